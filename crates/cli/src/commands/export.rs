//! `detr-pose export`: any checkpoint kind `forward` reads -> this project's checkpoint, in f32 or
//! (`--f16`) half precision for shipping. With `--image`, the exported model and the source run on that
//! image and the largest output differences are printed (class probabilities, boxes, rotation unit
//! vectors in degrees, visibility), so the cost of f16 storage is measured, not assumed; `--max-diff`
//! turns that into a check that leaves nothing written when it fails.

use std::path::PathBuf;

use anyhow::{Context, bail};
use burn::prelude::*;
use burn::tensor::activation::softmax;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::image::{load_rgb, prepare_rgb};
use detr_pose_model::input::batch_tensors;
use detr_pose_model::io::checkpoint::{Storage, save_checkpoint_as};
use detr_pose_model::io::import::{LoadRequest, load_model};
use detr_pose_model::nn::detr::{DetrPose, DetrPoseOutput};

/// Arguments of `detr-pose export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Source checkpoint (ours, the official DETR .pth, a Hugging Face folder / model.safetensors).
    #[arg(long, value_name = "CKPT")]
    pub weights: PathBuf,
    /// Output checkpoint (safetensors), written atomically.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Store the parameters in f16 (half the size; loads back as f32).
    #[arg(long)]
    pub f16: bool,
    /// Run source and export on this image and print the largest output differences.
    #[arg(long, value_name = "IMG")]
    pub image: Option<PathBuf>,
    /// With --image: fail (and remove the export) if class probabilities, boxes or visibility differ by
    /// more than this (the rotation difference, in degrees, is printed only).
    #[arg(long, value_name = "D", requires = "image")]
    pub max_diff: Option<f32>,
}

/// Largest output differences of two runs of a model.
#[derive(Debug, Clone, Copy)]
struct Differences {
    probabilities: f32,
    boxes: f32,
    rotation_deg: f32,
    visibility: f32,
}

impl Differences {
    /// The largest of the bounded differences; NaN when any is NaN (`f32::max` would drop it and
    /// let a broken export pass).
    fn largest(&self) -> f32 {
        let all = [self.probabilities, self.boxes, self.visibility];
        if all.iter().any(|d| d.is_nan()) {
            return f32::NAN;
        }
        all.into_iter().fold(0.0, f32::max)
    }
}

/// The largest absolute difference, NaN when any difference is NaN.
fn max_abs<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    let diff = (a - b).abs();
    if diff.clone().is_nan().any().into_scalar() {
        return f32::NAN;
    }
    diff.max().into_scalar()
}

fn compare(a: &DetrPoseOutput, b: &DetrPoseOutput) -> Differences {
    let probabilities = max_abs(softmax(a.logits.clone(), 2), softmax(b.logits.clone(), 2));
    let boxes = max_abs(a.boxes.clone(), b.boxes.clone());
    let rotation_deg = match (&a.rotation, &b.rotation) {
        (Some(ra), Some(rb)) => {
            let unit = |r: Tensor<3>| {
                let norm = r.clone().powi_scalar(2).sum_dim(2).sqrt().clamp_min(1e-12);
                r / norm
            };
            let cos = (unit(ra.clone()) * unit(rb.clone()))
                .sum_dim(2)
                .clamp(-1.0, 1.0);
            let worst: f32 = cos.min().into_scalar();
            worst.acos().to_degrees()
        }
        _ => 0.0,
    };
    let visibility = match (&a.visibility, &b.visibility) {
        (Some(va), Some(vb)) => max_abs(va.clone(), vb.clone()),
        _ => 0.0,
    };
    Differences {
        probabilities,
        boxes,
        rotation_deg,
        visibility,
    }
}

fn run_on(model: &DetrPose, batch: &ImageBatch, device: &Device) -> DetrPoseOutput {
    let (images, mask) = batch_tensors(batch, device);
    model.forward(images, mask)
}

/// Runs `detr-pose export`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(bound) = args.max_diff {
        anyhow::ensure!(
            bound.is_finite() && bound >= 0.0,
            "--max-diff {bound}: must be a finite number >= 0"
        );
    }
    let device = Device::flex();
    let rgb = args.image.as_ref().map(|p| load_rgb(p)).transpose()?;
    let (model, config, _) = load_model(&args.weights, &LoadRequest::default(), &device)?;
    let storage = if args.f16 { Storage::F16 } else { Storage::F32 };
    save_checkpoint_as(&model, &config, &args.out, storage)?;
    let bytes = std::fs::metadata(&args.out)
        .with_context(|| format!("{}", args.out.display()))?
        .len();
    eprintln!(
        "{}: {} checkpoint, {:.1} MB, from {}",
        args.out.display(),
        if args.f16 { "f16" } else { "f32" },
        bytes as f64 / 1e6,
        args.weights.display()
    );
    let Some(rgb) = rgb else { return Ok(()) };
    let image = prepare_rgb(&rgb, Some(&config.resize()))?;
    let batch = ImageBatch::from_images(&[image])?;
    let (exported, _, _) = load_model(&args.out, &LoadRequest::default(), &device)?;
    let diff = compare(
        &run_on(&model, &batch, &device),
        &run_on(&exported, &batch, &device),
    );
    println!(
        "largest |difference| exported vs source: class probabilities {:.2e}, boxes {:.2e}, visibility {:.2e}, rotation {:.3} deg",
        diff.probabilities, diff.boxes, diff.visibility, diff.rotation_deg
    );
    // Written so that a NaN difference fails the bound too.
    if let Some(bound) = args.max_diff
        && !matches!(
            diff.largest().partial_cmp(&bound),
            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
        )
    {
        let _ = std::fs::remove_file(&args.out);
        bail!(
            "{}: outputs differ by {:.2e} > --max-diff {bound:.1e}; removed the export",
            args.out.display(),
            diff.largest()
        );
    }
    Ok(())
}
