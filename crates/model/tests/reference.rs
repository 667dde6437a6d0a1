//! The port against the PyTorch reference: random-weight Hugging Face DETR models (timm and `no_timm`
//! backbone names) and the same weights as an official `.pth`, made by
//! scripts/make_reference_fixtures.py (torch 2.9.0, transformers 4.57.6, timm 1.0.22) into
//! tests/fixtures/. Every kind must reproduce `pred_logits` and `pred_boxes` of a two-image batch (the
//! second padded) within 1e-4. Also: our checkpoint's bit-exact round trip, the fine-tuning rules and
//! the errors for wrong files. The DETR-R50-size comparison is `#[ignore]`d (needs `--full` output).

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::ModuleSnapshot;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::error::ModelError;
use detr_pose_model::io::checkpoint::save_checkpoint;
use detr_pose_model::io::import::{CheckpointKind, LoadRequest, load_model};
use detr_pose_model::nn::detr::DetrPose;
use safetensors::SafeTensors;

mod common;
use common::test_device;

const TOLERANCE: f32 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A safetensors file's f32 tensor as (values, shape).
fn read_f32(path: &Path, key: &str) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(path).expect("fixture readable");
    let file = SafeTensors::deserialize(&bytes).expect("fixture is safetensors");
    let view = file.tensor(key).expect("fixture tensor");
    let values = view
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    (values, view.shape().to_vec())
}

/// The reference batch: images `[2, 3, H, W]` and padding mask `[2, H, W]` (true = padding).
fn input(dir: &Path, device: &Device) -> (Tensor<4>, Tensor<3, Bool>) {
    let file = dir.join("input.safetensors");
    let (values, shape) = read_f32(&file, "pixel_values");
    let images = Tensor::<4>::from_data(TensorData::new(values, shape), device);
    let (mask, shape) = read_f32(&file, "pixel_mask");
    let padding: Vec<bool> = mask.iter().map(|&m| m < 0.5).collect();
    let padding = Tensor::<3, Bool>::from_data(TensorData::new(padding, shape), device);
    (images, padding)
}

