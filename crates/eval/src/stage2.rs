//! Stage 2 scored against the generator's ground-truth poses (what `detr-pose pose3d-eval` reports).
//!
//! Without predictions, every annotation with a pose is lifted from its own box and direction (the
//! stage-2 error alone); with predictions, those scoring at least [`Stage2Settings::score_threshold`]
//! are matched greedily, highest score first, to same-class ground truth by box IoU (at least
//! [`Stage2Settings::iou`]; the matching of [`crate::greedy::claim_in_order`]), and each matched pair
//! is lifted from the prediction and scored against its ground truth (the whole chain). Errors are
//! symmetry-aware (`detr_pose_pose3d::metrics`). [`write_stage2_report`] writes `metrics.json` (keys
//! `axis_error_deg`, `normal_error_deg`, `translation_error_mm` {median, mean, p90},
//! `ms_per_object`, `n`, `n_failed`, plus breakdowns) and `report.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use detr_pose_dataset::Detection;
use detr_pose_dataset::coco::{Annotation, Dataset, ImageInfo};
use detr_pose_pose3d::metrics::{EvalMetrics, EvalRecord, Summary, object_errors};
use detr_pose_pose3d::{Camera, DepthImage, Pose3dConfig, PoseStatus, RigidPose, estimate_pose};
use serde::{Deserialize, Serialize};

use crate::error::EvalError;
use crate::greedy::claim_in_order;
use crate::predictions::write_atomic;

/// The `schema` of a stage-2 report's metrics.json.
pub const STAGE2_METRICS_SCHEMA: &str = "detr-pose/pose3d-metrics/v1";

/// What stage 2 is scored on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stage2Settings {
    /// Only objects whose true visibility is at least this, in [0, 1].
    pub min_visibility: f64,
    /// Objects whose true projected axis is shorter than this (pixels) are reported as `end_on`,
    /// outside the headline figures (the axis points at the camera: no 2-D direction).
    pub min_axis_px: f64,
    /// Predictions below this score are ignored, in [0, 1].
    pub score_threshold: f64,
    /// Smallest box IoU for a prediction to match a ground-truth object.
    pub iou: f64,
}

impl Default for Stage2Settings {
    /// Every visibility, end-on under 10 px, predictions from score 0.5, matched at IoU 0.5.
    fn default() -> Self {
        Self {
            min_visibility: 0.0,
            min_axis_px: 10.0,
            score_threshold: 0.5,
            iou: 0.5,
        }
    }
}

impl Stage2Settings {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), EvalError> {
        for (name, value) in [
            ("minimum visibility", self.min_visibility),
            ("score threshold", self.score_threshold),
            ("IoU", self.iou),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(EvalError::Setting(format!(
                    "{name} {value}: must be in [0, 1]"
                )));
            }
        }
        if !(self.min_axis_px.is_finite() && self.min_axis_px >= 0.0) {
            return Err(EvalError::Setting(format!(
                "minimum axis length {} px: must be a non-negative number",
                self.min_axis_px
            )));
        }
        Ok(())
    }
}

/// Matching of predictions to ground truth (with predictions only).
#[derive(Serialize, Deserialize, Debug, Default, Clone, PartialEq)]
pub struct MatchStats {
    /// The IoU a match needs.
    pub iou_threshold: f64,
    /// The score a prediction needs.
    pub score_threshold: f64,
    /// Ground-truth objects considered.
    pub n_gt: usize,
    /// Predictions considered.
    pub n_predictions: usize,
    /// Matched pairs.
    pub n_matched: usize,
    /// Ground truth no prediction matched.
    pub n_unmatched_gt: usize,
    /// Predictions that matched nothing.
    pub n_false_positives: usize,
}

/// Everything metrics.json holds.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Stage2Metrics {
    /// [`STAGE2_METRICS_SCHEMA`] (empty in reports written before the field).
    #[serde(default)]
    pub schema: String,
    /// The headline figures (objects not seen end-on).
    #[serde(flatten)]
    pub overall: EvalMetrics,
    /// `predictions` or `ground_truth`.
    pub inputs: String,
    /// The dataset folder.
    pub data: String,
    /// The prediction file, when predictions were scored.
    pub predictions: Option<String>,
    /// [`Stage2Settings::min_visibility`].
    pub min_visibility: f64,
    /// [`Stage2Settings::min_axis_px`].
    pub min_axis_px: f64,
    /// Objects seen end-on.
    pub end_on: EvalMetrics,
    /// Per class name.
    pub by_class: BTreeMap<String, EvalMetrics>,
    /// Per true-visibility bin.
    pub by_visibility: BTreeMap<String, EvalMetrics>,
    /// Failures by status.
    pub failures: BTreeMap<String, usize>,
    /// The matching, with predictions.
    pub matching: Option<MatchStats>,
    /// The estimator's settings.
    pub config: Pose3dConfig,
}

