//! Training-step benchmark: seconds per step and per image for a preset on `$DETR_POSE_DEVICE` (default
//! flex; `tch` when built with `--features tch`) (forward,
//! matching, the full criterion with auxiliary losses, backward, global-norm clipping, AdamW).
//! Prints figures; asserts nothing. PyTorch's side of the comparison is `scripts/bench_train_step.py`.
//!
//! `cargo run --release -p detr-pose-train --example bench_step -- [tiny|lite|lite-detr|r50] [batch] [height] [width] [steps] [replicas] [denoising] [queries] [polarity] [iou-aware] [one-to-many] [dense-encoder] [class-on-pixels] [fine-queries] [token-nms-iou] [fine-nms-iou] [deformable-points]`
//!
//! `lite-detr` is DETR's own layout on the `lite` backbone (stride-32 tokens, learnt query
//! positions, the paper's heads): the architecture of bench_train_step.py's `lite`, for comparing
//! like with like; `lite` is the project's (stride-16 tokens, query selection, the rotation head on
//! pixels), which does more work a step than that PyTorch model.
//!
//! `replicas` > 1 runs the step data-parallel, as `detr-pose train --replicas`; `denoising` > 0 adds
//! that many denoising queries per image (`lite` only, as `detr-pose train --denoising`); `queries`
//! sets the object query count (0: the preset's; `--queries`); `polarity` 1 adds the polarity head
//! (`lite` only, `--polarity-head`); `iou-aware` 1 the IoU-aware class targets (`--iou-aware`);
//! `one-to-many` K the one-to-many earlier layers (`--one-to-many K`); `dense-encoder` K every
//! encoder token's proposal scored one-to-many (`lite` only, `--dense-encoder K`); `class-on-pixels` 1
//! the class head's correction from the object's pixels (`lite` only, `--class-on-pixels`); `fine-queries`
//! N of the queries from the stride-8 map (`lite` only, `--fine-queries N`); `token-nms-iou` and
//! `fine-nms-iou` IOU (0: off) the tokens' and the cells' suppression in query selection
//! (`--token-nms-iou`, `--fine-nms-iou`); `deformable-points` N the decoder's deformable
//! cross-attention (`lite` only, `--deformable-points N`). The levers of the
//! lite ablation, one step each, side by side. `DETR_POSE_MALLOC=system` keeps glibc's allocator
//! defaults (crates/model/src/allocator.rs), to measure its tuning in one binary.

use std::time::Instant;

use detr_pose_model::config::{DenoisingConfig, DetrPoseConfig};
use detr_pose_model::device::{DEVICE_ENV, parse_device};
use detr_pose_model::loss::criterion::{Criterion, CriterionConfig};
use detr_pose_model::loss::matcher::Preset;
use detr_pose_train::data::TrainBatch;
use detr_pose_train::optim::{
    OptimizerSettings, clip_global_norm, freeze_untrained, step, trained_scalars,
};
use detr_pose_train::synthetic::synthetic_batch;
use detr_pose_train::trainer::{StepGradients, forward_backward};