fn max_abs_diff(got: Tensor<3>, want: &(Vec<f32>, Vec<usize>)) -> f32 {
    assert_eq!(got.dims().to_vec(), want.1, "output shape");
    let got: Vec<f32> = got.into_data().try_to_vec().expect("f32");
    got.iter()
        .zip(&want.0)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// Largest |difference| of logits and boxes against `name-reference.safetensors`.
fn compare(model: &DetrPose, dir: &Path, name: &str) -> (f32, f32) {
    let device = test_device();
    let (images, padding) = input(dir, &device);
    let out = model.forward(images, padding);
    let reference = dir.join(format!("{name}-reference.safetensors"));
    let logits = max_abs_diff(out.logits, &read_f32(&reference, "pred_logits"));
    let boxes = max_abs_diff(out.boxes, &read_f32(&reference, "pred_boxes"));
    (logits, boxes)
}

fn load(
    path: &Path,
) -> (
    DetrPose,
    DetrPoseConfig,
    detr_pose_model::io::import::LoadReport,
) {
    load_model(path, &LoadRequest::default(), &test_device())
        .unwrap_or_else(|e| panic!("loading {}: {e}", path.display()))
}

#[test]
fn every_kind_matches_the_pytorch_reference() {
    let dir = fixtures();
    for name in ["timm", "notimm"] {
        for (file, kind) in [
            (dir.join(name), CheckpointKind::HuggingFaceFolder),
            (
                dir.join(name).join("model.safetensors"),
                CheckpointKind::HuggingFaceSafetensors,
            ),
            (dir.join(format!("{name}.pth")), CheckpointKind::OfficialPth),
        ] {
            let (model, config, report) = load(&file);
            assert_eq!(report.kind, Some(kind), "{}", file.display());
            assert!(report.initialised.is_empty(), "{:?}", report.initialised);
            assert!(report.unused.is_empty(), "{:?}", report.unused);
            assert_eq!(config.d_model, 32);
            assert_eq!(config.heads, 8);
            assert_eq!((config.encoder_layers, config.decoder_layers), (2, 2));
            assert_eq!((config.queries, config.num_classes), (20, 4));
            let BackboneShape { depths, widths } = backbone_shape(&config);
            assert_eq!((depths, widths), ([2, 1, 1, 1], [8, 16, 32, 64]));
            let (logits, boxes) = compare(&model, &dir, name);
            println!(
                "{} on {:?}: max |logits diff| {logits:.2e}, max |boxes diff| {boxes:.2e}",
                file.display(),
                test_device()
            );
            assert!(
                logits < TOLERANCE && boxes < TOLERANCE,
                "{}: logits differ by {logits}, boxes by {boxes}",
                file.display()
            );
            // The inference form (batch norm folded into the convolutions) computes the same.
            let (logits, boxes) = compare(&model.fold_batch_norm(), &dir, name);
            assert!(
                logits < TOLERANCE && boxes < TOLERANCE,
                "folded: {logits} {boxes}"
            );
        }
    }
}

struct BackboneShape {
    depths: [usize; 4],
    widths: [usize; 4],
}

fn backbone_shape(config: &DetrPoseConfig) -> BackboneShape {
    let detr_pose_model::config::BackboneConfig::ResNet(resnet) = &config.backbone else {
        panic!("ResNet expected");
    };
    BackboneShape {
        depths: resnet.depths,
        widths: resnet.widths,
    }
}

#[test]
fn fine_tuning_rules_fresh_class_and_pose_heads() {
    let dir = fixtures();
    let request = LoadRequest {
        num_classes: Some(3),
        with_rotation: Some(true),
        with_visibility: Some(true),
        seed: 5,
        ..LoadRequest::default()
    };
    let (model, config, report) =
        load_model(&dir.join("timm.pth"), &request, &test_device()).expect("loads");
    assert_eq!(config.num_classes, 3);
    assert!(config.with_rotation && config.with_visibility);
    let fresh: Vec<&str> = report.initialised.iter().map(String::as_str).collect();
    assert!(fresh.contains(&"class_embed.weight") && fresh.contains(&"class_embed.bias"));
    assert_eq!(
        fresh
            .iter()
            .filter(|p| p.starts_with("rotation_head."))
            .count(),
        6
    );
    assert_eq!(
        fresh
            .iter()
            .filter(|p| p.starts_with("visibility_head."))
            .count(),
        6
    );
    assert_eq!(fresh.len(), 14);
    assert_eq!(
        report.unused,
        vec![
            "class_embed.bias".to_string(),
            "class_embed.weight".to_string()
        ]
    );
    let (images, padding) = input(&dir, &test_device());
    let out = model.forward(images, padding);
    assert_eq!(out.logits.dims(), [2, 20, 4]);
    assert_eq!(out.rotation.map(|t| t.dims()), Some([2, 20, 2]));
    // The boxes come from loaded weights only, so they still match the reference.
    let boxes = max_abs_diff(
        out.boxes,
        &read_f32(&dir.join("timm-reference.safetensors"), "pred_boxes"),
    );
    assert!(boxes < TOLERANCE, "{boxes}");
}

fn parameter_bytes(model: &DetrPose) -> Vec<(String, Vec<u8>)> {
    model
        .collect(None, None, true)
        .into_iter()
        .map(|t| {
            let bytes = t.to_bytes().expect("resident").to_vec();
            (t.name, bytes)
        })
        .collect()
}

#[test]
fn own_checkpoint_round_trip_is_bit_exact() {
    let dir = fixtures();
    let request = LoadRequest {
        with_rotation: Some(true),
        with_visibility: Some(true),
        seed: 9,
        ..LoadRequest::default()
    };
    let (model, config, _) =
        load_model(&dir.join("notimm"), &request, &test_device()).expect("loads");
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("model.safetensors");
    save_checkpoint(&model, &config, &path).expect("saves");
    assert!(!tmp.path().join(".model.safetensors.tmp").exists());
    let (back, back_config, report) = load(&path);
    assert_eq!(report.kind, Some(CheckpointKind::Own));
    assert_eq!(back_config, config);
    assert!(report.initialised.is_empty() && report.unused.is_empty());
    let (a, b) = (parameter_bytes(&model), parameter_bytes(&back));
    assert_eq!(a.len(), b.len());
    // Frozen batch-norm statistics are stored too.
    assert!(a.iter().any(|(n, _)| n.ends_with("bn1.running_var")));
    for ((name_a, bytes_a), (name_b, bytes_b)) in a.iter().zip(&b) {
        assert_eq!(name_a, name_b);
        assert!(bytes_a == bytes_b, "{name_a} changed in the round trip");
    }
    let (logits, boxes) = compare(&back, &dir, "notimm");
    assert!(logits < TOLERANCE && boxes < TOLERANCE);
    // A folded model is inference-only.
    let err = save_checkpoint(&back.fold_batch_norm(), &config, &path).unwrap_err();
    assert!(matches!(err, ModelError::Folded { .. }), "{err}");
}

fn tiny_checkpoint(dir: &Path) -> (PathBuf, DetrPoseConfig) {
    let device = test_device();
    device.seed(1);
    let config = DetrPoseConfig::tiny();
    let model = config.init(&device);
    let path = dir.join("tiny.safetensors");
    save_checkpoint(&model, &config, &path).expect("saves");
    (path, config)
}

#[test]
fn truncated_and_foreign_files_are_not_checkpoints() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (path, _) = tiny_checkpoint(tmp.path());
    let bytes = std::fs::read(&path).expect("readable");
    let truncated = tmp.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("writes");
    let err = load_model(&truncated, &LoadRequest::default(), &test_device()).unwrap_err();
    let message = err.to_string();
    assert!(
        matches!(err, ModelError::NotACheckpoint { .. }),
        "{message}"
    );
    assert!(message.contains("truncated.safetensors"), "{message}");

    let text = tmp.path().join("notes.txt");
    std::fs::write(&text, "these are not weights").expect("writes");
    let err = load_model(&text, &LoadRequest::default(), &test_device()).unwrap_err();
    assert!(
        err.to_string()
            .starts_with(&format!("{}: not a checkpoint", text.display())),
        "{err}"
    );

    let missing = tmp.path().join("absent.safetensors");
    let err = load_model(&missing, &LoadRequest::default(), &test_device()).unwrap_err();
    assert!(
        matches!(err, ModelError::Io { .. }) && err.to_string().contains("absent"),
        "{err}"
    );
}

