//! The COCO+pose dataset reader: serde types for `DIR/annotations.json` (COCO plus the pose fields of
//! docs/design.md) and [`load_dataset`], which validates the file and names the bad annotation.
//!
//! Checks made by [`load_dataset`], each failing with the file and the image or annotation id:
//! malformed JSON (with line and column), duplicate image, annotation or category ids, an annotation whose
//! `category_id` or `image_id` is unknown, a missing or unreadable image file or one whose pixel size
//! (read from its header) is not the entry's `width` x `height`, a `rotation` whose
//! length differs from 1 by more than [`ROTATION_NORM_TOLERANCE`], a `visibility` outside [0, 1], a `bbox`
//! with negative size or outside the image by more than [`BBOX_TOLERANCE_PX`], and non-finite numbers.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::DatasetError;

/// Largest accepted | |rotation| - 1 |: the generator writes unit vectors as decimal JSON numbers.
pub const ROTATION_NORM_TOLERANCE: f64 = 1e-3;
/// How far (pixels) a bbox may reach outside the image before it is rejected (rounding of clipped boxes).
pub const BBOX_TOLERANCE_PX: f64 = 0.01;

/// Pinhole camera intrinsics, as in `DIR/camera.json` and each image's `camera` entry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Millimetres per raw depth unit: depth_mm = raw uint16 value * `depth_scale`.
    pub depth_scale: f64,
}

/// One entry of `images`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageInfo {
    /// COCO image id.
    pub id: u64,
    /// RGB file, relative to `DIR` as the generator writes it (`images/000000.png`, like `depth_file`);
    /// a name not found there is looked up under `DIR/images/` (plain COCO's convention), see
    /// [`resolve_image_path`].
    pub file_name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Depth image path relative to `DIR`, e.g. `depth/000000.png` (uint16, see [`Camera::depth_scale`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_file: Option<String>,
    /// Camera intrinsics of this image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<Camera>,
    /// Number of objects dropped into the bin for this image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_objects: Option<u32>,
}

/// COCO run-length encoding in its compressed string form.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rle {
    /// `[height, width]` of the mask.
    pub size: [u32; 2],
    /// The compressed counts string (pycocotools' `counts` as text).
    pub counts: String,
}

/// An object's pose: object frame -> OpenCV camera frame (x right, y down, z forward), metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Rotation, 9 numbers row-major: x_camera = R x_object + t.
    #[serde(rename = "R")]
    pub r: [f64; 9],
    /// Translation of the object frame's origin (bounding-box centre), metres.
    pub t: [f64; 3],
}

/// One entry of `annotations`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Annotation {
    /// COCO annotation id.
    pub id: u64,
    /// Id of the image it belongs to.
    pub image_id: u64,
    /// Category id (bottle 1, can 2, box 3).
    pub category_id: u64,
    /// `[x, y, w, h]` in pixels: the full silhouette, visible or not, clipped to the image.
    pub bbox: [f64; 4],
    /// Area in pixels (COCO: of the visible mask).
    pub area: f64,
    /// COCO crowd flag; always 0 in generated data.
    #[serde(default)]
    pub iscrowd: u8,
    /// RLE of the visible mask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmentation: Option<Rle>,
    /// Unit vector `[dx, dy]` of the long axis projected into the image (x right, y down); bottles point
    /// base -> neck, `flip` classes have either sign.
    pub rotation: [f64; 2],
    /// Length in pixels of the projected axis; near 0 the angle is undefined.
    pub axis_px: f64,
    /// Visible pixels / pixels of the object rendered alone, in [0, 1].
    pub visibility: f64,
    /// Object -> camera pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<Pose>,
}

/// A category's symmetry for the long-axis direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Symmetry {
    /// The direction has a sign (bottles: base -> neck).
    #[default]
    None,
    /// v and -v are the same direction (cans, boxes).
    Flip,
}

/// One entry of `categories`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    /// Category id.
    pub id: u64,
    /// Name (`bottle`, `can`, `box`).
    pub name: String,
    /// COCO supercategory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supercategory: Option<String>,
    /// Direction symmetry; `none` when absent.
    #[serde(default)]
    pub symmetry: Symmetry,
}

