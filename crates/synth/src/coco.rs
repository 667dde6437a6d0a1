//! The COCO+pose annotations.json writer: the file's types (docs/design.md "Dataset on disk") and how one
//! image's annotations are made from [`ObjectAnnotation`]s.
//!
//! Images are numbered by their dataset index: image `i` has id `i` and the files
//! `images/{i:06}.png` and `depth/{i:06}.png`; annotation ids count from 1 over the images in index
//! order, so a dataset merged from shards numbers them exactly as one run does.

use detr_pose_dataset::classes::CategoryIds;
use serde::{Deserialize, Serialize};

use crate::annotate::ObjectAnnotation;
use crate::scene::{Intrinsics, ObjectClass, Symmetry};

/// Depth PNG scale: millimetres = raw value * `DEPTH_SCALE` (0.1 mm steps, up to 6.5535 m).
pub const DEPTH_SCALE: f32 = 0.1;

/// `camera.json` and each image's `camera`: pinhole intrinsics (OpenCV pixel convention, pixels)
/// and the depth PNG scale.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraJson {
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Millimetres = depth PNG value * `depth_scale`.
    pub depth_scale: f32,
}

impl CameraJson {
    /// The camera of `intrinsics` with [`DEPTH_SCALE`].
    pub fn from_intrinsics(intrinsics: &Intrinsics) -> CameraJson {
        CameraJson {
            fx: intrinsics.fx,
            fy: intrinsics.fy,
            cx: intrinsics.cx,
            cy: intrinsics.cy,
            width: intrinsics.width,
            height: intrinsics.height,
            depth_scale: DEPTH_SCALE,
        }
    }
}

/// One entry of `images`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoImage {
    /// Image id = dataset index.
    pub id: u64,
    /// RGB file relative to the dataset folder (`images/000000.png`).
    pub file_name: String,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Depth file relative to the dataset folder (`depth/000000.png`).
    pub depth_file: String,
    /// This image's camera (the intrinsics vary between images).
    pub camera: CameraJson,
    /// Objects in the scene, annotated or not (fully hidden ones are not; see [`crate::annotate`]).
    pub num_objects: u32,
}

/// COCO compressed RLE.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rle {
    /// `[height, width]`.
    pub size: [u32; 2],
    /// The compressed string (pycocotools `rleToString`).
    pub counts: String,
}

/// `pose`: object -> OpenCV camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseJson {
    /// Rotation, row-major.
    #[serde(rename = "R")]
    pub r: [f32; 9],
    /// Translation, metres.
    pub t: [f32; 3],
}

/// One entry of `annotations`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoAnnotation {
    /// Annotation id (from 1, over the images in index order).
    pub id: u64,
    /// Image id.
    pub image_id: u64,
    /// Category id (bottle 1, can 2, box 3; COCO's 44, 47, 84 with `--category-ids coco`).
    pub category_id: u32,
    /// Box `[x, y, w, h]`, pixels: amodal (the whole silhouette, clipped to the image; the
    /// default) or modal (the visible pixels', as BlenderProc's COCO writer has it), as the
    /// dataset's `generate --bbox` says.
    pub bbox: [u32; 4],
    /// Visible pixel count.
    pub area: u64,
    /// Always 0.
    pub iscrowd: u8,
    /// The visible mask.
    pub segmentation: Rle,
    /// Unit long-axis direction in the image (x right, y down); bottles base -> neck.
    pub rotation: [f32; 2],
    /// Projected axis length, pixels.
    pub axis_px: f32,
    /// Visible pixels / pixels of the object alone on an extended canvas, in [0, 1].
    pub visibility: f32,
    /// Object -> OpenCV camera.
    pub pose: PoseJson,
}

/// One entry of `categories`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoCategory {
    /// Category id.
    pub id: u32,
    /// Name (`bottle`, `can`, `box`).
    pub name: String,
    /// Always `object`.
    pub supercategory: String,
    /// Symmetry of the direction.
    pub symmetry: Symmetry,
}

/// The whole annotations.json.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoDataset {
    /// Images in index order.
    pub images: Vec<CocoImage>,
    /// Annotations in image order, then object order.
    pub annotations: Vec<CocoAnnotation>,
    /// The categories asked for, in id order.
    pub categories: Vec<CocoCategory>,
}

