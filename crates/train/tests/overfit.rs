//! `tiny` overfits eight generated bin images: the loss falls by at least 75% and the predicted
//! directions come close to the truth on those same images: within 10 degrees for the objects paired
//! by the training matcher (s5, whose rotation cost could pair each object with whichever query
//! happens to point its way) and within 15 for the objects found at IoU 0.5, each judged by the query
//! whose box overlaps it most (a pairing no direction chooses).

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::coco::{Symmetry, load_dataset};
use detr_pose_dataset::image::{ResizeConfig, prepare_image};
use detr_pose_model::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use detr_pose_model::input::batch_tensors;
use detr_pose_model::io::import::{LoadRequest, load_model};
use detr_pose_model::loss::rotation::angle_error_rad;
use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::sample::SceneConfig;
use detr_pose_train::trainer::{EpochStats, RunPaths, Start, TrainConfig, files, train};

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
    // settles, then falls; after 400 epochs the validation loss is 2.89 (from 19.23, an 85 % fall)
    // and the angle error 3.0 deg over 36 matched objects (162-185 s on 2 cores). Before the
    // patched convolution weight gradient (vendor/README.md; another summation order) the same
    // run gave 3.95 (79 %) and 4.3 deg; 500 epochs then reached only 3.80, so the loss levels off.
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
    let (found_deg, found) = found_angle_deg(&paths.run, &paths.train, &config);
    println!("found at IoU 0.5: {found} objects, angle error {found_deg:.2} deg");
    // Measured: 28 of the 36 objects found, 2.6 deg off (before the patched weight gradient: 22,
    // 9.5 deg).
    assert!(found >= 15, "found {found} objects at IoU 0.5");
    assert!(
        found_deg < 15.0,
        "angle error of the found objects {found_deg}"
    );
}

/// Mean angle error (degrees) and count of the objects with a defined direction (axis >= 10 px) that
/// the trained model's best-overlapping query covers at IoU >= 0.5.
fn found_angle_deg(run: &Path, data: &Path, config: &TrainConfig) -> (f64, usize) {
    let device = Device::flex();
    let (model, _, _) = load_model(&run.join(files::LAST), &LoadRequest::default(), &device)
        .expect("the last checkpoint loads");
    let dataset = load_dataset(data).expect("the dataset loads");
    let resize = ResizeConfig {
        short_side: config.model.image_short_side,
        max_long_side: Some(config.model.image_long_side),
    };
    let (mut sum_deg, mut found) = (0.0f64, 0usize);
    for info in dataset.images() {
        let prepared = prepare_image(&dataset.image_path(info), Some(&resize)).expect("image");
        let batch = ImageBatch::from_images(&[prepared.image]).expect("batch");
        let (pixels, mask) = batch_tensors(&batch, &device);
        let out = model.forward(pixels, mask);
        let boxes: Vec<f32> = out.boxes.into_data().try_to_vec().expect("f32");
        let rotation: Vec<f32> = out
            .rotation
            .expect("rotation head")
            .into_data()
            .try_to_vec()
            .expect("f32");
        let (width, height) = (info.width as f32, info.height as f32);
        for a in dataset.annotations_of(info.id) {
            if a.axis_px < 10.0 {
                continue;
            }
            let [x, y, w, h] = a.bbox.map(|v| v as f32);
            let truth = [x / width, y / height, (x + w) / width, (y + h) / height];
            let (query, iou) = boxes
                .chunks(4)
                .map(|b| iou_xyxy(cxcywh_to_xyxy([b[0], b[1], b[2], b[3]]), truth))
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .expect("queries");
            if iou < 0.5 {
                continue;
            }
            let flip = dataset
                .category(a.category_id)
                .is_some_and(|c| c.symmetry == Symmetry::Flip);
            let predicted = [rotation[2 * query], rotation[2 * query + 1]];
            let truth = [a.rotation[0] as f32, a.rotation[1] as f32];
            sum_deg += f64::from(angle_error_rad(predicted, truth, flip).to_degrees());
            found += 1;
        }
    }
    (sum_deg / found.max(1) as f64, found)
}