/// Visibility bins of the breakdown: [low, high).
const VISIBILITY_BINS: [(f64, f64); 4] = [(0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)];

/// Scores stage 2 on every image of `dataset` (`data` names its folder, `predictions_path` the
/// prediction file in the report): from `predictions` when given, else from the ground truth.
/// `progress(done, total)` is called after each image.
pub fn evaluate_stage2(
    dataset: &Dataset,
    data: &Path,
    predictions: Option<(&[Detection], &Path)>,
    settings: &Stage2Settings,
    config: &Pose3dConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Stage2Metrics, EvalError> {
    settings.validate()?;
    if let Some((detections, path)) = predictions {
        // The checks eval makes on the same file (image and category known, numbers in range).
        crate::predictions::validate_against_dataset(path, detections, dataset)?;
    }
    let fallback_camera = dataset.root.join("camera.json");
    let mut records = Vec::new();
    let mut matching = predictions.map(|_| MatchStats {
        iou_threshold: settings.iou,
        score_threshold: settings.score_threshold,
        ..MatchStats::default()
    });
    let total = dataset.images().len();
    for (done, image) in dataset.images().iter().enumerate() {
        let camera = image_camera(image, &fallback_camera)?;
        let depth = image_depth(dataset, image, &camera)?;
        let truths: Vec<&Annotation> = dataset
            .annotations_of(image.id)
            .into_iter()
            .filter(|a| a.pose.is_some() && a.visibility >= settings.min_visibility)
            .collect();
        let pairs: Vec<(Detection, &Annotation)> = match (predictions, &mut matching) {
            (Some((all, _)), Some(stats)) => {
                let mine: Vec<&Detection> = all
                    .iter()
                    .filter(|p| p.image_id == image.id && p.score >= settings.score_threshold)
                    .collect();
                match_predictions(&mine, &truths, settings.iou, stats)
            }
            _ => truths.iter().map(|a| (truth_detection(a), *a)).collect(),
        };
        for (detection, truth) in pairs {
            let Some(pose) = truth.pose else {
                continue;
            };
            let truth_pose = RigidPose {
                rotation_row_major: pose.r,
                translation_m: pose.t,
            };
            let start = Instant::now();
            let estimate = estimate_pose(&detection, &depth, &camera, config);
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
        progress(done + 1, total);
    }
    Ok(summarise(
        settings,
        dataset,
        data,
        predictions.map(|(_, path)| path),
        &records,
        matching,
        config.clone(),
    ))
}

/// Writes `out/metrics.json` and `out/report.md` (creating `out`).
pub fn write_stage2_report(out: &Path, metrics: &Stage2Metrics) -> Result<(), EvalError> {
    std::fs::create_dir_all(out).map_err(|e| EvalError::io(out, e))?;
    let json = serde_json::to_string_pretty(metrics).expect("metrics serialise");
    write_atomic(&out.join("metrics.json"), format!("{json}\n").as_bytes())?;
    write_atomic(&out.join("report.md"), report_markdown(metrics).as_bytes())
}

/// Reads a report folder's `metrics.json` written by [`write_stage2_report`].
pub fn read_stage2_metrics(dir: &Path) -> Result<Stage2Metrics, EvalError> {
    let path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&path).map_err(|e| EvalError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| EvalError::json(&path, &e))
}

/// The image's own camera, else the dataset's camera.json.
fn image_camera(image: &ImageInfo, fallback: &Path) -> Result<Camera, EvalError> {
    let camera = match image.camera {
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
            camera
        }
        None => Camera::load_json(fallback)?,
    };
    Ok(camera)
}

fn image_depth(
    dataset: &Dataset,
    image: &ImageInfo,
    camera: &Camera,
) -> Result<DepthImage, EvalError> {
    let Some(file) = &image.depth_file else {
        return Err(EvalError::NoDepth {
            annotations: dataset.annotations_path(),
            image_id: image.id,
        });
    };
    let path = dataset.root.join(file);
    let depth = DepthImage::load_png(&path, camera.depth_scale)?;
    depth.check_size(camera.width, camera.height, &path)?;
    Ok(depth)
}

