//! `detr-pose eval`: scores a prediction file (`--predictions`) or a checkpoint run over the dataset's
//! images (`--weights`: every query of every image, with its class distribution) against a dataset and
//! writes the report folder (detections.json, metrics.json, report.md, Fig. 5/6 as PNG and SVG);
//! `--compare` draws other reports' curves in the same figures and rows in the same tables.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use detr_pose_app::Weights;
use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::report::DUPLICATE_SCORE_MIN;
use detr_pose_eval::{EvalSettings, MatcherSource, Metrics, evaluate_to_report, read_predictions};
use detr_pose_model::infer::postprocess::widen;
use detr_pose_model::loss::matcher::{MatcherConfig, Preset};

use crate::args::{DeviceArg, TtaArg};
use crate::jobs;

/// Arguments of `detr-pose eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Prediction file: COCO results plus `rotation`, optional `visibility` and `probs` per detection.
    #[arg(long, value_name = "FILE", conflicts_with = "weights")]
    pub predictions: Option<PathBuf>,
    /// Checkpoint to run over the dataset's images instead (any kind `forward` reads); without this
    /// and --predictions, the shipped `lite` model runs.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// Dataset folder (annotations.json, images/).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Report folder to write (created if missing).
    #[arg(long, value_name = "REPORT")]
    pub out: PathBuf,
    /// Hungarian matcher preset of the paper's metrics: s1..s5. Default: with --weights from a
    /// training run, the scenario the run trained with (its config.json), else s5 (the paper's best).
    #[arg(long, value_name = "PRESET")]
    pub matcher: Option<Preset>,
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
    /// The pick list's score threshold the duplicate share and the operating point are taken at.
    /// Default: with --weights (or the shipped model) the model's own (recorded by `detr-pose
    /// calibrate`), else 0.7, `predict`'s default.
    #[arg(long, value_name = "T", value_parser = unit_interval)]
    pub threshold: Option<f32>,
    /// With --weights (or the shipped model): test-time augmentation, none, flip (the image and its
    /// mirror, averaged; 2x the time) or flip4 (also the top-bottom mirror and both; 4-5x).
    #[arg(long, value_enum, default_value_t = TtaArg::None, conflicts_with = "predictions")]
    pub tta: TtaArg,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// The matcher scenario of the training run that wrote `weights`: the preset whose costs equal the
/// `matcher` of the run folder's config.json (`RUN/last.safetensors`, `RUN/best.safetensors` or
/// `RUN/checkpoints/step-N/last.safetensors`); `None` when there is no run folder or its costs are
/// none of the presets. A config.json that exists but cannot be read is an error naming it.
fn run_matcher(weights: &Path) -> anyhow::Result<Option<Preset>> {
    let parent = weights.parent().unwrap_or(Path::new("."));
    let candidates = [parent.join("config.json"), parent.join("../../config.json")];
    let Some(config) = candidates.iter().find(|p| p.is_file()) else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(config).with_context(|| format!("{}", config.display()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}", config.display()))?;
    let Some(matcher) = doc.get("matcher") else {
        return Ok(None);
    };
    let costs: MatcherConfig = serde_json::from_value(matcher.clone())
        .with_context(|| format!("{}: matcher", config.display()))?;
    Ok(Preset::ALL.into_iter().find(|p| p.config() == costs))
}

/// Runs `detr-pose eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let dataset = load_dataset(&args.data)?;
    // Before the (slow) model runs: a run config that cannot be read fails fast.
    let (matcher, matcher_from) = match (args.matcher, &args.weights) {
        (Some(preset), _) => (preset, MatcherSource::Flag),
        (None, Some(weights)) if args.predictions.is_none() => match run_matcher(weights)? {
            Some(preset) => (preset, MatcherSource::Run),
            None => (Preset::S5, MatcherSource::Default),
        },
        _ => (Preset::S5, MatcherSource::Default),
    };
    let (detections, source, model_threshold) = match &args.predictions {
        Some(file) => (read_predictions(file)?, file.clone(), None),
        None => {
            let weights = Weights::or_shipped(args.weights.as_deref());
            let source = weights.path();
            let (detections, threshold) =
                jobs::every_query("eval", &dataset, weights, args.tta, &args.device)?;
            (detections, source, Some(threshold))
        }
    };
    let label = args.label.clone().unwrap_or_else(|| {
        source
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "predictions".into())
    });
    let settings = EvalSettings {
        matcher,
        matcher_from,
        axis_px_min: args.axis_px_min,
        pick_score_min: args.pick_score_min,
        score_threshold: args
            .threshold
            .map(widen)
            .or(model_threshold)
            .unwrap_or(DUPLICATE_SCORE_MIN),
    };
    let metrics = evaluate_to_report(
        &dataset,
        &detections,
        &settings,
        &label,
        &source,
        &args.out,
        &args.compare,
    )?;
    print_summary(&metrics, &args.out);
    Ok(())
}

