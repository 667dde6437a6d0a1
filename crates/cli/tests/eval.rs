//! End-to-end tests of `detr-pose eval` and `detr-pose baseline pca`, each in a fresh folder with a
//! hand-made dataset: three 160x120 PNG images with bright elongated rectangles (cans and boxes, whose
//! direction has flip symmetry) on a dark background; `--weights` runs a tiny random checkpoint over it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use burn::prelude::*;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::io::checkpoint::save_checkpoint;
use serde_json::{Value, json};

fn detr_pose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .output()
        .expect("run detr-pose")
}

/// Saves a tiny random DETR-POSE-2D drawn from `seed` at `path`. The device generator is one per
/// process and these tests run in parallel: seeding and drawing under one lock gives each test its
/// seed's weights, not an interleaving with another test's draws.
fn save_tiny_checkpoint(seed: u64, path: &Path) {
    static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _rng = DEVICE_RNG
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let device = Device::flex();
    device.seed(seed);
    let config = DetrPoseConfig::tiny();
    save_checkpoint(&config.init(&device), &config, path).expect("checkpoint saves");
}

/// One object: (category, centre x, centre y, half length, half width, angle deg).
type Rect = (u64, f64, f64, f64, f64, f64);

/// Writes the dataset into `dir`; returns its annotations (as written).
fn make_dataset(dir: &Path) -> Vec<Value> {
    std::fs::create_dir_all(dir.join("images")).expect("images folder");
    let scenes: [&[Rect]; 3] = [
        &[
            (2, 45.0, 40.0, 30.0, 9.0, 20.0),
            (3, 110.0, 80.0, 28.0, 10.0, 115.0),
        ],
        &[(2, 80.0, 60.0, 40.0, 12.0, 70.0)],
        &[
            (3, 50.0, 60.0, 35.0, 8.0, 0.0),
            (2, 120.0, 40.0, 25.0, 8.0, 145.0),
        ],
    ];
    let mut annotations = Vec::new();
    let mut images = Vec::new();
    for (i, objects) in scenes.iter().enumerate() {
        let image_id = i as u64 + 1;
        let name = format!("{i:06}.png");
        let img = image::RgbImage::from_fn(160, 120, |x, y| {
            let inside = objects.iter().any(|&(_, cx, cy, hl, hw, deg)| {
                let (s, c) = f64::to_radians(deg).sin_cos();
                let (dx, dy) = (f64::from(x) - cx, f64::from(y) - cy);
                (dx * c + dy * s).abs() <= hl && (-dx * s + dy * c).abs() <= hw
            });
            if inside {
                image::Rgb([210, 200, 190])
            } else {
                image::Rgb([25, 30, 35])
            }
        });
        img.save(dir.join("images").join(&name)).expect("write png");
        images.push(json!({"id": image_id, "file_name": name, "width": 160, "height": 120}));
        for (k, &(category, cx, cy, hl, hw, deg)) in objects.iter().enumerate() {
            let (s, c) = f64::to_radians(deg).sin_cos();
            let ex = hl * c.abs() + hw * s.abs();
            let ey = hl * s.abs() + hw * c.abs();
            let x0 = (cx - ex - 1.0).max(0.0);
            let y0 = (cy - ey - 1.0).max(0.0);
            let x1 = (cx + ex + 1.0).min(160.0);
            let y1 = (cy + ey + 1.0).min(120.0);
            annotations.push(json!({
                "id": image_id * 10 + k as u64, "image_id": image_id, "category_id": category,
                "bbox": [x0, y0, x1 - x0, y1 - y0], "area": 4.0 * hl * hw, "iscrowd": 0,
                "rotation": [c, s], "axis_px": 2.0 * hl, "visibility": 1.0 - 0.2 * k as f64
            }));
        }
    }
    let file = json!({
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "bottle", "symmetry": "none"},
                       {"id": 2, "name": "can", "symmetry": "flip"},
                       {"id": 3, "name": "box", "symmetry": "flip"}]
    });
    std::fs::write(
        dir.join("annotations.json"),
        serde_json::to_string_pretty(&file).expect("json"),
    )
    .expect("write annotations");
    annotations
}

