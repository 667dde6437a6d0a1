//! The prediction file: COCO results plus the pose fields, its reader, writer and validation.
//!
//! A prediction file is a JSON array of detections, the COCO results format with extra keys:
//!
//! ```json
//! [{"image_id": 1, "category_id": 2, "bbox": [x, y, w, h], "score": 0.97,
//!   "rotation": [dx, dy], "visibility": 0.81, "probs": [p0, p1, p2, p3, p_no_object]}]
//! ```
//!
//! - `image_id`, `category_id`, `bbox` (pixels, top-left x, y, width, height), `score`: COCO results, so
//!   pycocotools and hotcoco read the file as it is;
//! - `rotation`: the predicted long-axis vector, image axes (x right, y down); need not be unit length
//!   (only its direction is scored); required;
//! - `visibility`: predicted visible fraction, in [0, 1] for our default models (a model with the
//!   paper's unnormalised visibility, `visibility_activation = none`, can leave that range, and its
//!   scores are taken as they are, within [`MAX_COORDINATE`]); optional (a method without a visibility estimate,
//!   such as the PCA baseline, leaves it out, and the visibility metrics and Fig. 6 are then empty);
//! - `probs`: optional full class distribution of the query, `num_classes + 1` numbers indexed by category
//!   id (index 0 unused, as in DETR), the last being no-object; when absent, the matcher and the class error
//!   use `score` for `category_id`, `1 - score` for no-object and 0 for the other classes.
//!
//! For the paper's metrics (Hungarian matching over every query) a model's file holds every query of
//! every image with its `probs`; for COCO AP it may hold fewer (at most 100 per image are scored).

use std::path::Path;

use detr_pose_dataset::coco::Dataset;
use detr_pose_dataset::detection::heading_confidence_of_logit;
use serde::Deserialize;

use crate::error::EvalError;

pub use detr_pose_dataset::Detection;

/// Reads a prediction file (a JSON array of [`Detection`]).
///
/// # Errors
/// [`EvalError::Io`] when unreadable, [`EvalError::Json`] (with line and column) when malformed.
pub fn read_predictions(path: &Path) -> Result<Vec<Detection>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let records: Vec<Record> =
        serde_json::from_str(&text).map_err(|e| EvalError::json(path, &e))?;
    Ok(records.into_iter().map(Detection::from).collect())
}

/// One entry of a prediction file as read: a [`Detection`] whose `rotation` is required (every
/// method scored here predicts a direction; the PCA baseline too).
#[derive(Deserialize)]
struct Record {
    image_id: u64,
    category_id: u64,
    bbox: [f64; 4],
    score: f64,
    rotation: [f64; 2],
    #[serde(default)]
    visibility: Option<f64>,
    #[serde(default)]
    polarity: Option<f64>,
    #[serde(default)]
    probs: Option<Vec<f64>>,
    #[serde(default)]
    query: Option<usize>,
}

impl From<Record> for Detection {
    fn from(r: Record) -> Self {
        Detection {
            image_id: r.image_id,
            category_id: r.category_id,
            bbox: r.bbox,
            score: r.score,
            rotation: Some(r.rotation),
            visibility: r.visibility,
            polarity: r.polarity,
            probs: r.probs,
            query: r.query,
        }
    }
}

/// Writes detections as a prediction file, through a temporary name renamed into place.
///
/// # Errors
/// [`EvalError::Io`] when the file cannot be written.
pub fn write_predictions(path: &Path, detections: &[Detection]) -> Result<(), EvalError> {
    let text = serde_json::to_string(detections).expect("detections always serialise");
    write_atomic(path, text.as_bytes())
}

/// Writes `bytes` to `path` through a temporary file and a rename, so no partial file is left
/// behind ([`detr_pose_fsio::write_atomic`]).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    detr_pose_fsio::write_atomic(path, bytes).map_err(|e| EvalError::io(&e.path, e.source))
}

