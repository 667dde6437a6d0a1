//! `tiny` overfits eight generated bin images: the loss falls by at least 75% and the predicted
//! directions of the matched objects come within 10 degrees of the truth on those same images.

mod common;

use std::sync::atomic::AtomicBool;

use burn::prelude::*;
use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::sample::SceneConfig;
use detr_pose_train::trainer::{EpochStats, RunPaths, Start, files, train};

use common::small_config;

#[test]
fn tiny_overfits_eight_generated_images() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("train");
    let generated = GenerateConfig {
        scene: SceneConfig {
            width: 160,
            height: 120,
            object_counts: vec![5],
            ..SceneConfig::default()
        },
        seed: 4,
        images: 8,
        ..GenerateConfig::default()
    };
    generate(&generated, &data, |_, _| {}).expect("the generator writes the images");
    let paths = RunPaths {
        train: data.clone(),
        // Validating on the training images measures the fit itself.
        val: data,
        run: dir.path().join("run"),
    };
    // Measured with these settings: the loss plateaus near 15 for ~60 epochs while the matching
    // settles, then falls; after 400 epochs the validation loss is 3.95 (from 19.23, a 79 % fall)
    // and the angle error 4.3 deg over 36 matched objects (65 s on 2 cores); 500 epochs reach only
    // 3.80, so the loss has levelled off (the images changed at rounding level with the renderer's
    // rotation matrices; before, 400 epochs gave 20.7 -> 3.0).
    let mut config = small_config(400);
    config.model.image_short_side = 96;
    config.model.image_long_side = 128;
    config.batch_size = 4;
    config.optimizer.lr = 5e-4;
    config.optimizer.lr_backbone = 1e-4;
    config.model.dropout = 0.0;
    let started = std::time::Instant::now();
    train(
        &config,
        &paths,
        Start::Scratch,
        &Device::flex(),
        &AtomicBool::new(false),
        |_| {},
    )
    .expect("training runs");
    let stats: Vec<EpochStats> = std::fs::read_to_string(paths.run.join(files::METRICS))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("metrics line"))
        .collect();
    let (first, last) = (&stats[0], stats.last().expect("an epoch"));
    println!(
        "{} epochs in {:.1}s: val loss {:.3} -> {:.3}, angle error {:.2} deg over {} objects",
        stats.len(),
        started.elapsed().as_secs_f64(),
        first.val_loss,
        last.val_loss,
        last.val_angle_error_deg,
        last.val_angle_count
    );
    assert!(
        last.val_loss <= 0.25 * first.val_loss,
        "loss fell from {} to {}",
        first.val_loss,
        last.val_loss
    );
    assert!(
        last.val_angle_count >= 30,
        "matched {} objects",
        last.val_angle_count
    );
    assert!(
        last.val_angle_error_deg < 10.0,
        "angle error {}",
        last.val_angle_error_deg
    );
}
