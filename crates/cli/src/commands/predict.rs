//! `detr-pose predict`: detections for each image (class, score, box in pixels, unit long-axis vector and
//! angle, visibility), sorted by predicted visibility (pick order), as `OUT/<stem>.json`, and an
//! overlay `OUT/<stem>.png` like the paper's Fig. 7: box, label, score, visibility and an arrow along
//! the predicted direction. `--json` also prints every image's result to stdout as one JSON array.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::prelude::*;
use detr_pose_dataset::image::{RgbImage, load_rgb, normalize_imagenet, resize_keep_aspect};
use detr_pose_model::postprocess::{Detection, PostProcessConfig, RawPredictions, postprocess};
use serde::Serialize;

use crate::commands::forward::{load_for_inference, resize_of, write_atomic};
use crate::device::DeviceArg;

/// Arguments of `detr-pose predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (any kind `forward` reads). Required until the lite model ships with the binary.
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
    /// Also print all results as one JSON array on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: DeviceArg,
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
    /// Sorted by visibility, highest first.
    detections: Vec<NamedDetection<'a>>,
}

/// Checks the flags before any work: threshold range, weights given, inputs exist with distinct stems.
fn validate(args: &Args) -> anyhow::Result<(PathBuf, Vec<String>)> {
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!("--threshold {}: must be in [0, 1]", args.threshold);
    }
    let Some(weights) = args.weights.clone() else {
        bail!(
            "--weights CKPT is needed: no model ships with this binary yet (pass a checkpoint of this \
             project, the official DETR .pth or a Hugging Face DETR)"
        );
    };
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
    Ok((weights, stems))
}

