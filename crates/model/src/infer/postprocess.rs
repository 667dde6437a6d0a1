//! Post-processing: the network's raw outputs -> detections in pixels of the original image, as DETR's
//! `PostProcess` (`models/detr.py`) plus the two pose heads.
//!
//! Per query: softmax over the `num_classes + 1` logits, the no-object column dropped, score = the
//! largest remaining probability and label = its index (the category id: class index = category id);
//! box (cx, cy, w, h), normalised by the unpadded network input, scaled by the original image size to
//! (x0, y0, x1, y1) and COCO (x, y, w, h) pixels (not clipped, as DETR); rotation normalised to a unit
//! vector (as `F.normalize`, eps 1e-12: a zero vector stays zero); visibility as predicted; `polarity`
//! the confidence of the direction's sign, from the polarity head or, for a single-vector head, from
//! the raw vector's length before it is normalised
//! ([`detr_pose_dataset::detection::heading_confidence_of_length`]). What DETR does not do: a score
//! threshold, and the detections sorted in pick order (score times predicted visibility times the
//! heading confidence, highest first: [`Detection::pick_priority`]), and, when
//! asked, duplicates suppressed: a detection whose box overlaps a higher-scored one's by more than
//! `duplicate_iou` is dropped, whatever the two classes (one physical object, two queries).

use burn::prelude::*;
use serde::{Deserialize, Serialize};

pub use detr_pose_dataset::Detection;
use detr_pose_dataset::detection::{heading_confidence_of_length, heading_confidence_of_logit};

use crate::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use crate::nn::detr::DetrPoseOutput;

/// Smallest norm the rotation vector is divided by (`F.normalize`'s eps).
const NORMALIZE_EPS: f32 = 1e-12;

/// Post-processing settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PostProcessConfig {
    /// Detections with a score at or below this are dropped; 0.7 as DETR's demo notebook.
    pub score_threshold: f32,
    /// Drop a detection whose box IoU with a higher-scored kept one is above this (any classes);
    /// `None` keeps every detection, as DETR, whose set loss is meant to make this needless.
    #[serde(default)]
    pub duplicate_iou: Option<f32>,
    /// Drop a detection whose predicted visibility is under this (the paper's Fig. 7 keeps those at
    /// 0.99 and above); `None` keeps every one. A detection without a visibility does not pass.
    #[serde(default)]
    pub min_visibility: Option<f32>,
    /// Drop a detection whose heading confidence ([`Detection::heading_confidence`], the pick
    /// list's `polarity`) is under this; `None` keeps every one. A detection without a direction
    /// does not pass.
    #[serde(default)]
    pub min_heading: Option<f32>,
}

impl Default for PostProcessConfig {
    /// Score threshold 0.7, no duplicate suppression.
    fn default() -> Self {
        Self {
            score_threshold: 0.7,
            duplicate_iou: None,
            min_visibility: None,
            min_heading: None,
        }
    }
}

/// The duplicate IoU `predict` and `pose3d` use by default. Real objects rarely overlap this much: in
/// the `lite` validation set (200 bins, 4508 objects) 0.7 % of the ground-truth boxes overlap another
/// by more than 0.7, while 26 % of the shipped model's detections above score 0.7 overlap a
/// higher-scored one by more than 0.6, and 47 of the 200 pick lists had a duplicate in their top 3.
pub const PICK_DUPLICATE_IOU: f32 = 0.7;

/// One image's raw predictions as plain arrays (row-major), the input of [`postprocess`].
#[derive(Debug, Clone, PartialEq)]
pub struct RawPredictions {
    /// Number of queries `Q`.
    pub queries: usize,
    /// `num_classes + 1` (the last column = no object).
    pub classes_with_no_object: usize,
    /// `[Q, num_classes + 1]` class logits.
    pub logits: Vec<f32>,
    /// `[Q, 4]` boxes (cx, cy, w, h) in [0, 1] of the unpadded network input.
    pub boxes: Vec<f32>,
    /// `[Q, 2]` raw long-axis vectors (image axes, x right, y down); `None` without the head.
    pub rotation: Option<Vec<f32>>,
    /// `[Q]` visibility in [0, 1]; `None` without the head.
    pub visibility: Option<Vec<f32>>,
    /// `[Q]` logit that `rotation` points at the object's head (the polarity head's `|l|`, >= 0, for
    /// one view; a mean over views can be lower); `None` without the polarity head.
    pub polarity: Option<Vec<f32>>,
}

