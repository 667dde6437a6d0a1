//! `detr-pose pose3d`: stage 2 for one image. Detections (from `--detections`, a prediction file as
//! `detr-pose eval` reads it or a `detr-pose predict` result) + the depth PNG + camera.json -> per object
//! class, score, visibility, status, R, t and fit quality, as text or (`--json`) one JSON object.
//! The flags map onto [`Pose3dConfig`] in [`config_of`], shared with `pose3d-eval`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use detr_pose_dataset::image::load_rgb;
use detr_pose_model::postprocess::{PICK_DUPLICATE_IOU, PostProcessConfig};

use crate::commands::forward::{TtaArg, load_for_inference, resize_of};
use crate::commands::predict::detect;
use crate::device::DeviceArg;
use crate::shipped::Weights;
use detr_pose_pose3d::{
    Camera, DepthImage, Detection, ObjectPose, Pose3dConfig, PoseStatus, RobustFit, SampleRadius,
    estimate_pose,
};
use serde::Serialize;

use crate::commands::predict::category_name;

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

/// Maps the flags onto the estimator's config (defaults elsewhere: [`Pose3dConfig::default`]).
pub fn config_of(args: &FitArgs) -> anyhow::Result<Pose3dConfig> {
    let radius = match args.radius_px {
        Some(px) => SampleRadius::Pixels(px),
        None => SampleRadius::Millimetres(args.radius_mm),
    };
    let value = match radius {
        SampleRadius::Pixels(v) | SampleRadius::Millimetres(v) => v,
    };
    if !(value.is_finite() && value > 0.0) {
        bail!("--radius-mm / --radius-px {value}: must be a positive number");
    }
    if !(args.inlier_mm.is_finite() && args.inlier_mm > 0.0) {
        bail!("--inlier-mm {}: must be a positive number", args.inlier_mm);
    }
    let robust = match args.robust {
        RobustArg::Ransac => RobustFit::Ransac {
            iterations: 64,
            inlier_threshold: args.inlier_mm,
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

/// Arguments of `detr-pose pose3d`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint to detect with (any kind `predict` takes; default: the shipped `lite` model); or
    /// pass --detections.
    #[arg(long, value_name = "CKPT", conflicts_with = "detections")]
    pub weights: Option<PathBuf>,
    /// Detections under this score are ignored (with --weights).
    #[arg(long, value_name = "T", default_value_t = PostProcessConfig::default().score_threshold)]
    pub threshold: f32,
    /// With --weights: drop a detection whose box overlaps a higher-scored one's by more than this
    /// IoU (as `predict`); 1 keeps every detection.
    #[arg(long, value_name = "IOU", default_value_t = PICK_DUPLICATE_IOU)]
    pub duplicate_iou: f32,
    /// With --weights: test-time augmentation, none, flip or flip4 (as `predict`).
    #[arg(long, value_enum, default_value_t = TtaArg::None, conflicts_with = "detections")]
    pub tta: TtaArg,
    /// Compute device for --weights.
    #[command(flatten)]
    pub device: DeviceArg,
    /// The RGB image (its size is checked against the camera).
    #[arg(long, value_name = "IMG")]
    pub image: PathBuf,
    /// uint16 depth PNG, millimetres = value * depth_scale.
    #[arg(long, value_name = "DEPTH.png")]
    pub depth: PathBuf,
    /// camera.json {fx, fy, cx, cy, width, height, depth_scale}.
    #[arg(long, value_name = "CAMERA.json")]
    pub camera: PathBuf,
    /// Detections: a prediction file (JSON array with image_id, category_id, bbox, score, rotation,
    /// visibility) or a `detr-pose predict` result (`<stem>.json`).
    #[arg(long, value_name = "FILE")]
    pub detections: Option<PathBuf>,
    /// Which image of a prediction file holding several (by image_id).
    #[arg(long, value_name = "ID")]
    pub image_id: Option<u64>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub fit: FitArgs,
}

/// One object's result as printed.
#[derive(Serialize, Debug)]
pub struct ObjectReport {
    /// Category name.
    pub category: String,
    /// The detection it came from.
    #[serde(flatten)]
    pub detection: Detection,
    /// The estimate.
    #[serde(flatten)]
    pub pose: ObjectPose,
    /// Wall time of the estimate, milliseconds.
    pub ms: f64,
}

/// The `--json` output.
#[derive(Serialize, Debug)]
struct ImageReport {
    image: String,
    depth: String,
    camera: Camera,
    objects: Vec<ObjectReport>,
}

/// Estimates every detection's pose and times each: the function the model path will call too.
pub fn poses_with_timing(
    detections: &[Detection],
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> Vec<ObjectReport> {
    detections
        .iter()
        .map(|detection| {
            let start = Instant::now();
            let pose = estimate_pose(detection, depth, camera, config);
            let ms = start.elapsed().as_secs_f64() * 1000.0;
            ObjectReport {
                category: category_name(detection.category_id as usize),
                detection: detection.clone(),
                pose,
                ms,
            }
        })
        .collect()
}

/// Runs the checkpoint on `--image` and turns its detections (with a rotation) into stage-2 inputs.
fn model_detections(
    weights: &Weights,
    args: &Args,
    postprocess: &PostProcessConfig,
) -> anyhow::Result<Vec<Detection>> {
    let (device, _) = args.device.resolve()?;
    let (model, model_config) = load_for_inference(weights, &device)?;
    anyhow::ensure!(
        model_config.with_rotation,
        "{}: the model has no rotation head, so stage 2 has no direction to lift",
        weights.display_name()
    );
    let rgb = load_rgb(&args.image)?;
    let found = detect(
        &model,
        &rgb,
        &resize_of(&model_config),
        postprocess,
        args.tta,
        &device,
    )?;
    Ok(found
        .into_iter()
        .filter_map(|d| {
            Some(Detection {
                category_id: d.category_id as u32,
                score: f64::from(d.score),
                bbox_xywh_px: d.bbox_xywh_px.map(f64::from),
                direction: d.rotation?.map(f64::from),
                visibility: d.visibility.map(f64::from),
                half_thickness_m: None,
            })
        })
        .collect())
}

/// Reads detections from a prediction file (array) or a `predict` result (object with `detections`).
pub fn read_detections(path: &Path, image_id: Option<u64>) -> anyhow::Result<Vec<Detection>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    if value.is_array() {
        let predictions = detr_pose_eval::predictions::read_predictions(path)?;
        let mut ids: Vec<u64> = predictions.iter().map(|p| p.image_id).collect();
        ids.sort_unstable();
        ids.dedup();
        let wanted = match (image_id, ids.as_slice()) {
            (Some(id), _) => id,
            (None, [only]) => *only,
            (None, []) => return Ok(Vec::new()),
            (None, _) => bail!(
                "{}: holds detections of {} images; choose one with --image-id",
                path.display(),
                ids.len()
            ),
        };
        return Ok(predictions
            .iter()
            .filter(|p| p.image_id == wanted)
            .map(|p| Detection {
                category_id: p.category_id as u32,
                score: p.score,
                bbox_xywh_px: p.bbox,
                direction: p.rotation,
                visibility: p.visibility,
                half_thickness_m: None,
            })
            .collect());
    }
    predict_result_detections(path, &value)
}

/// Detections of a `detr-pose predict` result: `{"detections": [{category_id, score, bbox_xywh_px,
/// rotation, visibility}, ...]}`.
fn predict_result_detections(
    path: &Path,
    value: &serde_json::Value,
) -> anyhow::Result<Vec<Detection>> {
    #[derive(serde::Deserialize)]
    struct Predicted {
        category_id: u32,
        score: f64,
        bbox_xywh_px: [f64; 4],
        rotation: Option<[f64; 2]>,
        visibility: Option<f64>,
    }
    #[derive(serde::Deserialize)]
    struct PredictResult {
        detections: Vec<Predicted>,
    }
    let result: PredictResult = serde_json::from_value(value.clone()).with_context(|| {
        format!(
            "{}: neither a prediction file (array) nor a `predict` result (object with detections)",
            path.display()
        )
    })?;
    result
        .detections
        .into_iter()
        .enumerate()
        .map(|(index, p)| {
            let Some(direction) = p.rotation else {
                bail!(
                    "{}: detection {index} has no rotation (model without a rotation head)",
                    path.display()
                );
            };
            Ok(Detection {
                category_id: p.category_id,
                score: p.score,
                bbox_xywh_px: p.bbox_xywh_px,
                direction,
                visibility: p.visibility,
                half_thickness_m: None,
            })
        })
        .collect()
}

/// Runs `detr-pose pose3d`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = config_of(&args.fit)?;
    // Checked before any work, used with --weights.
    let postprocess = PostProcessConfig {
        score_threshold: args.threshold,
        duplicate_iou: crate::commands::predict::duplicate_iou(args.duplicate_iou)?,
    };
    let camera = Camera::load_json(&args.camera)?;
    let (width, height) = image::image_dimensions(&args.image)
        .with_context(|| format!("{}: cannot read image", args.image.display()))?;
    if (width, height) != (camera.width, camera.height) {
        bail!(
            "{}: image is {width}x{height}, but {} says {}x{}",
            args.image.display(),
            args.camera.display(),
            camera.width,
            camera.height
        );
    }
    let depth = DepthImage::load_png(&args.depth, camera.depth_scale)?;
    depth.check_size(camera.width, camera.height, &args.depth)?;
    let detections = match &args.detections {
        Some(path) => read_detections(path, args.image_id)?,
        None => model_detections(
            &Weights::or_shipped(args.weights.as_deref()),
            &args,
            &postprocess,
        )?,
    };
    let objects = poses_with_timing(&detections, &depth, &camera, &config);
    if args.json {
        let report = ImageReport {
            image: args.image.display().to_string(),
            depth: args.depth.display().to_string(),
            camera,
            objects,
        };
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("reports serialise")
        );
    } else {
        print_text(&objects);
    }
    Ok(())
}

