//! From detections and a dataset to a report: [`evaluate`] computes every metric ([`Metrics`], the
//! content of metrics.json) and [`write_report`] writes the report folder: detections.json,
//! metrics.json, report.md and Fig. 5/6 (PNG and SVG), with other reports' curves drawn beside this one.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use detr_pose_dataset::coco::Dataset;
use detr_pose_model::loss::matcher::Preset;
use serde::{Deserialize, Serialize};

use crate::breakdown::{Breakdown, BreakdownSettings, Bucket, breakdown};
use crate::coco_ap::{CocoMetrics, coco_ap};
use crate::error::EvalError;
use crate::greedy::{
    Localised, Pick, PickSettings, SURE_HEADING, greedy_match, localised, orientation_ap, pick,
};
use crate::paper::{
    PairMetrics, PairSettings, RankBy, RankPoint, match_pairs, pair_metrics, rank_curve,
};
use crate::plot::{Curve, Figure, write_figure};
use crate::predictions::{Detection, validate_against_dataset, write_atomic, write_predictions};
use crate::threshold::{OperatingPoints, operating_points};

/// The angle thresholds of orientation AP, degrees.
pub const ORIENTATION_THRESHOLDS_DEG: [u32; 3] = [5, 10, 20];

/// Where the matcher of Table 1's pairs came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatcherSource {
    /// The default, s5 (the paper's best): no flag, and no training run (or its costs are none of
    /// the presets).
    #[default]
    Default,
    /// `--matcher`.
    Flag,
    /// The training run's own scenario, from the run folder's config.json: each scenario scored
    /// with the matcher it trained with, as the paper's Table 1.
    Run,
}

impl std::fmt::Display for MatcherSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            MatcherSource::Default => "the default, the paper's best",
            MatcherSource::Flag => "given by --matcher",
            MatcherSource::Run => "the one the run trained with (its config.json)",
        })
    }
}

/// Evaluation settings (the cli's flags).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalSettings {
    /// Matcher preset of the Hungarian pairs (default s5, the paper's best).
    pub matcher: Preset,
    /// Why this matcher (absent in reports written before it).
    #[serde(default)]
    pub matcher_from: MatcherSource,
    /// Objects with a shorter projected axis (pixels) have no defined angle (default 10).
    pub axis_px_min: f64,
    /// Detections under this score are not candidates for `pick` (default 0.5).
    pub pick_score_min: f64,
    /// The pick list's score threshold: the model's own (its checkpoint's `score_threshold`, from
    /// `detr-pose calibrate`) or `predict`'s default 0.7. The duplicate share counts the
    /// detections at least this score, and the operating point is taken here (reports written
    /// before the field read 0.7).
    #[serde(default = "default_score_threshold")]
    pub score_threshold: f64,
}

fn default_score_threshold() -> f64 {
    DUPLICATE_SCORE_MIN
}

impl Default for EvalSettings {
    fn default() -> Self {
        Self {
            matcher: Preset::S5,
            matcher_from: MatcherSource::Default,
            axis_px_min: 10.0,
            pick_score_min: 0.5,
            score_threshold: DUPLICATE_SCORE_MIN,
        }
    }
}

/// The `schema` of an eval report's metrics.json.
pub const METRICS_SCHEMA: &str = "detr-pose/eval-metrics/v1";

