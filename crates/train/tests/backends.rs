//! The same training steps on Flex and on LibTorch give the same losses (within 1e-4): one tiny model,
//! built once and moved to each device, two full steps (forward, matching, criterion with auxiliary
//! losses, backward, global-norm clipping, AdamW) on a fixed synthetic batch, dropout off so both run the
//! same function. Needs `--features tch`; scripts/test_tch.sh runs it.
#![cfg(feature = "tch")]

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::image::NormalizedImage;
use detr_pose_model::checkpoint::save_checkpoint;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::criterion::{Criterion, CriterionConfig, ImageTargets};
use detr_pose_model::import::{LoadRequest, load_model};
use detr_pose_model::input::batch_tensors;
use detr_pose_model::matcher::Preset;
use detr_pose_train::optim::{
    GroupedGradients, OptimizerSettings, clip_global_norm, freeze_untrained, step,
};

fn batch() -> (ImageBatch, Vec<ImageTargets>) {
    let (height, width) = (96, 128);
    let images: Vec<NormalizedImage> = (0..2)
        .map(|b| NormalizedImage {
            pixels: (0..3 * height * width)
                .map(|i| (((i * 7919 + b * 104729) % 1000) as f32 / 500.0) - 1.0)
                .collect(),
            height: height - 16 * b,
            width,
        })
        .map(|mut image| {
            image.pixels.truncate(3 * image.height * image.width);
            image
        })
        .collect();
    let targets = (0..2)
        .map(|b| {
            let mut t = ImageTargets::default();
            for k in 0..6 {
                let f = (k + b) as f32 / 6.0;
                t.labels.push(1 + k % 2);
                t.boxes.extend([0.15 + 0.7 * f, 0.5, 0.1, 0.2]);
                let angle = f * std::f32::consts::TAU;
                t.rotation.extend([angle.cos(), angle.sin()]);
                t.visibility.push(0.4 + 0.5 * f);
                t.flip.push(k % 2 == 1);
            }
            t
        })
        .collect();
    (
        ImageBatch::from_images(&images).expect("consistent images"),
        targets,
    )
}

/// Losses of two training steps of the checkpoint at `weights`, loaded onto `device`.
fn two_steps(weights: &std::path::Path, device: &Device) -> Vec<f32> {
    let settings = OptimizerSettings::default();
    let (model, _, _) = load_model(weights, &LoadRequest::default(), device).expect("loads");
    let mut model = freeze_untrained(model, settings.lr_backbone);
    let mut optimizer = settings.optimizer();
    let criterion = Criterion::new(
        CriterionConfig {
            num_classes: 4,
            ..CriterionConfig::default()
        },
        Preset::S5.config(),
    );
    let (images, targets) = batch();
    let mut losses = Vec::new();
    for _ in 0..2 {
        let (pixels, mask) = batch_tensors(&images, device);
        let output = model.forward(pixels, mask);
        let loss = criterion.forward(&output, &targets).expect("loss");
        losses.push(loss.total.clone().into_scalar());
        let mut grads = GroupedGradients::split(loss.total.backward(), &model);
        clip_global_norm(&model, &mut grads, settings.clip_max_norm);
        model = step(&mut optimizer, model, grads, 1e-3, 1e-4);
    }
    losses
}

#[test]
fn flex_and_tch_training_steps_agree() {
    let config = DetrPoseConfig {
        dropout: 0.0,
        ..DetrPoseConfig::tiny()
    };
    // One set of weights for both: built once, saved, loaded onto each device.
    let flex = Device::flex();
    flex.seed(11);
    let dir = tempfile::tempdir().expect("temporary folder");
    let weights = dir.path().join("tiny.safetensors");
    save_checkpoint(&config.init(&flex), &config, &weights).expect("saved");
    let tch = detr_pose_model::device::parse_device("tch").expect("tch compiled in");
    let on_flex = two_steps(&weights, &flex.autodiff());
    let on_tch = two_steps(&weights, &tch.autodiff());
    println!("losses flex {on_flex:?}, tch {on_tch:?}");
    assert!(on_flex[1] < on_flex[0], "the step lowers the loss");
    for (a, b) in on_flex.iter().zip(&on_tch) {
        assert!((a - b).abs() <= 1e-4, "flex {a} vs tch {b}");
    }
}
