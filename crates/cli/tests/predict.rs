//! End-to-end tests of `detr-pose forward` and `detr-pose predict`, running the built binary in a fresh
//! temporary folder each: raw outputs against the PyTorch reference (crates/model/tests/fixtures, made
//! by scripts/make_reference_fixtures.py), the JSON and overlay PNG of `predict` on a tiny random
//! checkpoint with both pose heads, and bad input ending in one clear line that names the file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use burn::prelude::*;
use detr_pose_model::box_ops::iou_xyxy;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::io::checkpoint::save_checkpoint;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../model/tests/fixtures")
}

fn detr_pose(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        // The default device, whatever the caller's environment says.
        .env_remove("DETR_POSE_DEVICE")
        .output()
        .expect("the binary runs")
}

/// `detr-pose forward --weights W --image I --out O EXTRA...` in `dir`.
fn forward(weights: &Path, image: &Path, out: &Path, extra: &[&str], dir: &Path) -> Output {
    let mut args = vec![
        "forward",
        "--weights",
        weights.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    detr_pose(&args, dir)
}

/// The device generator is one per process and the tests of this file run in parallel: every draw
/// (a seeded one, and an unseeded one that would advance the generator under it) happens under this
/// lock, so every test gets the same weights (without it a test's model depended on another test's
/// draws, and the mirror check once failed with a gap of 2.0e-3).
fn device_rng() -> std::sync::MutexGuard<'static, ()> {
    static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    DEVICE_RNG
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A tiny random DETR-POSE-2D (both pose heads, 20 queries) saved as this project's checkpoint.
fn tiny_checkpoint(dir: &Path) -> PathBuf {
    let _rng = device_rng();
    let device = Device::flex();
    device.seed(7);
    let config = DetrPoseConfig::tiny();
    let model = config.init(&device);
    let path = dir.join("tiny.safetensors");
    save_checkpoint(&model, &config, &path).expect("checkpoint saves");
    path
}

/// The tensors of a safetensors file: name -> (shape, f32 values).
fn read_tensors(path: &Path) -> std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    file.tensors()
        .into_iter()
        .map(|(name, view)| {
            assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}");
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (name, (view.shape().to_vec(), values))
        })
        .collect()
}

/// Largest |a - b| over `ours` and the leading values of `reference` (the reference batch's first image).
fn largest_difference(ours: &[f32], reference: &[f32]) -> f32 {
    ours.iter()
        .zip(&reference[..ours.len()])
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
}

fn stderr_line(output: &Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr).trim().to_string();
    assert_eq!(
        stderr.lines().count(),
        1,
        "one line expected, got:\n{stderr}"
    );
    stderr
}

#[test]
fn forward_matches_the_pytorch_reference() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("raw.safetensors");
    let weights = fixtures().join("notimm.pth");
    let image = fixtures().join("input.png");
    let output = forward(&weights, &image, &out, &["--no-resize"], dir.path());
    assert!(output.status.success(), "{output:?}");
    let ours = read_tensors(&out);
    // A DETR without pose heads: exactly the two DETR outputs.
    assert_eq!(
        ours.keys().collect::<Vec<_>>(),
        vec!["pred_boxes", "pred_logits"]
    );
    // The reference batch's first image is input.png at its own size, unpadded.
    let reference = read_tensors(&fixtures().join("notimm-reference.safetensors"));
    for name in ["pred_logits", "pred_boxes"] {
        let (shape, values) = &ours[name];
        let (reference_shape, reference_values) = &reference[name];
        assert_eq!(shape[..], reference_shape[1..], "{name}");
        let worst = largest_difference(values, reference_values);
        assert!(worst < 1e-4, "{name}: largest difference {worst}");
    }
    // Written atomically: no temporary file left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("raw.safetensors")]);
}

