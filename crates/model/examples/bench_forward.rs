//! Forward-pass benchmark of the full-size network on `$DETR_POSE_DEVICE` (default flex; `tch` in a
//! `--features tch` build), the Rust half of
//! scripts/bench_forward.py (which runs PyTorch on the same weights in the same run).
//!
//! `cargo run -p detr-pose-model --example bench_forward -- [--weights CKPT] [--sizes 480x640,800x1066]
//! [--iters 3] [--no-fold] [--every-layer]`: without `--weights`, random DETR-R50 weights (seed 0,
//! 91 classes). Prints one `RESULT` line per size: the median seconds per image over `--iters` timed
//! runs after one warm-up. Inference form: no autodiff device, so no dropout; frozen batch norms
//! folded unless `--no-fold`; the heads on the last decoder layer only (`DetrPose::predict`, as
//! `predict` and `eval` run it, and as PyTorch's DETR does without auxiliary losses) unless
//! `--every-layer` (`DetrPose::forward`, training's form).

use std::path::PathBuf;
use std::time::Instant;

use burn::prelude::*;
use burn::tensor::Distribution;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::io::import::{LoadRequest, load_model};

fn main() {
    // As the detr-pose binary does (DETR_POSE_MALLOC=system measures glibc's defaults).
    let tuning = detr_pose_model::allocator::tune_for_tensors();
    eprintln!("allocator: {tuning:?}");
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let iters: usize = value("--iters").map_or(3, |v| v.parse().expect("--iters N"));
    let sizes: Vec<(usize, usize)> = value("--sizes")
        .unwrap_or_else(|| "480x640,800x1066".to_string())
        .split(',')
        .map(|s| {
            let (h, w) = s.split_once('x').expect("--sizes HxW,HxW");
            (h.parse().expect("height"), w.parse().expect("width"))
        })
        .collect();
    let device_name =
        std::env::var(detr_pose_model::device::DEVICE_ENV).unwrap_or_else(|_| "flex".to_string());
    let device = detr_pose_model::device::parse_device(&device_name)
        .unwrap_or_else(|e| panic!("DETR_POSE_DEVICE={device_name}: {e}"));
    let model = match value("--weights") {
        Some(path) => {
            let (model, config, _) =
                load_model(&PathBuf::from(&path), &LoadRequest::default(), &device)
                    .unwrap_or_else(|e| panic!("{e}"));
            println!(
                "weights {path}: d_model {} queries {} classes {}",
                config.d_model, config.queries, config.num_classes
            );
            model
        }
        None => {
            device.seed(0);
            let config = DetrPoseConfig {
                num_classes: 91,
                with_rotation: false,
                with_visibility: false,
                ..DetrPoseConfig::r50()
            };
            println!("weights: random DETR-R50 (seed 0)");
            config.init(&device)
        }
    };
    let fold = !args.iter().any(|a| a == "--no-fold");
    // Inference runs the last decoder layer's heads only (`DetrPose::predict`); `--every-layer`
    // times training's form, every layer's heads and the kept proposals' (`DetrPose::forward`).
    let every_layer = args.iter().any(|a| a == "--every-layer");
    let model = if fold { model.fold_batch_norm() } else { model };
    println!(
        "DEVICE burn {device_name}, batch norm folded: {fold}, heads on every layer: {every_layer}"
    );
    for (h, w) in sizes {
        let images = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
        let mask =
            Tensor::<3, Bool>::from_data(TensorData::new(vec![false; h * w], [1, h, w]), &device);
        let mut times = Vec::new();
        let mut backbone_times = Vec::new();
        for it in 0..=iters {
            let start = Instant::now();
            let out = if every_layer {
                model.forward(images.clone(), mask.clone())
            } else {
                model.predict(images.clone(), mask.clone())
            };
            // Reading a value back forces the whole graph to run.
            let _: f32 = out.logits.sum().into_scalar();
            let seconds = start.elapsed().as_secs_f64();
            let start = Instant::now();
            let _: f32 = model.backbone.forward(images.clone()).sum().into_scalar();
            let backbone = start.elapsed().as_secs_f64();
            if it > 0 {
                times.push(seconds);
                backbone_times.push(backbone);
            }
        }
        times.sort_by(|a, b| a.total_cmp(b));
        backbone_times.sort_by(|a, b| a.total_cmp(b));
        let median = times[times.len() / 2];
        println!(
            "RESULT burn-{device_name} {h}x{w} s_per_img={median:.4} min={:.4} backbone={:.4} runs={}",
            times[0],
            backbone_times[backbone_times.len() / 2],
            times.len()
        );
    }
}