/// Runs `detr-pose predict`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (weights, stems) = validate(&args)?;
    let (device, _) = args.device.resolve()?;
    // Decode every image first: a corrupt one fails before the model loads and before any output.
    let images = args
        .images
        .iter()
        .map(|path| load_rgb(path))
        .collect::<Result<Vec<_>, _>>()?;
    let (model, config) = load_for_inference(&weights, &device)?;
    let resize = resize_of(&config);
    let postprocess_config = PostProcessConfig {
        score_threshold: args.threshold,
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let mut all = Vec::new();
    for ((path, rgb), stem) in args.images.iter().zip(&images).zip(&stems) {
        let detections = detect(&model, rgb, &resize, &postprocess_config, &device)?;
        let result = ImageResult {
            image: path.display().to_string(),
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            score_threshold: args.threshold,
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

/// Resizes, runs the model on one image and post-processes to original-image pixels.
fn detect(
    model: &detr_pose_model::detr::DetrPose,
    rgb: &RgbImage,
    resize: &detr_pose_dataset::image::ResizeConfig,
    config: &PostProcessConfig,
    device: &Device,
) -> anyhow::Result<Vec<Detection>> {
    let image = normalize_imagenet(&resize_keep_aspect(rgb, resize));
    let batch = detr_pose_dataset::batch::ImageBatch::from_images(&[image])?;
    let (images, mask) = detr_pose_model::input::batch_tensors(&batch, device);
    let output = model.forward(images, mask);
    let raw = RawPredictions::from_output(&output);
    let original_size = [rgb.height() as usize, rgb.width() as usize];
    Ok(postprocess(&raw[0], original_size, config))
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

/// The overlay: for each detection its box, an arrow through the box centre along the predicted
/// direction (tail to head = the vector's sense; for bottles base -> neck) reaching 80 % of the way
/// to the box edge, and a label `name score v visibility` above the box.
pub fn overlay(image: &RgbImage, detections: &[Detection]) -> RgbImage {
    let mut canvas = image.clone();
    for detection in detections.iter().rev() {
        // Drawn last-first, so the first to pick ends on top.
        let rgb = colour(detection.category_id);
        let [x0, y0, x1, y1] = detection.bbox_xyxy_px;
        raster::rectangle(&mut canvas, [x0, y0, x1, y1], rgb, 2);
        if let Some([dx, dy]) = detection.rotation {
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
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
                raster::arrow(&mut canvas, tail, head, rgb, 2);
            }
        }
        let mut label = format!(
            "{} {:.2}",
            category_name(detection.category_id),
            detection.score
        );
        if let Some(visibility) = detection.visibility {
            label.push_str(&format!(" v{visibility:.2}"));
        }
        raster::label(&mut canvas, [x0, y0], &label, rgb);
    }
    canvas
}

/// The few raster primitives the overlay needs (thick lines, rectangles, arrows, a 5x7 bitmap label).
/// TODO: use S2's crates/cli/src/draw.rs once it lands, and drop this module.
mod raster {
    use detr_pose_dataset::image::RgbImage;

    /// Sets the pixels within `half_width` of (x, y) (a square stamp), clipped to the image.
    fn stamp(canvas: &mut RgbImage, x: f32, y: f32, half_width: i64, rgb: [u8; 3]) {
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        for py in cy - half_width..=cy + half_width {
            for px in cx - half_width..=cx + half_width {
                if px >= 0
                    && py >= 0
                    && (px as u32) < canvas.width()
                    && (py as u32) < canvas.height()
                {
                    canvas.put_pixel(px as u32, py as u32, image::Rgb(rgb));
                }
            }
        }
    }

    /// A line `thickness` pixels wide from `a` to `b` (pixel coordinates, x right, y down).
    pub fn line(canvas: &mut RgbImage, a: [f32; 2], b: [f32; 2], rgb: [u8; 3], thickness: u32) {
        let half_width = i64::from(thickness / 2);
        let steps = (b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil().max(1.0);
        // Guard against absurd coordinates from an untrained model.
        let steps = steps.min(100_000.0) as usize;
        for i in 0..=steps {
            let t = i as f32 / steps as f32;
            let x = a[0] + (b[0] - a[0]) * t;
            let y = a[1] + (b[1] - a[1]) * t;
            stamp(canvas, x, y, half_width, rgb);
        }
    }

    /// The outline of the box `[x0, y0, x1, y1]`.
    pub fn rectangle(canvas: &mut RgbImage, b: [f32; 4], rgb: [u8; 3], thickness: u32) {
        let [x0, y0, x1, y1] = b;
        line(canvas, [x0, y0], [x1, y0], rgb, thickness);
        line(canvas, [x1, y0], [x1, y1], rgb, thickness);
        line(canvas, [x1, y1], [x0, y1], rgb, thickness);
        line(canvas, [x0, y1], [x0, y0], rgb, thickness);
    }

    /// A line from `tail` to `head` with two barbs at the head, each 30 degrees off the shaft.
    pub fn arrow(
        canvas: &mut RgbImage,
        tail: [f32; 2],
        head: [f32; 2],
        rgb: [u8; 3],
        thickness: u32,
    ) {
        line(canvas, tail, head, rgb, thickness);
        let (dx, dy) = (head[0] - tail[0], head[1] - tail[1]);
        let length = (dx * dx + dy * dy).sqrt();
        if length < 1.0 {
            return;
        }
        let barb = (0.3 * length).clamp(4.0, 16.0);
        let (ux, uy) = (dx / length, dy / length);
        let (sin, cos) = 30f32.to_radians().sin_cos();
        for side in [-1.0, 1.0] {
            // The shaft's reverse direction rotated by +-30 degrees.
            let bx = -ux * cos + side * uy * sin;
            let by = -uy * cos - side * ux * sin;
            line(
                canvas,
                head,
                [head[0] + bx * barb, head[1] + by * barb],
                rgb,
                thickness,
            );
        }
    }

    /// 5x7 glyphs, one row per byte (bit 4 = leftmost column), for the label alphabet.
    fn glyph(c: char) -> [u8; 7] {
        match c {
            '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
            '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
            '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
            '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
            '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
            '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
            '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
            '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
            '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
            '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
            '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
            'a' => [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
            'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E],
            'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E],
            'e' => [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E],
            'l' => [0x0C, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
            'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
            'o' => [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E],
            's' => [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
            't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
            'v' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04],
            'x' => [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11],
            ' ' => [0; 7],
            // Anything else: a filled block, visibly "unknown".
            _ => [0x1F; 7],
        }
    }

    /// `text` in 5x7 glyphs scaled 2x, white on a `background` strip whose bottom-left is at `at`
    /// (the box's top-left corner), moved inside the image where it would leave it.
    pub fn label(canvas: &mut RgbImage, at: [f32; 2], text: &str, background: [u8; 3]) {
        const SCALE: i64 = 2;
        let width = text.chars().count() as i64 * 6 * SCALE + SCALE;
        let height = 9 * SCALE;
        let max_x = (i64::from(canvas.width()) - width).max(0);
        let x0 = (at[0].round() as i64).clamp(0, max_x);
        let y0 =
            (at[1].round() as i64 - height).clamp(0, (i64::from(canvas.height()) - height).max(0));
        let mut put = |x: i64, y: i64, rgb: [u8; 3]| {
            if x >= 0 && y >= 0 && (x as u32) < canvas.width() && (y as u32) < canvas.height() {
                canvas.put_pixel(x as u32, y as u32, image::Rgb(rgb));
            }
        };
        for y in 0..height {
            for x in 0..width {
                put(x0 + x, y0 + y, background);
            }
        }
        for (i, c) in text.chars().enumerate() {
            let rows = glyph(c);
            for (row, bits) in rows.iter().enumerate() {
                for column in 0..5 {
                    if bits & (0x10 >> column) == 0 {
                        continue;
                    }
                    for sy in 0..SCALE {
                        for sx in 0..SCALE {
                            let x = x0 + SCALE + (i as i64 * 6 + column) * SCALE + sx;
                            let y = y0 + SCALE + row as i64 * SCALE + sy;
                            put(x, y, [255, 255, 255]);
                        }
                    }
                }
            }
        }
    }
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