/// A prediction file reproducing the annotations exactly.
fn perfect_predictions(annotations: &[Value], path: &Path) {
    let dets: Vec<Value> = annotations
        .iter()
        .map(|a| {
            let mut probs = vec![0.0; 5];
            probs[a["category_id"].as_u64().expect("category") as usize] = 1.0;
            json!({"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0,
                   "rotation": a["rotation"], "visibility": a["visibility"], "probs": probs})
        })
        .collect();
    std::fs::write(path, serde_json::to_string(&dets).expect("json")).expect("write predictions");
}

fn metrics(report: &Path) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(report.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics json")
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

#[test]
fn perfect_predictions_give_zero_errors_and_ap_one() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let annotations = make_dataset(&data);
    let preds = dir.path().join("perfect.json");
    perfect_predictions(&annotations, &preds);
    let report = dir.path().join("report");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&preds),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
        "--matcher",
        "s4",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = metrics(&report);
    assert_eq!(m["n_matched"], json!(annotations.len()));
    assert_eq!(m["n_angle_excluded"], json!(0));
    assert!(m["angle_error_deg"]["all"].as_f64().expect("angle") < 1e-3);
    assert_eq!(m["center_error_px"], json!(0.0));
    assert_eq!(m["class_error_pct"], json!(0.0));
    assert_eq!(m["visibility_error"], json!(0.0));
    // The paper's units, in metrics.json, report.md and the summary line.
    let paper = &m["paper_units"];
    assert_eq!(paper["center_error_normalised"], json!(0.0));
    assert_eq!(paper["class_error_top1_pct"], json!(0.0));
    assert_eq!(paper["visibility_error_signed"], json!(0.0));
    assert!(
        paper["angle_error_deg_mean_of_classes"]
            .as_f64()
            .expect("mean")
            < 1e-3
    );
    assert!(
        paper["angle_error_deg_every_axis"]["all"]
            .as_f64()
            .expect("all")
            < 1e-3
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("in the paper's units: centre 0.0000 (normalised)"),
        "{stdout}"
    );
    assert!((m["coco"]["AP"].as_f64().expect("AP") - 1.0).abs() < 1e-9);
    for t in ["5", "10", "20"] {
        assert!((m["orientation_ap"][t].as_f64().expect("orientation AP") - 1.0).abs() < 1e-9);
    }
    assert_eq!(m["settings"]["matcher"], json!("s4"));
    for figure in ["fig5.png", "fig6.png"] {
        let img = image::open(report.join(figure)).expect("figure decodes");
        assert!(img.width() > 100 && img.height() > 100);
    }
    for figure in ["fig5.svg", "fig6.svg"] {
        assert!(
            std::fs::read_to_string(report.join(figure))
                .expect("svg")
                .starts_with("<svg")
        );
    }
    let detections: Value = serde_json::from_str(
        &std::fs::read_to_string(report.join("detections.json")).expect("detections"),
    )
    .expect("json");
    assert_eq!(
        detections.as_array().expect("array").len(),
        annotations.len()
    );
    let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
    assert!(md.contains("| perfect |") && md.contains("fig5.png"));
    assert!(
        md.contains("| model | centre (normalised) | class top-1 (%) |"),
        "{md}"
    );
}

/// With a rotation cost, the matcher's pairs depend on the predicted vectors' length: each object
/// has a short vector along its axis and a unit one 30 deg off at the same box. Raw, the matcher takes
/// the unit one (Euclidean distance 0.52 against 0.9); scaled to unit length, the exact one.
#[test]
fn table_1_is_also_reported_on_unit_vectors_when_the_lengths_differ() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let annotations = make_dataset(&data);
    let dets: Vec<Value> = annotations
        .iter()
        .flat_map(|a| {
            let mut probs = vec![0.0; 5];
            probs[a["category_id"].as_u64().expect("category") as usize] = 1.0;
            let g: Vec<f64> = serde_json::from_value(a["rotation"].clone()).expect("rotation");
            let (s, c) = f64::to_radians(30.0).sin_cos();
            let turned = [g[0] * c - g[1] * s, g[0] * s + g[1] * c];
            [vec![0.1 * g[0], 0.1 * g[1]], turned.to_vec()].map(|rotation| {
                json!({"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"],
                       "score": 1.0, "rotation": rotation, "visibility": a["visibility"], "probs": probs})
            })
        })
        .collect();
    let preds = dir.path().join("raw.json");
    std::fs::write(&preds, serde_json::to_string(&dets).expect("json")).expect("write predictions");
    let report = dir.path().join("report");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&preds),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = metrics(&report);
    assert!((m["angle_error_deg"]["all"].as_f64().expect("angle") - 30.0).abs() < 1e-3);
    let unit = m["angle_error_deg_unit_vectors"]["all"]
        .as_f64()
        .expect("unit-vector angle");
    assert!(unit < 1e-3, "{unit}");
    let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
    assert!(
        md.contains("the angle means become: bottle -, box 0.00, can 0.00, all 0.00 deg"),
        "{md}"
    );
    // Unit vectors already: no second figure.
    let perfect = dir.path().join("perfect.json");
    perfect_predictions(&annotations, &perfect);
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&perfect),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
    ]);
    assert!(out.status.success());
    assert!(
        metrics(&report)
            .get("angle_error_deg_unit_vectors")
            .is_none()
    );
}

