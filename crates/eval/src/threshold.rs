//! The pick list's operating point: what a score threshold keeps, and the threshold a model should
//! ship with.
//!
//! `predict` keeps a detection when its score is above the threshold and no higher-scored kept
//! detection's box overlaps it by more than the duplicate IoU (`suppress_duplicates`,
//! crates/model/src/infer/postprocess.rs). Here, per image, the detections are suppressed in that
//! way once, and each kept one claims an object of its class by the greedy matching at IoU 0.5
//! ([`greedy_match`], as recall is counted). A threshold `t` then keeps the prefix of the kept
//! detections scored above `t`, and both steps give every detection of that prefix the outcome it
//! has in the whole list (suppression and matching go down the scores, so a detection's fate
//! depends only on higher-scored ones). Over the prefixes:
//! - **precision** = found objects / kept detections, **recall** = found objects / all objects,
//!   **F1** = `2 found / (kept + objects)`;
//! - the **calibrated threshold** is the F1-maximising prefix's: midway between the last score it
//!   keeps and the next one below (0 when it keeps everything), so that it does not sit on a
//!   validation image's score. `detr-pose calibrate` writes it into the checkpoint
//!   (`DetrPoseConfig::score_threshold`).
//!
//! Why F1: a pick list is read top down by a robot that skips nothing, so both a ghost (a false
//! detection kept) and a missed object cost; F1 weighs them alike. The curve is in the report for
//! a cell that weighs them otherwise.

use detr_pose_dataset::coco::Dataset;
use detr_pose_model::infer::postprocess::{suppress_duplicates, widen};
use serde::{Deserialize, Serialize};

use crate::greedy::greedy_match;
use crate::predictions::Detection;

/// What one score threshold keeps.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OperatingPoint {
    /// Detections scored above this are kept.
    pub threshold: f64,
    /// Detections kept (after the duplicates).
    pub detections: usize,
    /// Objects found among them at IoU 0.5.
    pub found: usize,
    /// `found / detections`; `None` when nothing is kept.
    pub precision: Option<f64>,
    /// `found / objects`; `None` without objects.
    pub recall: Option<f64>,
    /// `2 found / (detections + objects)`; `None` when both are 0.
    pub f1: Option<f64>,
}

/// The operating points of a model on a dataset.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct OperatingPoints {
    /// Duplicates dropped above this IoU before counting (`predict`'s default 0.7).
    pub duplicate_iou: f64,
    /// At the threshold in force (the model's own, else `predict`'s 0.7).
    pub at_threshold: OperatingPoint,
    /// At the F1-maximising threshold ([`OperatingPoint::threshold`] is what `calibrate` writes).
    pub best_f1: OperatingPoint,
    /// Precision and recall at the thresholds 0.05, 0.10, ..., 0.95.
    pub curve: Vec<OperatingPoint>,
}

/// The operating points of `detections` on `dataset` at `threshold`, at the best F1 and on a grid
/// (see the module doc). Detections must belong to the dataset's images (as every metric's).
pub fn operating_points(
    dataset: &Dataset,
    detections: &[Detection],
    threshold: f64,
    duplicate_iou: f64,
) -> OperatingPoints {
    let n_objects = dataset.file.annotations.len();
    let kept = kept_detections(detections, duplicate_iou);
    let claims = greedy_match(dataset, &kept, None, 0.0);
    // Kept detections, best first, with whether each found an object.
    let mut ranked: Vec<(f64, bool)> = kept
        .iter()
        .zip(&claims)
        .map(|(d, claim)| (d.score, claim.is_some()))
        .collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    let at = |t: f64| {
        let prefix = ranked.partition_point(|&(score, _)| score > t);
        let found = ranked[..prefix].iter().filter(|r| r.1).count();
        point(t, prefix, found, n_objects)
    };
    // Every prefix that a threshold can keep: one that ends where the score changes. Keeping
    // nothing (above every score, and above 1: a threshold JSON can hold) is the start.
    let mut best = at(ranked.first().map_or(1.0, |r| r.0.max(1.0)));
    let mut found = 0;
    for (i, &(score, is_found)) in ranked.iter().enumerate() {
        found += usize::from(is_found);
        let next = ranked.get(i + 1).map(|r| r.0);
        if next == Some(score) {
            continue;
        }
        let t = next.map_or(0.0, |next| midway(score, next));
        let candidate = point(t, i + 1, found, n_objects);
        if candidate.f1.unwrap_or(0.0) > best.f1.unwrap_or(0.0) {
            best = candidate;
        }
    }
    OperatingPoints {
        duplicate_iou,
        at_threshold: at(threshold),
        best_f1: best,
        curve: (1..20).map(|k| at(f64::from(k) * 0.05)).collect(),
    }
}