/// The whole of `annotations.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoFile {
    /// COCO `info` block, kept as is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
    /// Images.
    pub images: Vec<ImageInfo>,
    /// Object annotations.
    pub annotations: Vec<Annotation>,
    /// Categories.
    pub categories: Vec<Category>,
}

/// A validated dataset: the parsed file plus indexes by id.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The dataset folder `DIR`.
    pub root: PathBuf,
    /// The parsed annotations file.
    pub file: CocoFile,
    image_index: HashMap<u64, usize>,
    category_index: HashMap<u64, usize>,
    annotations_by_image: HashMap<u64, Vec<usize>>,
}

impl Dataset {
    /// Builds the indexes over an already validated file.
    fn new(root: PathBuf, file: CocoFile) -> Self {
        let image_index = file
            .images
            .iter()
            .enumerate()
            .map(|(i, im)| (im.id, i))
            .collect();
        let category_index = file
            .categories
            .iter()
            .enumerate()
            .map(|(i, c)| (c.id, i))
            .collect();
        let mut annotations_by_image: HashMap<u64, Vec<usize>> = HashMap::new();
        for (i, ann) in file.annotations.iter().enumerate() {
            annotations_by_image
                .entry(ann.image_id)
                .or_default()
                .push(i);
        }
        Self {
            root,
            file,
            image_index,
            category_index,
            annotations_by_image,
        }
    }

    /// Path of `annotations.json` inside [`Dataset::root`].
    pub fn annotations_path(&self) -> PathBuf {
        self.root.join("annotations.json")
    }

    /// Images in file order.
    pub fn images(&self) -> &[ImageInfo] {
        &self.file.images
    }

    /// Categories in file order.
    pub fn categories(&self) -> &[Category] {
        &self.file.categories
    }

    /// The image with this id.
    pub fn image(&self, id: u64) -> Option<&ImageInfo> {
        self.image_index.get(&id).map(|&i| &self.file.images[i])
    }

    /// The category with this id.
    pub fn category(&self, id: u64) -> Option<&Category> {
        self.category_index
            .get(&id)
            .map(|&i| &self.file.categories[i])
    }

    /// The annotations of one image, in file order (empty for an image without objects).
    pub fn annotations_of(&self, image_id: u64) -> Vec<&Annotation> {
        self.annotations_by_image
            .get(&image_id)
            .map(|idx| idx.iter().map(|&i| &self.file.annotations[i]).collect())
            .unwrap_or_default()
    }

    /// Path of an image's RGB file (see [`resolve_image_path`]).
    pub fn image_path(&self, image: &ImageInfo) -> PathBuf {
        resolve_image_path(&self.root, &image.file_name)
    }

    /// Largest category id (the model's `num_classes` is this + 1 for ids used as class indices).
    pub fn max_category_id(&self) -> u64 {
        self.file.categories.iter().map(|c| c.id).max().unwrap_or(0)
    }
}

/// Where an image's `file_name` points: `dir/<file_name>` when that file exists (the generator's
/// `images/000000.png`), else `dir/images/<file_name>` (plain COCO names such as `000000.png`); a name
/// that already starts with `images/` is never looked up under `images/images/` (so a missing file
/// is named as written).
pub fn resolve_image_path(dir: &Path, file_name: &str) -> PathBuf {
    let direct = dir.join(file_name);
    if direct.is_file() || Path::new(file_name).starts_with("images") {
        direct
    } else {
        dir.join("images").join(file_name)
    }
}

/// Reads and validates `dir/annotations.json` (see the module doc for the checks).
///
/// # Errors
/// [`DatasetError::Io`] when the file cannot be read, [`DatasetError::Json`] when it does not parse,
/// [`DatasetError::Image`] / [`DatasetError::Annotation`] / [`DatasetError::Invalid`] naming the first
/// entry that breaks a rule.
pub fn load_dataset(dir: &Path) -> Result<Dataset, DatasetError> {
    let path = dir.join("annotations.json");
    let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io {
        path: path.clone(),
        source,
    })?;
    let file: CocoFile = serde_json::from_str(&text).map_err(|err| DatasetError::Json {
        path: path.clone(),
        line: err.line(),
        column: err.column(),
        message: err.to_string(),
    })?;
    validate(dir, &path, &file)?;
    Ok(Dataset::new(dir.to_path_buf(), file))
}

