//! `detr-pose sheet`: a contact sheet of a dataset's images with their annotations drawn back
//! (visible masks tinted, boxes, direction arrows, class and visibility), to see what a generator
//! setting makes before training on it, or of several datasets' same images side by side (a row
//! each: renderers, randomisation settings); the demo draws its own with the same code.

use std::path::{Path, PathBuf};

use anyhow::Context;
use detr_pose_app::draw;
use detr_pose_synth::coco::CocoDataset;
use detr_pose_synth::rle;
use image::RgbImage;

/// Flags of `detr-pose sheet`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset folder (annotations.json + images/); given several times, one row per dataset with
    /// the same images side by side (e.g. the ray caster's and Cycles' renders of the same scenes).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// The sheet to write (PNG, or JPEG by extension).
    #[arg(long)]
    pub out: PathBuf,
    /// How many images, the first of each dataset.
    #[arg(long, default_value_t = 4)]
    pub images: usize,
    /// Images per row (with one dataset; with several, a row holds one dataset's images).
    #[arg(long, default_value_t = 2)]
    pub columns: usize,
    /// The images as they are, without the annotations drawn over them.
    #[arg(long)]
    pub plain: bool,
}

/// A dataset's annotations.json.
fn read_dataset(folder: &Path) -> anyhow::Result<CocoDataset> {
    let path = folder.join("annotations.json");
    let bytes = std::fs::read(&path).with_context(|| format!("{}: cannot read", path.display()))?;
    let dataset: CocoDataset = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a COCO+pose file", path.display()))?;
    anyhow::ensure!(
        !dataset.images.is_empty(),
        "{}: the dataset has no images",
        path.display()
    );
    Ok(dataset)
}

/// Runs `detr-pose sheet`.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.images > 0, "invalid --images: 0; expected at least 1");
    anyhow::ensure!(
        args.columns > 0,
        "invalid --columns: 0; expected at least 1"
    );
    let mut images = Vec::new();
    let mut size: Option<(PathBuf, (u32, u32))> = None;
    for folder in &args.data {
        let dataset = read_dataset(folder)?;
        let count = args.images.min(dataset.images.len());
        if args.data.len() > 1 {
            anyhow::ensure!(
                count == args.images,
                "{}: {} images, fewer than --images {}",
                folder.display(),
                dataset.images.len(),
                args.images
            );
        }
        for i in 0..count {
            let image = if args.plain {
                let path = folder.join(&dataset.images[i].file_name);
                image::open(&path)
                    .with_context(|| format!("{}: cannot read the image", path.display()))?
                    .to_rgb8()
            } else {
                annotated_image(folder, &dataset, i)?
            };
            let dimensions = image.dimensions();
            if let Some((first, first_size)) = &size
                && *first_size != dimensions
            {
                anyhow::bail!(
                    "{}: images of {}x{}, but {} has {}x{}: a sheet needs one size",
                    folder.display(),
                    dimensions.0,
                    dimensions.1,
                    first.display(),
                    first_size.0,
                    first_size.1
                );
            }
            size.get_or_insert((folder.clone(), dimensions));
            images.push(image);
        }
    }
    let columns = if args.data.len() > 1 {
        args.images
    } else {
        args.columns.min(images.len())
    };
    let sheet = contact_sheet(&images, columns);
    let format = image::ImageFormat::from_path(&args.out).unwrap_or(image::ImageFormat::Png);
    let mut bytes = std::io::Cursor::new(Vec::new());
    sheet
        .write_to(&mut bytes, format)
        .with_context(|| format!("{}: cannot encode the sheet", args.out.display()))?;
    detr_pose_fsio::write_atomic(&args.out, bytes.get_ref())
        .with_context(|| format!("{}: cannot write", args.out.display()))?;
    println!("{}", args.out.display());
    Ok(())
}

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

/// Draws every annotation of image `image_index` of `dataset` over its image: visible masks tinted,
/// boxes, direction arrows, the category name (the dataset's own) and the visibility.
pub fn annotated_image(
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
        let name = dataset
            .categories
            .iter()
            .find(|c| c.id == a.category_id)
            .map_or("?", |c| c.name.as_str());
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

/// A grid of images, `columns` wide (every image the size of the first).
pub fn contact_sheet(images: &[RgbImage], columns: usize) -> RgbImage {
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