/// Everything metrics.json holds; the paper's keys (`angle_error_deg`, `center_error_px`,
/// `class_error_pct`, `visibility_error`, `n_matched`, `n_angle_excluded`) sit at the top level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// [`METRICS_SCHEMA`] (empty in reports written before the field).
    #[serde(default)]
    pub schema: String,
    /// Name of the evaluated model or method (legend text in compared figures).
    pub label: String,
    /// Table 1 over Hungarian-matched pairs.
    #[serde(flatten)]
    pub pairs: PairMetrics,
    /// Fig. 5: `[rank by true visibility, mean angle error deg, count]`.
    pub fig5: Vec<RankPoint>,
    /// Fig. 6: `[rank by predicted visibility, mean angle error deg, count]`; empty without visibility.
    pub fig6: Vec<RankPoint>,
    /// COCO bbox AP/AR.
    pub coco: CocoMetrics,
    /// Orientation-aware AP50 at 5, 10 and 20 degrees, keys `"5"`, `"10"`, `"20"`.
    pub orientation_ap: BTreeMap<String, Option<f64>>,
    /// The most visible 1 and 3 predictions per image.
    pub pick: Pick,
    /// Angle error of the objects found at IoU 0.5 (absent from reports written before it).
    #[serde(default)]
    pub localised: Localised,
    /// Recall and angle by visibility and object count, duplicates, spoiled pick lists (absent
    /// from reports written before it).
    #[serde(default)]
    pub breakdown: Breakdown,
    /// Precision, recall and F1 of the pick list at the score threshold in force, at the
    /// F1-maximising one and on a grid (absent from reports written before it).
    #[serde(default)]
    pub operating_points: OperatingPoints,
    /// Table 1's angle means again with every predicted vector scaled to unit length before matching;
    /// present only when the matcher has a rotation cost (s2-s5) and some vector's length is not 1 (a
    /// model's raw rotation output). The angles themselves do not depend on the length, but the
    /// matcher's rotation cost does, so the pairs do.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_error_deg_unit_vectors: Option<BTreeMap<String, Option<f64>>>,
    /// The settings used.
    pub settings: EvalSettings,
    /// Images in the dataset.
    pub n_images: usize,
    /// Ground-truth objects in the dataset.
    pub n_objects: usize,
    /// Detections scored.
    pub n_detections: usize,
}

/// `predict`'s default score threshold, where a model records none of its own: the duplicate
/// share counts detections with at least this score.
pub const DUPLICATE_SCORE_MIN: f64 = 0.7;
/// Boxes overlapping more than this are duplicates: `predict`'s default `--duplicate-iou`.
pub const DUPLICATE_IOU: f64 = 0.7;

/// How far from 1 a predicted vector's length may be and still count as a unit vector.
const UNIT_TOLERANCE: f64 = 1e-3;

/// The detection with its vector scaled to unit length (a zero vector stays zero).
fn with_unit_rotation(detection: &Detection) -> Detection {
    let [dx, dy] = detection.direction();
    let length = dx.hypot(dy);
    let mut unit = detection.clone();
    if length > 0.0 {
        unit.rotation = Some([dx / length, dy / length]);
    }
    unit
}

