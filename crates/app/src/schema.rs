//! The files detr-pose writes for a robot, one versioned schema per kind, each with a `"schema"`
//! field naming its kind and version:
//!
//! - a pick list ([`PickList`], `detr-pose/pick-list/v1`): one image's detections in pick order, as
//!   `predict` writes `<stem>.json` and the service answers `/v1/detect`;
//! - a pose list ([`PoseList`], `detr-pose/poses/v1`): the same detections with their 6DoF poses, as
//!   `pose3d --json` prints and the service answers `/v1/pose`.
//!
//! Prediction files (what `eval` scores) are COCO results arrays of [`Detection`], read by
//! `detr_pose_eval::read_predictions`; [`read_pick_list`] and [`detections_of_image`] read either kind
//! for stage 2.

use std::path::Path;

use detr_pose_dataset::Detection;
use detr_pose_model::infer::flip_tta::TestTimeAugmentation;
use detr_pose_model::infer::postprocess::{PostProcessConfig, widen};
use detr_pose_pose3d::{Camera, ObjectPose};
use serde::{Deserialize, Serialize};

use crate::predictor::PosedDetection;

/// The `schema` of a pick list.
pub const PICK_LIST_SCHEMA: &str = "detr-pose/pick-list/v1";
/// The `schema` of a pose list.
pub const POSE_LIST_SCHEMA: &str = "detr-pose/poses/v1";

/// One entry of a pick list: a detection in pixels of the image, with its class name and the box
/// and angle in the forms a robot program wants.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PickEntry {
    /// Class name (the model's class table).
    pub category: String,
    /// Category id.
    pub category_id: u64,
    /// Probability of the class, in [0, 1].
    pub score: f64,
    /// COCO box `[x, y, w, h]`: top-left corner and size, pixels.
    pub bbox_xywh_px: [f64; 4],
    /// The same box as `[x0, y0, x1, y1]`, pixels.
    pub bbox_xyxy_px: [f64; 4],
    /// Unit long-axis vector `[dx, dy]` (x right, y down; bottles base -> neck); `None` without a
    /// rotation head.
    pub rotation: Option<[f64; 2]>,
    /// `atan2(dy, dx)` in degrees, (-180, 180]: 0 = pointing right, 90 = pointing down.
    pub angle_deg: Option<f64>,
    /// Predicted visible fraction in [0, 1]; `None` without a visibility head.
    pub visibility: Option<f64>,
    /// Confidence in [0, 1] that `rotation` points base -> neck rather than the other way (0.5:
    /// either), from a model with the polarity head; meaningful for classes with a direction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polarity: Option<f64>,
    /// The model query it came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query: Option<usize>,
}

impl PickEntry {
    /// The entry of `detection`, named `category`.
    pub fn new(detection: &Detection, category: String) -> Self {
        Self {
            category,
            category_id: detection.category_id,
            score: detection.score,
            bbox_xywh_px: detection.bbox,
            // x + w in f64 carries the sum's rounding noise; the corners are f32 values at heart.
            bbox_xyxy_px: detection.bbox_xyxy().map(|v| widen(v as f32)),
            rotation: detection.rotation,
            angle_deg: detection.angle_deg(),
            visibility: detection.visibility,
            polarity: detection.polarity,
            query: detection.query,
        }
    }

    /// Back to a [`Detection`] of image `image_id`.
    pub fn detection(&self, image_id: u64) -> Detection {
        Detection {
            image_id,
            category_id: self.category_id,
            bbox: self.bbox_xywh_px,
            score: self.score,
            rotation: self.rotation,
            visibility: self.visibility,
            polarity: self.polarity,
            probs: None,
            query: self.query,
        }
    }
}

/// One image's pick list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PickList {
    /// [`PICK_LIST_SCHEMA`] (empty in pick lists written before the field).
    #[serde(default)]
    pub schema: String,
    /// The image, as named by the caller.
    pub image: String,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// The weights that made it (empty in pick lists written before the field).
    #[serde(default)]
    pub model: String,
    /// Detections scored at or below this were dropped.
    pub score_threshold: f64,
    /// Detections overlapping a better one above this IoU were dropped; `None`: none were.
    #[serde(default)]
    pub duplicate_iou: Option<f64>,
    /// Detections predicted less visible than this were dropped; absent: none were for visibility.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_visibility: Option<f64>,
    /// Detections whose heading confidence is under this were dropped; absent: none were for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_heading: Option<f64>,
    /// The test-time augmentation the detections came from (`none`, `flip`, `flip4`).
    pub tta: String,
    /// In pick order: score times predicted visibility times heading confidence, highest first.
    pub detections: Vec<PickEntry>,
}

