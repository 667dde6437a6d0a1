//! `detr-pose pose3d-eval`: stage 2 scored against the generator's ground-truth poses.
//!
//! Without `--predictions`, every annotation with a pose is lifted from its own box and direction (the
//! stage-2 error alone); with a prediction file (as `detr-pose eval` reads it), predictions above
//! `--score-threshold` are matched greedily, highest score first, to same-class ground truth by box IoU
//! (>= `--iou`), and each matched pair is lifted from the prediction and scored against its ground truth
//! (the whole chain). Writes `REPORT/metrics.json` (keys `axis_error_deg`, `normal_error_deg`,
//! `translation_error_mm` {median, mean, p90}, `ms_per_object`, `n`, `n_failed`, plus breakdowns) and
//! `REPORT/report.md`. Errors are symmetry-aware (see detr_pose_pose3d::metrics).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use detr_pose_dataset::coco::{Annotation, Dataset, ImageInfo, load_dataset};
use detr_pose_pose3d::metrics::{EvalMetrics, EvalRecord, object_errors};
use detr_pose_pose3d::{
    Camera, DepthImage, Detection, Pose3dConfig, PoseStatus, RigidPose, estimate_pose,
};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::commands::forward::write_atomic;
use crate::commands::pose3d::{FitArgs, config_of};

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
    #[arg(long, value_name = "V", default_value_t = 0.0)]
    pub min_visibility: f64,
    /// Objects whose true projected axis is shorter than this (pixels; the axis points at the camera, so
    /// the 2-D direction is undefined) are left out of the headline figures and reported as `end_on`.
    #[arg(long, value_name = "PX", default_value_t = 10.0)]
    pub min_axis_px: f64,
    /// Predictions below this score are ignored, in [0, 1].
    #[arg(long, value_name = "S", default_value_t = 0.5)]
    pub score_threshold: f64,
    /// Smallest box IoU for a prediction to match a ground-truth object.
    #[arg(long, value_name = "IOU", default_value_t = 0.5)]
    pub iou: f64,
    #[command(flatten)]
    pub fit: FitArgs,
}

/// Matching of predictions to ground truth (`--predictions` only).
#[derive(Serialize, Debug, Default)]
struct MatchStats {
    iou_threshold: f64,
    score_threshold: f64,
    n_gt: usize,
    n_predictions: usize,
    n_matched: usize,
    n_unmatched_gt: usize,
    n_false_positives: usize,
}

/// Everything metrics.json holds.
#[derive(Serialize, Debug)]
struct MetricsFile {
    #[serde(flatten)]
    overall: EvalMetrics,
    inputs: &'static str,
    data: String,
    predictions: Option<String>,
    min_visibility: f64,
    min_axis_px: f64,
    end_on: EvalMetrics,
    by_class: BTreeMap<String, EvalMetrics>,
    by_visibility: BTreeMap<String, EvalMetrics>,
    failures: BTreeMap<String, usize>,
    matching: Option<MatchStats>,
    config: Pose3dConfig,
}

/// Visibility bins of the breakdown: [low, high).
const VISIBILITY_BINS: [(f64, f64); 4] = [(0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)];

/// Checks the flags before any work.
fn validate(args: &Args) -> anyhow::Result<Pose3dConfig> {
    for (name, value) in [
        ("--min-visibility", args.min_visibility),
        ("--score-threshold", args.score_threshold),
        ("--iou", args.iou),
    ] {
        if !(0.0..=1.0).contains(&value) {
            bail!("{name} {value}: must be in [0, 1]");
        }
    }
    if !(args.min_axis_px.is_finite() && args.min_axis_px >= 0.0) {
        bail!(
            "--min-axis-px {}: must be a non-negative number",
            args.min_axis_px
        );
    }
    config_of(&args.fit)
}