#[test]
fn forward_checks_itself_against_a_reference_file() {
    // What scripts/gpu_check.sh runs on a GPU: the reference equality of the Rust tests, from the
    // binary alone.
    let dir = tempfile::tempdir().unwrap();
    let weights = fixtures().join("notimm.pth");
    let image = fixtures().join("input.png");
    let out = dir.path().join("raw.safetensors");
    let reference = fixtures().join("notimm-reference.safetensors");
    let reference = reference.to_str().unwrap();
    let output = forward(
        &weights,
        &image,
        &out,
        &["--no-resize", "--reference", reference],
        dir.path(),
    );
    assert!(output.status.success(), "{output:?}");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("largest difference from") && stdout.contains("pred_logits"),
        "{stdout}"
    );
    // Tighter than f32 rounding: refused, naming the tensor.
    let output = forward(
        &weights,
        &image,
        &out,
        &[
            "--no-resize",
            "--reference",
            reference,
            "--max-diff",
            "1e-12",
        ],
        dir.path(),
    );
    assert!(!output.status.success());
    let last = |output: &Output| {
        let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
        stderr.trim().lines().last().unwrap_or_default().to_string()
    };
    assert!(last(&output).contains("more than --max-diff"), "{output:?}");
    // Another model's reference (same shapes, other weights): refused at the default 1e-4.
    let other = fixtures().join("timm-reference.safetensors");
    let output = forward(
        &weights,
        &image,
        &out,
        &["--no-resize", "--reference", other.to_str().unwrap()],
        dir.path(),
    );
    assert!(!output.status.success());
    assert!(
        last(&output).contains("timm-reference.safetensors"),
        "{output:?}"
    );
}

/// `--precision bf16 / f16` computes in that type (the outputs move away from f32's) and stays close
/// to the PyTorch reference: measured on this fixture, largest logit difference 4.4e-2 (bf16) and
/// 3.4e-3 (f16) against 1.2e-6 in f32.
#[test]
fn forward_in_half_precision_stays_near_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let weights = fixtures().join("notimm.pth");
    let image = fixtures().join("input.png");
    let reference = read_tensors(&fixtures().join("notimm-reference.safetensors"));
    for (precision, lower, upper) in [("bf16", 1e-3, 0.2), ("f16", 1e-4, 0.03)] {
        let out = dir.path().join(format!("{precision}.safetensors"));
        let extra = ["--no-resize", "--precision", precision];
        let output = forward(&weights, &image, &out, &extra, dir.path());
        assert!(output.status.success(), "{output:?}");
        let ours = read_tensors(&out);
        let worst = largest_difference(&ours["pred_logits"].1, &reference["pred_logits"].1);
        assert!(
            worst > lower && worst < upper,
            "{precision}: largest logit difference {worst} outside ({lower}, {upper})"
        );
    }
}

#[test]
fn forward_writes_the_pose_heads_with_their_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let out = dir.path().join("raw.safetensors");
    let image = fixtures().join("input.png");
    let output = forward(&weights, &image, &out, &[], dir.path());
    assert!(output.status.success(), "{output:?}");
    let tensors = read_tensors(&out);
    let shape = |name: &str| tensors[name].0.clone();
    // tiny: 20 queries, num_classes 4 (+ no object).
    assert_eq!(shape("pred_logits"), vec![20, 5]);
    assert_eq!(shape("pred_boxes"), vec![20, 4]);
    assert_eq!(shape("pred_rot"), vec![20, 2]);
    assert_eq!(shape("pred_vis"), vec![20, 1]);
    assert!(
        tensors["pred_boxes"]
            .1
            .iter()
            .all(|v| (0.0..=1.0).contains(v))
    );
    assert!(
        tensors["pred_vis"]
            .1
            .iter()
            .all(|v| (0.0..=1.0).contains(v))
    );
}

