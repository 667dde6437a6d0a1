//! The same training steps on Flex and on LibTorch give the same losses (within 1e-4): one tiny model,
//! built once and moved to each device, two full steps (forward, matching, criterion with auxiliary
//! losses, backward, global-norm clipping, AdamW) on a fixed synthetic batch, dropout off so both run the
//! same function. Needs `--features tch`; scripts/test_tch.sh runs it.
#![cfg(feature = "tch")]

use burn::prelude::*;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::input::batch_tensors;
use detr_pose_model::io::checkpoint::save_checkpoint;
use detr_pose_model::io::import::{LoadRequest, load_model};
use detr_pose_model::loss::criterion::{Criterion, CriterionConfig};
use detr_pose_model::loss::matcher::Preset;
use detr_pose_train::optim::{
    GroupedGradients, OptimizerSettings, clip_global_norm, freeze_untrained, step,
};
use detr_pose_train::synthetic::synthetic_batch;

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
    // Two images of different heights: a padded batch.
    let (images, targets) = synthetic_batch(&[(96, 128), (80, 128)], 6);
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