/// Runs `detr-pose pose3d-eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = validate(&args)?;
    let dataset = load_dataset(&args.data)?;
    let predictions = match &args.predictions {
        Some(path) => Some(detr_pose_eval::predictions::read_predictions(path)?),
        None => None,
    };
    let fallback_camera = args.data.join("camera.json");
    let bar = ProgressBar::new(dataset.images().len() as u64);
    bar.set_style(
        ProgressStyle::with_template("pose3d-eval {bar:40} {pos}/{len} images {elapsed}")
            .expect("valid template"),
    );
    let mut records = Vec::new();
    let mut matching = predictions.as_ref().map(|_| MatchStats {
        iou_threshold: args.iou,
        score_threshold: args.score_threshold,
        ..MatchStats::default()
    });
    for image in dataset.images() {
        let camera = image_camera(image, &fallback_camera)?;
        let depth = image_depth(&dataset, image, &camera)?;
        let truths: Vec<&Annotation> = dataset
            .annotations_of(image.id)
            .into_iter()
            .filter(|a| a.pose.is_some() && a.visibility >= args.min_visibility)
            .collect();
        let pairs: Vec<(Detection, &Annotation)> = match (&predictions, &mut matching) {
            (Some(all), Some(stats)) => {
                let mine: Vec<&detr_pose_eval::predictions::Detection> = all
                    .iter()
                    .filter(|p| p.image_id == image.id && p.score >= args.score_threshold)
                    .collect();
                match_predictions(&mine, &truths, args.iou, stats)
            }
            _ => truths.iter().map(|a| (truth_detection(a), *a)).collect(),
        };
        for (detection, truth) in pairs {
            let pose = truth.pose.expect("only annotations with a pose are kept");
            let truth_pose = RigidPose {
                rotation_row_major: pose.r,
                translation_m: pose.t,
            };
            let start = Instant::now();
            let estimate = estimate_pose(&detection, &depth, &camera, &config);
            let ms = start.elapsed().as_secs_f64() * 1000.0;
            let prior = config.class(detection.category_id);
            records.push(EvalRecord {
                category_id: truth.category_id as u32,
                visibility: Some(truth.visibility),
                axis_px: Some(truth.axis_px),
                status: estimate.status,
                errors: estimate
                    .fit
                    .map(|fit| object_errors(&fit, &truth_pose, prior)),
                ms,
            });
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let metrics = summarise(&args, &dataset, &records, matching, config);
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let json = serde_json::to_string_pretty(&metrics).expect("metrics serialise");
    write_atomic(
        &args.out.join("metrics.json"),
        format!("{json}\n").as_bytes(),
    )?;
    write_atomic(
        &args.out.join("report.md"),
        report_markdown(&metrics).as_bytes(),
    )?;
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

/// The image's own camera, else the dataset's camera.json.
fn image_camera(image: &ImageInfo, fallback: &Path) -> anyhow::Result<Camera> {
    match image.camera {
        Some(c) => {
            let camera = Camera {
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                width: c.width,
                height: c.height,
                depth_scale: c.depth_scale,
            };
            camera.validate(Path::new(&format!("annotations.json image {}", image.id)))?;
            Ok(camera)
        }
        None => Ok(Camera::load_json(fallback)?),
    }
}

fn image_depth(
    dataset: &Dataset,
    image: &ImageInfo,
    camera: &Camera,
) -> anyhow::Result<DepthImage> {
    let Some(file) = &image.depth_file else {
        bail!(
            "{}: image {} has no depth_file",
            dataset.annotations_path().display(),
            image.id
        );
    };
    let path = dataset.root.join(file);
    let depth = DepthImage::load_png(&path, camera.depth_scale)?;
    depth.check_size(camera.width, camera.height, &path)?;
    Ok(depth)
}

/// A perfect stage 1: the annotation's own box and direction.
fn truth_detection(annotation: &Annotation) -> Detection {
    Detection {
        category_id: annotation.category_id as u32,
        score: 1.0,
        bbox_xywh_px: annotation.bbox,
        direction: annotation.rotation,
        visibility: Some(annotation.visibility),
        half_thickness_m: None,
    }
}

/// IoU of two `[x, y, w, h]` boxes.
fn iou_xywh(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[0] + a[2]).min(b[0] + b[2]) - a[0].max(b[0]);
    let h = (a[1] + a[3]).min(b[1] + b[3]) - a[1].max(b[1]);
    if w <= 0.0 || h <= 0.0 {
        return 0.0;
    }
    let intersection = w * h;
    intersection / (a[2] * a[3] + b[2] * b[3] - intersection)
}

/// Greedy matching, highest score first, each ground truth at most once, same class, IoU >= `iou`.
fn match_predictions<'a>(
    predictions: &[&detr_pose_eval::predictions::Detection],
    truths: &[&'a Annotation],
    iou: f64,
    stats: &mut MatchStats,
) -> Vec<(Detection, &'a Annotation)> {
    let mut order: Vec<usize> = (0..predictions.len()).collect();
    order.sort_by(|&a, &b| predictions[b].score.total_cmp(&predictions[a].score));
    let mut taken = vec![false; truths.len()];
    let mut pairs = Vec::new();
    for index in order {
        let prediction = predictions[index];
        let best = truths
            .iter()
            .enumerate()
            .filter(|(t, truth)| !taken[*t] && truth.category_id == prediction.category_id)
            .map(|(t, truth)| (t, iou_xywh(&prediction.bbox, &truth.bbox)))
            .filter(|&(_, overlap)| overlap >= iou)
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((t, _)) = best {
            taken[t] = true;
            pairs.push((
                Detection {
                    category_id: prediction.category_id as u32,
                    score: prediction.score,
                    bbox_xywh_px: prediction.bbox,
                    direction: prediction.rotation,
                    visibility: prediction.visibility,
                    half_thickness_m: None,
                },
                truths[t],
            ));
        }
    }
    stats.n_gt += truths.len();
    stats.n_predictions += predictions.len();
    stats.n_matched += pairs.len();
    stats.n_unmatched_gt += truths.len() - pairs.len();
    stats.n_false_positives += predictions.len() - pairs.len();
    pairs
}

fn summarise(
    args: &Args,
    dataset: &Dataset,
    all_records: &[EvalRecord],
    matching: Option<MatchStats>,
    config: Pose3dConfig,
) -> MetricsFile {
    let end_on = |r: &EvalRecord| r.axis_px.is_some_and(|px| px < args.min_axis_px);
    let records: Vec<EvalRecord> = all_records.iter().filter(|r| !end_on(r)).cloned().collect();
    let records = records.as_slice();
    let by_class = dataset
        .categories()
        .iter()
        .map(|c| {
            let id = c.id as u32;
            (
                c.name.clone(),
                EvalMetrics::of(records, |r| r.category_id == id),
            )
        })
        .collect();
    let by_visibility = VISIBILITY_BINS
        .iter()
        .map(|&(low, high)| {
            (
                format!("{low:.2}-{:.2}", high.min(1.0)),
                EvalMetrics::of(records, |r| {
                    r.visibility.is_some_and(|v| v >= low && v < high)
                }),
            )
        })
        .collect();
    let mut failures = BTreeMap::new();
    for record in records.iter().filter(|r| r.status != PoseStatus::Ok) {
        let name = serde_json::to_value(record.status).expect("status serialises");
        *failures
            .entry(name.as_str().unwrap_or("unknown").to_string())
            .or_insert(0) += 1;
    }
    MetricsFile {
        overall: EvalMetrics::of(records, |_| true),
        inputs: if args.predictions.is_some() {
            "predictions"
        } else {
            "ground_truth"
        },
        data: args.data.display().to_string(),
        predictions: args.predictions.as_ref().map(|p| p.display().to_string()),
        min_visibility: args.min_visibility,
        min_axis_px: args.min_axis_px,
        end_on: EvalMetrics::of(all_records, end_on),
        by_class,
        by_visibility,
        failures,
        matching,
        config,
    }
}

fn summary_cell(summary: Option<detr_pose_pose3d::metrics::Summary>, digits: usize) -> String {
    summary.map_or("-".into(), |s| {
        format!(
            "{:.digits$} / {:.digits$} / {:.digits$}",
            s.median, s.mean, s.p90
        )
    })
}

fn metrics_row(name: &str, m: &EvalMetrics) -> String {
    format!(
        "| {name} | {} | {} | {} | {} | {} | {:.3} |\n",
        m.n,
        m.n_failed,
        summary_cell(m.axis_error_deg, 2),
        summary_cell(m.normal_error_deg, 2),
        summary_cell(m.translation_error_mm, 1),
        m.ms_per_object
    )
}

fn report_markdown(metrics: &MetricsFile) -> String {
    let mut text = String::new();
    let inputs = match metrics.inputs {
        "predictions" => "predicted boxes and directions (the whole chain)",
        _ => "ground-truth boxes and directions (the stage-2 error alone)",
    };
    let _ = writeln!(text, "# Stage 2: 6DoF pose from depth\n");
    let _ = writeln!(text, "Data `{}`, inputs: {inputs}.", metrics.data);
    if let Some(path) = &metrics.predictions {
        let _ = writeln!(text, "Predictions `{path}`.");
    }
    let _ = writeln!(
        text,
        "Objects with true visibility >= {} and a projected axis of at least {} px (shorter: `end on`, the \
         axis points at the camera and the 2-D direction is undefined). Errors are median / mean / p90; axis \
         error folds v ~ -v for flip classes; the normal is compared with the side facing the camera.\n",
        metrics.min_visibility, metrics.min_axis_px
    );
    let header = "| subset | n | failed | axis error deg | normal error deg | translation error mm | ms/object |\n|---|---|---|---|---|---|---|\n";
    text.push_str(header);
    text.push_str(&metrics_row("all", &metrics.overall));
    for (name, m) in &metrics.by_class {
        text.push_str(&metrics_row(name, m));
    }
    for (name, m) in &metrics.by_visibility {
        text.push_str(&metrics_row(&format!("visibility {name}"), m));
    }
    text.push_str(&metrics_row(
        "end on (not in the rows above)",
        &metrics.end_on,
    ));
    if !metrics.failures.is_empty() {
        let _ = writeln!(text, "\nFailures by status:");
        for (status, count) in &metrics.failures {
            let _ = writeln!(text, "- {status}: {count}");
        }
    }
    if let Some(m) = &metrics.matching {
        let _ = writeln!(
            text,
            "\nMatching (IoU >= {}, score >= {}): {} ground truth, {} predictions, {} matched, {} missed, {} false positives.",
            m.iou_threshold,
            m.score_threshold,
            m.n_gt,
            m.n_predictions,
            m.n_matched,
            m.n_unmatched_gt,
            m.n_false_positives
        );
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_of_known_boxes() {
        assert!(
            (iou_xywh(&[0.0, 0.0, 10.0, 10.0], &[5.0, 0.0, 10.0, 10.0]) - 50.0 / 150.0).abs()
                < 1e-12
        );
        assert_eq!(
            iou_xywh(&[0.0, 0.0, 10.0, 10.0], &[20.0, 0.0, 5.0, 5.0]),
            0.0
        );
        assert_eq!(iou_xywh(&[1.0, 2.0, 3.0, 4.0], &[1.0, 2.0, 3.0, 4.0]), 1.0);
    }
}
