//! End-to-end tests of `detr-pose pose3d` and `detr-pose pose3d-eval`, running the built binary in a fresh
//! temporary folder each on a tiny dataset made by `detr-pose generate`: the stage-2 errors with
//! ground-truth inputs under thresholds set from measurements (docs/testing.md, "Stage 2"), clean and with
//! `--depth-noise`, the whole-chain path with a prediction file, `--json` output that parses, and bad
//! input ending in one clear line that names the file.

use std::path::Path;
use std::process::Output;

use serde_json::Value;

mod common;
use common::detr_pose;

fn assert_success(output: &Output, what: &str) {
    assert!(
        output.status.success(),
        "{what} failed: {}\n{}",
        String::from_utf8_lossy(&output.stderr),
        String::from_utf8_lossy(&output.stdout)
    );
}

/// `generate` of 4 images with 5 and 10 objects of every class, 320x240, into `dir/name`.
fn generate(dir: &Path, name: &str, noise: bool) {
    let mut args = vec![
        "generate",
        "--out",
        name,
        "--images",
        "4",
        "--objects",
        "5,10",
        "--classes",
        "bottle,can,box",
        "--width",
        "320",
        "--height",
        "240",
        "--seed",
        "3",
    ];
    if noise {
        args.push("--depth-noise");
    }
    assert_success(&detr_pose(&args, dir), "generate");
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn median(metrics: &Value, key: &str) -> f64 {
    metrics[key]["median"]
        .as_f64()
        .unwrap_or_else(|| panic!("{key}.median missing in {metrics}"))
}

/// Runs `pose3d-eval` on `data` and returns metrics.json, checking its contract keys.
fn evaluate(dir: &Path, data: &str, out: &str, extra: &[&str]) -> Value {
    let mut args = vec!["pose3d-eval", "--data", data, "--out", out];
    args.extend_from_slice(extra);
    assert_success(&detr_pose(&args, dir), "pose3d-eval");
    let metrics = read_json(&dir.join(out).join("metrics.json"));
    for key in ["axis_error_deg", "normal_error_deg", "translation_error_mm"] {
        for figure in ["median", "mean", "p90"] {
            assert!(
                metrics[key][figure].is_number(),
                "{key}.{figure} in {metrics}"
            );
        }
    }
    for key in ["ms_per_object", "n", "n_failed"] {
        assert!(metrics[key].is_number(), "{key} in {metrics}");
    }
    let report = std::fs::read_to_string(dir.join(out).join("report.md")).expect("report.md");
    assert!(
        report.contains("axis error deg") && report.contains("| all |"),
        "{report}"
    );
    metrics
}

#[test]
fn ground_truth_inputs_on_clean_and_noisy_depth() {
    let dir = tempfile::tempdir().expect("temporary directory");
    generate(dir.path(), "clean", false);
    generate(dir.path(), "noisy", true);
    let clean = evaluate(
        dir.path(),
        "clean",
        "report-clean",
        &["--min-visibility", "0.5"],
    );
    let noisy = evaluate(
        dir.path(),
        "noisy",
        "report-noisy",
        &["--min-visibility", "0.5"],
    );
    for (name, metrics, axis_max, translation_max) in [
        ("clean", &clean, AXIS_CLEAN_DEG, TRANSLATION_CLEAN_MM),
        ("noisy", &noisy, AXIS_NOISY_DEG, TRANSLATION_NOISY_MM),
    ] {
        let n = metrics["n"].as_u64().expect("n");
        let failed = metrics["n_failed"].as_u64().expect("n_failed");
        assert!(n >= 20, "{name}: only {n} objects");
        assert!(failed * 5 <= n, "{name}: {failed} of {n} failed");
        let axis = median(metrics, "axis_error_deg");
        let translation = median(metrics, "translation_error_mm");
        println!(
            "{name}: n {n} failed {failed} axis median {axis:.2} deg translation median {translation:.1} mm"
        );
        assert!(axis < axis_max, "{name}: axis median {axis} deg");
        assert!(
            translation < translation_max,
            "{name}: translation median {translation} mm"
        );
        assert!(metrics["ms_per_object"].as_f64().expect("ms") > 0.0);
        assert_eq!(metrics["inputs"], "ground_truth");
    }
    assert!(median(&noisy, "axis_error_deg") > median(&clean, "axis_error_deg"));
}

/// Thresholds above the medians measured on this dataset (4 images 320x240, seed 3, visibility >= 0.5,
/// 26 objects): clean axis 0.13 deg, translation 6.5 mm; `--depth-noise` axis 3.00 deg, translation
/// 8.8 mm. Translation is dominated by the class-typical half-thickness of bottles and boxes (true
/// sizes vary by +-10 mm; cans measure theirs from the box).
const AXIS_CLEAN_DEG: f64 = 1.0;
const TRANSLATION_CLEAN_MM: f64 = 15.0;
const AXIS_NOISY_DEG: f64 = 6.0;
const TRANSLATION_NOISY_MM: f64 = 15.0;

/// The ground truth of image `image_id` as a prediction file (what a perfect detector would write).
fn truth_as_predictions(data: &Path, image_id: Option<u64>) -> Value {
    let annotations = read_json(&data.join("annotations.json"));
    let predictions: Vec<Value> = annotations["annotations"]
        .as_array()
        .expect("annotations")
        .iter()
        .filter(|a| image_id.is_none_or(|id| a["image_id"].as_u64() == Some(id)))
        .map(|a| {
            serde_json::json!({
                "image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"],
                "score": 0.9, "rotation": a["rotation"], "visibility": a["visibility"],
            })
        })
        .collect();
    Value::Array(predictions)
}