#[test]
fn pca_baseline_recovers_directions_and_compares_in_one_report() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let annotations = make_dataset(&data);
    let pca = dir.path().join("pca.json");
    let out = detr_pose(&[
        "baseline",
        "pca",
        "--data",
        path_str(&data),
        "--out",
        path_str(&pca),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pca_report = dir.path().join("pca-report");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&pca),
        "--data",
        path_str(&data),
        "--out",
        path_str(&pca_report),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = metrics(&pca_report);
    assert_eq!(m["n_matched"], json!(annotations.len()));
    for class in ["can", "box", "all"] {
        let err = m["angle_error_deg"][class].as_f64().expect("angle");
        assert!(err < 3.0, "{class}: {err} deg");
    }
    assert_eq!(
        m["visibility_error"],
        Value::Null,
        "the baseline has no visibility"
    );
    assert_eq!(m["pick"]["ranked_by"], json!("score"));
    // a second report drawn beside the baseline
    let preds = dir.path().join("perfect.json");
    perfect_predictions(&annotations, &preds);
    let report = dir.path().join("report");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&preds),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
        "--compare",
        path_str(&pca_report),
        "--label",
        "model",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
    assert!(md.contains("| model |") && md.contains("| pca |"), "{md}");
}

#[test]
fn malformed_prediction_file_is_one_clear_line() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    make_dataset(&data);
    let bad: PathBuf = dir.path().join("bad.json");
    std::fs::write(
        &bad,
        "[{\"image_id\": 1, \"category_id\": 2,\n \"bbox\": [1, 2, 3]}]",
    )
    .expect("write");
    let report = dir.path().join("report");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&bad),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("bad.json") && stderr.contains("line 2"),
        "{stderr}"
    );
    assert!(!report.exists(), "no partial report");
    // an unknown image id is named with the detection's index
    std::fs::write(
        &bad,
        r#"[{"image_id": 9, "category_id": 2, "bbox": [1, 2, 3, 4], "score": 0.5, "rotation": [1, 0]}]"#,
    )
    .expect("write");
    let out = detr_pose(&[
        "eval",
        "--predictions",
        path_str(&bad),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("bad.json: detection 0: image_id 9 is not in the dataset"),
        "{stderr}"
    );
    assert!(!report.exists(), "no partial report");
}

