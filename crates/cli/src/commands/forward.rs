//! `detr-pose forward`: the network's raw outputs for one image, as float32 safetensors (`pred_logits`
//! `[Q, C+1]`, `pred_boxes` `[Q, 4]` cx, cy, w, h normalised, and `pred_rot` `[Q, 2]`, `pred_vis`
//! `[Q, 1]` when the checkpoint has those heads), written atomically. Compares directly with a PyTorch
//! DETR's `outputs["pred_logits"][0]` and `outputs["pred_boxes"][0]`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::*;
use detr_pose_app::Weights;
use detr_pose_app::predictor::check_network_shape;
use detr_pose_app::weights::describe_load;
use detr_pose_dataset::image::{ResizeConfig, RgbImage, prepare_rgb, resized_size};
use detr_pose_model::io::import::SourceTensor;
use detr_pose_model::io::import::huggingface::read_safetensors;

use crate::args::DeviceArg;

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
    /// Compare the outputs with a reference file (e.g. PyTorch's, from
    /// scripts/make_reference_fixtures.py): every tensor both files hold, the reference's first
    /// image when it holds a batch. Prints the largest difference of each; fails above --max-diff
    /// (the outputs are written either way, to be looked at).
    #[arg(long, value_name = "REF.safetensors")]
    pub reference: Option<PathBuf>,
    /// With --reference: the largest absolute difference allowed.
    #[arg(long, value_name = "D", default_value_t = 1e-4, requires = "reference")]
    pub max_diff: f32,
    #[command(flatten)]
    pub device: DeviceArg,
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
fn write_safetensors_atomic(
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
    Ok(detr_pose_fsio::write_atomic(path, &bytes)?)
}

/// Refuses an image the network cannot take at its input size (the image's own with
/// `--no-resize`, else `resize`'s), naming the file.
fn check_shape(args: &Args, rgb: &RgbImage, resize: &ResizeConfig) -> anyhow::Result<()> {
    let (width, height) = (rgb.width(), rgb.height());
    let network = if args.no_resize {
        [height as usize, width as usize]
    } else {
        resized_size(width as usize, height as usize, resize)
    };
    check_network_shape(width, height, network).with_context(|| format!("{}", args.image.display()))
}

/// The largest |ours - reference| of every tensor both hold (`ours` `[Q, k]`; the reference `[Q, k]`
/// or a batch `[B, Q, k]`, of which the first image is compared). Errors name the file and tensor
/// when the shapes disagree or no tensor is shared.
fn compare_with_reference(
    ours: &BTreeMap<String, (Vec<usize>, Vec<u8>)>,
    path: &Path,
) -> anyhow::Result<Vec<(String, f32)>> {
    // The model crate's reader: every float tensor as f32, errors naming the file.
    let reference = read_safetensors(path)?;
    let mut differences = Vec::new();
    for (name, (shape, bytes)) in ours {
        let Some(SourceTensor {
            shape: ref_shape,
            data: ref_values,
        }) = reference.tensors.get(name)
        else {
            continue;
        };
        let inner = if ref_shape.len() == shape.len() + 1 {
            &ref_shape[1..]
        } else {
            &ref_shape[..]
        };
        anyhow::ensure!(
            inner == &shape[..],
            "{}: {name} has shape {ref_shape:?}, the model's output {shape:?}",
            path.display()
        );
        let worst = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .zip(ref_values)
            .map(|(a, b)| (a - b).abs())
            .fold(
                0f32,
                |worst, d| if d.is_nan() || d > worst { d } else { worst },
            );
        differences.push((name.clone(), worst));
    }
    anyhow::ensure!(
        !differences.is_empty(),
        "{}: holds none of the outputs ({})",
        path.display(),
        ours.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    Ok(differences)
}

/// Runs `detr-pose forward`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (device, _) = args.device.resolve()?;
    // Read the image before the (slow) model, so a bad image fails fast.
    let rgb = detr_pose_dataset::image::load_rgb(&args.image)?;
    if args.no_resize {
        // The network's size is the image's: a too large one fails before the model loads.
        check_shape(&args, &rgb, &ResizeConfig::default())?;
    }
    let weights = Weights::File(args.weights.clone());
    let (model, config, report) = weights.load_for_inference(&device)?;
    eprintln!("{}", describe_load(&weights, &report));
    let resize = config.resize();
    check_shape(&args, &rgb, &resize)?;
    let image = prepare_rgb(&rgb, (!args.no_resize).then_some(&resize))?;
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
    if let Some(reference) = &args.reference {
        let differences = compare_with_reference(&tensors, reference)?;
        let listed: Vec<String> = differences
            .iter()
            .map(|(name, d)| format!("{name} {d:.2e}"))
            .collect();
        println!(
            "largest difference from {}: {} (allowed {:.0e})",
            reference.display(),
            listed.join(", "),
            args.max_diff
        );
        if let Some((name, d)) = differences
            .iter()
            .find(|(_, d)| d.is_nan() || *d > args.max_diff)
        {
            anyhow::bail!(
                "{}: {name} differs from {} by {d:.2e}, more than --max-diff {:.0e}",
                args.image.display(),
                reference.display(),
                args.max_diff
            );
        }
    }
    let [height, width] = batch.image_sizes[0];
    eprintln!(
        "{}: {} queries, input {width}x{height}, wrote {}",
        args.image.display(),
        config.queries,
        tensors.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    Ok(())
}