#[test]
fn predict_writes_sorted_json_and_an_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let image = fixtures().join("input.png");
    let out = dir.path().join("predictions");
    let output = detr_pose(
        &[
            "predict",
            "--weights",
            weights.to_str().unwrap(),
            image.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threshold",
            "0",
            "--duplicate-iou",
            "1",
            "--json",
        ],
        dir.path(),
    );
    assert!(output.status.success(), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("tensors loaded"), "load report: {stderr}");

    let text = std::fs::read_to_string(out.join("input.json")).unwrap();
    let result: serde_json::Value = serde_json::from_str(&text).unwrap();
    let input = image::open(&image).unwrap().to_rgb8();
    assert_eq!(result["width"], input.width());
    assert_eq!(result["height"], input.height());
    let detections = result["detections"].as_array().unwrap();
    // Threshold 0 and no duplicate suppression keep every query of the random model.
    assert_eq!(detections.len(), 20);
    let mut previous_priority = f64::INFINITY;
    for detection in detections {
        let visibility = detection["visibility"].as_f64().unwrap();
        // The heading's confidence from the raw vector's length, in every entry.
        let polarity = detection["polarity"].as_f64().unwrap();
        assert!((0.5..=1.0).contains(&polarity));
        let priority = visibility * detection["score"].as_f64().unwrap() * polarity;
        assert!(
            priority <= previous_priority,
            "sorted by score x visibility x heading confidence"
        );
        assert!((0.0..=1.0).contains(&visibility));
        previous_priority = priority;
        let category = detection["category_id"].as_u64().unwrap();
        assert!(category <= 3, "a class index, never no-object (4)");
        let name = detection["category"].as_str().unwrap();
        let expected = ["class 0", "bottle", "can", "box"][category as usize];
        assert_eq!(name, expected);
        let score = detection["score"].as_f64().unwrap();
        assert!(score > 0.0 && score <= 1.0);
        let rotation: Vec<f64> = serde_json::from_value(detection["rotation"].clone()).unwrap();
        let norm = (rotation[0].powi(2) + rotation[1].powi(2)).sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "unit rotation, norm {norm}");
        let angle = detection["angle_deg"].as_f64().unwrap();
        assert!((angle - rotation[1].atan2(rotation[0]).to_degrees()).abs() < 1e-3);
        let xywh: Vec<f64> = serde_json::from_value(detection["bbox_xywh_px"].clone()).unwrap();
        let xyxy: Vec<f64> = serde_json::from_value(detection["bbox_xyxy_px"].clone()).unwrap();
        assert!((xywh[0] - xyxy[0]).abs() < 1e-3 && (xywh[1] - xyxy[1]).abs() < 1e-3);
        assert!((xywh[0] + xywh[2] - xyxy[2]).abs() < 1e-3);
        assert!((xywh[1] + xywh[3] - xyxy[3]).abs() < 1e-3);
        assert!(xywh[2] >= 0.0 && xywh[3] >= 0.0);
    }
    // --json prints the same results as an array on stdout.
    let printed: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(printed[0], result);

    let overlay = image::open(out.join("input.png")).unwrap().to_rgb8();
    assert_eq!(overlay.dimensions(), input.dimensions());
    let changed = overlay
        .pixels()
        .zip(input.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed > 100,
        "the overlay draws on the image ({changed} pixels)"
    );
}

/// `predict --threshold 0 --duplicate-iou 1 EXTRA... IMAGE` with `weights`: every query's detection.
fn every_detection(
    weights: &Path,
    image: &Path,
    extra: &[&str],
    dir: &Path,
) -> Vec<serde_json::Value> {
    let out = dir.join("every");
    let mut args = vec![
        "predict",
        "--weights",
        weights.to_str().unwrap(),
        image.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--threshold",
        "0",
        "--duplicate-iou",
        "1",
        "--json",
    ];
    args.extend_from_slice(extra);
    let output = detr_pose(&args, dir);
    assert!(output.status.success(), "{output:?}");
    let printed: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let tta = extra
        .iter()
        .position(|&a| a == "--tta")
        .map_or("none", |i| extra[i + 1]);
    assert_eq!(printed[0]["tta"], tta, "the result says how it was made");
    printed[0]["detections"].as_array().unwrap().clone()
}

/// For each detection of `a`, the smallest difference to a detection of `b` mirrored back (box
/// corners in pixels, unit vector, score, visibility); the largest of those over `a`.
fn mirror_gap(a: &[serde_json::Value], b: &[serde_json::Value], width: f64) -> f64 {
    let values = |d: &serde_json::Value, mirror: bool| -> Vec<f64> {
        let f = |key: &str| -> Vec<f64> { serde_json::from_value(d[key].clone()).unwrap() };
        let (xyxy, r) = (f("bbox_xyxy_px"), f("rotation"));
        let (x0, x1, dx) = if mirror {
            (width - xyxy[2], width - xyxy[0], -r[0])
        } else {
            (xyxy[0], xyxy[2], r[0])
        };
        vec![
            x0,
            xyxy[1],
            x1,
            xyxy[3],
            dx,
            r[1],
            d["score"].as_f64().unwrap(),
            d["visibility"].as_f64().unwrap(),
        ]
    };
    a.iter()
        .map(|da| {
            let va = values(da, false);
            b.iter()
                .map(|db| {
                    let vb = values(db, true);
                    va.iter()
                        .zip(&vb)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f64::max)
                })
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max)
}