/// Which box an annotation's `bbox` is (`generate --bbox`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoxKind {
    /// The whole silhouette's box, hidden parts included, clipped to the image (ours; what a
    /// grasp needs: the object's extent).
    #[default]
    Amodal,
    /// The box of the visible pixels (BlenderProc's COCO writer, whose renderer family the paper
    /// used).
    Modal,
}

impl BoxKind {
    /// Whether this is the default (for `skip_serializing_if`).
    pub fn is_amodal(&self) -> bool {
        *self == Self::Amodal
    }
}

/// The categories of `classes` under the numbering `ids`, in id order.
pub fn categories(classes: &[ObjectClass], ids: CategoryIds) -> Vec<CocoCategory> {
    let mut classes = classes.to_vec();
    classes.sort_by_key(|c| c.category_id_in(ids));
    classes.dedup();
    classes
        .into_iter()
        .map(|class| CocoCategory {
            id: class.category_id_in(ids),
            name: class.name().to_string(),
            supercategory: detr_pose_dataset::classes::SUPERCATEGORY.to_string(),
            symmetry: class.symmetry(),
        })
        .collect()
}

/// File name of image `index` relative to the dataset folder.
pub fn image_file(index: u64) -> String {
    format!("images/{index:06}.png")
}

/// Depth file name of image `index` relative to the dataset folder.
pub fn depth_file(index: u64) -> String {
    format!("depth/{index:06}.png")
}

/// The image entry of image `index`.
pub fn image_entry(index: u64, intrinsics: &Intrinsics, num_objects: usize) -> CocoImage {
    CocoImage {
        id: index,
        file_name: image_file(index),
        width: intrinsics.width,
        height: intrinsics.height,
        depth_file: depth_file(index),
        camera: CameraJson::from_intrinsics(intrinsics),
        num_objects: num_objects as u32,
    }
}

/// The annotations of image `index` (ids 0: [`number_annotations`] sets them), objects that COCO
/// keeps only ([`ObjectAnnotation::in_coco`]), with category ids under `ids` and boxes of `kind`.
pub fn image_annotations(
    index: u64,
    intrinsics: &Intrinsics,
    objects: &[ObjectAnnotation],
    ids: CategoryIds,
    kind: BoxKind,
) -> Vec<CocoAnnotation> {
    objects
        .iter()
        .filter(|o| o.in_coco())
        .map(|o| CocoAnnotation {
            id: 0,
            image_id: index,
            category_id: o.class.category_id_in(ids),
            bbox: match kind {
                BoxKind::Amodal => o.bbox.expect("in_coco implies a box"),
                // in_coco needs visible pixels, so the visible box exists.
                BoxKind::Modal => o.bbox_visib.expect("in_coco implies visible pixels"),
            },
            area: o.px_count_visib,
            iscrowd: 0,
            segmentation: Rle {
                size: [intrinsics.height, intrinsics.width],
                counts: crate::rle::counts_to_string(&o.visible_counts),
            },
            rotation: o.rotation,
            axis_px: o.axis_px,
            visibility: o.visibility,
            pose: PoseJson {
                r: o.camera_r_object,
                t: o.camera_t_object_m,
            },
        })
        .collect()
}

/// Numbers annotation ids from 1 in the given order.
pub fn number_annotations(annotations: &mut [CocoAnnotation]) {
    for (i, a) in annotations.iter_mut().enumerate() {
        a.id = i as u64 + 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categories_are_sorted_with_symmetry() {
        let c = categories(
            &[ObjectClass::Can, ObjectClass::Bottle, ObjectClass::Can],
            CategoryIds::Own,
        );
        assert_eq!(c.len(), 2);
        assert_eq!(
            (c[0].id, c[0].name.as_str(), c[0].symmetry),
            (1, "bottle", Symmetry::None)
        );
        assert_eq!(
            (c[1].id, c[1].name.as_str(), c[1].symmetry),
            (2, "can", Symmetry::Flip)
        );
        let json = serde_json::to_string(&c[1]).expect("serialises");
        assert_eq!(
            json,
            r#"{"id":2,"name":"can","supercategory":"object","symmetry":"flip"}"#
        );
    }

    #[test]
    fn pose_serialises_with_capital_r() {
        let p = PoseJson {
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            t: [0.0, 0.5, 1.25],
        };
        let json = serde_json::to_string(&p).expect("serialises");
        assert_eq!(
            json,
            r#"{"R":[1.0,0.0,0.0,0.0,1.0,0.0,0.0,0.0,1.0],"t":[0.0,0.5,1.25]}"#
        );
    }
}