/// Rewrites a safetensors file with `edit` applied to its (name, shape, bytes) list and metadata.
fn rewrite(
    from: &Path,
    to: &Path,
    edit: impl FnOnce(
        &mut Vec<(String, Vec<usize>, Vec<u8>)>,
        &mut std::collections::HashMap<String, String>,
    ),
) {
    let bytes = std::fs::read(from).expect("readable");
    let file = SafeTensors::deserialize(&bytes).expect("safetensors");
    let (_, header) = SafeTensors::read_metadata(&bytes).expect("header");
    let mut metadata = header.metadata().clone().unwrap_or_default();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = file
        .tensors()
        .into_iter()
        .map(|(k, v)| (k, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut tensors, &mut metadata);
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(k, s, b)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .expect("view");
            (k.clone(), view)
        })
        .collect();
    let out = safetensors::serialize(views, Some(metadata)).expect("serialises");
    std::fs::write(to, out).expect("writes");
}

#[test]
fn wrong_shapes_name_the_tensor_and_both_shapes() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (path, mut config) = tiny_checkpoint(tmp.path());
    // Same tensors, but the config claims a wider feed-forward than they have.
    config.ffn = 96;
    let wrong = tmp.path().join("wrong.safetensors");
    rewrite(&path, &wrong, |_, metadata| {
        metadata.insert(
            "config".into(),
            serde_json::to_string(&config).expect("json"),
        );
    });
    let err = load_model(&wrong, &LoadRequest::default(), &test_device()).unwrap_err();
    let message = err.to_string();
    match err {
        ModelError::Shape {
            key,
            expected,
            found,
            ..
        } => {
            assert_eq!(key, "transformer.encoder.layers.0.linear1.weight");
            assert_eq!((expected, found), (vec![64, 96], vec![64, 128]));
        }
        other => panic!("expected a shape error, got {other}"),
    }
    assert!(
        message.contains("wrong.safetensors") && message.contains("[64, 128]"),
        "{message}"
    );

    // A Hugging Face file missing one tensor.
    let hf = fixtures().join("timm/model.safetensors");
    let cut = tmp.path().join("cut.safetensors");
    let gone = "model.decoder.layers.1.fc2.bias";
    rewrite(&hf, &cut, |tensors, _| {
        tensors.retain(|(k, _, _)| k != gone)
    });
    let err = load_model(&cut, &LoadRequest::default(), &test_device()).unwrap_err();
    match &err {
        ModelError::MissingTensor { key, target, .. } => {
            assert_eq!(key, gone);
            assert_eq!(target, "transformer.decoder.layers.1.linear2.bias");
        }
        other => panic!("expected a missing-tensor error, got {other}"),
    }
}