/// Each scenario with its own matcher: a checkpoint in a run folder is paired with the matcher the
/// run trained with (its config.json), unless --matcher says otherwise; outside a run, s5.
#[test]
fn a_run_checkpoint_is_paired_with_the_run_matcher() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    make_dataset(&data);
    let run = dir.path().join("run");
    std::fs::create_dir_all(run.join("checkpoints/step-00000004")).expect("run folder");
    let weights = run.join("last.safetensors");
    save_tiny_checkpoint(12, &weights);
    let in_step = run.join("checkpoints/step-00000004/last.safetensors");
    std::fs::copy(&weights, &in_step).expect("copied");
    let loose = dir.path().join("loose.safetensors");
    std::fs::copy(&weights, &loose).expect("copied");
    // The run's config as train writes it (only its matcher is read): scenario s3's costs.
    let s3 = json!({"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_rot": 1.0,
                    "rot_norm": "l1", "cost_vis": 0.0});
    std::fs::write(
        run.join("config.json"),
        json!({"matcher": s3, "epochs": 1}).to_string(),
    )
    .expect("config");
    let eval = |weights: &Path, extra: &[&str], name: &str| -> Output {
        let report = dir.path().join(name);
        let mut args = vec![
            "eval",
            "--weights",
            path_str(weights),
            "--data",
            path_str(&data),
            "--out",
            path_str(&report),
        ];
        args.extend(extra);
        detr_pose(&args)
    };
    let paired = |weights: &Path, extra: &[&str], name: &str| -> (Value, String) {
        let out = eval(weights, extra, name);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report = dir.path().join(name);
        let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
        (metrics(&report)["settings"].clone(), md)
    };
    for (weights, name) in [(&weights, "top"), (&in_step, "step")] {
        let (settings, md) = paired(weights, &[], name);
        assert_eq!(settings["matcher"], json!("s3"), "{name}");
        assert_eq!(settings["matcher_from"], json!("run"), "{name}");
        assert!(
            md.contains("Hungarian matcher s3 (the one the run trained with"),
            "{md}"
        );
    }
    let (settings, _) = paired(&weights, &["--matcher", "s1"], "flag");
    assert_eq!(
        (&settings["matcher"], &settings["matcher_from"]),
        (&json!("s1"), &json!("flag"))
    );
    let (settings, _) = paired(&loose, &[], "loose");
    assert_eq!(
        (&settings["matcher"], &settings["matcher_from"]),
        (&json!("s5"), &json!("default"))
    );
    // A run config that is not JSON is an error naming it.
    std::fs::write(run.join("config.json"), "{").expect("config");
    let out = eval(&weights, &[], "broken");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("config.json"));
}

#[test]
fn eval_runs_a_checkpoint_over_every_image() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let annotations = make_dataset(&data);
    let config = DetrPoseConfig::tiny();
    let weights = dir.path().join("tiny.safetensors");
    save_tiny_checkpoint(11, &weights);
    let report = dir.path().join("report");
    let out = detr_pose(&[
        "eval",
        "--weights",
        path_str(&weights),
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
        "--matcher",
        "s4",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = metrics(&report);
    // every object is matched to one of the queries
    assert_eq!(m["n_matched"], json!(annotations.len()));
    assert_eq!(m["label"], json!("tiny"));
    assert_eq!(m["n_detections"], json!(3 * config.queries));
    let detections: Value = serde_json::from_str(
        &std::fs::read_to_string(report.join("detections.json")).expect("detections"),
    )
    .expect("json");
    let first = &detections[0];
    let probs = first["probs"].as_array().expect("probs per query");
    assert_eq!(probs.len(), config.num_classes + 1);
    let sum: f64 = probs.iter().map(|p| p.as_f64().expect("number")).sum();
    assert!((sum - 1.0).abs() < 1e-6);
    assert!(first["visibility"].as_f64().is_some() && first["rotation"].as_array().is_some());
    // --tta flip / flip4: still one detection per query, each a merge of the views (other values)
    let flipped = dir.path().join("report-flip");
    for tta in ["flip", "flip4"] {
        let out = detr_pose(&[
            "eval",
            "--weights",
            path_str(&weights),
            "--data",
            path_str(&data),
            "--out",
            path_str(&flipped),
            "--matcher",
            "s4",
            "--tta",
            tta,
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(metrics(&flipped)["n_detections"], json!(3 * config.queries));
        let merged: Value = serde_json::from_str(
            &std::fs::read_to_string(flipped.join("detections.json")).expect("detections"),
        )
        .expect("json");
        assert_ne!(
            merged[0]["bbox"], first["bbox"],
            "{tta}: the mirrors' views took part"
        );
    }
    // a prediction file is not run, so --tta with it is refused
    let out = detr_pose(&[
        "eval",
        "--predictions",
        "x.json",
        "--tta",
        "flip",
        "--data",
        path_str(&data),
        "--out",
        path_str(&flipped),
    ]);
    let refused = |out: &Output| {
        !out.status.success()
            && String::from_utf8_lossy(&out.stderr).contains("cannot be used with")
    };
    assert!(refused(&out), "{}", String::from_utf8_lossy(&out.stderr));
    // both flags at once is refused by the parser
    let out = detr_pose(&[
        "eval",
        "--weights",
        path_str(&weights),
        "--predictions",
        "x.json",
        "--data",
        path_str(&data),
        "--out",
        path_str(&report),
    ]);
    assert!(refused(&out), "{}", String::from_utf8_lossy(&out.stderr));
}