#[test]
fn predict_with_flip_tta_mirrors_with_the_image() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let image = fixtures().join("input.png");
    let input = image::open(&image).unwrap().to_rgb8();
    let mirrored = dir.path().join("mirrored.png");
    image::imageops::flip_horizontal(&input)
        .save(&mirrored)
        .unwrap();
    let width = f64::from(input.width());
    let tta = ["--tta", "flip"];
    let (a, b) = (
        every_detection(&weights, &image, &tta, dir.path()),
        every_detection(&weights, &mirrored, &tta, dir.path()),
    );
    assert_eq!((a.len(), b.len()), (20, 20), "one detection per query");
    // The merge treats the two views alike, so mirroring the input mirrors the detections (up to
    // f32 sums in the other batch slot and the resize's rounding).
    let with = mirror_gap(&a, &b, width);
    assert!(with < 1e-3, "largest gap with --tta flip: {with}");
    // The network alone is not mirror-symmetric: without the flag the same check fails.
    let (a, b) = (
        every_detection(&weights, &image, &[], dir.path()),
        every_detection(&weights, &mirrored, &[], dir.path()),
    );
    let without = mirror_gap(&a, &b, width);
    eprintln!("largest mirror gap: {with:.2e} with --tta flip, {without:.2e} without");
    assert!(
        without > 10.0 * with.max(1e-3),
        "without: {without}, with: {with}"
    );
}

#[test]
fn predict_drops_duplicates_by_default_keeping_the_higher_score() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let image = fixtures().join("input.png");
    let run = |iou: Option<&str>| {
        let mut args = vec![
            "predict",
            "--weights",
            weights.to_str().unwrap(),
            image.to_str().unwrap(),
            "--threshold",
            "0",
            "--json",
        ];
        args.extend(iou.map(|v| ["--duplicate-iou", v]).into_iter().flatten());
        let output = detr_pose(&args, dir.path());
        assert!(output.status.success(), "{output:?}");
        let printed: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        printed[0]["detections"].as_array().unwrap().clone()
    };
    let boxes = |d: &serde_json::Value| -> [f32; 4] {
        serde_json::from_value(d["bbox_xyxy_px"].clone()).unwrap()
    };
    let all = run(Some("1"));
    for (bound, flag) in [(0.7f32, None), (0.3, Some("0.3"))] {
        let kept = run(flag);
        // The random model's 20 queries overlap: the bound must have something to drop.
        assert!(
            kept.len() < all.len(),
            "{bound}: {} of {}",
            kept.len(),
            all.len()
        );
        for (i, a) in kept.iter().enumerate() {
            for b in &kept[i + 1..] {
                assert!(
                    iou_xyxy(boxes(a), boxes(b)) <= bound + 1e-6,
                    "{bound}: {a} ~ {b}"
                );
            }
        }
        // Every dropped detection overlaps a kept one with a score at least its own.
        for d in &all {
            if kept.iter().any(|k| k["query"] == d["query"]) {
                continue;
            }
            let score = d["score"].as_f64().unwrap();
            assert!(
                kept.iter().any(|k| iou_xyxy(boxes(k), boxes(d)) > bound
                    && k["score"].as_f64().unwrap() >= score),
                "{bound}: {d} dropped without a better overlapping detection"
            );
        }
    }
}

#[test]
fn predict_above_every_score_draws_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let image = fixtures().join("input.png");
    let output = detr_pose(
        &[
            "predict",
            "--weights",
            weights.to_str().unwrap(),
            image.to_str().unwrap(),
            "--threshold",
            "1",
        ],
        dir.path(),
    );
    assert!(output.status.success(), "{output:?}");
    // The default output folder.
    let out = dir.path().join("predictions");
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("input.json")).unwrap()).unwrap();
    assert_eq!(result["detections"].as_array().unwrap().len(), 0);
    let overlay = image::open(out.join("input.png")).unwrap().to_rgb8();
    let input = image::open(&image).unwrap().to_rgb8();
    assert_eq!(overlay, input);
}