/// Reads a `[batch, queries, k]` tensor into host memory, image by image.
fn per_image(tensor: &Tensor<3>) -> Vec<Vec<f32>> {
    let [batch, queries, width] = tensor.dims();
    let values = tensor
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("a float tensor converts to f32");
    (0..batch)
        .map(|b| values[b * queries * width..(b + 1) * queries * width].to_vec())
        .collect()
}

impl RawPredictions {
    /// Splits the final layer of a network output into one [`RawPredictions`] per image.
    pub fn from_output(output: &DetrPoseOutput) -> Vec<RawPredictions> {
        let [batch, queries, classes_with_no_object] = output.logits.dims();
        let logits = per_image(&output.logits);
        let boxes = per_image(&output.boxes);
        let rotation = output.rotation.as_ref().map(per_image);
        let visibility = output.visibility.as_ref().map(per_image);
        let polarity = output
            .polarity
            .as_ref()
            .map(|l| per_image(&l.clone().abs()));
        (0..batch)
            .map(|b| RawPredictions {
                queries,
                classes_with_no_object,
                logits: logits[b].clone(),
                boxes: boxes[b].clone(),
                rotation: rotation.as_ref().map(|r| r[b].clone()),
                visibility: visibility.as_ref().map(|v| v[b].clone()),
                polarity: polarity.as_ref().map(|p| p[b].clone()),
            })
            .collect()
    }

    /// Panics unless every array has the length its shape says (our own invariant).
    fn check(&self) {
        let q = self.queries;
        assert!(
            self.classes_with_no_object >= 2,
            "need a class and no-object"
        );
        assert_eq!(
            self.logits.len(),
            q * self.classes_with_no_object,
            "logits [Q, C+1]"
        );
        assert_eq!(self.boxes.len(), q * 4, "boxes [Q, 4]");
        if let Some(rotation) = &self.rotation {
            assert_eq!(rotation.len(), q * 2, "rotation [Q, 2]");
        }
        if let Some(visibility) = &self.visibility {
            assert_eq!(visibility.len(), q, "visibility [Q]");
        }
        if let Some(polarity) = &self.polarity {
            assert_eq!(polarity.len(), q, "polarity [Q]");
        }
    }
}

/// Numerically stable softmax of one row.
fn softmax(row: &[f32]) -> Vec<f32> {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exps: Vec<f32> = row.iter().map(|v| (v - max).exp()).collect();
    let total: f32 = exps.iter().sum();
    exps.iter().map(|e| e / total).collect()
}

/// `value` as the f64 nearest the shortest decimal that reads back as the same f32: a pick list
/// then shows `0.97312` rather than `0.9731200337409973`, the f32's other digits being noise. The
/// difference from `f64::from(value)` is below half an f32 ulp.
pub fn widen(value: f32) -> f64 {
    if !value.is_finite() {
        return f64::from(value);
    }
    value
        .to_string()
        .parse()
        .unwrap_or_else(|_| f64::from(value))
}

/// `v / max(|v|, eps)`, as PyTorch's `F.normalize`.
pub fn normalize_vector(v: [f32; 2]) -> [f32; 2] {
    let norm = (v[0] * v[0] + v[1] * v[1]).sqrt().max(NORMALIZE_EPS);
    [v[0] / norm, v[1] / norm]
}

/// Normalised (cx, cy, w, h) -> pixel (x0, y0, x1, y1) for an image `original_size` = (height, width).
pub fn box_to_pixels(box_cxcywh: [f32; 4], original_size: [usize; 2]) -> [f32; 4] {
    let [x0, y0, x1, y1] = cxcywh_to_xyxy(box_cxcywh);
    let (height, width) = (original_size[0] as f32, original_size[1] as f32);
    [x0 * width, y0 * height, x1 * width, y1 * height]
}

