//! Writing a pick list to disk as `predict` leaves it: `DIR/<stem>.json` (the [`PickList`]) and
//! `DIR/<stem>.png` (its [`overlay`]), each written atomically.

use std::path::{Path, PathBuf};

use detr_pose_dataset::Detection;
use image::RgbImage;

use crate::error::AppError;
use crate::overlay::overlay;
use crate::schema::PickList;

/// The two files of one image's pick list.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PickListFiles {
    /// `DIR/<stem>.json`.
    pub json: PathBuf,
    /// `DIR/<stem>.png`.
    pub overlay: PathBuf,
}

/// Writes `list` as `dir/<stem>.json` and the overlay of `detections` on `image` as
/// `dir/<stem>.png`; returns the paths and the JSON text written.
pub fn write_pick_list(
    dir: &Path,
    stem: &str,
    list: &PickList,
    image: &RgbImage,
    detections: &[Detection],
) -> Result<(PickListFiles, String), AppError> {
    let files = PickListFiles {
        json: dir.join(format!("{stem}.json")),
        overlay: dir.join(format!("{stem}.png")),
    };
    let text = serde_json::to_string_pretty(list).expect("pick lists serialise");
    detr_pose_fsio::write_atomic(&files.json, format!("{text}\n").as_bytes())?;
    let names: Vec<(u64, String)> = list
        .detections
        .iter()
        .map(|e| (e.category_id, e.category.clone()))
        .collect();
    let name = |id: u64| {
        names
            .iter()
            .find(|(c, _)| *c == id)
            .map_or_else(|| format!("class {id}"), |(_, n)| n.clone())
    };
    save_png_atomic(&overlay(image, detections, name), &files.overlay)?;
    Ok((files, text))
}

/// Encodes `image` as PNG to a temporary name beside `path`, then renames it.
pub fn save_png_atomic(image: &RgbImage, path: &Path) -> Result<(), AppError> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| AppError::Write {
            path: path.to_path_buf(),
            reason: format!("encoding PNG: {e}"),
        })?;
    Ok(detr_pose_fsio::write_atomic(path, &bytes)?)
}