#[test]
fn non_finite_weights_are_refused_naming_the_tensor() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (path, _) = tiny_checkpoint(tmp.path());
    let key = "transformer.decoder.layers.1.linear2.bias";
    for (name, value) in [
        ("nan", f32::NAN),
        ("inf", f32::INFINITY),
        ("neg-inf", f32::NEG_INFINITY),
    ] {
        let damaged = tmp.path().join(format!("{name}.safetensors"));
        rewrite(&path, &damaged, |tensors, _| {
            let (_, _, bytes) = tensors
                .iter_mut()
                .find(|(k, _, _)| k == key)
                .expect("tensor");
            // Values 3 and 5 of the tensor (f32, little-endian).
            for index in [3usize, 5] {
                bytes[4 * index..4 * index + 4].copy_from_slice(&value.to_le_bytes());
            }
        });
        let err = load_model(&damaged, &LoadRequest::default(), &test_device()).unwrap_err();
        let message = err.to_string();
        match err {
            ModelError::NonFinite {
                key: found,
                count,
                first,
                ..
            } => assert_eq!((found.as_str(), count, first), (key, 2, 3), "{message}"),
            other => panic!("{name}: expected a non-finite error, got {other}"),
        }
        assert!(
            message.contains(&format!("{name}.safetensors")),
            "{message}"
        );
    }
    // The undamaged file still loads.
    load_model(&path, &LoadRequest::default(), &test_device()).expect("loads");
}

/// DETR-R50 size (ResNet-50, d 256, 6+6 layers, 100 queries, 92 logits) with random weights; needs
/// `.venv-ref/bin/python scripts/make_reference_fixtures.py --full` first. Prints the differences.
#[test]
#[ignore = "needs .cache/reference-full from make_reference_fixtures.py --full; slow"]
fn full_size_matches_the_pytorch_reference() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/reference-full");
    for file in [dir.join("timm"), dir.join("timm.pth")] {
        let (model, config, report) = load(&file);
        assert!(report.unused.is_empty() && report.initialised.is_empty());
        assert_eq!(
            (config.d_model, config.queries, config.num_classes),
            (256, 100, 91)
        );
        let (logits, boxes) = compare(&model, &dir, "timm");
        println!(
            "{}: max |logits diff| {logits:e}, max |boxes diff| {boxes:e}",
            file.display()
        );
        let (folded_logits, folded_boxes) = compare(&model.fold_batch_norm(), &dir, "timm");
        println!("  folded: {folded_logits:e}, {folded_boxes:e}");
        assert!(logits < 1e-3 && boxes < 1e-3, "{logits} {boxes}");
    }
}

#[test]
fn hugging_face_folder_reads_the_head_count_from_config_json() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let folder = tmp.path().join("hf");
    std::fs::create_dir(&folder).expect("mkdir");
    let source = fixtures().join("timm");
    std::fs::copy(
        source.join("model.safetensors"),
        folder.join("model.safetensors"),
    )
    .expect("copies");
    let config = std::fs::read_to_string(source.join("config.json")).expect("readable");
    let mut json: serde_json::Value = serde_json::from_str(&config).expect("json");
    json["encoder_attention_heads"] = 4.into();
    json["decoder_attention_heads"] = 4.into();
    std::fs::write(folder.join("config.json"), json.to_string()).expect("writes");
    let (model, config, _) = load(&folder);
    assert_eq!(config.heads, 4);
    // Same weights split into 4 heads instead of 8 compute something else.
    let (logits, _) = compare(&model, &fixtures(), "timm");
    assert!(logits > 1e-3, "head count had no effect: {logits}");

    json["decoder_attention_heads"] = 2.into();
    std::fs::write(folder.join("config.json"), json.to_string()).expect("writes");
    let err = load_model(&folder, &LoadRequest::default(), &test_device()).unwrap_err();
    assert!(
        err.to_string().contains("config.json") && err.to_string().contains("differ"),
        "{err}"
    );
}
