//! `detr-pose predict`: detections for each image (class, score, box in pixels, unit long-axis vector and
//! angle, visibility), sorted by predicted visibility (pick order), as `OUT/<stem>.json`, and an
//! overlay `OUT/<stem>.png` like the paper's Fig. 7: box, label, score, visibility and an arrow along
//! the predicted direction. `--json` also prints every image's result to stdout as one JSON array.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::prelude::*;
use detr_pose_dataset::image::{RgbImage, load_rgb, normalize_imagenet, resize_keep_aspect};
use detr_pose_model::flip_tta::forward_image;
use detr_pose_model::postprocess::{Detection, PICK_DUPLICATE_IOU, PostProcessConfig, postprocess};
use detr_pose_pose3d::ClassPrior;
use serde::Serialize;

use crate::commands::forward::{TtaArg, load_for_inference, resize_of, write_atomic};
use crate::device::DeviceArg;
use crate::draw;
use crate::shipped::Weights;

/// Arguments of `detr-pose predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (any kind `forward` reads); default: the shipped `lite` model.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// Input images (PNG or JPEG).
    #[arg(required = true, value_name = "IMAGE")]
    pub images: Vec<PathBuf>,
    /// Folder for `<stem>.json` and `<stem>.png` per image (created if missing).
    #[arg(long, value_name = "DIR", default_value = "predictions")]
    pub out: PathBuf,
    /// Keep detections whose class probability is above this, in [0, 1].
    #[arg(long, value_name = "T", default_value_t = PostProcessConfig::default().score_threshold)]
    pub threshold: f32,
    /// Drop a detection whose box overlaps a higher-scored one's by more than this IoU, whatever
    /// their classes (the model still yields duplicates; real objects in a bin rarely overlap this
    /// much); 1 keeps every detection.
    #[arg(long, value_name = "IOU", default_value_t = PICK_DUPLICATE_IOU)]
    pub duplicate_iou: f32,
    /// Also print all results as one JSON array on stdout.
    #[arg(long)]
    pub json: bool,
    /// Test-time augmentation: none; flip (the image and its mirror, averaged: 2x the time); flip4
    /// (also the top-bottom mirror and both: 5.5x).
    #[arg(long, value_enum, default_value_t = TtaArg::None)]
    pub tta: TtaArg,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// `--duplicate-iou` as [`PostProcessConfig::duplicate_iou`]: 1 (no IoU is above it) turns it off;
/// outside (0, 1] it is an error.
pub fn duplicate_iou(iou: f32) -> anyhow::Result<Option<f32>> {
    if !(iou > 0.0 && iou <= 1.0) {
        bail!("--duplicate-iou {iou}: must be in (0, 1] (1 keeps every detection)");
    }
    Ok((iou < 1.0).then_some(iou))
}

/// Category names by id (this project's data: bottle 1, can 2, box 3).
pub fn category_name(category_id: usize) -> String {
    match category_id {
        1 => "bottle".into(),
        2 => "can".into(),
        3 => "box".into(),
        other => format!("class {other}"),
    }
}

/// One detection as written to JSON: the category's name beside the model's fields.
#[derive(Serialize, Debug)]
struct NamedDetection<'a> {
    category: String,
    #[serde(flatten)]
    detection: &'a Detection,
}

/// One image's result as written to `<stem>.json`.
#[derive(Serialize, Debug)]
struct ImageResult<'a> {
    image: String,
    width: usize,
    height: usize,
    score_threshold: f32,
    /// The test-time augmentation the detections came from (`none`, `flip`, `flip4`).
    tta: String,
    /// Sorted by visibility, highest first.
    detections: Vec<NamedDetection<'a>>,
}