/// Computes every metric of the detections against the dataset. `source` names the detections in errors
/// (the prediction file, or the checkpoint).
///
/// # Errors
/// [`EvalError::Detection`] for an invalid detection, [`EvalError::Match`] when the matcher refuses an
/// image, [`EvalError::Coco`] when hotcoco fails, [`EvalError::Setting`] for an out-of-range setting.
pub fn evaluate(
    dataset: &Dataset,
    detections: &[Detection],
    settings: &EvalSettings,
    label: &str,
    source: &Path,
) -> Result<Metrics, EvalError> {
    if !(settings.axis_px_min.is_finite() && settings.axis_px_min >= 0.0) {
        return Err(EvalError::Setting(format!(
            "axis_px_min {} must be >= 0",
            settings.axis_px_min
        )));
    }
    let num_classes = validate_against_dataset(source, detections, dataset)?;
    let pair_settings = PairSettings {
        matcher: settings.matcher.config(),
        axis_px_min: settings.axis_px_min,
        num_classes,
    };
    let pairs = match_pairs(dataset, detections, &pair_settings)?;
    let angle_error_deg_unit_vectors = if pair_settings.matcher.uses_rotation()
        && detections.iter().any(|d| {
            let [dx, dy] = d.direction();
            (dx.hypot(dy) - 1.0).abs() > UNIT_TOLERANCE
        }) {
        let unit: Vec<Detection> = detections.iter().map(with_unit_rotation).collect();
        Some(pair_metrics(dataset, &match_pairs(dataset, &unit, &pair_settings)?).angle_error_deg)
    } else {
        None
    };
    let orientation = ORIENTATION_THRESHOLDS_DEG
        .iter()
        .map(|&t| {
            (
                t.to_string(),
                orientation_ap(dataset, detections, f64::from(t), settings.axis_px_min),
            )
        })
        .collect();
    // Pick and the localised angles read the same greedy matching at IoU 0.5 (no angle condition).
    let claims = greedy_match(dataset, detections, None, settings.axis_px_min);
    let pick_settings = PickSettings {
        score_min: settings.pick_score_min,
        axis_px_min: settings.axis_px_min,
    };
    Ok(Metrics {
        schema: METRICS_SCHEMA.to_string(),
        label: label.to_string(),
        pairs: pair_metrics(dataset, &pairs),
        fig5: rank_curve(&pairs, RankBy::TrueVisibility),
        fig6: rank_curve(&pairs, RankBy::PredictedVisibility),
        coco: coco_ap(dataset, detections)?,
        orientation_ap: orientation,
        pick: pick(dataset, detections, &claims, &pick_settings),
        localised: localised(dataset, detections, &claims, settings.axis_px_min),
        breakdown: breakdown(
            dataset,
            detections,
            &claims,
            &BreakdownSettings {
                score_min: settings.score_threshold,
                pick_score_min: settings.pick_score_min,
                duplicate_iou: DUPLICATE_IOU,
                axis_px_min: settings.axis_px_min,
            },
        ),
        operating_points: operating_points(
            dataset,
            detections,
            settings.score_threshold,
            DUPLICATE_IOU,
        ),
        angle_error_deg_unit_vectors,
        settings: *settings,
        n_images: dataset.images().len(),
        n_objects: dataset.file.annotations.len(),
        n_detections: detections.len(),
    })
}

/// Reads a report's metrics.json (`path` is the report folder or the file itself).
///
/// # Errors
/// [`EvalError::Io`] / [`EvalError::Json`] naming the file.
pub fn read_metrics(path: &Path) -> Result<Metrics, EvalError> {
    let file = if path.is_dir() {
        path.join("metrics.json")
    } else {
        path.to_path_buf()
    };
    let text = std::fs::read_to_string(&file).map_err(|e| EvalError::io(&file, e))?;
    serde_json::from_str(&text).map_err(|e| EvalError::json(&file, &e))
}

/// [`evaluate`] then [`write_report`] into `out`, with the reports in `compare` (folders or
/// metrics.json files) drawn beside it: the step `eval --predictions` and `eval --weights` share.
/// Every input is read before anything is written, so bad input leaves no partial report.
pub fn evaluate_to_report(
    dataset: &Dataset,
    detections: &[Detection],
    settings: &EvalSettings,
    label: &str,
    source: &Path,
    out: &Path,
    compare: &[std::path::PathBuf],
) -> Result<Metrics, EvalError> {
    let others = compare
        .iter()
        .map(|dir| read_metrics(dir))
        .collect::<Result<Vec<_>, _>>()?;
    let metrics = evaluate(dataset, detections, settings, label, source)?;
    write_report(out, &metrics, detections, &others)?;
    Ok(metrics)
}

/// The files a report folder holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportFiles {
    /// detections.json.
    pub detections: PathBuf,
    /// metrics.json.
    pub metrics: PathBuf,
    /// report.md.
    pub markdown: PathBuf,
    /// fig5.png, fig5.svg, fig6.png, fig6.svg.
    pub figures: Vec<PathBuf>,
}