/// Applies every rule of the module doc; `path` is the annotations file named in errors.
fn validate(dir: &Path, path: &Path, file: &CocoFile) -> Result<(), DatasetError> {
    let invalid = |problem: String| DatasetError::Invalid {
        path: path.to_path_buf(),
        problem,
    };
    let mut category_ids = HashSet::new();
    for category in &file.categories {
        if !category_ids.insert(category.id) {
            return Err(invalid(format!("duplicate category id {}", category.id)));
        }
    }
    let mut images: HashMap<u64, &ImageInfo> = HashMap::new();
    for image in &file.images {
        let image_error = |problem: String| DatasetError::Image {
            path: path.to_path_buf(),
            id: image.id,
            problem,
        };
        if images.insert(image.id, image).is_some() {
            return Err(image_error("duplicate image id".into()));
        }
        if image.width == 0 || image.height == 0 {
            return Err(image_error(format!(
                "size {}x{} is empty",
                image.width, image.height
            )));
        }
        let image_file = resolve_image_path(dir, &image.file_name);
        if !image_file.is_file() {
            return Err(image_error(format!(
                "image file {} not found",
                image_file.display()
            )));
        }
        // The header only (a few bytes per file): an image that is not one, or whose pixels are not
        // the size the annotations are in, would otherwise be trained on or scored silently.
        let (width, height) = ::image::image_dimensions(&image_file).map_err(|err| {
            image_error(format!(
                "image file {} is unreadable: {err}",
                image_file.display()
            ))
        })?;
        if (width, height) != (image.width, image.height) {
            return Err(image_error(format!(
                "image file {} is {width}x{height} pixels, but the annotations say {}x{}",
                image_file.display(),
                image.width,
                image.height
            )));
        }
    }
    let mut annotation_ids = HashSet::new();
    for ann in &file.annotations {
        let ann_error = |problem: String| DatasetError::Annotation {
            path: path.to_path_buf(),
            id: ann.id,
            problem,
        };
        if !annotation_ids.insert(ann.id) {
            return Err(ann_error("duplicate annotation id".into()));
        }
        if !category_ids.contains(&ann.category_id) {
            return Err(ann_error(format!(
                "unknown category_id {}",
                ann.category_id
            )));
        }
        let Some(image) = images.get(&ann.image_id) else {
            return Err(ann_error(format!(
                "image_id {} is not in images",
                ann.image_id
            )));
        };
        let numbers =
            ann.bbox
                .iter()
                .chain(&ann.rotation)
                .chain([&ann.area, &ann.axis_px, &ann.visibility]);
        if numbers.into_iter().any(|v| !v.is_finite()) {
            return Err(ann_error(
                "a bbox, area, rotation, axis_px or visibility value is not finite".into(),
            ));
        }
        let norm = ann.rotation[0].hypot(ann.rotation[1]);
        if (norm - 1.0).abs() > ROTATION_NORM_TOLERANCE {
            return Err(ann_error(format!(
                "rotation [{}, {}] is not a unit vector (length {norm:.6})",
                ann.rotation[0], ann.rotation[1]
            )));
        }
        if !(0.0..=1.0).contains(&ann.visibility) {
            return Err(ann_error(format!(
                "visibility {} is outside [0, 1]",
                ann.visibility
            )));
        }
        if ann.axis_px < 0.0 {
            return Err(ann_error(format!("axis_px {} is negative", ann.axis_px)));
        }
        check_bbox(ann, image).map_err(ann_error)?;
    }
    Ok(())
}

