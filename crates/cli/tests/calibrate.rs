//! End-to-end test of `detr-pose calibrate` on the shipped model and two generated bins: the
//! threshold it writes is the one `eval` finds best on the same set, `eval` and `predict` take it
//! from the checkpoint unless `--threshold` says otherwise, the weights are copied unchanged, and
//! bad input ends in one line naming the file, with nothing written.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

fn detr_pose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .output()
        .expect("run detr-pose")
}

fn ok(output: Output, what: &str) -> String {
    assert!(
        output.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json")
}

fn s(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// The data section of a safetensors file (after the 8-byte length and the JSON header).
fn data_section(bytes: &[u8]) -> &[u8] {
    let length = u64::from_le_bytes(bytes[..8].try_into().expect("eight bytes")) as usize;
    &bytes[8 + length..]
}

fn config_of(checkpoint: &Path) -> Value {
    let bytes = std::fs::read(checkpoint).expect("checkpoint");
    let length = u64::from_le_bytes(bytes[..8].try_into().expect("eight bytes")) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + length]).expect("header");
    serde_json::from_str(header["__metadata__"]["config"].as_str().expect("config")).expect("json")
}

/// `images` generated bins of `objects` objects each (seed `seed`) in `dir/val`.
fn generate(dir: &Path, images: u32, objects: u32, seed: u64) -> std::path::PathBuf {
    let data = dir.join("val");
    let (images, objects, seed) = (images.to_string(), objects.to_string(), seed.to_string());
    let args = [
        "generate",
        "--out",
        s(&data),
        "--images",
        &images,
        "--objects",
        &objects,
    ];
    ok(
        detr_pose(&[&args[..], &["--seed", &seed]].concat()),
        "generate",
    );
    data
}

#[test]
fn calibrate_writes_the_best_f1_threshold_that_eval_and_predict_then_use() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = generate(dir.path(), 2, 20, 91);
    let calibrated = dir.path().join("calibrated.safetensors");
    let stdout = ok(
        detr_pose(&["calibrate", "--data", s(&data), "--out", s(&calibrated)]),
        "calibrate",
    );
    assert!(stdout.contains("calibrated"), "{stdout}");
    let threshold = config_of(&calibrated)["score_threshold"]
        .as_f64()
        .expect("a threshold in the config");
    assert!(threshold > 0.0 && threshold < 1.0, "{threshold}");
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/lite/detr-pose-lite.safetensors");
    assert_eq!(
        data_section(&std::fs::read(&calibrated).expect("calibrated")),
        data_section(&std::fs::read(&shipped).expect("shipped")),
        "the weights are copied byte for byte"
    );

    // eval of the shipped model on the same set finds the same best threshold; eval of the
    // calibrated one works at it, and there the threshold in force is the best.
    let report = |weights: Option<&Path>, name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec!["eval", "--data", s(&data), "--out", s(&out)];
        if let Some(w) = weights {
            args.extend(["--weights", s(w)]);
        }
        args.extend(extra);
        ok(detr_pose(&args), "eval");
        json(&out.join("metrics.json"))
    };
    // The shipped model holds the threshold calibrate chose on its validation split.
    let shipped_threshold = config_of(&shipped)["score_threshold"]
        .as_f64()
        .expect("the shipped model's own threshold");
    let before = report(None, "shipped", &[]);
    let in_force_before = before["settings"]["score_threshold"].as_f64().expect("t");
    assert!((in_force_before - shipped_threshold).abs() < 1e-6);
    let best = &before["operating_points"]["best_f1"];
    assert!((best["threshold"].as_f64().expect("best") - threshold).abs() < 1e-6);
    let after = report(Some(&calibrated), "calibrated", &[]);
    let in_force = &after["operating_points"]["at_threshold"];
    assert!((after["settings"]["score_threshold"].as_f64().expect("t") - threshold).abs() < 1e-6);
    for key in ["detections", "found", "f1"] {
        assert_eq!(in_force[key], best[key], "{key}");
    }
    let shown = shipped_threshold.to_string();
    let forced = report(Some(&calibrated), "forced", &["--threshold", &shown]);
    let in_force_forced = forced["settings"]["score_threshold"].as_f64().expect("t");
    assert!((in_force_forced - shipped_threshold).abs() < 1e-6);
    assert_eq!(
        forced["operating_points"]["at_threshold"],
        before["operating_points"]["at_threshold"]
    );

    // predict keeps what scores above the model's threshold, or above --threshold when given.
    let image = data.join("images").join("000000.png");
    let pick = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "predict",
            s(&image),
            "--weights",
            s(&calibrated),
            "--out",
            s(&out),
        ];
        args.extend(extra);
        ok(detr_pose(&args), "predict");
        json(&out.join("000000.json"))
    };
    let own = pick("own", &[]);
    assert!((own["score_threshold"].as_f64().expect("t") - threshold).abs() < 1e-6);
    let scores = |list: &Value| -> Vec<f64> {
        list["detections"]
            .as_array()
            .expect("detections")
            .iter()
            .map(|d| d["score"].as_f64().expect("score"))
            .collect()
    };
    assert!(scores(&own).iter().all(|&v| v > threshold));
    let given = pick("given", &["--threshold", "0.05"]);
    assert_eq!(given["score_threshold"].as_f64(), Some(0.05));
    assert!(scores(&given).len() > scores(&own).len());
}

/// `--fine-nms-iou` and `--token-nms-iou` on the shipped model (which has stride-8 proposals and
/// query selection): recorded beside the threshold, the staged copy gone, and a value outside
/// (0, 1] refused with nothing written.
#[test]
fn proposal_nms_is_written_with_the_threshold() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = generate(dir.path(), 1, 10, 93);
    for (flag, field, said) in [
        ("--fine-nms-iou", "fine_nms_iou", "stride-8 proposals"),
        ("--token-nms-iou", "token_nms_iou", "stride-16 tokens"),
    ] {
        let out = dir.path().join(format!("{field}.safetensors"));
        let stdout = ok(
            detr_pose(&[
                "calibrate",
                "--data",
                s(&data),
                "--out",
                s(&out),
                flag,
                "0.7",
            ]),
            "calibrate",
        );
        assert!(stdout.contains(said), "{stdout}");
        let config = config_of(&out);
        assert!((config[field].as_f64().expect("recorded") - 0.7).abs() < 1e-6);
        assert!(config["score_threshold"].as_f64().is_some());
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .expect("folder")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains("staged"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
        let refused = dir.path().join("refused.safetensors");
        let output = detr_pose(&[
            "calibrate",
            "--data",
            s(&data),
            "--out",
            s(&refused),
            flag,
            "1.5",
        ]);
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(&format!("{flag} 1.5")), "{stderr}");
        assert!(!refused.exists());
    }
}

#[test]
fn bad_input_is_one_line_naming_the_file_and_writes_nothing() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = generate(dir.path(), 1, 5, 92);
    let out = dir.path().join("out.safetensors");
    let image = data.join("images").join("000000.png");
    let missing = dir.path().join("missing");
    for (weights, data_dir, named) in [
        (image.as_path(), data.as_path(), image.as_path()),
        (Path::new(""), missing.as_path(), missing.as_path()),
    ] {
        let mut args = vec!["calibrate", "--data", s(data_dir), "--out", s(&out)];
        if !weights.as_os_str().is_empty() {
            args.extend(["--weights", s(weights)]);
        }
        let output = detr_pose(&args);
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
        assert_eq!(lines.len(), 1, "{stderr}");
        assert!(lines[0].contains(s(named)), "{stderr}");
        assert!(!out.exists(), "nothing written");
    }
}