/// Writes the report folder `dir` (created if missing): detections.json, metrics.json, report.md and
/// Fig. 5/6, whose curves are `metrics` first, then each of `compare` (other reports' metrics).
///
/// # Errors
/// [`EvalError::Io`] when a file cannot be written, [`EvalError::Plot`] when a figure fails.
pub fn write_report(
    dir: &Path,
    metrics: &Metrics,
    detections: &[Detection],
    compare: &[Metrics],
) -> Result<ReportFiles, EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let files = ReportFiles {
        detections: dir.join("detections.json"),
        metrics: dir.join("metrics.json"),
        markdown: dir.join("report.md"),
        figures: ["fig5.png", "fig5.svg", "fig6.png", "fig6.svg"]
            .iter()
            .map(|f| dir.join(f))
            .collect(),
    };
    write_predictions(&files.detections, detections)?;
    let json = serde_json::to_string_pretty(metrics).expect("metrics always serialise");
    write_atomic(&files.metrics, json.as_bytes())?;
    let all: Vec<&Metrics> = std::iter::once(metrics).chain(compare).collect();
    let curves = |select: fn(&Metrics) -> &Vec<RankPoint>| {
        all.iter()
            .map(|m| Curve {
                // A report without the data (Fig. 6 of a method without visibility) stays in the legend.
                label: if select(m).is_empty() {
                    format!("{} (no data)", m.label)
                } else {
                    m.label.clone()
                },
                points: select(m).clone(),
            })
            .collect::<Vec<_>>()
    };
    let fig5 = Figure {
        title: "Fig. 5: angle error by rank of true visibility".into(),
        x_label: "object rank in its image by true visibility (1 = most visible)".into(),
        curves: curves(|m| &m.fig5),
    };
    let fig6 = Figure {
        title: "Fig. 6: angle error by rank of predicted visibility".into(),
        x_label: "object rank in its image by predicted visibility (1 = most visible)".into(),
        curves: curves(|m| &m.fig6),
    };
    write_figure(dir, "fig5", &fig5)?;
    write_figure(dir, "fig6", &fig6)?;
    write_atomic(&files.markdown, markdown(&all).as_bytes())?;
    Ok(files)
}

/// A number with `digits` decimals, or `-` when absent (or COCO's -1 "nothing to average").
fn cell(value: Option<f64>, digits: usize) -> String {
    match value {
        Some(v) if v >= 0.0 => format!("{v:.digits$}"),
        _ => "-".to_string(),
    }
}