/// Turns one image's raw predictions into detections above `config.score_threshold`, in pick order
/// ([`sort_by_pick_order`]).
/// `original_size` is the image's `(height, width)` in pixels as read from its file.
pub fn postprocess(
    raw: &RawPredictions,
    original_size: [usize; 2],
    config: &PostProcessConfig,
) -> Vec<Detection> {
    raw.check();
    let classes = raw.classes_with_no_object;
    let mut detections = Vec::new();
    for query in 0..raw.queries {
        let probabilities = softmax(&raw.logits[query * classes..(query + 1) * classes]);
        // Drop the last (no-object) column; the first maximum wins, as torch.max.
        let (category_id, score) = probabilities[..classes - 1].iter().enumerate().fold(
            (0, f32::NEG_INFINITY),
            |best, (i, &p)| {
                if p > best.1 { (i, p) } else { best }
            },
        );
        if score.is_nan() || score <= config.score_threshold {
            continue;
        }
        let b = &raw.boxes[query * 4..query * 4 + 4];
        let [x0, y0, x1, y1] = box_to_pixels([b[0], b[1], b[2], b[3]], original_size);
        let raw_rotation = raw
            .rotation
            .as_ref()
            .map(|r| [r[query * 2], r[query * 2 + 1]]);
        let rotation = raw_rotation.map(normalize_vector);
        // The sign's confidence: the polarity head's, or (a single-vector head) the raw vector's
        // length, which the unit vector of the pick list no longer carries.
        let polarity = match (&raw.polarity, raw_rotation) {
            (Some(p), _) => Some(heading_confidence_of_logit(f64::from(p[query])) as f32),
            (None, Some([dx, dy])) => {
                Some(heading_confidence_of_length(f64::from(dx.hypot(dy))) as f32)
            }
            (None, None) => None,
        };
        // Computed in f32 as the network's outputs, stored in f64 as every stage after it.
        detections.push(Detection {
            image_id: 0,
            category_id: category_id as u64,
            score: widen(score),
            bbox: [x0, y0, x1 - x0, y1 - y0].map(widen),
            rotation: rotation.map(|v| v.map(widen)),
            visibility: raw.visibility.as_ref().map(|v| widen(v[query])),
            polarity: polarity.map(widen),
            probs: None,
            query: Some(query),
        });
    }
    if let Some(iou_max) = config.duplicate_iou {
        detections = suppress_duplicates(detections, iou_max);
    }
    // After the duplicates: a less visible copy still suppresses its duplicates, as in `serve`.
    // Compared in f32, the network's type (a widened 0.99 is below f64::from(0.99f32)).
    if let Some(min) = config.min_visibility {
        detections.retain(|d| d.visibility.is_some_and(|v| v as f32 >= min));
    }
    if let Some(min) = config.min_heading {
        detections.retain(|d| d.heading_confidence().is_some_and(|c| c as f32 >= min));
    }
    sort_by_pick_order(&mut detections);
    detections
}

/// Greedy suppression, highest score first (ties by query): keeps a detection unless its pixel box's
/// IoU with an already kept one is above `iou_max`. Returns the kept ones in score order.
pub fn suppress_duplicates(mut detections: Vec<Detection>, iou_max: f32) -> Vec<Detection> {
    detections.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.query.cmp(&b.query)));
    let xyxy = |d: &Detection| d.bbox_xyxy().map(|v| v as f32);
    let mut kept: Vec<Detection> = Vec::with_capacity(detections.len());
    for detection in detections {
        let duplicate = kept
            .iter()
            .any(|k| iou_xyxy(xyxy(k), xyxy(&detection)) > iou_max);
        if !duplicate {
            kept.push(detection);
        }
    }
    kept
}

/// Sorts detections in pick order: [`Detection::pick_priority`] (score, visibility, heading) highest
/// first, then score highest first, then query index. NaNs sort after every number.
pub fn sort_by_pick_order(detections: &mut [Detection]) {
    let score = |d: &Detection| {
        if d.score.is_nan() {
            f64::NEG_INFINITY
        } else {
            d.score
        }
    };
    detections.sort_by(|a, b| {
        b.pick_priority()
            .total_cmp(&a.pick_priority())
            .then(score(b).total_cmp(&score(a)))
            .then(a.query.cmp(&b.query))
    });
}

