//! Long library jobs run with a progress bar on stderr, shared by the commands that start them.

use anyhow::Context;
use detr_pose_synth::error::SynthError;
use detr_pose_synth::generate::{GenerateConfig, GenerateReport, generate};
use indicatif::{ProgressBar, ProgressStyle};

use detr_pose_app::{Detection, Predictor, Weights};
use detr_pose_dataset::coco::Dataset;
use detr_pose_model::infer::postprocess::{PostProcessConfig, widen};
use detr_pose_pose3d::Pose3dConfig;

use crate::args::{DeviceArg, TtaArg, announced, predictor_config, with_flag};

/// Runs a generate job with a progress bar in a pool of `threads` (None = all cores).
pub fn generate_with_progress(
    config: &GenerateConfig,
    out: &std::path::Path,
    threads: Option<usize>,
) -> anyhow::Result<GenerateReport> {
    config.validate().map_err(flag_advice)?;
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = threads {
        pool = pool.num_threads(t);
    }
    let pool = pool.build().context("could not start the worker threads")?;
    let bar = ProgressBar::new(config.images);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} images, {per_sec}, eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message("generate");
    let report = pool.install(|| generate(config, out, |done, _| bar.set_position(done)));
    bar.finish_and_clear();
    Ok(report?)
}

/// The flag of each setting the generator may refuse (its errors name settings, not flags).
const GENERATE_FLAGS: &[(&str, &str)] = &[
    ("image width", "--width"),
    ("image height", "--height"),
    ("classes", "--classes"),
    ("object counts", "--objects"),
    ("image count", "--images"),
    ("start index", "--start-index"),
    ("rgb noise sigma", "--rgb-noise"),
    ("exposure stops", "--exposure-stops"),
    ("blur", "--blur-px"),
    ("renderer", "--renderer"),
    ("cycles samples", "--cycles-samples"),
    ("cycles light radius", "--cycles-light-radius"),
    ("cycles denoise", "--cycles-denoise"),
    ("category ids", "--category-ids"),
    ("class weights", "--objects-spec"),
];

/// A refused setting as `invalid FLAG: problem`; other errors as they are.
pub(crate) fn flag_advice(error: SynthError) -> anyhow::Error {
    match &error {
        SynthError::InvalidConfig { what, problem } => {
            with_flag(what, problem, GENERATE_FLAGS).unwrap_or_else(|| error.into())
        }
        _ => error.into(),
    }
}

/// A progress bar over `total` items with `label` in front.
pub fn bar(label: &str, total: usize) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{label} {{bar:30}} {{pos}}/{{len}} images {{elapsed}} eta {{eta}}"
        ))
        .expect("valid progress template"),
    );
    bar
}

/// Every query of every image of the dataset as detections (what `eval` scores and `calibrate`
/// chooses on), from the model of `weights`, and the pick list's score threshold in force for it
/// (its own, else `predict`'s default); `label` names the progress bar.
pub fn every_query(
    label: &str,
    dataset: &Dataset,
    weights: Weights,
    tta: TtaArg,
    device: &DeviceArg,
) -> anyhow::Result<(Vec<Detection>, f64)> {
    let (opened, choice) = device.resolve()?;
    let config = predictor_config(
        weights,
        device,
        PostProcessConfig::default(),
        true,
        tta,
        Pose3dConfig::default(),
    );
    let predictor = announced(Predictor::on_device(config, opened, choice)?);
    let bar = bar(label, dataset.images().len());
    let detections =
        predictor.every_query_of_dataset(dataset, |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let threshold = widen(predictor.config().postprocess.score_threshold);
    Ok((detections, threshold))
}