/// report.md: one row per report in each table (the first is this report), then the figures.
fn markdown(all: &[&Metrics]) -> String {
    let first = all[0];
    let classes: Vec<&String> = first
        .pairs
        .angle_error_deg
        .keys()
        .filter(|k| *k != "all")
        .collect();
    let mut md = String::new();
    let _ = writeln!(md, "# Evaluation: {}\n", first.label);
    let _ = writeln!(
        md,
        "{} images, {} objects, {} detections; Hungarian matcher {} ({}); angles undefined below axis {} px.\n",
        first.n_images,
        first.n_objects,
        first.n_detections,
        first.settings.matcher,
        first.settings.matcher_from,
        first.settings.axis_px_min
    );
    let _ = writeln!(md, "## Table 1: errors over matched pairs\n");
    let mut header = String::from("| model |");
    for class in &classes {
        let _ = write!(header, " angle {class} (deg) |");
    }
    header.push_str(
        " angle all (deg) | centre (px) | class (%) | visibility | matched | angle excluded |",
    );
    let _ = writeln!(md, "{header}");
    let _ = writeln!(md, "|{}", "---|".repeat(classes.len() + 7));
    for m in all {
        let mut row = format!("| {} |", m.label);
        for class in &classes {
            let _ = write!(
                row,
                " {} |",
                cell(m.pairs.angle_error_deg.get(*class).copied().flatten(), 2)
            );
        }
        let _ = writeln!(
            md,
            "{row} {} | {} | {} | {} | {} | {} |",
            cell(m.pairs.angle_error_deg.get("all").copied().flatten(), 2),
            cell(m.pairs.center_error_px, 2),
            cell(m.pairs.class_error_pct, 2),
            cell(m.pairs.visibility_error, 3),
            m.pairs.n_matched,
            m.pairs.n_angle_excluded
        );
    }
    let _ = writeln!(
        md,
        "\nThe same pairs in the paper's units (its centre error is in normalised box coordinates, its \
         overall angle the mean of the class means, its visibility error signed; the soft class error \
         above is its Eq. 13, the top-1 error DETR's `class_error`; the paper has no rule for objects \
         seen end-on):\n"
    );
    let mut header = String::from(
        "| model | centre (normalised) | class top-1 (%) | visibility, signed | angle, mean of class means (deg) |",
    );
    for class in classes.iter().map(|c| c.as_str()).chain(["all"]) {
        let _ = write!(header, " angle {class}, end-on included (deg) |");
    }
    let _ = writeln!(md, "{header}");
    let _ = writeln!(md, "|{}", "---|".repeat(classes.len() + 6));
    for m in all {
        let p = &m.pairs.paper_units;
        let mut row = format!(
            "| {} | {} | {} | {} | {} |",
            m.label,
            cell(p.center_error_normalised, 4),
            cell(p.class_error_top1_pct, 2),
            p.visibility_error_signed
                .map_or("-".to_string(), |v| format!("{v:+.3}")),
            cell(p.angle_error_deg_mean_of_classes, 2)
        );
        for class in classes.iter().map(|c| c.as_str()).chain(["all"]) {
            let _ = write!(
                row,
                " {} |",
                cell(
                    p.angle_error_deg_every_axis.get(class).copied().flatten(),
                    2
                )
            );
        }
        let _ = writeln!(md, "{row}");
    }
    for m in all {
        if let Some(unit) = &m.angle_error_deg_unit_vectors {
            let means: Vec<String> = classes
                .iter()
                .map(|class| class.as_str())
                .chain(["all"])
                .map(|class| format!("{class} {}", cell(unit.get(class).copied().flatten(), 2)))
                .collect();
            let _ = writeln!(
                md,
                "\n{}: the predicted vectors are not unit length, and the matcher's rotation cost depends on \
                 the length (the angles do not). Scaled to unit length before matching, the angle means \
                 become: {} deg.",
                m.label,
                means.join(", ")
            );
        }
    }
    let _ = writeln!(md, "\n## COCO bbox AP (hotcoco)\n");
    let _ = writeln!(
        md,
        "| model | AP | AP50 | AP75 | APs | APm | APl | AR1 | AR10 | AR100 | ARs | ARm | ARl |"
    );
    let _ = writeln!(md, "|{}", "---|".repeat(13));
    for m in all {
        let values: Vec<String> = m
            .coco
            .to_array()
            .iter()
            .map(|&v| cell(Some(v), 3))
            .collect();
        let _ = writeln!(md, "| {} | {} |", m.label, values.join(" | "));
    }
    let _ = writeln!(md, "\n## Orientation-aware AP at IoU 0.5\n");
    let _ = writeln!(
        md,
        "A detection is a true positive when it claims an object of its class at IoU >= 0.5 (greedy by score, \
         as COCO) and its angle error is under the threshold; objects with an undefined angle count on the \
         box alone. 101-point AP, mean over classes.\n"
    );
    let _ = writeln!(md, "| model | 5 deg | 10 deg | 20 deg |");
    let _ = writeln!(md, "|---|---|---|---|");
    for m in all {
        let at = |t: &str| cell(m.orientation_ap.get(t).copied().flatten(), 3);
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            m.label,
            at("5"),
            at("10"),
            at("20")
        );
    }
    let _ = writeln!(md, "\n## Angle error of the objects found at IoU 0.5\n");
    let _ = writeln!(
        md,
        "Each object is judged by the detection that claims it (greedy by score at IoU >= 0.5, as COCO, \
         every detection a candidate), not by its Hungarian pair, which with a rotation cost in the matcher \
         can be any query that points its way.\n"
    );
    let mut header = String::from("| model | found (recall) |");
    for class in &classes {
        let _ = write!(header, " angle {class} (deg) |");
    }
    header.push_str(" angle all (deg) |");
    let _ = writeln!(md, "{header}");
    let _ = writeln!(md, "|{}", "---|".repeat(classes.len() + 3));
    for m in all {
        let l = &m.localised;
        let mut row = format!("| {} | {} ({}) |", m.label, l.n_matched, cell(l.recall, 3));
        for class in &classes {
            let _ = write!(
                row,
                " {} |",
                cell(l.angle_error_deg.get(*class).copied().flatten(), 2)
            );
        }
        let _ = writeln!(
            md,
            "{row} {} |",
            cell(l.angle_error_deg.get("all").copied().flatten(), 2)
        );
    }
    let directed: Vec<&String> = all
        .iter()
        .flat_map(|m| m.localised.reversed.keys())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    if !directed.is_empty() {
        let _ = writeln!(
            md,
            "\nThe same objects, classes with a sign (a bottle's base -> neck): the median error, the share \
             reversed (over 90 deg off) and the error of the axis alone, the sign ignored.\n"
        );
        let _ = writeln!(
            md,
            "| model | class | median angle (deg) | reversed (%) | axis error (deg) |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|");
        for m in all {
            let l = &m.localised;
            for class in &directed {
                let get = |map: &BTreeMap<String, Option<f64>>| map.get(*class).copied().flatten();
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} |",
                    m.label,
                    class,
                    cell(get(&l.median_angle_error_deg), 2),
                    cell(get(&l.reversed).map(|r| 100.0 * r), 1),
                    cell(get(&l.axis_error_deg), 2)
                );
            }
        }
        heading_markdown(&mut md, all, &directed);
    }
    let _ = writeln!(md, "\n## Pick: the first predictions of each pick list\n");
    let _ = writeln!(
        md,
        "| model | ranked by | top-1 true visibility | top-1 angle (deg) | top-3 true visibility | top-3 angle (deg) | top-3 matched / picked |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    for m in all {
        let p = &m.pick;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} / {} |",
            m.label,
            p.ranked_by,
            cell(p.top1.true_visibility, 3),
            cell(p.top1.angle_error_deg, 2),
            cell(p.top3.true_visibility, 3),
            cell(p.top3.angle_error_deg, 2),
            p.top3.n_matched,
            p.top3.n_picked
        );
    }
    breakdown_markdown(&mut md, all);
    operating_points_markdown(&mut md, all);
    let _ = writeln!(md, "\n## Figures\n");
    let _ = writeln!(md, "![Fig. 5](fig5.png)\n\n![Fig. 6](fig6.png)");
    md
}

