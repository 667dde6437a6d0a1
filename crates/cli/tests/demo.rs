//! `detr-pose demo` end to end in a fresh folder: every file it promises is written and parses, with the
//! shipped `lite` model (whose accuracy on the demo's fixed-seed images is bounded here) and with a
//! checkpoint given by `--weights` (a tiny model trained for one epoch by `detr-pose train`).

use std::path::Path;
use std::process::Command;

fn detr_pose(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the binary runs")
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn assert_png(path: &Path) {
    let image = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(image.width() > 0 && image.height() > 0);
}

#[test]
fn demo_writes_every_file_it_promises() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let out = detr_pose(dir.path(), &["demo", "--out", "demo"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let demo = dir.path().join("demo");
    let dataset = json(&demo.join("dataset/annotations.json"));
    assert_eq!(dataset["images"].as_array().map(Vec::len), Some(4));
    assert_png(&demo.join("contact_sheet.png"));
    let report = json(&demo.join("report-pca/metrics.json"));
    assert!(report["angle_error_deg"]["all"].as_f64().is_some());
    assert!(report["fig5"].as_array().is_some_and(|f| !f.is_empty()));
    assert_png(&demo.join("report-pca/fig5.png"));
    assert!(demo.join("report-pca/report.md").exists());
    for pose in ["pose3d-gt", "pose3d-pca"] {
        let metrics = json(&demo.join(pose).join("metrics.json"));
        let median = metrics["axis_error_deg"]["median"]
            .as_f64()
            .expect("axis median");
        assert!(median.is_finite());
    }
    // The stage-2 error from ground-truth directions is small on these scenes (measured 0.54 deg).
    let gt = json(&demo.join("pose3d-gt/metrics.json"));
    assert!(gt["axis_error_deg"]["median"].as_f64().expect("median") < 2.0);
    assert!(
        stdout.contains("PCA baseline") && stdout.contains("contact sheet"),
        "{stdout}"
    );

    // The shipped model ran: an overlay and a pick list per image, sorted by score times predicted
    // visibility times the heading confidence (`polarity`, which every entry carries).
    let mut found = 0;
    for i in 0..4 {
        let pick = json(&demo.join(format!("predict/{i:06}.json")));
        let detections = pick["detections"].as_array().expect("detections");
        found += detections.len();
        let priority: Vec<f64> = detections
            .iter()
            .map(|d| {
                let polarity = d["polarity"].as_f64().expect("polarity");
                assert!((0.5..=1.0).contains(&polarity), "{d}");
                d["score"].as_f64().expect("score")
                    * d["visibility"].as_f64().expect("visibility")
                    * polarity
            })
            .collect();
        assert!(
            priority.windows(2).all(|w| w[0] >= w[1]),
            "pick list sorted by score x visibility x heading confidence: {priority:?}"
        );
        assert_png(&demo.join(format!("predict/{i:06}.png")));
    }
    assert!(found > 0, "the shipped model's overlays show detections");
    let model = json(&demo.join("report-model/metrics.json"));
    let angle = model["angle_error_deg"]["all"]
        .as_f64()
        .expect("angle error");
    let pca = report["angle_error_deg"]["all"]
        .as_f64()
        .expect("angle error");
    // Bounds from the measurements in models/lite/README.md, with margins.
    assert!(
        angle < SHIPPED_ANGLE_BOUND_DEG,
        "shipped model: mean angle error {angle:.2} deg on the demo images (PCA {pca:.2})"
    );
    let centre = model["center_error_px"].as_f64().expect("centre error");
    assert!(
        centre < SHIPPED_CENTRE_BOUND_PX,
        "shipped model: centre error {centre:.1} px on the demo images"
    );
    let ap = model["coco"]["AP"].as_f64().expect("COCO AP");
    assert!(ap > SHIPPED_AP_MIN, "shipped model: COCO AP {ap:.3}");
    // The objects the model finds at IoU 0.5, each judged by the detection that claims it: a
    // pairing the matcher's rotation cost cannot choose.
    let found = model["localised"]["n_matched"]
        .as_u64()
        .expect("found count");
    assert!(
        found >= SHIPPED_FOUND_MIN,
        "shipped model: {found} objects found at IoU 0.5"
    );
    let found_angle = model["localised"]["angle_error_deg"]["all"]
        .as_f64()
        .expect("found angle error");
    assert!(
        found_angle < SHIPPED_FOUND_ANGLE_BOUND_DEG,
        "shipped model: angle error {found_angle:.2} deg of the objects found at IoU 0.5"
    );
    // The heading confidence means something: the bottles the model is sure of (>= 0.9) are
    // reversed less often than all it found (measured: 0 of 14 against 10 of 39; part 9 0 of 13
    // against 9 of 37; part 8 0 of 10 against 10 of 38).
    let sure = &model["localised"]["reversed_when_sure"]["bottle"];
    let all = &model["localised"]["reversed"]["bottle"];
    assert!(
        sure.as_f64().expect("sure bottles") < all.as_f64().expect("found bottles"),
        "reversed when sure {sure}, all {all}"
    );
    assert!(demo.join("pose3d-model/metrics.json").exists());
    assert!(demo.join("report-model/report.md").exists());
    assert!(stdout.contains("lite (shipped)"), "{stdout}");
}

/// Mean angle error (Table 1, s5) the shipped model must stay under on the demo's images: measured
/// 8.66 deg (the previous checkpoints 10.05, 10.65, 13.8, 15.4, 17.2, 21.6 and 22.0, and 34.4 for
/// the one whose rotation head read only the decoder output).
const SHIPPED_ANGLE_BOUND_DEG: f64 = 18.0;
/// Mean centre error over the Hungarian pairs: measured 19.3 px (the previous checkpoints 23.0,
/// 25.2, 29.0, 30.3, 28.7 and 25.9).
const SHIPPED_CENTRE_BOUND_PX: f64 = 31.0;
/// COCO AP the shipped model must stay above: measured 0.275 (the previous checkpoints 0.256,
/// 0.216, 0.163, 0.161, 0.163 and 0.161).
const SHIPPED_AP_MIN: f64 = 0.2;
/// Objects of the demo's 108 found at IoU 0.5: measured 87 (the previous checkpoints 88, 83, 61,
/// 62, 65 and 65).
const SHIPPED_FOUND_MIN: u64 = 78;
/// Their mean angle error: measured 32.0 deg (the previous checkpoints 31.2, 31.4, 35.2, 36.7,
/// 30.6, 29.6 and 41.4, and 66.5, random directions, for the one before). On 4 images it swings
/// with a few reversed bottles (10 of the 39 found here), so the bound leaves room for that.
const SHIPPED_FOUND_ANGLE_BOUND_DEG: f64 = 45.0;

#[test]
fn demo_with_a_checkpoint_runs_the_model_stages() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let first = detr_pose(dir.path(), &["demo", "--out", "first"]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    // A tiny model trained for one epoch on the demo's images, batch 2, on `replicas` threads.
    let train_tiny = |out: &str, replicas: &str| {
        detr_pose(
            dir.path(),
            &[
                "train",
                "--train",
                "first/dataset",
                "--val",
                "first/dataset",
                "--out",
                out,
                "--model",
                "tiny",
                "--epochs",
                "1",
                "--batch-size",
                "2",
                "--short-side",
                "96",
                "--replicas",
                replicas,
            ],
        )
    };
    let train = train_tiny("run", "2");
    assert!(
        train.status.success(),
        "{}",
        String::from_utf8_lossy(&train.stderr)
    );
    let config = json(&dir.path().join("run/config.json"));
    assert_eq!(config["replicas"], 2, "two replicas, each with one image");
    // More replicas than images per step: one line naming the flag, and no run folder.
    let bad = train_tiny("bad-run", "3");
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success());
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("--replicas"), "{stderr}");
    assert!(!dir.path().join("bad-run").exists(), "{stderr}");
    for name in [
        "last.safetensors",
        "metrics.jsonl",
        "config.json",
        "state.json",
    ] {
        assert!(dir.path().join("run").join(name).exists(), "{name}");
    }
    assert_png(&dir.path().join("run/loss_curve.png"));
    let out = detr_pose(
        dir.path(),
        &["demo", "--out", "demo", "--weights", "run/last.safetensors"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let demo = dir.path().join("demo");
    for i in 0..4 {
        let pick = json(&demo.join(format!("predict/{i:06}.json")));
        assert!(pick.is_object() || pick.is_array());
        assert_png(&demo.join(format!("predict/{i:06}.png")));
    }
    let report = json(&demo.join("report-model/metrics.json"));
    assert!(report["n_detections"].as_u64().is_some_and(|n| n > 0));
    assert!(demo.join("pose3d-model/metrics.json").exists());
    assert!(String::from_utf8_lossy(&out.stdout).contains("model"));
    // --tta reaches every model run: the pick lists, the report and the summary.
    let out = detr_pose(
        dir.path(),
        &[
            "demo",
            "--out",
            "demo-tta",
            "--weights",
            "run/last.safetensors",
            "--tta",
            "flip4",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tta = dir.path().join("demo-tta");
    assert_eq!(json(&tta.join("predict/000000.json"))["tta"], "flip4");
    // eval ran the merged views too: the same checkpoint on the same images, other detections.
    let boxes = |demo: &Path| json(&demo.join("report-model/detections.json"))[0]["bbox"].clone();
    assert_ne!(boxes(&tta), boxes(&demo));
    assert_eq!(
        json(&tta.join("report-model/metrics.json"))["label"],
        "model, flip4"
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("model, flip4"));

    // Stage 2 straight from the model: every kept detection gets a status, and the JSON parses.
    let pose = detr_pose(
        dir.path(),
        &[
            "pose3d",
            "--weights",
            "run/last.safetensors",
            "--image",
            "first/dataset/images/000000.png",
            "--depth",
            "first/dataset/depth/000000.png",
            "--camera",
            "first/dataset/camera.json",
            "--threshold",
            "0",
            "--json",
        ],
    );
    assert!(
        pose.status.success(),
        "{}",
        String::from_utf8_lossy(&pose.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&pose.stdout).expect("pose3d --json parses");
    let objects = report["objects"].as_array().expect("objects");
    assert!(!objects.is_empty(), "threshold 0 keeps every query");
    assert!(
        objects
            .iter()
            .all(|o| o["status"].is_string() || o["status"].is_object())
    );
}
