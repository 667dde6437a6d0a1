//! `detr-pose pose3d`: stage 2 for one image. Detections (from the model, or `--detections`: a
//! prediction file as `detr-pose eval` reads it, or a `detr-pose predict` pick list) + the depth PNG +
//! camera.json -> per object class, score, visibility, status, R, t and fit quality, as text or
//! (`--json`) one pose list (schema `detr-pose/poses/v1`).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use detr_pose_app::schema::{PoseList, detections_of_image, pick_list_detections, read_pick_list};
use detr_pose_app::{Detection, PosedDetection, Predictor, Weights, lift};
use detr_pose_dataset::classes::{builtin_categories, class_name};
use detr_pose_dataset::image::load_rgb;
use detr_pose_pose3d::{Camera, DepthImage, PoseStatus};

use crate::args::{
    DeviceArg, FitArgs, PickArgs, TtaArg, announced, model_threshold, predictor_config,
};

/// Arguments of `detr-pose pose3d`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint to detect with (any kind `predict` takes; default: the shipped `lite` model); or
    /// pass --detections.
    #[arg(long, value_name = "CKPT", conflicts_with = "detections")]
    pub weights: Option<PathBuf>,
    /// With --weights: the pick list's filters (as `predict`).
    #[command(flatten)]
    pub pick: PickArgs,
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

/// Reads detections from a prediction file (array) or a pick list (object with `detections`).
fn read_detections(path: &Path, image_id: Option<u64>) -> anyhow::Result<Vec<Detection>> {
    match read_pick_list(path)? {
        Some(list) => Ok(pick_list_detections(path, &list)?),
        None => {
            let predictions = detr_pose_eval::read_predictions(path)?;
            detections_of_image(path, predictions, image_id)
                .map_err(|e| anyhow::anyhow!("{e} (--image-id)"))
        }
    }
}

/// Runs `detr-pose pose3d`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let fit = args.fit.config()?;
    // Checked before any work, used with --weights.
    let postprocess = args.pick.postprocess()?;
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
    let (objects, categories) = match &args.detections {
        Some(path) => (
            lift(
                &read_detections(path, args.image_id)?,
                &depth,
                &camera,
                &fit,
            ),
            builtin_categories(),
        ),
        None => {
            let (device, choice) = args.device.resolve()?;
            let config = predictor_config(
                Weights::or_shipped(args.weights.as_deref()),
                &args.device,
                postprocess,
                model_threshold(args.pick.threshold, args.pick.fig7),
                args.tta,
                fit,
            );
            let predictor = announced(Predictor::on_device(config, device, choice)?);
            predictor.require_rotation()?;
            let rgb = load_rgb(&args.image)?;
            let detections = predictor.detect(&rgb)?;
            (
                predictor.lift(&detections, &depth, &camera),
                predictor.categories().to_vec(),
            )
        }
    };
    let name = |id: u64| class_name(&categories, id);
    if args.json {
        let list = PoseList::new(
            args.image.display().to_string(),
            args.depth.display().to_string(),
            camera,
            &objects,
            name,
        );
        println!(
            "{}",
            serde_json::to_string_pretty(&list).expect("pose lists serialise")
        );
    } else {
        print_text(&objects, name);
    }
    Ok(())
}

fn print_text(objects: &[PosedDetection], name: impl Fn(u64) -> String) {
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
            name(object.detection.category_id),
            object.detection.score,
            object.pose.status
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