/// [`postprocess`] for every image of a batched network output; `original_sizes[b]` is image `b`'s
/// `(height, width)`. Panics if the number of sizes differs from the batch.
pub fn postprocess_output(
    output: &DetrPoseOutput,
    original_sizes: &[[usize; 2]],
    config: &PostProcessConfig,
) -> Vec<Vec<Detection>> {
    let raws = RawPredictions::from_output(output);
    assert_eq!(raws.len(), original_sizes.len(), "one size per image");
    raws.iter()
        .zip(original_sizes)
        .map(|(raw, size)| postprocess(raw, *size, config))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three queries, classes 0..=3 plus no-object (index 4).
    fn raw() -> RawPredictions {
        RawPredictions {
            queries: 3,
            classes_with_no_object: 5,
            logits: vec![
                0.0, 5.0, 0.0, 0.0, 0.0, // query 0: class 1 (bottle), confident
                0.0, 0.0, 0.0, 0.0, 9.0, // query 1: no object
                0.0, 0.0, 4.0, 0.0, 1.0, // query 2: class 2 (can)
            ],
            boxes: vec![
                0.5, 0.5, 0.2, 0.4, // centred, 0.2 x 0.4 of the image
                0.1, 0.1, 0.1, 0.1, //
                0.25, 0.75, 0.5, 0.5, //
            ],
            rotation: Some(vec![3.0, 4.0, 1.0, 0.0, 0.0, -2.0]),
            polarity: None,
            visibility: Some(vec![0.4, 0.99, 0.9]),
        }
    }

    #[test]
    fn boxes_scale_to_original_pixels() {
        // 480 high, 640 wide: cx 0.5 -> 320, w 0.2 -> 128; cy 0.5 -> 240, h 0.4 -> 192.
        let xyxy = box_to_pixels([0.5, 0.5, 0.2, 0.4], [480, 640]);
        let expected = [256.0, 144.0, 384.0, 336.0];
        for (got, want) in xyxy.iter().zip(expected) {
            assert!((got - want).abs() < 1e-3, "{xyxy:?}");
        }
        let detections = postprocess(&raw(), [480, 640], &PostProcessConfig::default());
        let bottle = detections.iter().find(|d| d.query == Some(0)).unwrap();
        let [x, y, w, h] = bottle.bbox;
        assert!((x - 256.0).abs() < 1e-3 && (y - 144.0).abs() < 1e-3);
        assert!((w - 128.0).abs() < 1e-3 && (h - 192.0).abs() < 1e-3);
    }

    #[test]
    fn scores_labels_and_unit_rotation() {
        let detections = postprocess(&raw(), [100, 200], &PostProcessConfig::default());
        // Query 1 is no-object with high probability: its best real class is tiny.
        assert_eq!(detections.len(), 2);
        let bottle = detections.iter().find(|d| d.query == Some(0)).unwrap();
        assert_eq!(bottle.category_id, 1);
        let expected = 5f32.exp() / (5f32.exp() + 4.0);
        assert!((bottle.score - f64::from(expected)).abs() < 1e-6);
        assert_eq!(bottle.rotation, Some([0.6, 0.8]));
        let angle = bottle.angle_deg().unwrap();
        assert!((angle - 53.130_104).abs() < 1e-3, "{angle}");
        let can = detections.iter().find(|d| d.query == Some(2)).unwrap();
        assert_eq!(can.category_id, 2);
        assert_eq!(can.rotation, Some([0.0, -1.0]));
        assert!((can.angle_deg().unwrap() + 90.0).abs() < 1e-4);
    }

    #[test]
    fn sorted_by_score_times_visibility() {
        let detections = postprocess(&raw(), [100, 200], &PostProcessConfig::default());
        // Query 0 has the higher score (0.974 vs 0.905) but query 2 is more visible:
        // 0.974 x 0.4 = 0.39 against 0.905 x 0.9 = 0.81.
        let order: Vec<usize> = detections.iter().filter_map(|d| d.query).collect();
        assert_eq!(order, vec![2, 0]);
        assert!(detections[0].score < detections[1].score);
        // Nearly as visible (0.48 against 0.5) and surer (0.974 against 0.905): query 0 now comes
        // first (0.47 against 0.45), where visibility alone would still put query 2 first.
        let mut raw = raw();
        raw.visibility = Some(vec![0.48, 0.99, 0.5]);
        let detections = postprocess(&raw, [100, 200], &PostProcessConfig::default());
        let order: Vec<usize> = detections.iter().filter_map(|d| d.query).collect();
        assert_eq!(order, vec![0, 2]);
        assert!(detections[0].visibility < detections[1].visibility);
    }

    #[test]
    fn a_short_raw_vector_is_an_unsure_heading() {
        // Query 2's raw vector is 0.1 of a unit: heading confidence 0.55, so 0.905 x 0.9 x 0.55 =
        // 0.448 ranks it after query 0 (0.974 x 0.5 x 1 = 0.487), more visible as it is (with a unit
        // vector it would be first, 0.81); its direction in the pick list is still a unit vector.
        let mut raw = raw();
        raw.visibility = Some(vec![0.5, 0.99, 0.9]);
        let order = |raw: &RawPredictions| -> Vec<usize> {
            postprocess(raw, [100, 200], &PostProcessConfig::default())
                .iter()
                .filter_map(|d| d.query)
                .collect()
        };
        assert_eq!(order(&raw), vec![2, 0]);
        raw.rotation = Some(vec![3.0, 4.0, 1.0, 0.0, 0.0, -0.1]);
        assert_eq!(order(&raw), vec![0, 2]);
        let detections = postprocess(&raw, [100, 200], &PostProcessConfig::default());
        let (bottle, can) = (&detections[0], &detections[1]);
        assert_eq!(bottle.polarity, Some(1.0), "a vector of length 5 is sure");
        assert!((can.polarity.expect("from the length") - 0.55).abs() < 1e-6);
        assert_eq!(can.rotation, Some([0.0, -1.0]));
        assert!((can.heading_confidence().expect("a direction") - 0.55).abs() < 1e-6);
        // With the polarity head its logit decides, not the length: sigmoid(|l|).
        raw.polarity = Some(vec![2.0, 0.0, 0.0]);
        let detections = postprocess(&raw, [100, 200], &PostProcessConfig::default());
        let bottle = detections
            .iter()
            .find(|d| d.query == Some(0))
            .expect("bottle");
        let can = detections.iter().find(|d| d.query == Some(2)).expect("can");
        assert!((bottle.polarity.expect("the head's") - 0.880_797).abs() < 1e-6);
        assert_eq!(can.polarity, Some(0.5));
        let even_odds = can.score * can.visibility.expect("visibility") * 0.5;
        assert!((can.pick_priority() - even_odds).abs() < 1e-12);
        // A minimum heading confidence keeps the sure one only; without a direction none passes.
        let sure_only = PostProcessConfig {
            min_heading: Some(0.8),
            ..PostProcessConfig::default()
        };
        let kept: Vec<usize> = postprocess(&raw, [100, 200], &sure_only)
            .iter()
            .filter_map(|d| d.query)
            .collect();
        assert_eq!(kept, vec![0]);
        raw.polarity = None;
        raw.rotation = None;
        assert!(postprocess(&raw, [100, 200], &sure_only).is_empty());
    }

    #[test]
    fn without_visibility_sorts_by_score() {
        let mut raw = raw();
        raw.visibility = None;
        raw.rotation = None;
        let detections = postprocess(&raw, [100, 200], &PostProcessConfig::default());
        let order: Vec<usize> = detections.iter().filter_map(|d| d.query).collect();
        assert_eq!(order, vec![0, 2]);
        assert!(detections.iter().all(|d| d.rotation.is_none()));
        assert!(detections.iter().all(|d| d.angle_deg().is_none()));
    }

    #[test]
    fn duplicates_go_to_the_higher_score_whatever_their_class() {
        let mut raw = raw();
        // Query 1 becomes a can on query 0's bottle, shifted by 0.02 (IoU 0.82), scoring lower
        // (~0.88 against ~0.97) but more visible, so without suppression it would be picked first
        // (0.88 x 0.99 against query 2's 0.905 x 0.9 and query 0's 0.974 x 0.4).
        raw.logits[5..10].copy_from_slice(&[0.0, 0.0, 4.0, 0.0, 1.5]);
        raw.boxes[4..8].copy_from_slice(&[0.52, 0.5, 0.2, 0.4]);
        let queries = |iou: Option<f32>| {
            let config = PostProcessConfig {
                duplicate_iou: iou,
                ..PostProcessConfig::default()
            };
            postprocess(&raw, [100, 200], &config)
                .iter()
                .filter_map(|d| d.query)
                .collect::<Vec<_>>()
        };
        assert_eq!(queries(None), vec![1, 2, 0]);
        assert_eq!(queries(Some(0.7)), vec![2, 0]);
        // At a bound above their overlap both stay; query 2's box overlaps neither.
        assert_eq!(queries(Some(0.9)), vec![1, 2, 0]);
        let kept = suppress_duplicates(
            postprocess(&raw, [100, 200], &PostProcessConfig::default()),
            0.7,
        );
        assert_eq!(
            kept.iter().filter_map(|d| d.query).collect::<Vec<_>>(),
            vec![0, 2]
        );
    }

    #[test]
    fn min_visibility_keeps_the_visible_ones() {
        let keep = |min: Option<f32>, raw: &RawPredictions| {
            let config = PostProcessConfig {
                score_threshold: 0.0,
                min_visibility: min,
                ..PostProcessConfig::default()
            };
            postprocess(raw, [100, 200], &config)
                .iter()
                .filter_map(|d| d.query)
                .collect::<Vec<_>>()
        };
        // Visibilities 0.4, 0.99, 0.9.
        assert_eq!(keep(None, &raw()), vec![2, 0, 1]);
        assert_eq!(keep(Some(0.9), &raw()), vec![2, 1]);
        assert_eq!(keep(Some(0.99), &raw()), vec![1]);
        // Without a visibility head nothing passes a visibility bound.
        let mut blind = raw();
        blind.visibility = None;
        assert!(keep(Some(0.1), &blind).is_empty());
    }

    #[test]
    fn threshold_drops_low_scores() {
        let threshold = |t: f32| {
            let config = PostProcessConfig {
                score_threshold: t,
                ..PostProcessConfig::default()
            };
            postprocess(&raw(), [100, 200], &config)
                .iter()
                .filter_map(|d| d.query)
                .collect::<Vec<_>>()
        };
        // Scores: query 0 ~0.974, query 1 ~1.2e-4, query 2 ~0.905.
        assert_eq!(threshold(0.93), vec![0]);
        assert_eq!(threshold(0.99), Vec::<usize>::new());
        // Pick order: 0.905 x 0.9, 0.974 x 0.4, then the barely-real query 1 (x 0.99).
        assert_eq!(threshold(0.0), vec![2, 0, 1]);
    }

    #[test]
    fn widened_values_keep_their_f32_and_read_short() {
        for v in [0.7f32, 0.973_12, 386.741, 1e-7, -2.5, 0.0] {
            let wide = widen(v);
            assert_eq!(wide as f32, v, "{v}");
            assert!(
                (wide - f64::from(v)).abs() <= f64::from(v.abs()) * 6e-8,
                "{v}"
            );
        }
        assert_eq!(widen(0.7).to_string(), "0.7");
        assert!(widen(f32::NAN).is_nan());
    }

    #[test]
    fn zero_rotation_stays_zero() {
        assert_eq!(normalize_vector([0.0, 0.0]), [0.0, 0.0]);
    }

    #[test]
    fn from_output_splits_batches() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let logits = Tensor::<3>::from_data(
            TensorData::new(
                vec![
                    0f32, 3.0, 0.0, 0.0, 0.0, 1.0, /* image 1 */ 0.0, 0.0, 0.0, 0.0, 0.0, 5.0,
                ],
                [2, 2, 3],
            ),
            &device,
        );
        let boxes = Tensor::<3>::from_data(TensorData::new(vec![0.5f32; 16], [2, 2, 4]), &device);
        let output = DetrPoseOutput {
            logits,
            boxes,
            rotation: None,
            polarity: None,
            visibility: Some(Tensor::<3>::from_data(
                TensorData::new(vec![0.1f32, 0.2, 0.3, 0.4], [2, 2, 1]),
                &device,
            )),
            aux: Vec::new(),
            encoder: None,
            encoder_dense: None,
            rotation_inputs: None,
        };
        let raws = RawPredictions::from_output(&output);
        assert_eq!(raws.len(), 2);
        assert_eq!(raws[1].logits, vec![0.0, 0.0, 0.0, 0.0, 0.0, 5.0]);
        assert_eq!(raws[1].visibility, Some(vec![0.3, 0.4]));
        let config = PostProcessConfig {
            score_threshold: 0.5,
            ..PostProcessConfig::default()
        };
        let all = postprocess_output(&output, &[[10, 10], [20, 20]], &config);
        // Image 0: query 0 (class 1, p = e^3 / (e^3 + 2)); query 1 is no object.
        assert_eq!(all[0].len(), 1);
        assert_eq!(all[0][0].category_id, 1);
        // Image 1: query 0 uniform (1/3), query 1 no object: nothing.
        assert!(all[1].is_empty());
    }
}
