//! `detr-pose calibrate`: chooses a checkpoint's pick-list score threshold on a validation split
//! (the F1-maximising one, crates/eval/src/threshold.rs) and writes a copy of the checkpoint that
//! records it (`DetrPoseConfig::score_threshold`), which `predict`, `pose3d`, `serve`, `demo` and
//! `eval` then use when no `--threshold` is given. The weights are copied byte for byte.
//!
//! `--fine-nms-iou IOU` also sets, for a model with proposals from the stride-8 map, how those
//! proposals are chosen at inference (`DetrPoseConfig::fine_nms_iou`), and `--token-nms-iou IOU` how
//! the stride-16 tokens are (`DetrPoseConfig::token_nms_iou`): the threshold is then chosen with the
//! rule in force, and both are written.

use std::path::PathBuf;

use anyhow::{Context, anyhow, bail};
use detr_pose_app::Weights;
use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::{OperatingPoint, operating_points};
use detr_pose_model::io::checkpoint::{read_checkpoint_config, with_config};

use crate::args::{DEFAULT_DUPLICATE_IOU, DeviceArg, TtaArg, duplicate_iou};
use crate::jobs;

/// Arguments of `detr-pose calibrate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The checkpoint to calibrate (this project's format; `export` converts others). Default:
    /// the shipped `lite` model.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// The validation split the threshold is chosen on (annotations.json, images/): never the
    /// split the model is reported on.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// The calibrated checkpoint to write (atomically; may be --weights itself).
    #[arg(long, value_name = "CKPT")]
    pub out: PathBuf,
    /// The duplicate rule the pick list will run with (`predict`'s `--duplicate-iou`); 1 keeps
    /// every detection.
    #[arg(long, value_name = "IOU", default_value_t = DEFAULT_DUPLICATE_IOU)]
    pub duplicate_iou: f32,
    /// Keep a stride-8 proposal only where its box overlaps no kept token's or cell's above this
    /// IoU (models trained with `--fine-queries`; the same rule as `train --fine-nms-iou`, here
    /// set for inference): recorded in the calibrated checkpoint, the threshold chosen with it.
    #[arg(long, value_name = "IOU")]
    pub fine_nms_iou: Option<f32>,
    /// Keep a stride-16 token's proposal only where its box overlaps no kept token's above this
    /// IoU (models with query selection; the same rule as `train --token-nms-iou`, here set for
    /// inference): recorded in the calibrated checkpoint, the threshold chosen with it.
    #[arg(long, value_name = "IOU")]
    pub token_nms_iou: Option<f32>,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// Runs `detr-pose calibrate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let duplicate = f64::from(duplicate_iou(args.duplicate_iou)?.unwrap_or(1.0));
    let weights = Weights::or_shipped(args.weights.as_deref());
    let source = weights.path();
    // Before the (slow) model runs: the file must be one of ours, and the data must load.
    let bytes = weights.bytes()?;
    let mut config = read_checkpoint_config(&bytes, &source).with_context(|| {
        "calibrate writes the threshold into this project's checkpoints; convert others with \
         `detr-pose export` first"
    })?;
    let asked: Vec<String> = [
        ("--fine-nms-iou", args.fine_nms_iou),
        ("--token-nms-iou", args.token_nms_iou),
    ]
    .into_iter()
    .filter_map(|(flag, iou)| iou.map(|iou| format!("{flag} {iou}")))
    .collect();
    if let Some(iou) = args.fine_nms_iou {
        config.fine_nms_iou = Some(iou);
    }
    if let Some(iou) = args.token_nms_iou {
        config.token_nms_iou = Some(iou);
    }
    if !asked.is_empty() {
        config
            .validate()
            .map_err(|reason| anyhow!("{}: {reason} ({})", asked.join(", "), source.display()))?;
    }
    let dataset = load_dataset(&args.data)?;
    if dataset.file.annotations.is_empty() {
        bail!(
            "{}: no annotated objects to choose a threshold on",
            args.data.display()
        );
    }
    // With a new proposal rule the model runs as the calibrated file will: from a staged copy
    // beside the output, removed whatever happens.
    let staged = (!asked.is_empty()).then(|| Staged(staged_path(&args.out)));
    let run_on = match &staged {
        Some(Staged(path)) => {
            detr_pose_fsio::write_atomic(path, &with_config(&bytes, &source, &config)?)
                .with_context(|| format!("{}: could not write the staged copy", path.display()))?;
            Weights::File(path.clone())
        }
        None => weights,
    };
    let (detections, in_force) =
        jobs::every_query("calibrate", &dataset, run_on, TtaArg::None, &args.device)?;
    drop(staged);
    let points = operating_points(&dataset, &detections, in_force, duplicate);
    let best = points.best_f1;
    if best.found == 0 {
        bail!(
            "{}: the model finds no object of this set at IoU 0.5 at any threshold; nothing to \
             calibrate on",
            args.data.display()
        );
    }
    let previous = config.score_threshold;
    config.score_threshold = Some(best.threshold as f32);
    let calibrated = with_config(&bytes, &source, &config)?;
    detr_pose_fsio::write_atomic(&args.out, &calibrated)
        .with_context(|| format!("{}: could not write the checkpoint", args.out.display()))?;
    let show = |p: &OperatingPoint| {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
        format!(
            "above {:.4}: {} kept, {} found of {} objects; precision {}, recall {}, F1 {}",
            p.threshold,
            p.detections,
            p.found,
            dataset.file.annotations.len(),
            f(p.precision),
            f(p.recall),
            f(p.f1)
        )
    };
    let before = match previous {
        Some(_) => "its own",
        None => "predict's default",
    };
    println!("before ({before}) {}", show(&points.at_threshold));
    println!("calibrated      {}", show(&best));
    let mut proposals = String::new();
    if let Some(iou) = args.token_nms_iou {
        proposals += &format!("; stride-16 tokens kept below IoU {iou} with the kept ones");
    }
    if let Some(iou) = args.fine_nms_iou {
        proposals += &format!("; stride-8 proposals kept below IoU {iou} with the kept ones");
    }
    println!(
        "wrote {} (score threshold {}, chosen on {} images of {}; duplicates above IoU {} \
         dropped{proposals})",
        args.out.display(),
        best.threshold as f32,
        dataset.images().len(),
        args.data.display(),
        args.duplicate_iou
    );
    Ok(())
}

/// Where the copy with the new proposal rule is staged: a hidden file beside `out`.
fn staged_path(out: &std::path::Path) -> PathBuf {
    let name = out
        .file_name()
        .map_or_else(|| "calibrated".into(), |n| n.to_string_lossy().into_owned());
    out.with_file_name(format!(".{name}.staged"))
}

/// A staged file, removed when dropped.
struct Staged(PathBuf);

impl Drop for Staged {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}