fn print_text(objects: &[ObjectReport]) {
    let ok = objects
        .iter()
        .filter(|o| o.pose.status == PoseStatus::Ok)
        .count();
    println!(
        "{} objects, {ok} with a pose (R: object -> OpenCV camera, t metres)",
        objects.len()
    );
    for (index, object) in objects.iter().enumerate() {
        let visibility = object
            .detection
            .visibility
            .map_or("-".to_string(), |v| format!("{v:.2}"));
        println!(
            "#{index} {} score {:.3} visibility {visibility} status {:?}",
            object.category, object.detection.score, object.pose.status
        );
        let Some(fit) = &object.pose.fit else {
            println!(
                "   points {} inliers {}",
                object.pose.points, object.pose.inliers
            );
            continue;
        };
        let r = fit.camera_from_object.rotation_row_major;
        for row in 0..3 {
            println!(
                "   R [{:+.4} {:+.4} {:+.4}]",
                r[row * 3],
                r[row * 3 + 1],
                r[row * 3 + 2]
            );
        }
        let t = fit.camera_from_object.translation_m;
        let symmetry = match (
            object.pose.symmetry.axis_sign_ambiguous,
            object.pose.symmetry.roll_free,
        ) {
            (true, true) => "z ~ -z, free roll about z",
            (true, false) => "z ~ -z",
            (false, true) => "free roll about z",
            (false, false) => "none",
        };
        println!(
            "   t [{:+.4} {:+.4} {:+.4}] m  residual {:.2} mm  inliers {}/{}  radius {:.1} px  {:.3} ms  symmetry: {symmetry}",
            t[0],
            t[1],
            t[2],
            fit.residual_mm,
            object.pose.inliers,
            object.pose.points,
            object.pose.radius_px,
            object.ms
        );
    }
}
