//! The paper's model choices as options, end to end through the real binary: data with COCO's
//! category ids and modal boxes (`generate --category-ids coco --bbox modal`), a model that keeps
//! COCO's 92-way class head and the unnormalised visibility (`train --class-head coco
//! --visibility-activation none`), scored by `eval`; and the mismatches between data and head
//! refused before any training, naming the file and the flag that fixes them.

use std::path::Path;

use serde_json::Value;

mod common;
use common::{detr_pose, tiny_train};

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).expect("readable")).expect("json")
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Generates `name` (160x120, 5 objects a bin) with `extra` flags.
fn generate(dir: &Path, name: &str, images: &str, seed: &str, extra: &[&str]) {
    let mut args = vec![
        "generate",
        "--out",
        name,
        "--images",
        images,
        "--width",
        "160",
        "--height",
        "120",
        "--objects",
        "5",
        "--seed",
        seed,
        "--threads",
        "2",
    ];
    args.extend(extra);
    let out = detr_pose(&args, dir);
    assert!(out.status.success(), "{}", stderr(&out));
}

/// `args` run in `dir` and refused: the error message.
fn refused(dir: &Path, args: &[&str]) -> String {
    let out = detr_pose(args, dir);
    assert!(!out.status.success(), "{args:?} was not refused");
    stderr(&out)
}

/// A one-epoch tiny run (batch 2, short side 64) from `train` to `val` into `out`, then `extra`.
fn train_args<'a>(train: &'a str, val: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = tiny_train(
        train,
        val,
        out,
        &["--epochs", "1", "--batch-size", "2", "--short-side", "64"],
    );
    args.extend(extra);
    args
}

#[test]
fn coco_head_and_unnormalised_visibility_train_and_evaluate() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let d = dir.path();
    let paper = ["--category-ids", "coco", "--bbox", "modal"];
    generate(d, "train", "4", "1", &paper);
    generate(d, "val", "2", "2", &paper);
    generate(d, "own", "2", "2", &[]);
    let categories: Vec<u64> = read_json(&d.join("train/annotations.json"))["categories"]
        .as_array()
        .expect("categories")
        .iter()
        .map(|c| c["id"].as_u64().expect("id"))
        .collect();
    assert_eq!(categories, [44, 47]);

    // An unknown value names the known ones.
    for (command, flag, value, known) in [
        (
            "generate",
            "--bbox",
            "fuzzy",
            "expected `amodal` or `modal`",
        ),
        (
            "generate",
            "--category-ids",
            "imagenet",
            "expected `own` or `coco`",
        ),
        (
            "train",
            "--visibility-activation",
            "tanh",
            "expected `sigmoid` or `none`",
        ),
    ] {
        let out = detr_pose(&[command, flag, value], d);
        assert!(!out.status.success());
        assert!(stderr(&out).contains(known), "{}", stderr(&out));
    }
    // COCO's ids with a fresh head of our 4 indices: refused, naming the file and the flag.
    let message = refused(d, &train_args("train", "val", "refused", &[]));
    assert!(
        message.contains("category 44 (bottle)") && message.contains("--class-head coco"),
        "{message}"
    );
    assert!(message.contains("train"), "{message}");
    // The same in the validation set alone: its flag is named.
    let message = refused(d, &train_args("own", "val", "refused-val", &[]));
    assert!(
        message.contains("invalid --val") && message.contains("category 44 (bottle)"),
        "{message}"
    );
    // Our ids with COCO's head: bottle 1 would be COCO's person; refused, naming the generate flag.
    let args = train_args("own", "own", "refused-own", &["--class-head", "coco"]);
    let message = refused(d, &args);
    assert!(
        message.contains("category 1 (bottle)") && message.contains("--category-ids coco"),
        "{message}"
    );
    assert!(!d.join("refused-own/last.safetensors").exists());
    // The ground-truth-box rotation term trains the rotation head on pixels, which tiny has not.
    let args = train_args("own", "own", "refused-truth", &["--rotation-on-truth", "1"]);
    let message = refused(d, &args);
    assert!(
        message.contains("--rotation-on-truth 1") && message.contains("--rotation-roi-grid 0"),
        "{message}"
    );
    assert!(!d.join("refused-truth/last.safetensors").exists());
    // Dense encoder supervision needs query selection's proposals, which tiny has not.
    let args = train_args("own", "own", "refused-dense", &["--dense-encoder", "4"]);
    let message = refused(d, &args);
    assert!(
        message.contains("--dense-encoder 4") && message.contains("query selection"),
        "{message}"
    );
    assert!(!d.join("refused-dense/last.safetensors").exists());

    // The paper's choices train and evaluate.
    let flags = [
        "--class-head",
        "coco",
        "--visibility-activation",
        "none",
        "--lr",
        "1e-3",
    ];
    let out = detr_pose(&train_args("train", "val", "run", &flags), d);
    assert!(out.status.success(), "{}", stderr(&out));
    let model = &read_json(&d.join("run/config.json"))["model"];
    assert_eq!(model["num_classes"], 91);
    assert_eq!(model["visibility_activation"], "none");
    let names: Vec<(u64, &str)> = model["categories"]
        .as_array()
        .expect("categories")
        .iter()
        .map(|c| {
            (
                c["id"].as_u64().expect("id"),
                c["name"].as_str().expect("name"),
            )
        })
        .collect();
    assert_eq!(names, [(44, "bottle"), (47, "can")]);
    let out = detr_pose(
        &[
            "eval",
            "--weights",
            "run/last.safetensors",
            "--data",
            "val",
            "--out",
            "report",
        ],
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let detections = read_json(&d.join("report/detections.json"));
    let detections = detections.as_array().expect("array");
    let first = &detections[0];
    // One query of 92 classes (COCO's 91 + no object), named by COCO's ids.
    assert_eq!(first["probs"].as_array().expect("probs").len(), 92);
    assert!(
        detections
            .iter()
            .all(|det| [44, 47].contains(&det["category_id"].as_u64().expect("id")))
    );
    let metrics = read_json(&d.join("report/metrics.json"));
    assert!(metrics["visibility_error"].as_f64().is_some(), "{metrics}");
    assert!(
        metrics["paper_units"]["visibility_error_signed"]
            .as_f64()
            .is_some()
    );
    // The raw visibility is written as the model said it (crates/model/src/nn/detr.rs tests that it
    // is the sigmoid's input), and eval read it.
    assert!(
        detections
            .iter()
            .all(|det| det["visibility"].as_f64().is_some_and(f64::is_finite))
    );
}
