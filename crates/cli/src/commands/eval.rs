//! `detr-pose eval`: scores a prediction file against a dataset and writes the report folder
//! (detections.json, metrics.json, report.md, Fig. 5/6 as PNG and SVG); `--compare` draws other reports'
//! curves in the same figures and rows in the same tables.

use std::path::{Path, PathBuf};

use anyhow::Context;
use detr_pose_dataset::coco::{Dataset, load_dataset};
use detr_pose_eval::predictions::Detection;
use detr_pose_eval::{
    EvalSettings, Metrics, evaluate, read_metrics, read_predictions, write_report,
};
use detr_pose_model::matcher::Preset;

/// Arguments of `detr-pose eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Prediction file: COCO results plus `rotation`, optional `visibility` and `probs` per detection.
    #[arg(long, value_name = "FILE")]
    pub predictions: PathBuf,
    /// Dataset folder (annotations.json, images/).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Report folder to write (created if missing).
    #[arg(long, value_name = "REPORT")]
    pub out: PathBuf,
    /// Hungarian matcher preset of the paper's metrics: s1..s5.
    #[arg(long, value_name = "PRESET", default_value = "s5")]
    pub matcher: Preset,
    /// Other report folders whose curves and rows are shown beside this one.
    #[arg(long, value_name = "REPORT", num_args = 1..)]
    pub compare: Vec<PathBuf>,
    /// Name of this model in tables and legends (default: the prediction file's stem).
    #[arg(long)]
    pub label: Option<String>,
    /// Objects whose projected axis is shorter than this (pixels) have no defined angle.
    #[arg(long, value_name = "PX", default_value_t = EvalSettings::default().axis_px_min)]
    pub axis_px_min: f64,
    /// Detections under this score are not candidates for the `pick` metric.
    #[arg(long, value_name = "SCORE", default_value_t = EvalSettings::default().pick_score_min)]
    pub pick_score_min: f64,
}

/// Evaluates detections (from a file or a model run) and writes the report folder: the step
/// `eval --predictions` and `eval --weights` share. `source` names the detections in errors.
pub fn evaluate_to_report(
    dataset: &Dataset,
    detections: &[Detection],
    settings: &EvalSettings,
    label: &str,
    source: &Path,
    out: &Path,
    compare: &[PathBuf],
) -> anyhow::Result<Metrics> {
    // Read everything before writing anything, so bad input leaves no partial report.
    let others = compare
        .iter()
        .map(|dir| read_metrics(dir).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let metrics = evaluate(dataset, detections, settings, label, source)?;
    write_report(out, &metrics, detections, &others)
        .with_context(|| format!("writing the report {}", out.display()))?;
    Ok(metrics)
}

/// Runs `detr-pose eval --predictions`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let dataset = load_dataset(&args.data)?;
    let detections = read_predictions(&args.predictions)?;
    let label = args.label.clone().unwrap_or_else(|| {
        args.predictions
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "predictions".into())
    });
    let settings = EvalSettings {
        matcher: args.matcher,
        axis_px_min: args.axis_px_min,
        pick_score_min: args.pick_score_min,
    };
    let metrics = evaluate_to_report(
        &dataset,
        &detections,
        &settings,
        &label,
        &args.predictions,
        &args.out,
        &args.compare,
    )?;
    print_summary(&metrics, &args.out);
    Ok(())
}

/// The headline numbers on stdout.
fn print_summary(m: &Metrics, out: &Path) {
    let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    let angles: Vec<String> = m
        .pairs
        .angle_error_deg
        .iter()
        .map(|(class, v)| format!("{class} {}", show(*v)))
        .collect();
    println!(
        "{}: {} matched ({} without angle); angle error deg: {}",
        m.label,
        m.pairs.n_matched,
        m.pairs.n_angle_excluded,
        angles.join(", ")
    );
    println!(
        "centre {} px, class {} %, visibility {}; COCO AP {:.3} AP50 {:.3}; orientation AP 5/10/20: {}/{}/{}",
        show(m.pairs.center_error_px),
        show(m.pairs.class_error_pct),
        m.pairs
            .visibility_error
            .map_or("-".to_string(), |v| format!("{v:.3}")),
        m.coco.AP,
        m.coco.AP50,
        show(
            m.orientation_ap
                .get("5")
                .copied()
                .flatten()
                .map(|v| v * 100.0)
        ),
        show(
            m.orientation_ap
                .get("10")
                .copied()
                .flatten()
                .map(|v| v * 100.0)
        ),
        show(
            m.orientation_ap
                .get("20")
                .copied()
                .flatten()
                .map(|v| v * 100.0)
        ),
    );
    println!("report: {}", out.join("report.md").display());
}
