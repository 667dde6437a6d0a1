//! `detr-pose forward`: the network's raw outputs for one image, as float32 safetensors (`pred_logits`
//! `[Q, C+1]`, `pred_boxes` `[Q, 4]` cx, cy, w, h normalised, and `pred_rot` `[Q, 2]`, `pred_vis`
//! `[Q, 1]` when the checkpoint has those heads), written atomically. Compares directly with a PyTorch
//! DETR's `outputs["pred_logits"][0]` and `outputs["pred_boxes"][0]`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::*;
use detr_pose_dataset::image::{ResizeConfig, normalize_imagenet, resize_keep_aspect};

use crate::device::DeviceArg;
use crate::shipped::{Weights, load_shipped};

/// Arguments of `detr-pose forward`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint: this project's, the official DETR .pth, or a Hugging Face folder / model.safetensors.
    #[arg(long, value_name = "CKPT")]
    pub weights: PathBuf,
    /// Input image (PNG or JPEG).
    #[arg(long, value_name = "IMG")]
    pub image: PathBuf,
    /// Output safetensors file.
    #[arg(long, value_name = "RAW.safetensors")]
    pub out: PathBuf,
    /// Feed the image at its own size (normalised, no resize, no padding) instead of the model's
    /// short/long side.
    #[arg(long)]
    pub no_resize: bool,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// `--tta`: the test-time augmentation of inference (`predict`, `eval` and `pose3d` when they run a
/// model, `demo`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TtaArg {
    /// The image alone, as DETR.
    #[default]
    None,
    /// The image and its left-right mirror, predictions grouped and averaged: twice the network's
    /// work; measured effect in the README, "Test-time mirrors".
    Flip,
    /// The image, its left-right and top-bottom mirrors and both (turned 180 degrees): four times
    /// the network's work (4-5.5x the time on 2 CPU cores), the most accurate.
    Flip4,
}

impl TtaArg {
    /// The flag's value as typed (`none`, `flip`, `flip4`).
    pub fn name(self) -> &'static str {
        match self {
            TtaArg::None => "none",
            TtaArg::Flip => "flip",
            TtaArg::Flip4 => "flip4",
        }
    }
}

impl From<TtaArg> for detr_pose_model::flip_tta::TestTimeAugmentation {
    fn from(arg: TtaArg) -> Self {
        match arg {
            TtaArg::None => Self::None,
            TtaArg::Flip => Self::Flip,
            TtaArg::Flip4 => Self::Flip4,
        }
    }
}

/// The model's resize rule from its config (short side, long-side cap).
pub fn resize_of(config: &detr_pose_model::config::DetrPoseConfig) -> ResizeConfig {
    ResizeConfig {
        short_side: config.image_short_side,
        max_long_side: Some(config.image_long_side),
    }
}

/// Loads a checkpoint (or the shipped model) for inference (batch norms folded) and prints its load
/// report to stderr.
pub fn load_for_inference(
    weights: &Weights,
    device: &Device,
) -> anyhow::Result<(
    detr_pose_model::detr::DetrPose,
    detr_pose_model::config::DetrPoseConfig,
)> {
    let request = detr_pose_model::import::LoadRequest::default();
    let (model, config, report) = match weights {
        Weights::File(path) => detr_pose_model::import::load_model(path, &request, device)?,
        Weights::Shipped => load_shipped(&request, device)?,
    };
    eprintln!(
        "{}: {} checkpoint, {} tensors loaded, {} initialised, {} unused",
        weights.display_name(),
        report
            .kind
            .map(|k| format!("{k:?}"))
            .unwrap_or_else(|| "unknown".into()),
        report.loaded.len(),
        report.initialised.len(),
        report.unused.len()
    );
    if !report.initialised.is_empty() {
        eprintln!(
            "  initialised afresh (untrained): {}",
            report.initialised.join(", ")
        );
    }
    if !report.unused.is_empty() {
        eprintln!("  unused keys in the file: {}", report.unused.join(", "));
    }
    let model = model.fold_batch_norm();
    // A device configured for bf16 / f16 (--precision) computes in it: bring the f32 weights along
    // (a no-op on an f32 device).
    let model = model.cast_parameters(device.settings().float_dtype);
    Ok((model, config))
}

/// One `[1, Q, k]` tensor as `(shape [Q, k], little-endian f32 bytes)`.
fn first_image(tensor: &Tensor<3>) -> (Vec<usize>, Vec<u8>) {
    let [_, queries, width] = tensor.dims();
    let values = tensor
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("a float tensor converts to f32");
    let bytes = values[..queries * width]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    (vec![queries, width], bytes)
}

/// Writes `tensors` as float32 safetensors to a temporary file beside `path`, then renames it.
pub fn write_safetensors_atomic(
    path: &Path,
    tensors: &BTreeMap<String, (Vec<usize>, Vec<u8>)>,
) -> anyhow::Result<()> {
    let views = tensors
        .iter()
        .map(|(name, (shape, bytes))| {
            safetensors::tensor::TensorView::new(
                safetensors::Dtype::F32,
                shape.clone(),
                bytes.as_slice(),
            )
            .map(|view| (name.clone(), view))
        })
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{}: building safetensors", path.display()))?;
    let bytes = safetensors::tensor::serialize(views, None)
        .with_context(|| format!("{}: serialising safetensors", path.display()))?;
    write_atomic(path, &bytes)
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    Ok(detr_pose_fsio::write_atomic(path, bytes)?)
}

/// Runs `detr-pose forward`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (device, _) = args.device.resolve()?;
    // Read the image before the (slow) model, so a bad image fails fast.
    let rgb = detr_pose_dataset::image::load_rgb(&args.image)?;
    let (model, config) = load_for_inference(&Weights::File(args.weights.clone()), &device)?;
    let image = if args.no_resize {
        normalize_imagenet(&rgb)
    } else {
        normalize_imagenet(&resize_keep_aspect(&rgb, &resize_of(&config)))
    };
    let batch = detr_pose_dataset::batch::ImageBatch::from_images(&[image])?;
    let (images, mask) = detr_pose_model::input::batch_tensors(&batch, &device);
    let output = model.forward(images, mask);
    let mut tensors = BTreeMap::new();
    tensors.insert("pred_logits".to_string(), first_image(&output.logits));
    tensors.insert("pred_boxes".to_string(), first_image(&output.boxes));
    if let Some(rotation) = &output.rotation {
        tensors.insert("pred_rot".to_string(), first_image(rotation));
    }
    if let Some(visibility) = &output.visibility {
        tensors.insert("pred_vis".to_string(), first_image(visibility));
    }
    write_safetensors_atomic(&args.out, &tensors)?;
    let [height, width] = batch.image_sizes[0];
    eprintln!(
        "{}: {} queries, input {width}x{height}, wrote {}",
        args.image.display(),
        config.queries,
        tensors.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::ValueEnum;

    use super::TtaArg;

    /// `TtaArg::name` spells each value as the parser reads it.
    #[test]
    fn tta_names_are_the_flag_values() {
        for tta in TtaArg::value_variants() {
            let value = tta.to_possible_value().expect("no skipped variants");
            assert_eq!(tta.name(), value.get_name());
            assert_eq!(TtaArg::from_str(tta.name(), false), Ok(*tta));
        }
    }
}