/// A `--threshold` value: a number in [0, 1].
fn unit_interval(text: &str) -> Result<f32, String> {
    let value: f32 = text.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&value) {
        Ok(value)
    } else {
        Err(format!("{value} must be in [0, 1]"))
    }
}

/// The headline numbers on stdout.
fn print_summary(m: &Metrics, out: &Path) {
    let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    let by_class = |angles: &BTreeMap<String, Option<f64>>| -> String {
        let shown: Vec<String> = angles
            .iter()
            .map(|(class, v)| format!("{class} {}", show(*v)))
            .collect();
        shown.join(", ")
    };
    println!(
        "{}: {} matched ({} without angle); angle error deg: {}",
        m.label,
        m.pairs.n_matched,
        m.pairs.n_angle_excluded,
        by_class(&m.pairs.angle_error_deg)
    );
    let paper = &m.pairs.paper_units;
    println!(
        "in the paper's units: centre {} (normalised), class top-1 {} %, visibility signed {}, angle mean of classes {} deg; end-on objects included: {}",
        paper
            .center_error_normalised
            .map_or("-".to_string(), |v| format!("{v:.4}")),
        show(paper.class_error_top1_pct),
        paper
            .visibility_error_signed
            .map_or("-".to_string(), |v| format!("{v:+.3}")),
        show(paper.angle_error_deg_mean_of_classes),
        by_class(&paper.angle_error_deg_every_axis)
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
    println!(
        "found at IoU 0.5: {} objects (recall {}); their angle error deg: {}",
        m.localised.n_matched,
        m.localised
            .recall
            .map_or("-".to_string(), |r| format!("{r:.3}")),
        by_class(&m.localised.angle_error_deg)
    );
    for (class, share) in &m.localised.reversed {
        let axis = m.localised.axis_error_deg.get(class).copied().flatten();
        let median = m
            .localised
            .median_angle_error_deg
            .get(class)
            .copied()
            .flatten();
        println!(
            "  found {class}s: median {} deg, reversed {} %, axis alone {} deg",
            show(median),
            show(share.map(|r| 100.0 * r)),
            show(axis)
        );
    }
    let b = &m.breakdown;
    let pct = |v: Option<f64>| show(v.map(|r| 100.0 * r));
    println!(
        "recall at visibility >= 0.5: {} %; duplicates {} % of {} confident detections; pick lists \
         spoiled by a ghost or duplicate: top-1 {} %, top-3 {} %",
        pct(b.recall_visible_half),
        pct(b.duplicates.share),
        b.duplicates.detections,
        pct(b.pick_lists.top1),
        pct(b.pick_lists.top3)
    );
    let o = &m.operating_points;
    let point = |p: &detr_pose_eval::OperatingPoint| {
        format!(
            "above {:.3}: {} kept, {} found, precision {}, recall {}, F1 {}",
            p.threshold,
            p.detections,
            p.found,
            show(p.precision),
            show(p.recall),
            show(p.f1)
        )
    };
    println!(
        "pick list {}; best F1 {}",
        point(&o.at_threshold),
        point(&o.best_f1)
    );
    println!("report: {}", out.join("report.md").display());
}