#[test]
fn pose3d_json_parses_and_the_chain_matches_predictions() {
    let dir = tempfile::tempdir().expect("temporary directory");
    generate(dir.path(), "data", false);
    let data = dir.path().join("data");
    let coco = read_json(&data.join("annotations.json"));
    let image = &coco["images"][0];
    let image_id = image["id"].as_u64().expect("image id");
    let predictions = truth_as_predictions(&data, Some(image_id));
    let count = predictions.as_array().expect("array").len();
    assert!(count >= 1);
    std::fs::write(dir.path().join("detections.json"), predictions.to_string()).expect("write");
    // file_name is relative to the dataset folder (`images/000000.png`) or to its images/ folder.
    let file_name = image["file_name"].as_str().expect("file name");
    let image_path = if file_name.starts_with("images/") {
        format!("data/{file_name}")
    } else {
        format!("data/images/{file_name}")
    };
    let depth_path = format!("data/{}", image["depth_file"].as_str().expect("depth file"));
    let args = [
        "pose3d",
        "--image",
        &image_path,
        "--depth",
        &depth_path,
        "--camera",
        "data/camera.json",
        "--detections",
        "detections.json",
    ];
    let mut json_args = args.to_vec();
    json_args.push("--json");
    let output = detr_pose(&json_args, dir.path());
    assert_success(&output, "pose3d --json");
    // Detections from a file are not a model run: --tta beside them is refused.
    let mut tta_args = args.to_vec();
    tta_args.extend(["--tta", "flip"]);
    let refused = detr_pose(&tta_args, dir.path());
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("cannot be used with"));
    let report: Value = serde_json::from_slice(&output.stdout).expect("stdout is JSON");
    let objects = report["objects"].as_array().expect("objects");
    assert_eq!(objects.len(), count);
    let mut ok = 0;
    for object in objects {
        let status = object["status"].as_str().expect("status");
        if status == "ok" {
            ok += 1;
            let pose = &object["fit"]["camera_from_object"];
            assert_eq!(pose["R"].as_array().expect("R").len(), 9);
            assert_eq!(pose["t"].as_array().expect("t").len(), 3);
            assert!(
                pose["t"][2].as_f64().expect("tz") > 0.1,
                "in front of the camera: {object}"
            );
            assert!(object["fit"]["residual_mm"].as_f64().expect("residual") >= 0.0);
            assert!(object["inliers"].as_u64().expect("inliers") >= 12);
        } else {
            assert!(object["fit"].is_null());
        }
        assert!(object["category"].is_string() && object["score"].is_number());
    }
    assert!(ok * 2 >= count, "{ok} of {count} ok");
    // The text form names every object.
    let output = detr_pose(&args, dir.path());
    assert_success(&output, "pose3d");
    let text = String::from_utf8_lossy(&output.stdout);
    assert_eq!(
        text.lines().filter(|l| l.starts_with('#')).count(),
        count,
        "{text}"
    );

    // The whole chain with perfect predictions of every image equals the ground-truth path.
    std::fs::write(
        dir.path().join("all.json"),
        truth_as_predictions(&data, None).to_string(),
    )
    .expect("write");
    let chain = evaluate(dir.path(), "data", "chain", &["--predictions", "all.json"]);
    let truth = evaluate(dir.path(), "data", "truth", &[]);
    assert_eq!(chain["inputs"], "predictions");
    assert_eq!(chain["n"], truth["n"]);
    assert_eq!(chain["matching"]["n_false_positives"], 0);
    assert_eq!(
        median(&chain, "axis_error_deg"),
        median(&truth, "axis_error_deg")
    );

    // pose3d-eval makes eval's checks on a prediction file: one line naming the file and the
    // detection, a non-zero exit, no report.
    let mut all = truth_as_predictions(&data, None);
    for (key, value, expected) in [
        (
            "category_id",
            serde_json::json!(99),
            "unknown category_id 99",
        ),
        ("score", serde_json::json!(5.0), "score 5 is outside [0, 1]"),
        (
            "visibility",
            serde_json::json!(-3e12),
            "visibility -3000000000000 is not a finite number within 1e9",
        ),
        (
            "image_id",
            serde_json::json!(777),
            "image_id 777 is not in the dataset",
        ),
        (
            "polarity",
            serde_json::json!(1.5),
            "polarity 1.5 is outside [0, 1]",
        ),
        // Finite in f64 but infinite in the matcher's f32: refused by the reader.
        (
            "rotation",
            serde_json::json!([1e308, 0.0]),
            "has a value beyond 1e9",
        ),
    ] {
        let good = all[1][key].clone();
        all[1][key] = value;
        std::fs::write(dir.path().join("bad.json"), all.to_string()).expect("write");
        all[1][key] = good;
        let out = detr_pose(
            &[
                "pose3d-eval",
                "--data",
                "data",
                "--out",
                "bad-report",
                "--predictions",
                "bad.json",
            ],
            dir.path(),
        );
        let line = stderr_line(&out);
        assert!(
            line.contains("bad.json") && line.contains("detection 1") && line.contains(expected),
            "{key}: {line}"
        );
        assert!(!dir.path().join("bad-report").exists(), "no partial output");
    }
}