/// [`validate_detections`] with the class count the detections imply: the model's (their `probs`'
/// length less one, so a model trained on bottle, can and box scores a bottle-and-can dataset with
/// its full distribution), else the dataset's ids. Returns that count. Every command that scores a
/// prediction file against a dataset calls this first (`eval`, `pose3d-eval`).
///
/// # Errors
/// [`EvalError::Detection`] for the first detection that breaks a rule.
pub fn validate_against_dataset(
    path: &Path,
    detections: &[Detection],
    dataset: &Dataset,
) -> Result<usize, EvalError> {
    let num_classes = detections
        .iter()
        .find_map(|d| d.probs.as_ref().map(|p| p.len().saturating_sub(1)))
        .unwrap_or(dataset.max_category_id() as usize + 1);
    validate_detections(path, detections, dataset, num_classes)?;
    Ok(num_classes)
}

/// Largest magnitude a box coordinate (pixels) or a rotation component may have: far beyond any
/// image, and small enough that the matcher's f32 costs (box L1 times 5, areas) stay finite. A
/// file with 1e308 passed the finiteness check in f64 and then failed in the matcher as an
/// infinite cost that named no file (found by the property test of the readers).
pub const MAX_COORDINATE: f64 = 1e9;

/// Checks detections against the dataset: known image and category, finite numbers (box and
/// rotation within [`MAX_COORDINATE`]), non-negative box size, `score`, `polarity` and `probs` in
/// [0, 1], `visibility` finite within [`MAX_COORDINATE`] (unnormalised models leave [0, 1]), `probs` of length `num_classes + 1`. `path` names the source in errors.
///
/// # Errors
/// [`EvalError::Detection`] for the first detection that breaks a rule.
pub fn validate_detections(
    path: &Path,
    detections: &[Detection],
    dataset: &Dataset,
    num_classes: usize,
) -> Result<(), EvalError> {
    for (index, det) in detections.iter().enumerate() {
        let fail = |problem: String| EvalError::Detection {
            path: path.to_path_buf(),
            index,
            problem,
        };
        if dataset.image(det.image_id).is_none() {
            return Err(fail(format!(
                "image_id {} is not in the dataset",
                det.image_id
            )));
        }
        if dataset.category(det.category_id).is_none() {
            return Err(fail(format!("unknown category_id {}", det.category_id)));
        }
        let Some(rotation) = &det.rotation else {
            return Err(fail(
                "no rotation (a prediction file needs one per detection)".into(),
            ));
        };
        let numbers = det.bbox.iter().chain(rotation).chain([&det.score]);
        if numbers.into_iter().any(|v| !v.is_finite()) {
            return Err(fail("bbox, rotation or score is not finite".into()));
        }
        if det
            .bbox
            .iter()
            .chain(rotation)
            .any(|v| v.abs() > MAX_COORDINATE)
        {
            return Err(fail(format!(
                "bbox {:?} or rotation {rotation:?} has a value beyond {MAX_COORDINATE:e}",
                det.bbox
            )));
        }
        if det.bbox[2] < 0.0 || det.bbox[3] < 0.0 {
            return Err(fail(format!("bbox {:?} has a negative size", det.bbox)));
        }
        if !(0.0..=1.0).contains(&det.score) {
            return Err(fail(format!("score {} is outside [0, 1]", det.score)));
        }
        // A model with the paper's unnormalised visibility (`visibility_activation = none`) scores
        // outside [0, 1]; such scores are kept as they are, only absurd ones refused.
        if let Some(v) = det.visibility
            && !(v.is_finite() && v.abs() <= MAX_COORDINATE)
        {
            return Err(fail(format!(
                "visibility {v} is not a finite number within {MAX_COORDINATE:e}"
            )));
        }
        if let Some(p) = det.polarity
            && !(p.is_finite() && (0.0..=1.0).contains(&p))
        {
            return Err(fail(format!("polarity {p} is outside [0, 1]")));
        }
        if let Some(probs) = &det.probs {
            if probs.len() != num_classes + 1 {
                return Err(fail(format!(
                    "probs has {} values, expected num_classes + 1 = {}",
                    probs.len(),
                    num_classes + 1
                )));
            }
            if probs
                .iter()
                .any(|p| !(p.is_finite() && (0.0..=1.0).contains(p)))
            {
                return Err(fail("probs has a value outside [0, 1]".into()));
            }
        }
    }
    Ok(())
}