impl PickList {
    /// The pick list of `detections` (in pick order) found in an image `width` x `height` named
    /// `image` by the weights named `model` under `postprocess` and `tta`; `name` names each class.
    pub fn new(
        image: String,
        [width, height]: [usize; 2],
        model: String,
        postprocess: &PostProcessConfig,
        tta: TestTimeAugmentation,
        detections: &[Detection],
        name: impl Fn(u64) -> String,
    ) -> Self {
        Self {
            schema: PICK_LIST_SCHEMA.to_string(),
            image,
            width,
            height,
            model,
            score_threshold: widen(postprocess.score_threshold),
            duplicate_iou: postprocess.duplicate_iou.map(widen),
            min_visibility: postprocess.min_visibility.map(widen),
            min_heading: postprocess.min_heading.map(widen),
            tta: tta.name().to_string(),
            detections: detections
                .iter()
                .map(|d| PickEntry::new(d, name(d.category_id)))
                .collect(),
        }
    }
}

/// One detection and its 6DoF pose, as a pose list holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PosedEntry {
    /// The detection.
    #[serde(flatten)]
    pub pick: PickEntry,
    /// Stage 2's status and, on success, the object -> camera pose.
    #[serde(flatten)]
    pub pose: ObjectPose,
    /// Wall time of the estimate, milliseconds.
    pub ms: f64,
}

/// One image's detections with their 6DoF poses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseList {
    /// [`POSE_LIST_SCHEMA`].
    pub schema: String,
    /// The RGB image.
    pub image: String,
    /// The depth image.
    pub depth: String,
    /// The camera the depth was read with.
    pub camera: Camera,
    /// The posed detections, in the order they came.
    pub objects: Vec<PosedEntry>,
}

impl PoseList {
    /// A pose list of `objects`, each named by `name`.
    pub fn new(
        image: String,
        depth: String,
        camera: Camera,
        objects: &[PosedDetection],
        name: impl Fn(u64) -> String,
    ) -> Self {
        Self {
            schema: POSE_LIST_SCHEMA.to_string(),
            image,
            depth,
            camera,
            objects: objects
                .iter()
                .map(|o| PosedEntry {
                    pick: PickEntry::new(&o.detection, name(o.detection.category_id)),
                    pose: o.pose.clone(),
                    ms: o.ms,
                })
                .collect(),
        }
    }
}

/// Why a detections file could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    /// Unreadable.
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Not JSON, or neither kind.
    #[error("{}: {problem}", path.display())]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        problem: String,
    },
}

/// Reads `path` as a pick list; `None` when it is a JSON array instead (a prediction file, which the
/// caller reads with `detr_pose_eval::read_predictions` and narrows with [`detections_of_image`]).
pub fn read_pick_list(path: &Path) -> Result<Option<PickList>, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| ReadError::Format {
        path: path.to_path_buf(),
        problem: format!("not JSON: {e}"),
    })?;
    if value.is_array() {
        return Ok(None);
    }
    serde_json::from_value::<PickList>(value)
        .map(Some)
        .map_err(|e| ReadError::Format {
            path: path.to_path_buf(),
            problem: format!(
                "neither a prediction file (array) nor a pick list (object with detections): {e}"
            ),
        })
}

/// The detections of image `wanted` (or of the only image) among `predictions`.
pub fn detections_of_image(
    path: &Path,
    predictions: Vec<Detection>,
    wanted: Option<u64>,
) -> Result<Vec<Detection>, ReadError> {
    let mut ids: Vec<u64> = predictions.iter().map(|p| p.image_id).collect();
    ids.sort_unstable();
    ids.dedup();
    let wanted = match (wanted, ids.as_slice()) {
        (Some(id), _) => id,
        (None, [only]) => *only,
        (None, []) => return Ok(Vec::new()),
        (None, _) => {
            return Err(ReadError::Format {
                path: path.to_path_buf(),
                problem: format!(
                    "holds detections of {} images; say which image id to use",
                    ids.len()
                ),
            });
        }
    };
    Ok(predictions
        .into_iter()
        .filter(|p| p.image_id == wanted)
        .collect())
}

/// The detections of a pick list, checked to carry directions (stage 2 needs them).
pub fn pick_list_detections(path: &Path, list: &PickList) -> Result<Vec<Detection>, ReadError> {
    list.detections
        .iter()
        .enumerate()
        .map(|(index, entry)| {
            if entry.rotation.is_none() {
                return Err(ReadError::Format {
                    path: path.to_path_buf(),
                    problem: format!(
                        "detection {index} has no rotation (model without a rotation head)"
                    ),
                });
            }
            Ok(entry.detection(0))
        })
        .collect()
}