/// report.md's table of how sure the heading is ([`Localised::heading_reliability`]) for the
/// `directed` classes.
fn heading_markdown(md: &mut String, all: &[&Metrics], directed: &[&String]) {
    let _ = writeln!(
        md,
        "\nHow sure the heading is: the same objects binned by the heading confidence of the detection \
         that found them (the polarity head's, or a single-vector head's (1 + min(|v|, 1)) / 2 of its raw \
         vector), with the share of each bin pointing the right way (a calibrated confidence matches it), \
         and the share whose heading is sure (confidence >= {SURE_HEADING}) with how many of those are reversed.\n"
    );
    let _ = writeln!(
        md,
        "| model | class | confidence | objects | mean confidence | right (%) |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for m in all {
        for class in directed {
            let Some(bins) = m.localised.heading_reliability.get(*class) else {
                continue;
            };
            for b in bins {
                let _ = writeln!(
                    md,
                    "| {} | {} | {:.2}-{:.2} | {} | {:.3} | {:.1} |",
                    m.label,
                    class,
                    b.from,
                    b.to,
                    b.objects,
                    b.mean_confidence,
                    100.0 * b.right
                );
            }
        }
    }
    let _ = writeln!(
        md,
        "\n| model | class | sure headings (%) | reversed among them (%) |"
    );
    let _ = writeln!(md, "|---|---|---|---|");
    for m in all {
        for class in directed {
            let get = |map: &BTreeMap<String, Option<f64>>| map.get(*class).copied().flatten();
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} |",
                m.label,
                class,
                cell(get(&m.localised.sure_share).map(|r| 100.0 * r), 1),
                cell(get(&m.localised.reversed_when_sure).map(|r| 100.0 * r), 1)
            );
        }
    }
}

