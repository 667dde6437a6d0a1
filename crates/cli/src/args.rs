//! Flag groups shared by several subcommands, each mapped onto the library's settings in one place:
//! the compute device and precision, the test-time mirrors, the pick-list thresholds and stage 2's
//! fit. Library errors name the problem; here they get the flag to change.

use anyhow::{Context, bail};
use burn::prelude::Device;
use detr_pose_app::device::{device_name, open_device};
use detr_pose_app::weights::describe_load;
use detr_pose_app::{Precision, Predictor, PredictorConfig, Weights};
use detr_pose_model::device::{DEVICE_ENV, DeviceChoice};
use detr_pose_model::infer::flip_tta::TestTimeAugmentation;
use detr_pose_model::infer::postprocess::{PICK_DUPLICATE_IOU, PostProcessConfig};
use detr_pose_pose3d::{Pose3dConfig, RobustFit, SampleRadius};

/// `--device flex|tch|tch-cuda[:N]|cuda[:N]|wgpu` and `--precision`, flattened into a command's
/// arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct DeviceArg {
    /// Compute device: flex (pure Rust CPU), tch, tch-cuda or tch-cuda:N, cuda or cuda:N, or wgpu
    /// (the last three need the binary's cargo features). Default: $DETR_POSE_DEVICE, else flex.
    #[arg(long, value_name = "DEVICE")]
    pub device: Option<String>,
    /// Float type the model computes in: f32, or bf16 / f16 (half the memory traffic; on a GPU the
    /// fast path). Outputs are f32 either way. Measured effect: docs/backends.md, "Mixed precision".
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
}

/// `--precision`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PrecisionArg {
    /// 32-bit floats (the reference).
    F32,
    /// bfloat16: f32's range, 8 bits of mantissa.
    Bf16,
    /// IEEE half: 11 bits of mantissa, range to 65504.
    F16,
}

impl From<PrecisionArg> for Precision {
    fn from(arg: PrecisionArg) -> Self {
        match arg {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::Bf16 => Precision::Bf16,
            PrecisionArg::F16 => Precision::F16,
        }
    }
}

impl DeviceArg {
    /// The device name in effect: the flag, else the environment variable, else `flex`.
    pub fn name(&self) -> String {
        device_name(self.device.as_deref()).0
    }

    /// `--device` or, when it came from the environment, `--device (from $DETR_POSE_DEVICE)`.
    fn flag(&self) -> String {
        if device_name(self.device.as_deref()).1 {
            format!("--device (from {DEVICE_ENV})")
        } else {
            "--device".to_string()
        }
    }

    /// Opens the device at its precision and runs one small operation on it, so a missing feature
    /// or a missing driver ends the command before any file is read.
    pub fn resolve(&self) -> anyhow::Result<(Device, DeviceChoice)> {
        open_device(&self.name(), self.precision.into()).with_context(|| self.flag())
    }
}

/// `--tta`: the test-time augmentation of inference (`predict`, `eval` and `pose3d` when they run a
/// model, `demo`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TtaArg {
    /// The image alone, as DETR.
    #[default]
    None,
    /// The image and its left-right mirror, predictions grouped and averaged: twice the network's
    /// work; measured effect in docs/training.md, "Test-time mirrors".
    Flip,
    /// The image, its left-right and top-bottom mirrors and both (turned 180 degrees): four times
    /// the network's work (4-5.5x the time on 2 CPU cores), the most accurate.
    Flip4,
}

impl TtaArg {
    /// The flag's value as typed (`none`, `flip`, `flip4`).
    pub fn name(self) -> &'static str {
        TestTimeAugmentation::from(self).name()
    }
}

impl From<TtaArg> for TestTimeAugmentation {
    fn from(arg: TtaArg) -> Self {
        match arg {
            TtaArg::None => Self::None,
            TtaArg::Flip => Self::Flip,
            TtaArg::Flip4 => Self::Flip4,
        }
    }
}

/// A flag's value as a library enum's serde name (`coco`, `modal`, `none`): the enums of the
/// config files are the flags' values, spelt the same, and serde's error lists the known ones.
pub fn serde_name<T: serde::de::DeserializeOwned>(value: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(value.to_string())).map_err(|e| e.to_string())
}