/// A threshold between the scores `above` > `below` that a checkpoint can store: the midpoint as
/// the f32 `predict` compares in (widened as scores are), or `below` itself when the midpoint
/// rounds up to `above` (keeping what scores above `below` keeps the same detections).
fn midway(above: f64, below: f64) -> f64 {
    let t = widen((0.5 * (above + below)) as f32);
    if t >= above || t < below { below } else { t }
}

/// Each image's detections with `predict`'s duplicate rule applied (image by image).
fn kept_detections(detections: &[Detection], duplicate_iou: f64) -> Vec<Detection> {
    let mut by_image: std::collections::BTreeMap<u64, Vec<Detection>> = Default::default();
    for d in detections {
        by_image.entry(d.image_id).or_default().push(d.clone());
    }
    by_image
        .into_values()
        .flat_map(|image| suppress_duplicates(image, duplicate_iou as f32))
        .collect()
}

fn point(threshold: f64, detections: usize, found: usize, objects: usize) -> OperatingPoint {
    let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
    OperatingPoint {
        threshold,
        detections,
        found,
        precision: ratio(found, detections),
        recall: ratio(found, objects),
        f1: ratio(2 * found, detections + objects),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::tests::{ann, dataset_with, perfect};
    use serde_json::json;

    const A: [f64; 4] = [10.0, 10.0, 30.0, 15.0];
    const B: [f64; 4] = [50.0, 10.0, 30.0, 15.0];
    const C: [f64; 4] = [10.0, 60.0, 30.0, 15.0];

    /// Bottles A and B in image 1, C in image 2 (of 100x100).
    fn three_bottles() -> (tempfile::TempDir, Dataset) {
        let mut c = ann(3, 1, C, [1.0, 0.0], 30.0, 1.0);
        c["image_id"] = json!(2);
        dataset_with(json!([
            ann(1, 1, A, [1.0, 0.0], 30.0, 1.0),
            ann(2, 1, B, [1.0, 0.0], 30.0, 1.0),
            c
        ]))
    }

    fn detection(data: &Dataset, image_id: u64, bbox: [f64; 4], score: f64) -> Detection {
        let mut d = perfect(&data.file.annotations[0]);
        d.image_id = image_id;
        d.bbox = bbox;
        d.score = score;
        d
    }

    /// Detections by score: 0.9 finds A, 0.8 is A's duplicate (IoU 0.9, dropped), 0.6 finds B, 0.5
    /// is a ghost, 0.3 finds C. Kept prefixes: {0.9} F1 2/4, {+0.6} 4/5, {+0.5} 4/6, {+0.3} 6/7:
    /// the best keeps everything, threshold 0.
    #[test]
    fn the_best_f1_prefix_and_the_points_on_it() {
        let (_dir, data) = three_bottles();
        let dets = vec![
            detection(&data, 1, A, 0.9),
            detection(&data, 1, [11.0, 10.0, 30.0, 15.0], 0.8),
            detection(&data, 1, B, 0.6),
            detection(&data, 2, [60.0, 60.0, 20.0, 20.0], 0.5),
            detection(&data, 2, C, 0.3),
        ];
        let points = operating_points(&data, &dets, 0.7, 0.7);
        assert_eq!(
            points.at_threshold.detections, 1,
            "0.8 is a duplicate of 0.9"
        );
        assert_eq!(points.at_threshold.found, 1);
        assert_eq!(points.at_threshold.precision, Some(1.0));
        assert_eq!(points.at_threshold.recall, Some(1.0 / 3.0));
        assert_eq!(points.at_threshold.f1, Some(0.5));
        assert_eq!(points.best_f1.threshold, 0.0);
        assert_eq!((points.best_f1.detections, points.best_f1.found), (4, 3));
        assert_eq!(points.best_f1.f1, Some(6.0 / 7.0));
        // The grid: 0.55 keeps 0.9 and 0.6 (F1 4/5), 0.45 adds the ghost.
        let at = |t: f64| {
            points
                .curve
                .iter()
                .find(|p| (p.threshold - t).abs() < 1e-9)
                .copied()
                .expect("grid point")
        };
        assert_eq!((at(0.55).detections, at(0.55).found), (2, 2));
        assert_eq!((at(0.45).detections, at(0.45).found), (3, 2));
        assert_eq!(points.curve.len(), 19);
        // Without duplicate suppression the copy is kept and is a false detection.
        let all = operating_points(&data, &dets, 0.7, 1.0);
        assert_eq!(
            (all.at_threshold.detections, all.at_threshold.found),
            (2, 1)
        );
    }

    /// With C scored under two ghosts, keeping C no longer pays: the best prefix is {0.9, 0.6}
    /// (F1 4/5 against 6/8 with everything), and the threshold sits midway between 0.6 and the
    /// next score, 0.5.
    #[test]
    fn ghosts_above_the_last_object_move_the_threshold() {
        let (_dir, data) = three_bottles();
        let dets = vec![
            detection(&data, 1, A, 0.9),
            detection(&data, 1, B, 0.6),
            detection(&data, 2, [60.0, 60.0, 20.0, 20.0], 0.5),
            detection(&data, 2, [60.0, 20.0, 20.0, 20.0], 0.4),
            detection(&data, 2, C, 0.3),
        ];
        let points = operating_points(&data, &dets, 0.7, 0.7);
        assert!((points.best_f1.threshold - 0.55).abs() < 1e-7);
        assert_eq!((points.best_f1.detections, points.best_f1.found), (2, 2));
        assert_eq!(points.best_f1.f1, Some(0.8));
    }

    /// A midpoint that f32 cannot hold between two adjacent f32 scores falls back to the lower.
    #[test]
    fn the_threshold_is_an_f32_that_keeps_the_same_detections() {
        let above = f64::from(0.5f32);
        let below = f64::from(f32::from_bits(0.5f32.to_bits() - 1));
        let t = midway(above, below);
        assert!(t < above && t >= below);
        assert_eq!(f64::from(t as f32), t);
        assert_eq!(midway(0.6, 0.5), 0.55);
    }

    /// Equal scores are kept or dropped together: a threshold cannot split them.
    #[test]
    fn ties_are_one_step() {
        let (_dir, data) = three_bottles();
        let dets = vec![
            detection(&data, 1, A, 0.5),
            detection(&data, 2, [60.0, 60.0, 20.0, 20.0], 0.5),
        ];
        let points = operating_points(&data, &dets, 0.7, 0.7);
        assert_eq!((points.best_f1.detections, points.best_f1.found), (2, 1));
        assert_eq!(points.best_f1.threshold, 0.0);
        assert_eq!(points.at_threshold.detections, 0);
        assert_eq!(points.at_threshold.f1, Some(0.0));
    }

    /// With no object found at any threshold the best keeps nothing, at a finite threshold (a
    /// report's JSON cannot hold an infinite one).
    #[test]
    fn nothing_found_keeps_nothing_at_a_finite_threshold() {
        let (_dir, data) = three_bottles();
        let dets = vec![detection(&data, 2, [60.0, 60.0, 20.0, 20.0], 0.5)];
        let points = operating_points(&data, &dets, 0.7, 0.7);
        assert_eq!(points.best_f1.threshold, 1.0);
        assert_eq!((points.best_f1.detections, points.best_f1.found), (0, 0));
        let json = serde_json::to_string(&points).expect("serialise");
        let back: OperatingPoints = serde_json::from_str(&json).expect("reads back");
        assert_eq!(back, points);
    }
}
