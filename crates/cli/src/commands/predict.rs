//! `detr-pose predict`: the pick list of each image (class, score, box in pixels, unit long-axis
//! vector and angle, visibility, heading confidence; sorted by score times predicted visibility times
//! heading confidence, the order to pick in) as
//! `OUT/<stem>.json` (schema `detr-pose/pick-list/v1`), and an overlay `OUT/<stem>.png` like the
//! paper's Fig. 7. `--json` also prints every image's pick list to stdout as one JSON array.

use std::collections::BTreeSet;
use std::path::PathBuf;

use anyhow::{Context, bail};
use detr_pose_app::files::write_pick_list;
use detr_pose_app::{Predictor, Weights};
use detr_pose_dataset::image::load_rgb;
use detr_pose_pose3d::Pose3dConfig;

use crate::args::{DeviceArg, PickArgs, TtaArg, announced, model_threshold, predictor_config};

/// Arguments of `detr-pose predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (any kind `forward` reads); default: the shipped `lite` model.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// Input images (PNG or JPEG).
    #[arg(required = true, value_name = "IMAGE")]
    pub images: Vec<PathBuf>,
    /// Folder for `<stem>.json` and `<stem>.png` per image (created if missing).
    #[arg(long, value_name = "DIR", default_value = "predictions")]
    pub out: PathBuf,
    #[command(flatten)]
    pub pick: PickArgs,
    /// Also print all results as one JSON array on stdout.
    #[arg(long)]
    pub json: bool,
    /// Test-time augmentation: none; flip (the image and its mirror, averaged: 2x the time); flip4
    /// (also the top-bottom mirror and both: 5.5x).
    #[arg(long, value_enum, default_value_t = TtaArg::None)]
    pub tta: TtaArg,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// The image files' stems, checked: each input exists, no two share a stem (outputs would
/// overwrite each other).
fn stems(images: &[PathBuf]) -> anyhow::Result<Vec<String>> {
    let mut stems = Vec::new();
    let mut seen = BTreeSet::new();
    for image in images {
        if !image.is_file() {
            bail!("{}: no such image file", image.display());
        }
        let stem = image
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .with_context(|| format!("{}: no file name", image.display()))?;
        if !seen.insert(stem.clone()) {
            bail!(
                "{}: another input has the same name `{stem}`; outputs would overwrite each other",
                image.display()
            );
        }
        stems.push(stem);
    }
    Ok(stems)
}

/// Runs `detr-pose predict`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let postprocess = args.pick.postprocess()?;
    let stems = stems(&args.images)?;
    let (device, choice) = args.device.resolve()?;
    // Decode every image first: a corrupt one fails before the model loads and before any output.
    let images = args
        .images
        .iter()
        .map(|path| load_rgb(path))
        .collect::<Result<Vec<_>, _>>()?;
    let config = predictor_config(
        Weights::or_shipped(args.weights.as_deref()),
        &args.device,
        postprocess,
        model_threshold(args.pick.threshold, args.pick.fig7),
        args.tta,
        Pose3dConfig::default(),
    );
    let predictor = announced(Predictor::on_device(config, device, choice)?);
    // Every image's detections before any file is written: a failure leaves no partial output.
    let found = args
        .images
        .iter()
        .zip(&images)
        .map(|(path, rgb)| {
            predictor
                .detect(rgb)
                .with_context(|| format!("{}", path.display()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let mut all = Vec::new();
    for (((path, rgb), stem), detections) in args.images.iter().zip(&images).zip(&stems).zip(found)
    {
        let size = [rgb.width() as usize, rgb.height() as usize];
        let list = predictor.pick_list(path.display().to_string(), size, &detections);
        let (files, text) = write_pick_list(&args.out, stem, &list, rgb, &detections)?;
        eprintln!(
            "{}: {} detections -> {}, {}",
            path.display(),
            detections.len(),
            files.json.display(),
            files.overlay.display()
        );
        // Re-read from the text, so stdout prints the same digits as the file.
        all.push(serde_json::from_str::<serde_json::Value>(&text).expect("our own JSON parses"));
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&all).expect("results serialise")
        );
    }
    Ok(())
}