/// A perfect stage 1: the annotation's own box and direction.
fn truth_detection(annotation: &Annotation) -> Detection {
    Detection {
        image_id: annotation.image_id,
        category_id: annotation.category_id,
        bbox: annotation.bbox,
        score: 1.0,
        rotation: Some(annotation.rotation),
        visibility: Some(annotation.visibility),
        polarity: None,
        probs: None,
        query: None,
    }
}

/// Greedy matching, highest score first, each ground truth at most once, same class, IoU >= `iou`;
/// the pairs in score order.
fn match_predictions<'a>(
    predictions: &[&Detection],
    truths: &[&'a Annotation],
    iou: f64,
    stats: &mut MatchStats,
) -> Vec<(Detection, &'a Annotation)> {
    let mut order: Vec<usize> = (0..predictions.len()).collect();
    order.sort_by(|&a, &b| predictions[b].score.total_cmp(&predictions[a].score));
    // Claims only compete within a class: match each class's predictions (in score order) on its
    // objects, then list the pairs in the global score order.
    let mut claim_of: Vec<Option<&'a Annotation>> = vec![None; predictions.len()];
    let mut classes: Vec<u64> = predictions.iter().map(|p| p.category_id).collect();
    classes.sort_unstable();
    classes.dedup();
    for class in classes {
        let ranked: Vec<usize> = order
            .iter()
            .copied()
            .filter(|&i| predictions[i].category_id == class)
            .collect();
        let objects: Vec<&'a Annotation> = truths
            .iter()
            .copied()
            .filter(|t| t.category_id == class)
            .collect();
        let dets: Vec<&Detection> = ranked.iter().map(|&i| predictions[i]).collect();
        for (&i, claim) in ranked
            .iter()
            .zip(claim_in_order(&dets, &objects, iou, |_, _| true))
        {
            claim_of[i] = claim.map(|g| objects[g]);
        }
    }
    let pairs: Vec<(Detection, &'a Annotation)> = order
        .iter()
        .filter_map(|&i| claim_of[i].map(|truth| (predictions[i].clone(), truth)))
        .collect();
    stats.n_gt += truths.len();
    stats.n_predictions += predictions.len();
    stats.n_matched += pairs.len();
    stats.n_unmatched_gt += truths.len() - pairs.len();
    stats.n_false_positives += predictions.len() - pairs.len();
    pairs
}

fn summarise(
    settings: &Stage2Settings,
    dataset: &Dataset,
    data: &Path,
    predictions: Option<&Path>,
    all_records: &[EvalRecord],
    matching: Option<MatchStats>,
    config: Pose3dConfig,
) -> Stage2Metrics {
    let end_on = |r: &EvalRecord| r.axis_px.is_some_and(|px| px < settings.min_axis_px);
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
    Stage2Metrics {
        schema: STAGE2_METRICS_SCHEMA.to_string(),
        overall: EvalMetrics::of(records, |_| true),
        inputs: if predictions.is_some() {
            "predictions"
        } else {
            "ground_truth"
        }
        .to_string(),
        data: data.display().to_string(),
        predictions: predictions.map(|p| p.display().to_string()),
        min_visibility: settings.min_visibility,
        min_axis_px: settings.min_axis_px,
        end_on: EvalMetrics::of(all_records, end_on),
        by_class,
        by_visibility,
        failures,
        matching,
        config,
    }
}

fn summary_cell(summary: Option<Summary>, digits: usize) -> String {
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

/// The report.md of [`write_stage2_report`].
pub fn report_markdown(metrics: &Stage2Metrics) -> String {
    let mut text = String::new();
    let inputs = match metrics.inputs.as_str() {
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
    use crate::greedy::iou_xywh;

    #[test]
    fn iou_of_known_boxes() {
        assert!(
            (iou_xywh([0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 10.0, 10.0]) - 50.0 / 150.0).abs() < 1e-6
        );
        assert_eq!(iou_xywh([0.0, 0.0, 10.0, 10.0], [20.0, 0.0, 5.0, 5.0]), 0.0);
        assert_eq!(iou_xywh([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0]), 1.0);
    }
}