/// report.md's sections on [`Breakdown`]: recall and angle by visibility and by object count,
/// duplicates and spoiled pick lists.
fn breakdown_markdown(md: &mut String, all: &[&Metrics]) {
    let pct = |v: Option<f64>| cell(v.map(|r| 100.0 * r), 1);
    let table = |md: &mut String,
                 title: &str,
                 what: &str,
                 rows: &dyn Fn(&Metrics) -> Vec<Bucket>| {
        let _ = writeln!(md, "\n## {title}\n");
        let _ = writeln!(
            md,
            "| model | {what} | objects | found (%) | their angle (deg) | directed reversed (%) |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for m in all {
            for b in rows(m) {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} |",
                    m.label,
                    b.label,
                    b.objects,
                    pct(b.recall),
                    cell(b.angle_error_deg, 2),
                    pct(b.reversed)
                );
            }
        }
    };
    table(md, "Found objects by true visibility", "visibility", &|m| {
        m.breakdown.by_visibility.clone()
    });
    table(
        md,
        "Found objects by objects in the image",
        "objects in image",
        &|m| m.breakdown.by_object_count.clone(),
    );
    if all.iter().any(|m| !m.breakdown.by_visible_ends.is_empty()) {
        table(
            md,
            "Directed objects by their visible ends",
            "ends visible",
            &|m| m.breakdown.by_visible_ends.clone(),
        );
        let _ = writeln!(
            md,
            "\nAn end (a bottle's neck, its base) is visible when at least {share} of the {points} \
             points on the outer part of its half of the projected axis fall in the object's \
             visible mask. With \
             neither end visible a heading's sign is a guess: that group's share of the found \
             objects, halved, is a floor under any model's reversed share.",
            share = crate::visible_ends::VISIBLE_SHARE,
            points = crate::visible_ends::ALONG.len() * crate::visible_ends::ACROSS.len(),
        );
    }
    let _ = writeln!(md, "\n## Duplicates and pick lists\n");
    let _ = writeln!(
        md,
        "Duplicates: detections scored at least the model's threshold (its own, else `predict`'s \
         {DUPLICATE_SCORE_MIN}) whose box overlaps a higher-scored one's above IoU {DUPLICATE_IOU}, \
         before any suppression. A pick list is spoiled when its first 1 (or 3) entries by predicted \
         visibility hold a ghost (claims no object at IoU 0.5) or a duplicate.\n"
    );
    let _ = writeln!(
        md,
        "| model | threshold | recall, visibility >= 0.5 (%) | duplicates (%) | spoiled top-1 (%) | spoiled top-3 (%) |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for m in all {
        let b = &m.breakdown;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} ({} of {}) | {} | {} |",
            m.label,
            m.settings.score_threshold,
            pct(b.recall_visible_half),
            pct(b.duplicates.share),
            b.duplicates.duplicates,
            b.duplicates.detections,
            pct(b.pick_lists.top1),
            pct(b.pick_lists.top3)
        );
    }
}