/// `--min-visibility` keeps the detections predicted at least that visible and `--min-heading` those
/// at least that sure of their heading, and each says so in the pick list; `--fig7` is the paper's
/// setting (0.99 and 0.99, no suppression) and excludes the others.
#[test]
fn min_visibility_min_heading_and_fig7_filter_the_pick_list() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let image = fixtures().join("input.png");
    let run = |extra: &[&str], out: &str| {
        let mut args = vec![
            "predict",
            "--weights",
            weights.to_str().unwrap(),
            image.to_str().unwrap(),
            "--out",
            out,
        ];
        args.extend(extra);
        detr_pose(&args, dir.path())
    };
    let read = |out: &str| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.path().join(out).join("input.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    // Each entry's `field` in a pick list.
    let values = |list: &serde_json::Value, field: &str| -> Vec<f64> {
        list["detections"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d[field].as_f64().unwrap())
            .collect()
    };
    let all = run(&["--threshold", "0", "--duplicate-iou", "1"], "all");
    assert!(all.status.success(), "{all:?}");
    // `flag` at a bound between the random model's values of `field` keeps exactly those at or
    // above it (compared in f32) and records the bound as `key`.
    let filters = |flag: &str, field: &str, key: &str| {
        let every = values(&read("all"), field);
        let mut sorted = every.clone();
        sorted.sort_by(f64::total_cmp);
        let bound = (sorted[sorted.len() / 2] + sorted[sorted.len() / 2 - 1]) / 2.0;
        let bound_text = format!("{bound}");
        let out = format!("kept-{key}");
        let some = run(
            &[
                "--threshold",
                "0",
                "--duplicate-iou",
                "1",
                flag,
                &bound_text,
            ],
            &out,
        );
        assert!(some.status.success(), "{some:?}");
        let kept = values(&read(&out), field);
        assert_eq!(
            kept.len(),
            every.iter().filter(|&&v| v as f32 >= bound as f32).count()
        );
        assert!(
            !kept.is_empty() && kept.len() < every.len(),
            "{flag}: {kept:?} of {every:?}"
        );
        assert!(kept.iter().all(|&v| v as f32 >= bound as f32), "{flag}");
        assert!(
            (read(&out)[key].as_f64().unwrap() - bound).abs() < 1e-6,
            "{key}"
        );
        assert!(read("all").get(key).is_none(), "{key}");
    };
    filters("--min-visibility", "visibility", "min_visibility");
    // On the heading confidence every entry carries as `polarity`.
    filters("--min-heading", "polarity", "min_heading");
    // Fig. 7's setting, recorded in the list.
    let fig7 = run(&["--fig7"], "fig7");
    assert!(fig7.status.success(), "{fig7:?}");
    let list = read("fig7");
    assert_eq!(list["score_threshold"], serde_json::json!(0.99));
    assert_eq!(list["min_visibility"], serde_json::json!(0.99));
    assert_eq!(list["duplicate_iou"], serde_json::Value::Null);
    // Refused: a bound outside [0, 1], and --fig7 beside a threshold of its own.
    for (extra, expected) in [
        (vec!["--min-visibility", "2"], "--min-visibility 2"),
        (vec!["--min-heading", "1.5"], "--min-heading 1.5"),
        (vec!["--fig7", "--min-heading", "0.9"], "--fig7"),
        (vec!["--fig7", "--threshold", "0.5"], "--fig7"),
    ] {
        let out = run(&extra, "refused");
        assert!(!out.status.success(), "{extra:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(expected), "{extra:?}: {stderr}");
        assert!(!dir.path().join("refused").exists());
    }
}

#[test]
fn bad_inputs_end_in_one_line_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(dir.path());
    let weights = weights.to_str().unwrap();
    let image = fixtures().join("input.png");
    let image = image.to_str().unwrap();
    let corrupt = dir.path().join("corrupt.png");
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\ntruncated").unwrap();
    let not_a_checkpoint = dir.path().join("notes.txt");
    std::fs::write(&not_a_checkpoint, "these are not weights\n").unwrap();
    let out = dir.path().join("out");
    let out_str = out.to_str().unwrap();
    let raw = dir.path().join("raw.safetensors");
    let raw_str = raw.to_str().unwrap();
    // 12 million pixels: without the resize, more than the network's memory bound.
    let huge = dir.path().join("huge.png");
    image::RgbImage::new(4000, 3000).save(&huge).unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "forward",
                "--weights",
                weights,
                "--image",
                huge.to_str().unwrap(),
                "--out",
                raw_str,
                "--no-resize",
            ],
            "huge.png: an image of 4000x3000 is 4000x3000 at the network's size, 12000000 pixels: at most 2359296",
        ),
        (
            vec![
                "predict",
                "--weights",
                weights,
                "missing.png",
                "--out",
                out_str,
            ],
            "missing.png",
        ),
        (
            vec![
                "predict",
                "--weights",
                weights,
                corrupt.to_str().unwrap(),
                "--out",
                out_str,
            ],
            "corrupt.png",
        ),
        (
            vec![
                "predict",
                "--weights",
                not_a_checkpoint.to_str().unwrap(),
                image,
                "--out",
                out_str,
            ],
            "notes.txt",
        ),
        (
            vec![
                "predict",
                "--weights",
                "missing-checkpoint.safetensors",
                image,
                "--out",
                out_str,
            ],
            "missing-checkpoint.safetensors",
        ),
        (
            vec![
                "predict",
                "--weights",
                weights,
                image,
                "--out",
                out_str,
                "--device",
                "cuda:x",
            ],
            "cuda:x",
        ),
        (
            vec![
                "predict",
                "--weights",
                weights,
                image,
                "--out",
                out_str,
                "--duplicate-iou",
                "0",
            ],
            "--duplicate-iou 0",
        ),
        (
            vec![
                "forward",
                "--weights",
                weights,
                "--image",
                corrupt.to_str().unwrap(),
                "--out",
                raw_str,
            ],
            "corrupt.png",
        ),
        (
            vec![
                "forward",
                "--weights",
                not_a_checkpoint.to_str().unwrap(),
                "--image",
                image,
                "--out",
                raw_str,
            ],
            "notes.txt",
        ),
    ];
    for (args, names) in cases {
        let output = detr_pose(&args, dir.path());
        assert!(!output.status.success(), "{args:?} should fail");
        let line = stderr_line(&output);
        assert!(line.starts_with("error: "), "{line}");
        assert!(
            line.contains(names),
            "{args:?}: `{line}` should name {names}"
        );
        // No partial output.
        assert!(!out.exists(), "{args:?} left {}", out.display());
        assert!(!raw.exists());
    }
}

