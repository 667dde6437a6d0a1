//! `detr-pose demo`: every stage on a few generated images, with no other step.
//!
//! 1. generates four bin images from a fixed seed (10, 20, 30 and 50 objects) and draws a contact sheet
//!    with their annotations (visible masks tinted, amodal boxes, rotation arrows, class and visibility);
//! 2. runs the model (the shipped `lite` one, or `--weights`): Fig.-7 overlays and pick lists sorted
//!    by score times predicted visibility times heading confidence (`predict`), and its Table 1
//!    metrics, Fig. 5/6, COCO AP and orientation AP (`eval`);
//! 3. runs the classical PCA baseline and scores it the same way (the reference a model must beat);
//! 4. recovers the 6DoF pose of every object from depth (`pose3d-eval` with ground-truth boxes and
//!    directions, and with the model's or the baseline's);
//! 5. prints a summary table and where every file is.

use std::path::{Path, PathBuf};

use anyhow::Context;
use detr_pose_app::files::write_pick_list;
use detr_pose_app::{Detection, Predictor, PredictorConfig, Weights};
use detr_pose_dataset::coco::{Dataset, load_dataset};
use detr_pose_dataset::image::load_rgb;
use detr_pose_eval::baseline::{PcaSettings, pca_baseline};
use detr_pose_eval::stage2::{Stage2Metrics, Stage2Settings, evaluate_stage2, write_stage2_report};
use detr_pose_eval::{EvalSettings, Metrics, evaluate_to_report, write_predictions};
use detr_pose_pose3d::Pose3dConfig;
use detr_pose_synth::coco::CocoDataset;
use detr_pose_synth::generate::GenerateConfig;
use detr_pose_synth::sample::SceneConfig;

use crate::args::{TtaArg, announced};
use crate::commands::sheet::{annotated_image, contact_sheet};
use crate::jobs::generate_with_progress;

/// Flags of `detr-pose demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder.
    #[arg(long, default_value = "detr-pose-demo")]
    pub out: PathBuf,
    /// A checkpoint to run on the demo images (any kind `predict` takes); default: the shipped `lite`
    /// model.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// Test-time augmentation of the model's runs (`predict` and `eval`): none, flip or flip4.
    #[arg(long, value_enum, default_value_t = TtaArg::None)]
    pub tta: TtaArg,
}

fn path_str(path: &Path) -> anyhow::Result<&str> {
    path.to_str()
        .with_context(|| format!("{}: the demo needs a UTF-8 path", path.display()))
}

/// One row of the summary table from an eval report's and a stage-2 report's metrics.
fn summary_row(label: &str, eval: Option<&Metrics>, pose: &Stage2Metrics) -> String {
    let num = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
    let angle =
        |class: &str| eval.and_then(|m| m.pairs.angle_error_deg.get(class).copied().flatten());
    format!(
        "{label:<22} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>9} {:>9}",
        num(angle("bottle")),
        num(angle("can")),
        num(angle("all")),
        num(eval.and_then(|m| m.localised.angle_error_deg.get("all").copied().flatten())),
        num(eval.and_then(|m| m.pairs.center_error_px)),
        num(eval.map(|m| m.coco.AP)),
        num(eval.and_then(|m| m.orientation_ap.get("10").copied().flatten())),
        num(pose.overall.axis_error_deg.map(|s| s.median)),
        num(pose.overall.translation_error_mm.map(|s| s.median)),
    )
}

/// The demo's fixed dataset seed.
const DEMO_SEED: u64 = 2026;

/// Generates the demo dataset into `out/dataset` and writes `out/contact_sheet.png`; returns the
/// sheet's path.
pub fn generated_contact_sheet(out: &Path) -> anyhow::Result<PathBuf> {
    let dataset_dir = out.join("dataset");
    let config = GenerateConfig {
        scene: SceneConfig {
            object_counts: vec![10, 20, 30, 50],
            ..SceneConfig::default()
        },
        seed: DEMO_SEED,
        images: 4,
        ..GenerateConfig::default()
    };
    generate_with_progress(&config, &dataset_dir, None)?;
    let annotations_path = dataset_dir.join("annotations.json");
    let bytes = std::fs::read(&annotations_path)
        .with_context(|| format!("{}: cannot read", annotations_path.display()))?;
    let dataset: CocoDataset = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a COCO+pose file", annotations_path.display()))?;
    let images = (0..dataset.images.len())
        .map(|i| annotated_image(&dataset_dir, &dataset, i))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let sheet = contact_sheet(&images, 2);
    let sheet_path = out.join("contact_sheet.png");
    sheet
        .save(&sheet_path)
        .with_context(|| format!("{}: cannot write", sheet_path.display()))?;
    Ok(sheet_path)
}