/// Checks the flags before any work: threshold and duplicate IoU ranges, weights given, inputs exist
/// with distinct stems. Returns the weights, the stems and the post-processing settings.
fn validate(args: &Args) -> anyhow::Result<(Weights, Vec<String>, PostProcessConfig)> {
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!("--threshold {}: must be in [0, 1]", args.threshold);
    }
    let postprocess_config = PostProcessConfig {
        score_threshold: args.threshold,
        duplicate_iou: duplicate_iou(args.duplicate_iou)?,
    };
    // A missing checkpoint fails when it loads (after the device check), before any output.
    let weights = Weights::or_shipped(args.weights.as_deref());
    let mut stems = Vec::new();
    let mut seen = BTreeSet::new();
    for image in &args.images {
        if !image.is_file() {
            bail!("{}: no such image file", image.display());
        }
        let stem = image
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .with_context(|| format!("{}: no file name", image.display()))?;
        if !seen.insert(stem.clone()) {
            bail!(
                "{}: another input has the same name `{stem}`; outputs would overwrite each other",
                image.display()
            );
        }
        stems.push(stem);
    }
    Ok((weights, stems, postprocess_config))
}

/// Runs `detr-pose predict`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (weights, stems, postprocess_config) = validate(&args)?;
    let (device, _) = args.device.resolve()?;
    // Decode every image first: a corrupt one fails before the model loads and before any output.
    let images = args
        .images
        .iter()
        .map(|path| load_rgb(path))
        .collect::<Result<Vec<_>, _>>()?;
    let (model, config) = load_for_inference(&weights, &device)?;
    let resize = resize_of(&config);
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let mut all = Vec::new();
    for ((path, rgb), stem) in args.images.iter().zip(&images).zip(&stems) {
        let detections = detect(&model, rgb, &resize, &postprocess_config, args.tta, &device)?;
        let result = ImageResult {
            image: path.display().to_string(),
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            score_threshold: args.threshold,
            tta: args.tta.name().to_string(),
            detections: detections
                .iter()
                .map(|detection| NamedDetection {
                    category: category_name(detection.category_id),
                    detection,
                })
                .collect(),
        };
        let json_path = args.out.join(format!("{stem}.json"));
        let text = serde_json::to_string_pretty(&result).expect("results serialise");
        write_atomic(&json_path, format!("{text}\n").as_bytes())?;
        let overlay_path = args.out.join(format!("{stem}.png"));
        save_png_atomic(&overlay(rgb, &detections), &overlay_path)?;
        eprintln!(
            "{}: {} detections -> {}, {}",
            path.display(),
            detections.len(),
            json_path.display(),
            overlay_path.display()
        );
        // Re-read from the text, so stdout prints the same (shortest f32) digits as the file.
        all.push(serde_json::from_str::<serde_json::Value>(&text).expect("our own JSON parses"));
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&all).expect("results serialise")
        );
    }
    Ok(())
}

/// Runs the model on one image (under `tta`) and post-processes (pixel boxes of `rgb`, pick order).
/// An image comes without a dataset, so which classes have no sign (for merging views) is the
/// project's class table, [`ClassPrior::dataset_defaults`].
pub fn detect(
    model: &detr_pose_model::detr::DetrPose,
    rgb: &RgbImage,
    resize: &detr_pose_dataset::image::ResizeConfig,
    config: &PostProcessConfig,
    tta: TtaArg,
    device: &Device,
) -> anyhow::Result<Vec<Detection>> {
    let image = normalize_imagenet(&resize_keep_aspect(rgb, resize));
    let priors = ClassPrior::dataset_defaults();
    let flip_symmetric = |class: usize| {
        priors
            .iter()
            .any(|prior| prior.category_id as usize == class && prior.flip)
    };
    let raw = forward_image(model, &image, tta.into(), &flip_symmetric, device)?;
    let original_size = [rgb.height() as usize, rgb.width() as usize];
    Ok(postprocess(&raw, original_size, config))
}

/// Encodes `image` as PNG to a temporary name beside `path`, then renames it.
fn save_png_atomic(image: &RgbImage, path: &Path) -> anyhow::Result<()> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .with_context(|| format!("{}: encoding PNG", path.display()))?;
    write_atomic(path, &bytes)
}

/// Box colour per category (RGB): bottle orange, can blue, box green, others magenta.
fn colour(category_id: usize) -> [u8; 3] {
    match category_id {
        1 => [255, 140, 0],
        2 => [30, 144, 255],
        3 => [50, 205, 50],
        _ => [255, 0, 255],
    }
}

/// Image pixels per font pixel of the overlay labels: 8x8 glyphs up to HD, 16x16 from 1280 pixels
/// wide (at 640x480, 16x16 labels of a full bin covered the objects they name).
fn label_scale(image: &RgbImage) -> u32 {
    if image.width() >= 1280 { 2 } else { 1 }
}

