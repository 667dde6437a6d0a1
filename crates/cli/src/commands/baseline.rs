//! `detr-pose baseline pca`: the classical baseline's prediction file — ground-truth boxes and classes
//! with directions from PCA of the image edges inside each box (see `detr_pose_eval::baseline`).

use std::path::PathBuf;

use crate::jobs;
use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::baseline::{PcaSettings, pca_baseline};
use detr_pose_eval::write_predictions;

/// Arguments of `detr-pose baseline`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub method: Method,
}

/// The baseline methods.
#[derive(clap::Subcommand, Debug)]
pub enum Method {
    /// Direction = principal axis of the Sobel edge points inside each ground-truth box.
    Pca(PcaArgs),
}

/// Arguments of `detr-pose baseline pca`.
#[derive(clap::Args, Debug)]
pub struct PcaArgs {
    /// Dataset folder (annotations.json, images/).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Prediction file to write (score with `detr-pose eval --predictions`).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Edge points: gradient magnitude at least this fraction of the box's maximum.
    #[arg(long, value_name = "F", default_value_t = PcaSettings::default().edge_fraction)]
    pub edge_fraction: f64,
    /// Edge points: Sobel magnitude at least this, on 0-255 luma.
    #[arg(long, value_name = "M", default_value_t = PcaSettings::default().min_magnitude)]
    pub min_magnitude: f64,
}

/// Runs `detr-pose baseline`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.method {
        Method::Pca(args) => run_pca(args),
    }
}

fn run_pca(args: PcaArgs) -> anyhow::Result<()> {
    if !(0.0..=1.0).contains(&args.edge_fraction) {
        anyhow::bail!("--edge-fraction {} must be in [0, 1]", args.edge_fraction);
    }
    let dataset = load_dataset(&args.data)?;
    let settings = PcaSettings {
        edge_fraction: args.edge_fraction,
        min_magnitude: args.min_magnitude,
    };
    let bar = jobs::bar("pca baseline", dataset.images().len());
    let detections = pca_baseline(&dataset, &settings, |done, _| bar.set_position(done as u64));
    bar.finish_and_clear();
    let detections = detections?;
    write_predictions(&args.out, &detections)?;
    println!(
        "{} detections from {} images -> {}",
        detections.len(),
        dataset.images().len(),
        args.out.display()
    );
    Ok(())
}