/// report.md's section on [`OperatingPoints`]: the pick list at the threshold in force and at the
/// best F1 (`calibrate`'s choice).
fn operating_points_markdown(md: &mut String, all: &[&Metrics]) {
    let _ = writeln!(md, "\n## The pick list's score threshold\n");
    let _ = writeln!(
        md,
        "Detections scored above the threshold, duplicates above IoU {DUPLICATE_IOU} dropped as \
         `predict` drops them; found = claims an object at IoU 0.5. The best F1's threshold is what \
         `detr-pose calibrate` writes into a checkpoint (choose it on a validation split).\n"
    );
    let _ = writeln!(
        md,
        "| model | at | threshold | kept | found | precision | recall | F1 |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for m in all {
        let o = &m.operating_points;
        for (at, p) in [("in force", &o.at_threshold), ("best F1", &o.best_f1)] {
            let _ = writeln!(
                md,
                "| {} | {at} | {:.3} | {} | {} | {} | {} | {} |",
                m.label,
                p.threshold,
                p.detections,
                p.found,
                cell(p.precision, 3),
                cell(p.recall, 3),
                cell(p.f1, 3)
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::tests::{ann, dataset_with, perfect};
    use serde_json::json;

    #[test]
    fn perfect_report_has_the_issue_keys_and_round_trips() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
            ann(3, 3, [10.0, 60.0, 30.0, 20.0], [1.0, 0.0], 5.0, 0.7),
        ]));
        let dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        let metrics = evaluate(
            &data,
            &dets,
            &EvalSettings::default(),
            "perfect",
            Path::new("<memory>"),
        )
        .expect("evaluate");
        for (key, value) in &metrics.orientation_ap {
            assert!((value.expect("objects") - 1.0).abs() < 1e-12, "{key}");
        }
        assert!((metrics.coco.AP - 1.0).abs() < 1e-9);
        let out = tempfile::tempdir().expect("temporary folder");
        let mut other = metrics.clone();
        other.label = "other".into();
        let files = write_report(out.path(), &metrics, &dets, &[other]).expect("report");
        let value: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&files.metrics).expect("read"))
                .expect("json");
        for key in [
            "angle_error_deg",
            "center_error_px",
            "class_error_pct",
            "visibility_error",
            "n_matched",
            "n_angle_excluded",
            "fig5",
            "fig6",
            "coco",
            "orientation_ap",
            "pick",
        ] {
            assert!(value.get(key).is_some(), "metrics.json lacks {key}");
        }
        assert_eq!(value["angle_error_deg"]["all"], json!(0.0));
        assert_eq!(value["fig5"][0][0], json!(1));
        assert_eq!(read_metrics(out.path()).expect("read back"), metrics);
        let md = std::fs::read_to_string(&files.markdown).expect("report.md");
        assert!(md.contains("| perfect | 0.00 | - | 0.00 |"), "{md}");
        assert!(md.contains("| other |"));
        // Only the bottle has a sign: one row per report, none reversed, the axis exact.
        assert!(
            md.contains("| perfect | bottle | 0.00 | 0.0 | 0.00 |"),
            "{md}"
        );
        assert!(!md.contains("| perfect | can |"), "{md}");
        // A metrics.json written before the direction fields still reads.
        let mut old = value.clone();
        for key in ["median_angle_error_deg", "reversed", "axis_error_deg"] {
            old["localised"]
                .as_object_mut()
                .expect("localised")
                .remove(key);
        }
        let old: Metrics = serde_json::from_value(old).expect("older metrics.json");
        assert!(old.localised.reversed.is_empty());
        for figure in &files.figures {
            assert!(figure.is_file(), "{}", figure.display());
        }
    }

    #[test]
    fn bad_detection_names_its_source() {
        let (_dir, data) = dataset_with(json!([ann(
            1,
            1,
            [10.0, 10.0, 20.0, 40.0],
            [0.0, 1.0],
            35.0,
            0.9
        )]));
        let mut det = perfect(&data.file.annotations[0]);
        det.image_id = 77;
        let err = evaluate(
            &data,
            &[det],
            &EvalSettings::default(),
            "x",
            Path::new("preds.json"),
        )
        .expect_err("unknown image");
        assert_eq!(
            err.to_string(),
            "preds.json: detection 0: image_id 77 is not in the dataset"
        );
    }
}
