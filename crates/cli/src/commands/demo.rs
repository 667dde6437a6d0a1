//! `detr-pose demo`: generates a few images from a fixed seed and draws a contact sheet of them
//! with their annotations (visible masks tinted, amodal boxes, rotation arrows, class and
//! visibility), read back from the written annotations.json. Later stages extend it.

use std::path::{Path, PathBuf};

use anyhow::Context;
use detr_pose_synth::ObjectClass;
use detr_pose_synth::coco::CocoDataset;
use detr_pose_synth::generate::GenerateConfig;
use detr_pose_synth::rle;
use detr_pose_synth::sample::SceneConfig;
use image::RgbImage;

use crate::draw;

/// Flags of `detr-pose demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder.
    #[arg(long, default_value = "detr-pose-demo")]
    pub out: PathBuf,
}

/// The demo's fixed dataset seed.
const DEMO_SEED: u64 = 2026;

/// A distinct colour per annotation.
fn palette(i: usize) -> [u8; 3] {
    const COLORS: [[u8; 3]; 8] = [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
    ];
    COLORS[i % COLORS.len()]
}

/// Draws every annotation of `image_id` over its image.
fn annotated_image(
    dataset_dir: &Path,
    dataset: &CocoDataset,
    image_index: usize,
) -> anyhow::Result<RgbImage> {
    let entry = &dataset.images[image_index];
    let path = dataset_dir.join(&entry.file_name);
    let mut image = image::open(&path)
        .with_context(|| format!("{}: cannot read the image", path.display()))?
        .to_rgb8();
    let (width, height) = (entry.width as usize, entry.height as usize);
    let annotations: Vec<_> = dataset
        .annotations
        .iter()
        .filter(|a| a.image_id == entry.id)
        .collect();
    for (i, a) in annotations.iter().enumerate() {
        let counts = rle::string_to_counts(&a.segmentation.counts)
            .with_context(|| format!("annotation {}: malformed RLE", a.id))?;
        let mask = rle::decode_counts(&counts, width, height)
            .with_context(|| format!("annotation {}: RLE does not cover the image", a.id))?;
        draw::tint(&mut image, &mask, palette(i), 0.45);
    }
    for (i, a) in annotations.iter().enumerate() {
        let color = palette(i);
        let [x, y, w, h] = a.bbox.map(|v| v as f32);
        draw::rectangle(&mut image, [x, y, w, h], 1, color);
        // Arrow from the box centre along the annotated direction, as long as half the projected
        // axis (at least 12 px so short ones stay visible).
        let centre = [x + 0.5 * w - 0.5, y + 0.5 * h - 0.5];
        let length = (0.5 * a.axis_px).max(12.0);
        let tip = [
            centre[0] + length * a.rotation[0],
            centre[1] + length * a.rotation[1],
        ];
        draw::arrow(&mut image, centre, tip, 2.0, 7.0, [255, 255, 255]);
        let name = ObjectClass::ALL
            .iter()
            .find(|c| c.category_id() == a.category_id)
            .map_or("?", |c| c.name());
        let label = format!("{name} {:.2}", a.visibility);
        draw::text(
            &mut image,
            x as i64 + 1,
            (y as i64 - 9).max(0),
            &label,
            1,
            color,
        );
    }
    Ok(image)
}

/// A grid of images, `columns` wide.
fn contact_sheet(images: &[RgbImage], columns: usize) -> RgbImage {
    let (w, h) = (images[0].width(), images[0].height());
    let rows = images.len().div_ceil(columns);
    let gap = 4;
    let mut sheet = RgbImage::new(
        columns as u32 * (w + gap) - gap,
        rows as u32 * (h + gap) - gap,
    );
    for (i, image) in images.iter().enumerate() {
        let (cx, cy) = (
            (i % columns) as u32 * (w + gap),
            (i / columns) as u32 * (h + gap),
        );
        image::imageops::replace(&mut sheet, image, i64::from(cx), i64::from(cy));
    }
    sheet
}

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
    crate::commands::generate::run_job(&config, &dataset_dir, None)?;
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

/// Runs `detr-pose demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let sheet = generated_contact_sheet(&args.out)?;
    println!("dataset: {}", args.out.join("dataset").display());
    println!("contact sheet: {}", sheet.display());
    Ok(())
}