/// Scores one source of 2-D detections on the demo's images: the eval report (`label`) of
/// `detections` from `source` into `OUT/report-NAME`, then stage 2 on the detections it wrote into
/// `OUT/pose3d-NAME`. Returns the summary row (named `row_label`) and the two folders.
fn score(
    out: &Path,
    dataset: &Dataset,
    name: &str,
    (label, row_label): (&str, &str),
    detections: &[Detection],
    source: &Path,
) -> anyhow::Result<(String, PathBuf, PathBuf)> {
    let report = out.join(format!("report-{name}"));
    let metrics = evaluate_to_report(
        dataset,
        detections,
        &EvalSettings::default(),
        label,
        source,
        &report,
        &[],
    )?;
    let pose = out.join(format!("pose3d-{name}"));
    let written = report.join("detections.json");
    let stage2 = stage2_report(dataset, Some((detections, &written)), &pose)?;
    let row = summary_row(row_label, Some(&metrics), &stage2);
    Ok((row, report, pose))
}

/// Stage 2 on the demo's images (from `predictions`, else from the ground truth) into `out`.
fn stage2_report(
    dataset: &Dataset,
    predictions: Option<(&[Detection], &Path)>,
    out: &Path,
) -> anyhow::Result<Stage2Metrics> {
    let metrics = evaluate_stage2(
        dataset,
        &dataset.root,
        predictions,
        &Stage2Settings::default(),
        &Pose3dConfig::default(),
        |_, _| {},
    )?;
    write_stage2_report(out, &metrics)?;
    Ok(metrics)
}

/// Runs `detr-pose demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let out = &args.out;
    let sheet = generated_contact_sheet(out)?;
    let data_dir = out.join("dataset");
    let data = path_str(&data_dir)?;
    let dataset = load_dataset(&data_dir)?;
    let mut rows = Vec::new();
    let mut files = vec![
        format!("dataset:        {data}"),
        format!("contact sheet:  {}", sheet.display()),
    ];

    {
        let weights = Weights::or_shipped(args.weights.as_deref());
        let name = if args.weights.is_some() {
            "model"
        } else {
            "lite (shipped)"
        };
        let label = match args.tta {
            TtaArg::None => name.to_string(),
            _ => format!("{name}, {}", args.tta.name()),
        };
        let config = PredictorConfig {
            weights,
            tta: args.tta.into(),
            ..PredictorConfig::default()
        };
        let predictor = announced(Predictor::new(config)?);
        // The pick lists and overlays, as `predict` writes them.
        let predict_dir = out.join("predict");
        std::fs::create_dir_all(&predict_dir)
            .with_context(|| format!("{}", predict_dir.display()))?;
        for info in dataset.images() {
            let path = dataset.image_path(info);
            let rgb = load_rgb(&path)?;
            let detections = predictor.detect(&rgb)?;
            let size = [rgb.width() as usize, rgb.height() as usize];
            let list = predictor.pick_list(path.display().to_string(), size, &detections);
            let stem = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .with_context(|| format!("{}: no file name", path.display()))?;
            write_pick_list(&predict_dir, &stem, &list, &rgb, &detections)?;
        }
        // Every query of every image, scored as `eval` scores them.
        let detections = predictor.every_query_of_dataset(&dataset, |_, _| {})?;
        let source = predictor.config().weights.path();
        let (row, report, pose) = score(
            out,
            &dataset,
            "model",
            (&label, &label),
            &detections,
            &source,
        )?;
        rows.push(row);
        files.push(format!(
            "model overlays: {} (PNG + JSON pick lists)",
            predict_dir.display()
        ));
        files.push(format!(
            "model report:   {}",
            report.join("report.md").display()
        ));
        files.push(format!(
            "model 6DoF:     {}",
            pose.join("report.md").display()
        ));
    }

    let baseline = out.join("pca_predictions.json");
    let pca = pca_baseline(&dataset, &PcaSettings::default(), |_, _| {})?;
    write_predictions(&baseline, &pca)?;
    let (row, report, pose_pca) = score(
        out,
        &dataset,
        "pca",
        ("pca", "PCA baseline (GT boxes)"),
        &pca,
        &baseline,
    )?;
    let pose_gt = out.join("pose3d-gt");
    let truth = stage2_report(&dataset, None, &pose_gt)?;
    rows.push(row);
    rows.push(summary_row("ground truth", None, &truth));
    files.push(format!(
        "PCA report:     {}",
        report.join("report.md").display()
    ));
    files.push(format!(
        "6DoF (GT 2-D):  {}",
        pose_gt.join("report.md").display()
    ));
    files.push(format!(
        "6DoF (PCA 2-D): {}",
        pose_pca.join("report.md").display()
    ));

    println!();
    // Angles: Table 1 (Hungarian pairs) per class and all, then over the objects found at IoU 0.5.
    println!(
        "{:<22} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>9} {:>9}",
        "2-D source", "bottle", "can", "all", "found", "centre", "AP", "oAP@10", "axis3D", "t (mm)"
    );
    println!(
        "{:<22} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>9} {:>9}",
        "", "deg", "deg", "deg", "deg", "px", "", "", "med deg", "median"
    );
    for row in rows {
        println!("{row}");
    }
    println!();
    for line in files {
        println!("{line}");
    }
    Ok(())
}
