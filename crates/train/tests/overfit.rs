//! `tiny` overfits a handful of images: the loss falls by at least 80% and the predicted directions of
//! the matched objects come within 10 degrees of the truth on those same images.

mod common;

use std::sync::atomic::AtomicBool;

use burn::prelude::*;
use detr_pose_train::trainer::{EpochStats, RunPaths, Start, files, train};

use common::{small_config, write_bar_dataset};

#[test]
fn tiny_overfits_eight_images() {
    let dir = tempfile::tempdir().expect("temporary folder");
    write_bar_dataset(&dir.path().join("train"), 8, 64, 48, 5);
    let paths = RunPaths {
        train: dir.path().join("train"),
        // Validating on the training images measures the fit itself.
        val: dir.path().join("train"),
        run: dir.path().join("run"),
    };
    // 300 epochs of 2 steps: measured, the loss plateaus near 12.9 for ~100 epochs (the matching
    // settles), then falls to ~1.2 with the angle error under 1 degree (about 50 s on 2 cores).
    let mut config = small_config(300);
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
        "{} epochs in {:.1}s: loss {:.3} -> {:.3}, val loss {:.3}, angle error {:.2} deg over {}",
        stats.len(),
        started.elapsed().as_secs_f64(),
        first.loss,
        last.loss,
        last.val_loss,
        last.val_angle_error_deg,
        last.val_angle_count
    );
    assert!(
        last.val_loss <= 0.2 * first.val_loss,
        "loss fell from {} to {}",
        first.val_loss,
        last.val_loss
    );
    assert!(
        last.val_angle_count >= 10,
        "matched {} objects",
        last.val_angle_count
    );
    assert!(
        last.val_angle_error_deg < 10.0,
        "angle error {}",
        last.val_angle_error_deg
    );
}