/// Weights that are finite but overflow f32 in the class head: the network's logits come out
/// infinite, and predict must say so instead of reporting an empty bin (a NaN score passes no
/// threshold).
#[test]
fn overflowing_weights_are_an_error_not_an_empty_bin() {
    let dir = tempfile::tempdir().unwrap();
    let weights = {
        let _rng = device_rng();
        let device = Device::flex();
        let config = DetrPoseConfig::tiny();
        let mut model = config.init(&device);
        let shape = model.class_embed.weight.dims();
        model.class_embed.weight =
            burn::module::Param::from_tensor(Tensor::<2>::full(shape, 3.0e38, &device));
        let path = dir.path().join("overflowing.safetensors");
        save_checkpoint(&model, &config, &path).expect("checkpoint saves");
        path
    };
    let image = fixtures().join("input.png");
    let out = dir.path().join("out");
    let output = detr_pose(
        &[
            "predict",
            "--weights",
            weights.to_str().unwrap(),
            image.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        dir.path(),
    );
    assert!(!output.status.success(), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let line = stderr.trim().lines().last().unwrap_or_default();
    assert!(line.starts_with("error: "), "{stderr}");
    for part in ["input.png", "not finite", "class logits"] {
        assert!(line.contains(part), "`{line}` should say {part}");
    }
    assert!(!out.exists(), "no partial output: {}", out.display());
}

#[test]
fn a_device_without_its_feature_names_the_feature() {
    if cfg!(feature = "wgpu") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let image = fixtures().join("input.png");
    let output = detr_pose(
        &[
            "predict",
            "--weights",
            "unused.safetensors",
            image.to_str().unwrap(),
            "--device",
            "wgpu",
        ],
        dir.path(),
    );
    assert!(!output.status.success());
    let line = stderr_line(&output);
    assert!(line.contains("--features wgpu"), "{line}");
}

#[test]
fn the_environment_sets_the_default_device() {
    let dir = tempfile::tempdir().unwrap();
    let image = fixtures().join("input.png");
    let output = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args([
            "predict",
            "--weights",
            "unused.safetensors",
            image.to_str().unwrap(),
        ])
        .current_dir(dir.path())
        .env("DETR_POSE_DEVICE", "tpu")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let line = stderr_line(&output);
    assert!(
        line.contains("DETR_POSE_DEVICE") && line.contains("`tpu`"),
        "{line}"
    );
}