/// The overlay: for each detection its box, an arrow through the box centre along the predicted
/// direction (tail to head = the vector's sense; for bottles base -> neck) reaching 80 % of the way
/// to the box edge, and a label `name score v visibility` on a strip of the box colour above it.
pub fn overlay(image: &RgbImage, detections: &[Detection]) -> RgbImage {
    let mut canvas = image.clone();
    // Drawn last-first, so the first to pick ends on top.
    for detection in detections.iter().rev() {
        let rgb = colour(detection.category_id);
        let [x0, y0, x1, y1] = detection.bbox_xyxy_px;
        draw::rectangle(&mut canvas, detection.bbox_xywh_px, 2, rgb);
        if let Some([dx, dy]) = detection.rotation {
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            // Distance from the centre to the box edge along (dx, dy).
            let half = |extent: f32, component: f32| {
                if component.abs() < 1e-6 {
                    f32::INFINITY
                } else {
                    (extent / 2.0) / component.abs()
                }
            };
            let reach = 0.8 * half(x1 - x0, dx).min(half(y1 - y0, dy));
            if reach.is_finite() && reach > 1.0 {
                let tail = [cx - dx * reach, cy - dy * reach];
                let head = [cx + dx * reach, cy + dy * reach];
                let barb = (0.3 * reach).clamp(4.0, 16.0);
                draw::arrow(&mut canvas, tail, head, 2.0, barb, rgb);
            }
        }
        let mut text = format!(
            "{} {:.2}",
            category_name(detection.category_id),
            detection.score
        );
        if let Some(visibility) = detection.visibility {
            text.push_str(&format!(" v{visibility:.2}"));
        }
        label(&mut canvas, [x0, y0], &text, rgb);
    }
    canvas
}

/// `text` in white on a strip of `background` whose bottom-left corner is `at` (a box's top-left),
/// moved inside the image where it would leave it.
fn label(canvas: &mut RgbImage, at: [f32; 2], text: &str, background: [u8; 3]) {
    let scale = label_scale(canvas);
    let pad = i64::from(scale);
    let width = i64::from(draw::text_width(text, scale)) + 2 * pad;
    let height = 8 * i64::from(scale) + 2 * pad;
    let x0 = (at[0].round() as i64).clamp(0, (i64::from(canvas.width()) - width).max(0));
    let y0 = (at[1].round() as i64 - height).clamp(0, (i64::from(canvas.height()) - height).max(0));
    for y in y0..y0 + height {
        for x in x0..x0 + width {
            draw::put(canvas, x, y, background);
        }
    }
    draw::text(canvas, x0 + pad, y0 + pad, text, scale, [255, 255, 255]);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detection(visibility: f32, rotation: [f32; 2]) -> Detection {
        Detection {
            category_id: 1,
            score: 0.9,
            bbox_xywh_px: [10.0, 10.0, 40.0, 20.0],
            bbox_xyxy_px: [10.0, 10.0, 50.0, 30.0],
            rotation: Some(rotation),
            angle_deg: Some(0.0),
            visibility: Some(visibility),
            query: 0,
        }
    }

    #[test]
    fn overlay_draws_the_box_and_the_arrow_in_the_class_colour() {
        let image = RgbImage::from_pixel(64, 48, image::Rgb([0, 0, 0]));
        let out = overlay(&image, &[detection(0.8, [1.0, 0.0])]);
        assert_eq!(out.dimensions(), (64, 48));
        let orange = [255, 140, 0];
        // The box's left edge, away from the label.
        assert_eq!(out.get_pixel(10, 25).0, orange);
        // The arrow runs horizontally through the centre (30, 20).
        assert_eq!(out.get_pixel(30, 20).0, orange);
        // A pixel inside the box, off the arrow, stays black.
        assert_eq!(out.get_pixel(20, 26).0, [0, 0, 0]);
        // The input is untouched.
        assert_eq!(image.get_pixel(10, 25).0, [0, 0, 0]);
    }

    #[test]
    fn category_names_follow_the_ids() {
        assert_eq!(category_name(1), "bottle");
        assert_eq!(category_name(2), "can");
        assert_eq!(category_name(3), "box");
        assert_eq!(category_name(7), "class 7");
    }
}