/// `invalid FLAG: problem` when `flags` (setting, flag) names the flag of the library's `setting`.
pub fn with_flag(setting: &str, problem: &str, flags: &[(&str, &str)]) -> Option<anyhow::Error> {
    flags
        .iter()
        .find(|(name, _)| *name == setting)
        .map(|(_, flag)| anyhow::anyhow!("invalid {flag}: {problem}"))
}

/// `predictor`, after printing what its load found to stderr (kind, tensors loaded, initialised,
/// unused): every model-running command says which weights it runs.
pub fn announced(predictor: Predictor) -> Predictor {
    eprintln!(
        "{}",
        describe_load(&predictor.config().weights, predictor.load_report())
    );
    predictor
}

/// `--duplicate-iou` as [`PostProcessConfig::duplicate_iou`]: 1 (no IoU is above it) turns it off;
/// outside (0, 1] it is an error.
pub fn duplicate_iou(iou: f32) -> anyhow::Result<Option<f32>> {
    if !(iou > 0.0 && iou <= 1.0) {
        bail!("--duplicate-iou {iou}: must be in (0, 1] (1 keeps every detection)");
    }
    Ok((iou < 1.0).then_some(iou))
}

/// The pick list's filters of `predict` and `pose3d`.
#[derive(clap::Args, Debug, Clone)]
pub struct PickArgs {
    /// Keep detections whose class probability is above this, in [0, 1]. Default: the model's own
    /// (recorded by `detr-pose calibrate`), else 0.7.
    #[arg(long, value_name = "T")]
    pub threshold: Option<f32>,
    /// Drop a detection whose box overlaps a higher-scored one's by more than this IoU, whatever
    /// their classes (the model still yields duplicates; real objects in a bin rarely overlap this
    /// much); 1 keeps every detection.
    #[arg(long, value_name = "IOU", default_value_t = DEFAULT_DUPLICATE_IOU)]
    pub duplicate_iou: f32,
    /// Keep detections predicted at least this visible, in [0, 1] (needs a visibility head).
    #[arg(long, value_name = "V")]
    pub min_visibility: Option<f32>,
    /// Keep detections whose heading confidence (the pick list's `polarity`: the chance that the
    /// direction is not reversed) is at least this, in [0, 1] (needs a rotation head; 0.9 keeps the
    /// headings a cell can act on, docs/training.md "How sure the heading is").
    #[arg(long, value_name = "C")]
    pub min_heading: Option<f32>,
    /// The paper's Fig. 7 setting: class score and visibility both above 0.99, no duplicate
    /// suppression.
    #[arg(long, conflicts_with_all = ["threshold", "duplicate_iou", "min_visibility", "min_heading"])]
    pub fig7: bool,
}

/// `--threshold` and `--duplicate-iou` as the pick list's post-processing, checked (`serve`'s flags).
pub fn pick_list(threshold: Option<f32>, iou: f32) -> anyhow::Result<PostProcessConfig> {
    PickArgs {
        threshold,
        duplicate_iou: iou,
        min_visibility: None,
        min_heading: None,
        fig7: false,
    }
    .postprocess()
}

/// The paper's Fig. 7 thresholds (class score and visibility).
pub const FIG7_THRESHOLD: f32 = 0.99;

impl PickArgs {
    /// The pick list's post-processing, checked.
    pub fn postprocess(&self) -> anyhow::Result<PostProcessConfig> {
        if self.fig7 {
            return Ok(PostProcessConfig {
                score_threshold: FIG7_THRESHOLD,
                duplicate_iou: None,
                min_visibility: Some(FIG7_THRESHOLD),
                min_heading: None,
            });
        }
        let threshold = self
            .threshold
            .unwrap_or(PostProcessConfig::default().score_threshold);
        for (flag, value) in [
            ("--threshold", Some(threshold)),
            ("--min-visibility", self.min_visibility),
            ("--min-heading", self.min_heading),
        ] {
            if let Some(value) = value
                && !(0.0..=1.0).contains(&value)
            {
                bail!("{flag} {value}: must be in [0, 1]");
            }
        }
        Ok(PostProcessConfig {
            score_threshold: threshold,
            duplicate_iou: duplicate_iou(self.duplicate_iou)?,
            min_visibility: self.min_visibility,
            min_heading: self.min_heading,
        })
    }
}