/// A bbox must have non-negative size and lie inside the image (within [`BBOX_TOLERANCE_PX`]).
fn check_bbox(ann: &Annotation, image: &ImageInfo) -> Result<(), String> {
    let [x, y, w, h] = ann.bbox;
    if w < 0.0 || h < 0.0 {
        return Err(format!("bbox {:?} has a negative size", ann.bbox));
    }
    let tol = BBOX_TOLERANCE_PX;
    let inside = x >= -tol
        && y >= -tol
        && x + w <= f64::from(image.width) + tol
        && y + h <= f64::from(image.height) + tol;
    if !inside {
        return Err(format!(
            "bbox {:?} is outside image {} ({}x{})",
            ann.bbox, image.id, image.width, image.height
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::{Value, json};

    /// A valid two-image dataset: a bottle and a can in image 1, nothing in image 2.
    fn valid() -> Value {
        json!({
            "images": [
                {"id": 1, "file_name": "000000.png", "width": 64, "height": 48, "depth_file": "depth/000000.png",
                 "camera": {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48,
                            "depth_scale": 0.1}, "num_objects": 2},
                {"id": 2, "file_name": "000001.png", "width": 64, "height": 48}
            ],
            "annotations": [
                {"id": 10, "image_id": 1, "category_id": 1, "bbox": [0.0, 0.0, 20.0, 10.0], "area": 150.0,
                 "iscrowd": 0, "segmentation": {"size": [48, 64], "counts": "abc"}, "rotation": [1.0, 0.0],
                 "axis_px": 18.0, "visibility": 0.8, "pose": {"R": [1,0,0,0,1,0,0,0,1], "t": [0.0, 0.0, 0.5]}},
                {"id": 11, "image_id": 1, "category_id": 2, "bbox": [44.0, 28.0, 20.0, 20.0], "area": 400.0,
                 "iscrowd": 0, "rotation": [0.6, -0.8], "axis_px": 12.5, "visibility": 1.0}
            ],
            "categories": [
                {"id": 1, "name": "bottle", "symmetry": "none"},
                {"id": 2, "name": "can", "symmetry": "flip"},
                {"id": 3, "name": "box", "symmetry": "flip"}
            ]
        })
    }

    /// Writes `value` (pretty, so errors have lines) and black 64x48 image files into a fresh folder.
    fn write(value: &Value) -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("temporary folder");
        std::fs::create_dir(dir.path().join("images")).expect("images folder");
        for name in ["000000.png", "000001.png"] {
            crate::image::RgbImage::new(64, 48)
                .save(dir.path().join("images").join(name))
                .expect("image file");
        }
        let text = serde_json::to_string_pretty(value).expect("serialise");
        std::fs::write(dir.path().join("annotations.json"), text).expect("write annotations");
        dir
    }

    fn error_of(value: &Value) -> String {
        let dir = write(value);
        load_dataset(dir.path())
            .expect_err("invalid dataset must fail")
            .to_string()
    }

    #[test]
    fn reads_a_valid_dataset_with_every_field() {
        let dir = write(&valid());
        let data = load_dataset(dir.path()).expect("valid dataset");
        assert_eq!(data.images().len(), 2);
        assert_eq!(data.category(2).expect("can").symmetry, Symmetry::Flip);
        assert_eq!(data.category(1).expect("bottle").symmetry, Symmetry::None);
        let anns = data.annotations_of(1);
        assert_eq!(anns.iter().map(|a| a.id).collect::<Vec<_>>(), vec![10, 11]);
        assert!(data.annotations_of(2).is_empty());
        let bottle = anns[0];
        assert_eq!(bottle.pose.expect("pose").t, [0.0, 0.0, 0.5]);
        assert_eq!(bottle.segmentation.as_ref().expect("rle").size, [48, 64]);
        let image = data.image(1).expect("image 1");
        assert_eq!(image.camera.expect("camera").depth_scale, 0.1);
        assert_eq!(image.num_objects, Some(2));
        assert_eq!(data.image_path(image), dir.path().join("images/000000.png"));
        // the generator's names are relative to the dataset folder
        let mut value = valid();
        value["images"][1]["file_name"] = json!("images/000001.png");
        let dir = write(&value);
        let data = load_dataset(dir.path()).expect("folder-relative name");
        let image = data.image(2).expect("image 2");
        assert_eq!(data.image_path(image), dir.path().join("images/000001.png"));
        assert_eq!(data.max_category_id(), 3);
    }

    #[test]
    fn a_missing_image_is_named_as_written() {
        let mut value = valid();
        value["images"][1]["file_name"] = json!("images/000009.png");
        let message = error_of(&value);
        assert!(
            message.contains("image 2")
                && message.contains("images/000009.png not found")
                && !message.contains("images/images"),
            "{message}"
        );
        value["images"][1]["file_name"] = json!("000009.png");
        let message = error_of(&value);
        assert!(message.contains("images/000009.png not found"), "{message}");
    }

    #[test]
    fn an_image_of_another_size_or_none_at_all_is_named() {
        let mut value = valid();
        value["images"][1]["width"] = json!(320);
        value["images"][1]["height"] = json!(240);
        let message = error_of(&value);
        assert!(
            message.contains("image 2")
                && message.contains("000001.png is 64x48 pixels, but the annotations say 320x240"),
            "{message}"
        );
        let dir = write(&valid());
        std::fs::write(dir.path().join("images/000000.png"), b"not a png").expect("overwrite");
        let message = load_dataset(dir.path()).expect_err("garbage").to_string();
        assert!(
            message.contains("image 1") && message.contains("000000.png is unreadable"),
            "{message}"
        );
    }

    #[test]
    fn unknown_category_names_file_and_annotation() {
        let mut value = valid();
        value["annotations"][1]["category_id"] = json!(7);
        let message = error_of(&value);
        assert!(
            message.contains("annotations.json: annotation 11: unknown category_id 7"),
            "{message}"
        );
    }

    #[test]
    fn missing_image_id_is_named() {
        let mut value = valid();
        value["annotations"][0]["image_id"] = json!(99);
        let message = error_of(&value);
        assert!(
            message.contains("annotation 10: image_id 99 is not in images"),
            "{message}"
        );
    }

    #[test]
    fn missing_image_file_is_named() {
        let mut value = valid();
        value["images"][1]["file_name"] = json!("nope.png");
        let message = error_of(&value);
        assert!(
            message.contains("image 2: image file") && message.contains("nope.png"),
            "{message}"
        );
    }

    #[test]
    fn non_unit_rotation_is_rejected_but_rounding_is_accepted() {
        let mut value = valid();
        value["annotations"][1]["rotation"] = json!([0.6, -0.8004]);
        let dir = write(&value);
        assert!(load_dataset(dir.path()).is_ok(), "within tolerance");
        value["annotations"][1]["rotation"] = json!([0.5, 0.5]);
        let message = error_of(&value);
        assert!(
            message.contains("annotation 11: rotation [0.5, 0.5] is not a unit vector"),
            "{message}"
        );
    }

    #[test]
    fn visibility_outside_unit_interval_is_rejected() {
        for bad in [1.2, -0.1] {
            let mut value = valid();
            value["annotations"][0]["visibility"] = json!(bad);
            let message = error_of(&value);
            assert!(
                message.contains(&format!(
                    "annotation 10: visibility {bad} is outside [0, 1]"
                )),
                "{message}"
            );
        }
    }

    #[test]
    fn bbox_outside_the_image_is_rejected() {
        let mut value = valid();
        value["annotations"][1]["bbox"] = json!([50.0, 28.0, 20.0, 20.0]);
        let message = error_of(&value);
        assert!(
            message.contains("annotation 11: bbox") && message.contains("outside image 1"),
            "{message}"
        );
        value["annotations"][1]["bbox"] = json!([5.0, 5.0, -1.0, 2.0]);
        assert!(error_of(&value).contains("negative size"));
    }

    #[test]
    fn malformed_json_gives_line() {
        let dir = write(&valid());
        let path = dir.path().join("annotations.json");
        let text = std::fs::read_to_string(&path).expect("read back");
        let broken = text.replacen("\"area\": 150.0,", "\"area\": 150.0,,", 1);
        let line = broken
            .lines()
            .position(|l| l.contains(",,"))
            .expect("broken line")
            + 1;
        std::fs::write(&path, broken).expect("write");
        let message = load_dataset(dir.path()).expect_err("malformed").to_string();
        assert!(
            message.contains(&format!("annotations.json: malformed JSON at line {line},")),
            "{message}"
        );
    }

    #[test]
    fn missing_field_and_missing_file_are_errors() {
        let mut value = valid();
        value["annotations"][0]
            .as_object_mut()
            .expect("object")
            .remove("visibility");
        assert!(error_of(&value).contains("missing field `visibility`"));
        let empty = tempfile::tempdir().expect("temporary folder");
        let message = load_dataset(empty.path()).expect_err("no file").to_string();
        assert!(message.contains("annotations.json"), "{message}");
    }

    #[test]
    fn duplicate_ids_are_rejected() {
        let mut value = valid();
        value["annotations"][1]["id"] = json!(10);
        assert!(error_of(&value).contains("annotation 10: duplicate annotation id"));
        let mut value = valid();
        value["images"][1]["id"] = json!(1);
        assert!(error_of(&value).contains("image 1: duplicate image id"));
    }
}