fn main() {
    // As the detr-pose binary does (DETR_POSE_MALLOC=system measures glibc's defaults).
    let tuning = detr_pose_model::allocator::tune_for_tensors();
    eprintln!("allocator: {tuning:?}");
    let args: Vec<String> = std::env::args().collect();
    let preset = args.get(1).map_or("tiny", String::as_str);
    let number =
        |i: usize, default: usize| args.get(i).and_then(|v| v.parse().ok()).unwrap_or(default);
    let mut config = match preset {
        "r50" => DetrPoseConfig::r50(),
        "lite" => DetrPoseConfig::lite(),
        // DETR's own layout on EfficientNet-Lite0, the architecture of bench_train_step.py's
        // `lite` (Hugging Face DETR on timm's tf_efficientnet_lite0): tokens from the stride-32
        // map only, learnt query positions, the paper's MLP rotation head.
        "lite-detr" => DetrPoseConfig {
            token_stride: 32,
            query_selection: false,
            rotation_roi_grid: 0,
            ..DetrPoseConfig::lite()
        },
        _ => DetrPoseConfig::tiny(),
    };
    let batch = number(2, 2);
    let (height, width) = (
        number(3, config.image_short_side),
        number(4, config.image_short_side * 4 / 3),
    );
    let steps = number(5, 6);
    let replicas = number(6, 1);
    let denoising = DenoisingConfig::with_queries(number(7, 0));
    config.denoising = denoising;
    let queries = number(8, 0);
    if queries > 0 {
        config.queries = queries;
    }
    config.polarity_head = number(9, 0) == 1;
    config.class_on_pixels = number(13, 0) == 1;
    config.fine_queries = number(14, 0);
    config.deformable_points = number(17, 0);
    let iou = |i: usize| {
        args.get(i)
            .and_then(|v| v.parse::<f32>().ok())
            .filter(|&v| v > 0.0)
    };
    config.token_nms_iou = iou(15);
    config.fine_nms_iou = iou(16);
    config
        .validate()
        .expect("a valid model for these arguments");
    let device_name = std::env::var(DEVICE_ENV).unwrap_or_else(|_| "flex".to_string());
    let device = parse_device(&device_name)
        .expect("DETR_POSE_DEVICE names a compiled-in device")
        .autodiff();
    device.seed(0);
    let settings = OptimizerSettings::default();
    let mut model = freeze_untrained(config.init(&device), settings.lr_backbone);
    let mut optimizer = settings.optimizer();
    let criterion = Criterion::new(
        CriterionConfig {
            num_classes: config.num_classes,
            iou_aware: number(10, 0) == 1,
            one_to_many: number(11, 0),
            dense_encoder: number(12, 0),
            ..CriterionConfig::default()
        },
        Preset::S5.config(),
    );
    // Deterministic pseudo-random pixels and 10 objects per image.
    let (images, targets) = synthetic_batch(&vec![(height, width); batch], 10);
    let batch_data = TrainBatch {
        images,
        targets,
        angle_defined: Vec::new(),
        indices: (0..batch).collect(),
    };
    let (backbone_trained, backbone_all) = trained_scalars(&model.backbone);
    println!(
        "device {device_name} (CPU, {} rayon threads); preset {preset}; batch {batch} at {height}x{width}; backbone parameters trained {backbone_trained} of {backbone_all}; {replicas} replica(s); {} denoising queries; {} queries; polarity head {}; class on pixels {}; {} stride-8 queries; token NMS {:?}; cell NMS {:?}; IoU-aware {}; one-to-many {}",
        rayon_threads(),
        denoising.queries,
        config.queries,
        if config.polarity_head { "on" } else { "off" },
        if config.class_on_pixels { "on" } else { "off" },
        config.fine_queries,
        config.token_nms_iou,
        config.fine_nms_iou,
        if criterion.config.iou_aware {
            "on"
        } else {
            "off"
        },
        criterion.config.one_to_many
    );
    let mut times = Vec::new();
    for i in 0..steps {
        let started = Instant::now();
        let StepGradients {
            mut grads,
            total: loss,
            ..
        } = forward_backward(
            &model,
            &criterion,
            &batch_data,
            &device,
            &denoising,
            replicas,
            i as u64,
        )
        .expect("loss");
        let backward_done = Instant::now();
        clip_global_norm(&model, &mut grads, settings.clip_max_norm);
        let clipped = Instant::now();
        model = step(
            &mut optimizer,
            model,
            grads,
            settings.lr,
            settings.lr_backbone,
        );
        let seconds = started.elapsed().as_secs_f64();
        println!(
            "step {i}: {seconds:.3} s, loss {loss:.4} (forward, loss and backward {:.3} s, clipping {:.3} s, optimizer {:.3} s)",
            (backward_done - started).as_secs_f64(),
            (clipped - backward_done).as_secs_f64(),
            clipped.elapsed().as_secs_f64()
        );
        if i > 0 {
            times.push(seconds);
        }
    }
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    println!(
        "RESULT burn-{device_name} {preset} train step median {median:.3} s ({:.3} s per image, {replicas} replica(s))",
        median / batch as f64
    );
}

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".to_string())
}