fn stderr_line(output: &Output) -> String {
    assert!(!output.status.success(), "expected a failure");
    let stderr = String::from_utf8_lossy(&output.stderr).trim().to_string();
    assert_eq!(stderr.lines().count(), 1, "one line expected: {stderr}");
    stderr
}

#[test]
fn bad_input_ends_in_one_line_naming_the_file() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let path = dir.path();
    std::fs::write(
        path.join("camera.json"),
        r#"{"fx": 500, "fy": 500, "cx": 16, "cy": 12, "width": 32, "height": 24, "depth_scale": 1}"#,
    )
    .expect("write");
    image::RgbImage::new(32, 24)
        .save(path.join("rgb.png"))
        .expect("rgb");
    image::RgbImage::new(32, 24)
        .save(path.join("colour-depth.png"))
        .expect("rgb");
    std::fs::write(path.join("detections.json"), "[]").expect("write");
    std::fs::write(path.join("broken.json"), "{\"fx\": ").expect("write");
    let run = |depth: &str, camera: &str| {
        detr_pose(
            &[
                "pose3d",
                "--image",
                "rgb.png",
                "--depth",
                depth,
                "--camera",
                camera,
                "--detections",
                "detections.json",
            ],
            path,
        )
    };
    let line = stderr_line(&run("missing.png", "camera.json"));
    assert!(line.contains("missing.png"), "{line}");
    let line = stderr_line(&run("colour-depth.png", "camera.json"));
    assert!(
        line.contains("colour-depth.png") && line.contains("16-bit"),
        "{line}"
    );
    let line = stderr_line(&run("colour-depth.png", "broken.json"));
    assert!(line.contains("broken.json"), "{line}");
    let line = stderr_line(&detr_pose(
        &[
            "pose3d",
            "--image",
            "rgb.png",
            "--depth",
            "colour-depth.png",
            "--camera",
            "camera.json",
            "--duplicate-iou",
            "1.5",
        ],
        path,
    ));
    assert!(line.contains("--duplicate-iou 1.5"), "{line}");
    let line = stderr_line(&detr_pose(
        &["pose3d-eval", "--data", "nowhere", "--out", "report"],
        path,
    ));
    assert!(line.contains("nowhere"), "{line}");
    assert!(!path.join("report").exists(), "no partial output");
}
