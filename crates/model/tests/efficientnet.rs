//! The EfficientNet-Lite0 port against timm's `tf_efficientnet_lite0` with the same ImageNet weights:
//! tests/fixtures/lite0-reference.safetensors, made by scripts/make_lite0_reference.py (torch 2.9.0,
//! timm 1.0.22), holds scikit-image's `chelsea` photo at 224x224, its stride-32 features and ImageNet
//! logits, and a random 97x130 batch (odd and even sides: asymmetric SAME padding) with its features.
//!
//! The weights are not in git: scripts/get_efficientnet_lite0.sh fetches them and scripts/test.sh sets
//! `DETR_POSE_LITE0_WEIGHTS`. Without them these tests print why they skip.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use detr_pose_model::config::{DetrPoseConfig, EfficientNetLiteConfig};
use detr_pose_model::io::import::efficientnet::{LITE0_FILE, LITE0_WEIGHTS_ENV, load_efficientnet};
use detr_pose_model::nn::backbone::Backbone;
use detr_pose_model::nn::efficientnet::EfficientNetLite;
use safetensors::SafeTensors;

mod common;
use common::test_device;

const TOLERANCE: f32 = 1e-4;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lite0-reference.safetensors")
}

/// The weights, or `None` (with the reason printed) when they are not on this machine.
fn weights() -> Option<PathBuf> {
    let path = std::env::var_os(LITE0_WEIGHTS_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../.cache/efficientnet-lite0")
                .join(LITE0_FILE)
        });
    if path.is_file() {
        Some(path)
    } else {
        eprintln!(
            "SKIPPED: EfficientNet-Lite0 weights not at {} (run scripts/get_efficientnet_lite0.sh or set {LITE0_WEIGHTS_ENV})",
            path.display()
        );
        None
    }
}

fn tensor<const D: usize>(key: &str, device: &Device) -> Tensor<D> {
    let bytes = std::fs::read(fixture()).expect("fixture readable");
    let file = SafeTensors::deserialize(&bytes).expect("fixture is safetensors");
    let view = file.tensor(key).expect("fixture tensor");
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Tensor::from_data(TensorData::new(values, view.shape().to_vec()), device)
}

fn max_diff<const D: usize>(got: Tensor<D>, want: Tensor<D>) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shape");
    (got - want).abs().max().into_scalar()
}

fn classifier(path: &Path, device: &Device) -> EfficientNetLite {
    let mut net = EfficientNetLiteConfig::lite0_classifier().init(device);
    let report = load_efficientnet(&mut net, path).expect("weights load");
    // stem 1 + 4, block 0: 2 convs + 2 bn = 10, blocks 1..15: 3 convs + 3 bn = 15 each, head 1 + 4,
    // fc 2 = 247: the file's 296 tensors less 49 int64 `num_batches_tracked`.
    assert_eq!(report.loaded.len(), 247);
    assert!(report.unused.is_empty(), "unused: {:?}", report.unused);
    net
}

#[test]
fn lite0_matches_timm_and_knows_the_cat() {
    let Some(path) = weights() else { return };
    let device = test_device();
    let net = classifier(&path, &device);
    let photo = tensor::<4>("chelsea", &device);
    let logits = net.classify(photo.clone()).expect("classifier");
    let diff = max_diff(logits.clone(), tensor("chelsea_logits", &device));
    println!("chelsea logits: max |diff| {diff:.2e}");
    assert!(diff <= TOLERANCE, "ImageNet logits differ by {diff}");
    let top: i64 = logits.argmax(1).into_scalar();
    assert_eq!(top, 285, "chelsea is class 285 (Egyptian cat)");

    let mut body = EfficientNetLiteConfig::lite0().init(&device);
    let report = load_efficientnet(&mut body, &path).expect("weights load");
    assert!(report.unused.iter().any(|k| k == "_fc.weight"));
    let diff = max_diff(
        body.forward_features(photo),
        tensor("chelsea_features", &device),
    );
    println!("chelsea features: max |diff| {diff:.2e}");
    assert!(diff <= TOLERANCE, "features differ by {diff}");
    let diff = max_diff(
        body.forward_features(tensor("odd", &device)),
        tensor("odd_features", &device),
    );
    println!("97x130 features: max |diff| {diff:.2e}");
    assert!(diff <= TOLERANCE, "odd-size features differ by {diff}");
    let folded = body.fold_batch_norm();
    let diff = max_diff(
        folded.forward_features(tensor("odd", &device)),
        tensor("odd_features", &device),
    );
    println!("97x130 features, batch norm folded: max |diff| {diff:.2e}");
    assert!(diff <= TOLERANCE, "folded features differ by {diff}");
}

#[test]
fn lite_backbone_takes_imagenet_normalised_input() {
    let Some(path) = weights() else { return };
    let device = test_device();
    let mut model = DetrPoseConfig::lite().init(&device);
    let net = model
        .backbone
        .as_efficientnet_mut()
        .expect("lite has EfficientNet");
    load_efficientnet(net, &path).expect("weights load");
    // chelsea is (x - 0.5) / 0.5; the DETR pipeline hands ImageNet-normalised images instead.
    let photo = tensor::<4>("chelsea", &device);
    let raw = photo * 0.5 + 0.5;
    let mean = Tensor::<1>::from_floats([0.485, 0.456, 0.406], &device).reshape([1, 3, 1, 1]);
    let std = Tensor::<1>::from_floats([0.229, 0.224, 0.225], &device).reshape([1, 3, 1, 1]);
    let imagenet = (raw - mean) / std;
    let Backbone::EfficientNetLite(_) = &model.backbone else {
        panic!("lite has EfficientNet")
    };
    let diff = max_diff(
        model.backbone.forward(imagenet),
        tensor("chelsea_features", &device),
    );
    assert!(diff <= TOLERANCE, "renormalised features differ by {diff}");
}