/// Whether the model's own score threshold may replace the post-processing's:
/// [`PredictorConfig::model_threshold`] for a command whose `--threshold` is `threshold` (and
/// `--fig7` is `fig7`, which sets its own).
pub fn model_threshold(threshold: Option<f32>, fig7: bool) -> bool {
    threshold.is_none() && !fig7
}

/// The default `--duplicate-iou`.
pub const DEFAULT_DUPLICATE_IOU: f32 = PICK_DUPLICATE_IOU;

/// The predictor a model-running command builds: `--weights` (else the shipped model), the device
/// flags, the pick-list settings, `--tta`, and stage 2's settings.
pub fn predictor_config(
    weights: Weights,
    device: &DeviceArg,
    postprocess: PostProcessConfig,
    model_threshold: bool,
    tta: TtaArg,
    pose3d: Pose3dConfig,
) -> PredictorConfig {
    PredictorConfig {
        weights,
        device: device.name(),
        precision: device.precision.into(),
        postprocess,
        model_threshold,
        tta: tta.into(),
        pose3d,
    }
}

/// Robust plane-fit methods selectable on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum RobustArg {
    /// RANSAC (64 hypotheses, --inlier-mm band) then least squares on the inliers.
    Ransac,
    /// Least squares, then trimmed refits (2.5 robust sigmas, at least 1 mm).
    Trimmed,
    /// Plain least squares over every point.
    None,
}

/// The stage-2 estimator's flags, shared by `pose3d` and `pose3d-eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct FitArgs {
    /// Sampling radius around the box centre on the object, millimetres.
    #[arg(
        long,
        value_name = "MM",
        default_value_t = 15.0,
        conflicts_with = "radius_px"
    )]
    pub radius_mm: f64,
    /// Sampling radius around the box centre in pixels (instead of --radius-mm).
    #[arg(long, value_name = "PX")]
    pub radius_px: Option<f64>,
    /// Robust plane fit against pixels of neighbours and the bin.
    #[arg(long, value_enum, default_value_t = RobustArg::Ransac)]
    pub robust: RobustArg,
    /// RANSAC inlier band, millimetres.
    #[arg(long, value_name = "MM", default_value_t = 5.0)]
    pub inlier_mm: f64,
}

impl FitArgs {
    /// Maps the flags onto the estimator's config (defaults elsewhere: [`Pose3dConfig::default`]).
    pub fn config(&self) -> anyhow::Result<Pose3dConfig> {
        let radius = match self.radius_px {
            Some(px) => SampleRadius::Pixels(px),
            None => SampleRadius::Millimetres(self.radius_mm),
        };
        let value = match radius {
            SampleRadius::Pixels(v) | SampleRadius::Millimetres(v) => v,
        };
        if !(value.is_finite() && value > 0.0) {
            bail!("--radius-mm / --radius-px {value}: must be a positive number");
        }
        if !(self.inlier_mm.is_finite() && self.inlier_mm > 0.0) {
            bail!("--inlier-mm {}: must be a positive number", self.inlier_mm);
        }
        let robust = match self.robust {
            RobustArg::Ransac => RobustFit::Ransac {
                iterations: 64,
                inlier_threshold: self.inlier_mm,
                seed: 0,
            },
            RobustArg::Trimmed => RobustFit::Trimmed {
                iterations: 5,
                k_sigma: 2.5,
                min_threshold: 1.0,
            },
            RobustArg::None => RobustFit::None,
        };
        Ok(Pose3dConfig {
            radius,
            robust,
            ..Pose3dConfig::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use clap::ValueEnum;

    use super::TtaArg;

    /// `TtaArg::name` spells each value as the parser reads it.
    #[test]
    fn tta_names_are_the_flag_values() {
        for tta in TtaArg::value_variants() {
            let value = tta.to_possible_value().expect("no skipped variants");
            assert_eq!(tta.name(), value.get_name());
            assert_eq!(TtaArg::from_str(tta.name(), false), Ok(*tta));
        }
    }
}
