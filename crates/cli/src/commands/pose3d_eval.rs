//! `detr-pose pose3d-eval`: stage 2 scored against the generator's ground-truth poses
//! ([`detr_pose_eval::stage2`]): from ground-truth boxes and directions (the stage-2 error alone), or
//! from a prediction file (the whole chain). Writes `REPORT/metrics.json` and `REPORT/report.md`.

use std::path::PathBuf;

use anyhow::Context;
use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::stage2::{Stage2Settings, evaluate_stage2, write_stage2_report};

use crate::args::FitArgs;
use crate::jobs;

/// Arguments of `detr-pose pose3d-eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (annotations.json with poses, depth/, camera.json).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Prediction file (COCO results + rotation + visibility); without it, ground-truth boxes and
    /// directions are used.
    #[arg(long, value_name = "FILE")]
    pub predictions: Option<PathBuf>,
    /// Report folder (created if missing).
    #[arg(long, value_name = "REPORT")]
    pub out: PathBuf,
    /// Only objects whose true visibility is at least this, in [0, 1].
    #[arg(long, value_name = "V", default_value_t = Stage2Settings::default().min_visibility)]
    pub min_visibility: f64,
    /// Objects whose true projected axis is shorter than this (pixels; the axis points at the camera, so
    /// the 2-D direction is undefined) are left out of the headline figures and reported as `end_on`.
    #[arg(long, value_name = "PX", default_value_t = Stage2Settings::default().min_axis_px)]
    pub min_axis_px: f64,
    /// Predictions below this score are ignored, in [0, 1].
    #[arg(long, value_name = "S", default_value_t = Stage2Settings::default().score_threshold)]
    pub score_threshold: f64,
    /// Smallest box IoU for a prediction to match a ground-truth object.
    #[arg(long, value_name = "IOU", default_value_t = Stage2Settings::default().iou)]
    pub iou: f64,
    #[command(flatten)]
    pub fit: FitArgs,
}

impl Args {
    /// The scoring settings, checked, with the flags named.
    fn settings(&self) -> anyhow::Result<Stage2Settings> {
        for (name, value) in [
            ("--min-visibility", self.min_visibility),
            ("--score-threshold", self.score_threshold),
            ("--iou", self.iou),
        ] {
            if !(0.0..=1.0).contains(&value) {
                anyhow::bail!("{name} {value}: must be in [0, 1]");
            }
        }
        if !(self.min_axis_px.is_finite() && self.min_axis_px >= 0.0) {
            anyhow::bail!(
                "--min-axis-px {}: must be a non-negative number",
                self.min_axis_px
            );
        }
        Ok(Stage2Settings {
            min_visibility: self.min_visibility,
            min_axis_px: self.min_axis_px,
            score_threshold: self.score_threshold,
            iou: self.iou,
        })
    }
}

/// Runs `detr-pose pose3d-eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let settings = args.settings()?;
    let config = args.fit.config()?;
    let dataset = load_dataset(&args.data)?;
    let predictions = match &args.predictions {
        Some(path) => Some(detr_pose_eval::read_predictions(path)?),
        None => None,
    };
    let bar = jobs::bar("pose3d-eval", dataset.images().len());
    let metrics = evaluate_stage2(
        &dataset,
        &args.data,
        predictions.as_deref().zip(args.predictions.as_deref()),
        &settings,
        &config,
        |done, _| bar.set_position(done as u64),
    )?;
    bar.finish_and_clear();
    write_stage2_report(&args.out, &metrics)
        .with_context(|| format!("writing the report {}", args.out.display()))?;
    eprintln!(
        "pose3d-eval: {} objects, {} failed, axis median {} deg, translation median {} mm, {:.3} ms/object -> {}",
        metrics.overall.n,
        metrics.overall.n_failed,
        metrics
            .overall
            .axis_error_deg
            .map_or("-".into(), |s| format!("{:.2}", s.median)),
        metrics
            .overall
            .translation_error_mm
            .map_or("-".into(), |s| format!("{:.1}", s.median)),
        metrics.overall.ms_per_object,
        args.out.display()
    );
    Ok(())
}