/// One image's raw network outputs, row-major `f32` as `detr-pose forward` writes them.
#[derive(Debug, Clone, Copy)]
pub struct RawOutputs<'a> {
    /// `[queries, num_classes + 1]` class logits, last = no object.
    pub logits: &'a [f32],
    /// `[queries, 4]` boxes (cx, cy, w, h) normalised to [0, 1] by the unpadded image size.
    pub boxes: &'a [f32],
    /// `[queries, 2]` raw rotation vectors (image axes), when the model has the head.
    pub rotation: Option<&'a [f32]>,
    /// `[queries]` (or `[queries, 1]`) visibility in [0, 1], when the model has the head.
    pub visibility: Option<&'a [f32]>,
    /// `[queries]` the polarity head's `|logit|` (the confidence of the direction's sign is its
    /// sigmoid), when the model has the head.
    pub polarity: Option<&'a [f32]>,
}

/// Every query of one image as a [`Detection`] (what `eval --weights` scores): `probs` = softmax of the
/// logits, `category_id` = the most probable of `category_ids` (class index = category id, so DETR's
/// unused index 0 and the no-object column never win),
/// `score` = its probability, `bbox` = the box scaled to `width` x `height` pixels, `rotation` as given
/// (`[1, 0]` without the head; its length is a single-vector head's heading confidence,
/// [`Detection::heading_confidence`]), `visibility` as given, `polarity` the sigmoid of the polarity
/// head's `|logit|`. Panics when the slices disagree on `queries`
/// (the caller's shapes are the model's own).
pub fn detections_from_raw(
    image_id: u64,
    width: u32,
    height: u32,
    raw: &RawOutputs<'_>,
    category_ids: &[u64],
) -> Vec<Detection> {
    let queries = raw.boxes.len() / 4;
    assert_eq!(raw.boxes.len(), queries * 4, "boxes must be [queries, 4]");
    let classes = raw.logits.len().checked_div(queries).unwrap_or(0);
    assert_eq!(
        raw.logits.len(),
        queries * classes,
        "logits must be [queries, classes + 1]"
    );
    assert!(
        queries == 0 || classes >= 2,
        "logits need a class and the no-object column"
    );
    let (w, h) = (f64::from(width), f64::from(height));
    (0..queries)
        .map(|q| {
            let logits = &raw.logits[q * classes..(q + 1) * classes];
            let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let exp: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
            let total: f64 = exp.iter().sum();
            let probs: Vec<f64> = exp.iter().map(|e| e / total).collect();
            let (category, score) = category_ids
                .iter()
                .filter(|&&c| (c as usize) < classes - 1)
                .map(|&c| (c, probs[c as usize]))
                .fold((0, f64::NEG_INFINITY), |best, (c, p)| {
                    if p > best.1 { (c, p) } else { best }
                });
            let b = &raw.boxes[q * 4..q * 4 + 4];
            let (cx, cy, bw, bh) = (
                f64::from(b[0]) * w,
                f64::from(b[1]) * h,
                f64::from(b[2]) * w,
                f64::from(b[3]) * h,
            );
            Detection {
                image_id,
                category_id: category,
                bbox: [cx - bw / 2.0, cy - bh / 2.0, bw, bh],
                score,
                rotation: Some(raw.rotation.map_or([1.0, 0.0], |r| {
                    [f64::from(r[q * 2]), f64::from(r[q * 2 + 1])]
                })),
                visibility: raw.visibility.map(|v| f64::from(v[q])),
                polarity: raw
                    .polarity
                    .map(|l| heading_confidence_of_logit(f64::from(l[q]))),
                probs: Some(probs),
                query: Some(q),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_every_field_and_omits_absent_ones() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("predictions.json");
        let dets = vec![
            Detection {
                image_id: 3,
                category_id: 2,
                bbox: [1.0, 2.0, 3.0, 4.0],
                score: 0.5,
                rotation: Some([0.0, 1.0]),
                visibility: Some(0.25),
                polarity: None,
                probs: Some(vec![0.0, 0.1, 0.5, 0.1, 0.3]),
                query: None,
            },
            Detection {
                image_id: 3,
                category_id: 1,
                bbox: [0.0, 0.0, 1.0, 1.0],
                score: 0.9,
                rotation: Some([1.0, 0.0]),
                visibility: None,
                polarity: None,
                probs: None,
                query: None,
            },
        ];
        write_predictions(&path, &dets).expect("write");
        let text = std::fs::read_to_string(&path).expect("read");
        assert_eq!(text.matches("visibility").count(), 1);
        assert_eq!(read_predictions(&path).expect("read back"), dets);
        assert!(!dir.path().join(".predictions.json.tmp").exists());
    }

    #[test]
    fn class_probs_from_score_when_absent() {
        let det = Detection {
            image_id: 1,
            category_id: 2,
            bbox: [0.0; 4],
            score: 0.8,
            rotation: Some([1.0, 0.0]),
            visibility: None,
            polarity: None,
            probs: None,
            query: None,
        };
        let probs = det.class_probs(4);
        assert_eq!(probs.len(), 5);
        assert!((probs[2] - 0.8).abs() < 1e-12 && (probs[4] - 0.2).abs() < 1e-12);
        assert_eq!(probs[1], 0.0);
        assert_eq!(det.center_px(), [0.0, 0.0]);
    }

    #[test]
    fn malformed_file_names_file_and_line() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("bad.json");
        std::fs::write(&path, "[\n{\"image_id\": 1,\n \"bbox\": oops}]").expect("write");
        let message = read_predictions(&path).expect_err("malformed").to_string();
        assert!(
            message.contains("bad.json: malformed JSON at line 3"),
            "{message}"
        );
        std::fs::write(
            &path,
            "[{\"image_id\": 1, \"category_id\": 1, \"bbox\": [0,0,1,1], \"score\": 1}]",
        )
        .expect("write");
        let message = read_predictions(&path)
            .expect_err("no rotation")
            .to_string();
        assert!(message.contains("missing field `rotation`"), "{message}");
    }

    #[test]
    fn raw_outputs_become_one_detection_per_query() {
        // two queries, classes 0..=3 + no object; query 0 is a can, query 1 mostly no object
        #[rustfmt::skip]
        let logits = [
            0.0, 0.0, 2.0f32.ln() + 1.0, 1.0, 0.0,
            2.0, 0.0, 0.0, 1.0, 3.0,
        ];
        let boxes = [0.5, 0.25, 0.2, 0.1, 0.1, 0.1, 0.05, 0.05];
        let rotation = [0.0, -2.0, 1.0, 1.0];
        let visibility = [0.7, 0.2];
        let raw = RawOutputs {
            logits: &logits,
            boxes: &boxes,
            rotation: Some(&rotation),
            visibility: Some(&visibility),
            polarity: None,
        };
        let dets = detections_from_raw(5, 200, 100, &raw, &[1, 2, 3]);
        assert_eq!(dets.len(), 2);
        let can = &dets[0];
        assert_eq!((can.image_id, can.category_id), (5, 2));
        // exp: 1, 1, 2e, e, 1 -> p(can) = 2e / (3 + 3e)
        let e = std::f64::consts::E;
        assert!((can.score - 2.0 * e / (3.0 + 3.0 * e)).abs() < 1e-6);
        let probs = can.probs.as_ref().expect("probs");
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        for (got, want) in can.bbox.iter().zip([80.0, 20.0, 40.0, 10.0]) {
            assert!((got - want).abs() < 1e-4, "{:?}", can.bbox);
        }
        assert_eq!(can.rotation, Some([0.0, -2.0]));
        assert!((can.visibility.expect("visibility") - 0.7).abs() < 1e-6);
        assert_eq!(
            dets[1].category_id, 3,
            "argmax over categories, never no-object"
        );
        // Without the polarity head the raw length is the heading's confidence; with it, the
        // sigmoid of its |logit|.
        assert_eq!(can.polarity, None);
        assert_eq!(dets[1].heading_confidence(), Some(1.0));
        let polarity = [0.0, 2.0];
        let with_head = RawOutputs {
            polarity: Some(&polarity),
            ..raw
        };
        let dets = detections_from_raw(5, 200, 100, &with_head, &[1, 2, 3]);
        assert_eq!(dets[0].polarity, Some(0.5));
        assert!((dets[1].polarity.expect("the head's") - 0.880_797).abs() < 1e-6);
    }
}
