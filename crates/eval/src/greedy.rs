//! COCO-style greedy matching by score, the orientation-aware AP built on it, and the `pick` metric.
//!
//! **Greedy matching** (pycocotools' `evaluateImg` at one IoU threshold, all areas, no crowds): per image
//! and class, the class's detections are taken in decreasing score (the first [`MAX_DETECTIONS`]), and each
//! one claims, among the objects of that class not yet claimed, the one with the largest similarity not
//! under the threshold; a detection that claims none is a false positive.
//!
//! **Orientation-aware AP at angle threshold θ**: the greedy matching above with similarity
//! `IoU(detection, object)` when the symmetry-aware angle error is under θ, or when the object's angle is
//! undefined (`axis_px` < `axis_px_min`: it counts on the box alone), and 0 otherwise, at threshold 0.5.
//! Per class, all images' detections are sorted by score, precision and recall are accumulated, the
//! precision is made monotone (its running maximum from the right) and sampled at the 101 recall points
//! 0, 0.01, ..., 1 (COCO's interpolation: the precision at the first recall not under the point, 0 past
//! the last), and AP is their mean. The result is the mean over the classes that have objects. With θ
//! = 180 degrees it is COCO's AP50.
//!
//! **Pick** (what a robot would grasp): per image, of the detections with score at least
//! [`PickSettings::score_min`], the `k` first in pick order (score times predicted visibility times
//! heading confidence, as `predict` sorts; score alone when the detections carry no visibility);
//! each is matched to an object by the greedy matching above at IoU 0.5 without the
//! angle condition; over the picks that matched, the mean true visibility and the mean angle error.

use std::collections::BTreeMap;

use detr_pose_dataset::coco::{Annotation, Dataset, Symmetry};
use detr_pose_model::box_ops::iou_xyxy;

use crate::paper::{angle_error_deg, mean, reversed_share, share};
use crate::predictions::Detection;

/// Detections per image and class considered, as COCO's `maxDets` 100.
pub const MAX_DETECTIONS: usize = 100;
/// The IoU threshold of orientation AP and pick.
pub const IOU_THRESHOLD: f64 = 0.5;

/// IoU of two `[x, y, w, h]` pixel boxes.
pub fn iou_xywh(a: [f64; 4], b: [f64; 4]) -> f64 {
    let xyxy = |v: [f64; 4]| {
        [
            v[0] as f32,
            v[1] as f32,
            (v[0] + v[2]) as f32,
            (v[1] + v[3]) as f32,
        ]
    };
    f64::from(iou_xyxy(xyxy(a), xyxy(b)))
}

/// For every detection, the index in `dataset.file.annotations` of the object it claims (or `None`).
///
/// `angle_threshold_deg`: `None` matches on IoU alone; `Some(θ)` also requires an angle error under θ
/// for objects whose angle is defined (`axis_px >= axis_px_min`).
pub fn greedy_match(
    dataset: &Dataset,
    detections: &[Detection],
    angle_threshold_deg: Option<f64>,
    axis_px_min: f64,
) -> Vec<Option<usize>> {
    let mut claims = vec![None; detections.len()];
    let ann_index: BTreeMap<u64, usize> = dataset
        .file
        .annotations
        .iter()
        .enumerate()
        .map(|(i, a)| (a.id, i))
        .collect();
    for ((_, _), det_indices) in cells(detections) {
        let image_id = detections[det_indices[0]].image_id;
        let category_id = detections[det_indices[0]].category_id;
        let objects: Vec<&Annotation> = dataset
            .annotations_of(image_id)
            .into_iter()
            .filter(|a| a.category_id == category_id)
            .collect();
        let ranked: Vec<&Detection> = det_indices
            .iter()
            .take(MAX_DETECTIONS)
            .map(|&d| &detections[d])
            .collect();
        let angle_ok = |det: &Detection, object: &Annotation| match angle_threshold_deg {
            None => true,
            Some(threshold) => {
                angle_error_deg(dataset, det, object, axis_px_min).is_none_or(|err| err < threshold)
            }
        };
        let claimed = claim_in_order(&ranked, &objects, IOU_THRESHOLD, angle_ok);
        for (&d, claim) in det_indices.iter().zip(claimed) {
            claims[d] = claim.map(|g| ann_index[&objects[g].id]);
        }
    }
    claims
}

/// The greedy claims of `ranked` (one image and class, best first) on `objects`: each detection in
/// turn claims the unclaimed object of the largest IoU not under `iou_threshold` (the last of equal
/// ones), where `eligible` allows the pair (else its similarity is 0). Returns, per detection, the
/// index in `objects` it claimed.
pub fn claim_in_order(
    ranked: &[&Detection],
    objects: &[&Annotation],
    iou_threshold: f64,
    eligible: impl Fn(&Detection, &Annotation) -> bool,
) -> Vec<Option<usize>> {
    let mut claimed = vec![false; objects.len()];
    ranked
        .iter()
        .map(|det| {
            let mut best: Option<usize> = None;
            let mut best_similarity = iou_threshold.min(1.0 - 1e-10);
            for (g, object) in objects.iter().enumerate() {
                if claimed[g] {
                    continue;
                }
                let similarity = if eligible(det, object) {
                    iou_xywh(det.bbox, object.bbox)
                } else {
                    0.0
                };
                if similarity < best_similarity {
                    continue;
                }
                best_similarity = similarity;
                best = Some(g);
            }
            if let Some(g) = best {
                claimed[g] = true;
            }
            best
        })
        .collect()
}

/// Detections grouped by (image, category), each group sorted by decreasing score (stable).
fn cells(detections: &[Detection]) -> BTreeMap<(u64, u64), Vec<usize>> {
    let mut cells: BTreeMap<(u64, u64), Vec<usize>> = BTreeMap::new();
    for (i, det) in detections.iter().enumerate() {
        cells
            .entry((det.image_id, det.category_id))
            .or_default()
            .push(i);
    }
    for indices in cells.values_mut() {
        indices.sort_by(|&a, &b| detections[b].score.total_cmp(&detections[a].score));
    }
    cells
}

/// 101-point interpolated AP from detections sorted by decreasing score (`true` = TP) and the number
/// of objects; `None` when there are no objects.
fn average_precision(tp_sorted: &[bool], n_objects: usize) -> Option<f64> {
    if n_objects == 0 {
        return None;
    }
    let mut precision = Vec::with_capacity(tp_sorted.len());
    let mut recall = Vec::with_capacity(tp_sorted.len());
    let (mut tp, mut fp) = (0usize, 0usize);
    for &is_tp in tp_sorted {
        if is_tp {
            tp += 1;
        } else {
            fp += 1;
        }
        precision.push(tp as f64 / (tp + fp) as f64);
        recall.push(tp as f64 / n_objects as f64);
    }
    for i in (1..precision.len()).rev() {
        precision[i - 1] = precision[i - 1].max(precision[i]);
    }
    let mut sum = 0.0;
    for step in 0..=100 {
        let r = step as f64 / 100.0;
        let idx = recall.partition_point(|&x| x < r);
        sum += precision.get(idx).copied().unwrap_or(0.0);
    }
    Some(sum / 101.0)
}

/// Orientation-aware AP (see the module doc) at one angle threshold in degrees, in [0, 1]; `None` when
/// the dataset has no objects.
pub fn orientation_ap(
    dataset: &Dataset,
    detections: &[Detection],
    angle_threshold_deg: f64,
    axis_px_min: f64,
) -> Option<f64> {
    let claims = greedy_match(dataset, detections, Some(angle_threshold_deg), axis_px_min);
    let cells = cells(detections);
    let mut per_class = Vec::new();
    for category in dataset.categories() {
        let n_objects = dataset
            .file
            .annotations
            .iter()
            .filter(|a| a.category_id == category.id)
            .count();
        // Images in dataset order, each image's first MAX_DETECTIONS by score, then a stable sort.
        let mut scored: Vec<(f64, bool)> = Vec::new();
        for image in dataset.images() {
            if let Some(indices) = cells.get(&(image.id, category.id)) {
                for &d in indices.iter().take(MAX_DETECTIONS) {
                    scored.push((detections[d].score, claims[d].is_some()));
                }
            }
        }
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        let tp: Vec<bool> = scored.iter().map(|s| s.1).collect();
        if let Some(ap) = average_precision(&tp, n_objects) {
            per_class.push(ap);
        }
    }
    mean(per_class)
}

/// Settings of [`pick`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PickSettings {
    /// Detections under this score are not candidates (default 0.5).
    pub score_min: f64,
    /// Objects with a shorter axis have no angle (as in the pair metrics).
    pub axis_px_min: f64,
}

/// The `pick` numbers for one `k`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PickStats {
    /// Detections picked (at most k per image).
    pub n_picked: usize,
    /// Picks that matched an object at IoU 0.5.
    pub n_matched: usize,
    /// Mean true visibility of the matched picks.
    pub true_visibility: Option<f64>,
    /// Mean angle error (degrees) of the matched picks with a defined angle.
    pub angle_error_deg: Option<f64>,
    /// Matched picks whose object's angle is undefined.
    pub n_angle_excluded: usize,
}

/// metrics.json's `pick`: the first 1 and 3 predictions per image in pick order.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pick {
    /// What ranked the candidates: `score x visibility x heading confidence`
    /// ([`Detection::pick_priority`]), `score x visibility` (detections without a direction) or
    /// `score` (detections without visibility).
    pub ranked_by: String,
    /// The top prediction of each image.
    pub top1: PickStats,
    /// The top three predictions of each image.
    pub top3: PickStats,
}

/// Indices of the detections of each image that pass `keep`, ordered by `key` falling (ties by
/// index).
pub(crate) fn ranked_by_image(
    detections: &[Detection],
    keep: impl Fn(&Detection) -> bool,
    key: impl Fn(&Detection) -> f64,
) -> BTreeMap<u64, Vec<usize>> {
    let mut by_image: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
    for (i, d) in detections.iter().enumerate() {
        if keep(d) {
            by_image.entry(d.image_id).or_default().push(i);
        }
    }
    for list in by_image.values_mut() {
        list.sort_by(|&a, &b| {
            key(&detections[b])
                .total_cmp(&key(&detections[a]))
                .then(a.cmp(&b))
        });
    }
    by_image
}

/// Each image's detections scored at least `score_min`, in pick order: by
/// [`Detection::pick_priority`] (score times predicted visibility times the heading confidence)
/// when every detection has a visibility, else by score, highest first, ties by index (predict's
/// order). Also says which ranked them (true: the pick priority). The pick metric and the
/// breakdown's spoiled pick lists both rank so.
pub(crate) fn pick_order(
    detections: &[Detection],
    score_min: f64,
) -> (bool, BTreeMap<u64, Vec<usize>>) {
    let by_visibility = detections.iter().all(|d| d.visibility.is_some());
    let key = |d: &Detection| {
        if by_visibility {
            d.pick_priority()
        } else {
            d.score
        }
    };
    let order = ranked_by_image(detections, |d| d.score >= score_min, key);
    (by_visibility, order)
}

/// The pick metric (see the module doc); `claims` is [`greedy_match`] without the angle condition.
pub fn pick(
    dataset: &Dataset,
    detections: &[Detection],
    claims: &[Option<usize>],
    settings: &PickSettings,
) -> Pick {
    let (by_visibility, by_image) = pick_order(detections, settings.score_min);
    let stats = |k: usize| {
        let picked: Vec<usize> = by_image
            .values()
            .flat_map(|v| v.iter().take(k).copied())
            .collect();
        let matched: Vec<(usize, &Annotation)> = picked
            .iter()
            .filter_map(|&d| claims[d].map(|a| (d, &dataset.file.annotations[a])))
            .collect();
        let angles: Vec<Option<f64>> = matched
            .iter()
            .map(|(d, a)| angle_error_deg(dataset, &detections[*d], a, settings.axis_px_min))
            .collect();
        PickStats {
            n_picked: picked.len(),
            n_matched: matched.len(),
            true_visibility: mean(matched.iter().map(|(_, a)| a.visibility)),
            angle_error_deg: mean(angles.iter().flatten().copied()),
            n_angle_excluded: angles.iter().filter(|a| a.is_none()).count(),
        }
    };
    let with_heading = detections.iter().all(|d| d.heading_confidence().is_some());
    Pick {
        ranked_by: match (by_visibility, with_heading) {
            (true, true) => "score x visibility x heading confidence",
            (true, false) => "score x visibility",
            (false, _) => "score",
        }
        .to_string(),
        top1: stats(1),
        top3: stats(3),
    }
}

/// metrics.json's `localised`: the angle error where a detection has found its object.
///
/// Table 1's Hungarian pairs take every query of the model, so with a rotation cost in the matcher a
/// model whose queries point in many directions is paired with the query that happens to point the
/// object's way, wherever its box is; its Table 1 angle error can be low while no detection that
/// localises an object knows its direction. Here each object is judged by the detection that
/// claims it in the greedy matching by score at IoU 0.5 (as COCO and orientation AP, no angle
/// condition), every detection a candidate.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Localised {
    /// Objects claimed by a detection of their class at IoU >= 0.5.
    pub n_matched: usize,
    /// `n_matched` over the objects, `None` without objects.
    pub recall: Option<f64>,
    /// Mean angle error (degrees) of the claimed objects with a defined angle, per category name and
    /// `"all"`.
    pub angle_error_deg: BTreeMap<String, Option<f64>>,
    /// Claimed objects whose angle is undefined.
    pub n_angle_excluded: usize,
    /// Median angle error (degrees) of the claimed objects with a defined angle, per category name
    /// and `"all"`: the mean of a directed class is dominated by its reversed directions.
    #[serde(default)]
    pub median_angle_error_deg: BTreeMap<String, Option<f64>>,
    /// Per category without flip symmetry (a bottle's base -> neck): the share of its claimed
    /// objects with a defined angle whose direction is reversed (error over 90 degrees).
    #[serde(default)]
    pub reversed: BTreeMap<String, Option<f64>>,
    /// Per category without flip symmetry: the mean error of the axis alone, the sign ignored
    /// (`min(e, 180 - e)`), what a parallel gripper needs.
    #[serde(default)]
    pub axis_error_deg: BTreeMap<String, Option<f64>>,
    /// Per category without flip symmetry: its claimed objects with a defined angle binned by the
    /// claiming detection's heading confidence ([`Detection::heading_confidence`]), each bin with the
    /// share that points the right way: a calibrated confidence has `right` near `mean_confidence`.
    #[serde(default)]
    pub heading_reliability: BTreeMap<String, Vec<ReliabilityBin>>,
    /// Per category without flip symmetry: the share of its claimed objects with a defined angle
    /// whose heading confidence is at least [`SURE_HEADING`], and the share of those reversed (what
    /// a cell that picks only sure headings would see).
    #[serde(default)]
    pub sure_share: BTreeMap<String, Option<f64>>,
    /// See [`Localised::sure_share`].
    #[serde(default)]
    pub reversed_when_sure: BTreeMap<String, Option<f64>>,
}

/// The heading confidence from which [`Localised::reversed_when_sure`] counts a heading as sure.
pub const SURE_HEADING: f64 = 0.9;

/// Lower edges of the heading-confidence bins of [`Localised::heading_reliability`]; the last bin
/// runs to 1 inclusive.
pub const RELIABILITY_EDGES: [f64; 6] = [0.5, 0.6, 0.7, 0.8, 0.9, 0.95];

/// One bin of [`Localised::heading_reliability`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReliabilityBin {
    /// Confidence range `[from, to)` (the last bin includes 1).
    pub from: f64,
    /// See `from`.
    pub to: f64,
    /// Claimed objects whose detection's confidence falls in the bin.
    pub objects: usize,
    /// Their mean heading confidence.
    pub mean_confidence: f64,
    /// The share of them pointing the right way (angle error at most 90 degrees).
    pub right: f64,
}

/// [`Localised::heading_reliability`] of one class: `(confidence, error in degrees)` per object.
fn reliability(sure: &[(f64, f64)]) -> Vec<ReliabilityBin> {
    let mut bins = Vec::new();
    for (i, &from) in RELIABILITY_EDGES.iter().enumerate() {
        let to = RELIABILITY_EDGES.get(i + 1).copied().unwrap_or(1.0);
        let last = i + 1 == RELIABILITY_EDGES.len();
        let inside: Vec<&(f64, f64)> = sure
            .iter()
            .filter(|(c, _)| *c >= from && (*c < to || (last && *c <= to)))
            .collect();
        if inside.is_empty() {
            continue;
        }
        let n = inside.len() as f64;
        bins.push(ReliabilityBin {
            from,
            to,
            objects: inside.len(),
            mean_confidence: inside.iter().map(|(c, _)| c).sum::<f64>() / n,
            right: inside.iter().filter(|(_, e)| *e <= 90.0).count() as f64 / n,
        });
    }
    bins
}

/// The median of the values, `None` when there are none.
fn median(mut values: Vec<f64>) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(values[n / 2]),
        _ => Some((values[n / 2 - 1] + values[n / 2]) / 2.0),
    }
}

/// The localised angle error (see [`Localised`]); `claims` is [`greedy_match`] without the angle
/// condition.
pub fn localised(
    dataset: &Dataset,
    detections: &[Detection],
    claims: &[Option<usize>],
    axis_px_min: f64,
) -> Localised {
    // (category id, angle error, heading confidence) of every claimed object.
    let claimed: Vec<(u64, Option<f64>, Option<f64>)> = claims
        .iter()
        .enumerate()
        .filter_map(|(d, claim)| {
            let object = &dataset.file.annotations[(*claim)?];
            let angle = angle_error_deg(dataset, &detections[d], object, axis_px_min);
            Some((
                object.category_id,
                angle,
                detections[d].heading_confidence(),
            ))
        })
        .collect();
    // The defined angle errors of the claimed objects of one category, or of all with `None`.
    let defined_of = |id: Option<u64>| -> Vec<f64> {
        claimed
            .iter()
            .filter(|(c, _, _)| id.is_none_or(|id| *c == id))
            .filter_map(|(_, a, _)| *a)
            .collect()
    };
    let mut angle_error_deg = BTreeMap::new();
    let mut median_angle_error_deg = BTreeMap::new();
    let mut reversed = BTreeMap::new();
    let mut axis_error_deg = BTreeMap::new();
    let mut heading_reliability = BTreeMap::new();
    let mut sure_share = BTreeMap::new();
    let mut reversed_when_sure = BTreeMap::new();
    for c in dataset.categories() {
        let errors = defined_of(Some(c.id));
        if c.symmetry != Symmetry::Flip {
            // (confidence, error) of the claimed objects with a defined angle and a direction.
            let judged: Vec<(f64, f64)> = claimed
                .iter()
                .filter(|(id, _, _)| *id == c.id)
                .filter_map(|(_, a, conf)| Some(((*conf)?, (*a)?)))
                .collect();
            heading_reliability.insert(c.name.clone(), reliability(&judged));
            let sure: Vec<f64> = judged
                .iter()
                .filter(|(conf, _)| *conf >= SURE_HEADING)
                .map(|(_, e)| *e)
                .collect();
            sure_share.insert(c.name.clone(), share(sure.len(), judged.len()));
            reversed_when_sure.insert(c.name.clone(), reversed_share(&sure));
            reversed.insert(c.name.clone(), reversed_share(&errors));
            let axis = errors.iter().map(|&e| e.min(180.0 - e));
            axis_error_deg.insert(c.name.clone(), mean(axis));
        }
        angle_error_deg.insert(c.name.clone(), mean(errors.iter().copied()));
        median_angle_error_deg.insert(c.name.clone(), median(errors));
    }
    let all = defined_of(None);
    angle_error_deg.insert("all".to_string(), mean(all.iter().copied()));
    median_angle_error_deg.insert("all".to_string(), median(all));
    let objects = dataset.file.annotations.len();
    Localised {
        n_matched: claimed.len(),
        recall: (objects > 0).then(|| claimed.len() as f64 / objects as f64),
        angle_error_deg,
        n_angle_excluded: claimed.iter().filter(|(_, a, _)| a.is_none()).count(),
        median_angle_error_deg,
        reversed,
        axis_error_deg,
        heading_reliability,
        sure_share,
        reversed_when_sure,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::tests::{ann, dataset_with, perfect};
    use serde_json::json;

    #[test]
    fn localised_angles_follow_the_detection_that_finds_the_object() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        // The bottle's detection is 40 degrees off; a lower-scored decoy far from every object
        // points exactly the bottle's way (Table 1's Hungarian pairs could take it, this may not).
        rotate(&mut dets[0], 40.0);
        let mut decoy = perfect(&data.file.annotations[0]);
        decoy.bbox = [200.0, 200.0, 20.0, 40.0];
        decoy.score = 0.1;
        dets.push(decoy);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        assert_eq!(m.n_matched, 2);
        assert_eq!(m.recall, Some(1.0));
        // (angles are computed in f32)
        assert!((m.angle_error_deg["bottle"].expect("bottle") - 40.0).abs() < 1e-3);
        assert!(m.angle_error_deg["can"].expect("can") < 1e-3);
        assert!((m.angle_error_deg["all"].expect("all") - 20.0).abs() < 1e-3);
        assert!((m.median_angle_error_deg["all"].expect("median") - 20.0).abs() < 1e-3);
        assert_eq!(m.reversed["bottle"], Some(0.0));
        assert!((m.axis_error_deg["bottle"].expect("axis") - 40.0).abs() < 1e-3);
        // Only directed classes have a sign to get wrong.
        assert!(!m.reversed.contains_key("can") && !m.axis_error_deg.contains_key("can"));
        // The bottle reversed (40 + 110 = 150 degrees off): its axis is 30 degrees off.
        rotate(&mut dets[0], 110.0);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        assert!((m.angle_error_deg["bottle"].expect("bottle") - 150.0).abs() < 1e-3);
        assert_eq!(m.reversed["bottle"], Some(1.0));
        assert!((m.axis_error_deg["bottle"].expect("axis") - 30.0).abs() < 1e-3);
        // Without the can's detection, half the objects are found.
        dets.remove(1);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        assert_eq!((m.n_matched, m.recall), (1, Some(0.5)));
        assert!(m.angle_error_deg["can"].is_none());
    }

    #[test]
    fn heading_reliability_bins_confidence_against_the_right_way() {
        // Four bottles far apart, each found exactly: two sure headings (raw length 1), one right and
        // one reversed, and two unsure ones (length 0.3, confidence 0.65), one right, one reversed.
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [5.0, 5.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 1, [30.0, 5.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(3, 1, [55.0, 5.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(4, 1, [5.0, 50.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        dets[1].rotation = Some([0.0, -1.0]);
        dets[2].rotation = Some([0.0, 0.3]);
        dets[3].rotation = Some([0.0, -0.3]);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        let bins = &m.heading_reliability["bottle"];
        assert_eq!(bins.len(), 2, "{bins:?}");
        assert_eq!((bins[0].from, bins[0].to, bins[0].objects), (0.6, 0.7, 2));
        assert!((bins[0].mean_confidence - 0.65).abs() < 1e-12);
        assert_eq!(bins[0].right, 0.5);
        assert_eq!((bins[1].from, bins[1].to, bins[1].objects), (0.95, 1.0, 2));
        assert_eq!((bins[1].mean_confidence, bins[1].right), (1.0, 0.5));
        assert_eq!(m.sure_share["bottle"], Some(0.5));
        assert_eq!(m.reversed_when_sure["bottle"], Some(0.5));
        assert_eq!(m.reversed["bottle"], Some(0.5));
        // Turned the right way, the sure ones are all right; the unsure reversed one stays.
        dets[1].rotation = Some([0.0, 1.0]);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        assert_eq!(m.reversed_when_sure["bottle"], Some(0.0));
        assert_eq!(m.reversed["bottle"], Some(0.25));
        // The polarity head's confidence is used where a detection has one.
        dets[0].polarity = Some(0.55);
        let m = localised(&data, &dets, &greedy_match(&data, &dets, None, 10.0), 10.0);
        assert_eq!(m.heading_reliability["bottle"][0].from, 0.5);
        assert_eq!(m.sure_share["bottle"], Some(0.25));
        assert!(!m.heading_reliability.contains_key("can"));
    }

    fn rotate(det: &mut Detection, deg: f64) {
        let (s, c) = deg.to_radians().sin_cos();
        let [x, y] = det.direction();
        det.rotation = Some([c * x - s * y, s * x + c * y]);
    }

    #[test]
    fn ap_of_a_known_ranking() {
        // TP, FP, TP over 2 objects: precision 1, 1/2, 2/3 -> envelope 1, 2/3, 2/3;
        // recall 0.5 after the first, 1 after the third: 51 points at 1, 50 at 2/3.
        let ap = average_precision(&[true, false, true], 2).expect("objects");
        assert!((ap - (51.0 + 50.0 * 2.0 / 3.0) / 101.0).abs() < 1e-12);
        assert_eq!(average_precision(&[], 3), Some(0.0));
        assert_eq!(average_precision(&[true], 0), None);
    }

    #[test]
    fn perfect_predictions_give_orientation_ap_one() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
        ]));
        let dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        for threshold in [5.0, 10.0, 20.0] {
            assert_eq!(orientation_ap(&data, &dets, threshold, 10.0), Some(1.0));
        }
    }

    #[test]
    fn angle_threshold_turns_a_hit_into_a_miss() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
            ann(3, 3, [10.0, 60.0, 30.0, 20.0], [1.0, 0.0], 5.0, 0.7),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        rotate(&mut dets[0], 7.0); // bottle 7 degrees off
        rotate(&mut dets[2], 80.0); // box: axis 5 px, angle undefined -> counts on the box alone
        let ap5 = orientation_ap(&data, &dets, 5.0, 10.0).expect("objects");
        let ap10 = orientation_ap(&data, &dets, 10.0, 10.0).expect("objects");
        // at 5 degrees the bottle class has AP 0, the can and box classes 1
        assert!((ap5 - 2.0 / 3.0).abs() < 1e-12, "{ap5}");
        assert_eq!(ap10, 1.0);
    }

    #[test]
    fn duplicates_and_low_iou_are_false_positives() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 1, [60.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        let mut duplicate = dets[0].clone();
        duplicate.score = 0.9;
        let mut shifted = dets[1].clone();
        shifted.score = 0.95;
        shifted.bbox[0] += 15.0; // IoU 5/35 with object 2
        dets[1].score = 0.8;
        dets.push(duplicate);
        dets.push(shifted);
        // by score: det0 (TP), shifted (FP), duplicate (FP), det1 (TP): precision 1, 1/2, 1/3, 1/2
        let claims = greedy_match(&data, &dets, None, 10.0);
        assert_eq!(claims, vec![Some(0), Some(1), None, None]);
        let ap = orientation_ap(&data, &dets, 180.0, 10.0).expect("objects");
        assert!((ap - (51.0 + 50.0 * 0.5) / 101.0).abs() < 1e-12, "{ap}");
    }

    #[test]
    fn pick_takes_the_surest_most_visible_predictions() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.3),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.9),
            ann(3, 3, [10.0, 60.0, 30.0, 20.0], [1.0, 0.0], 20.0, 0.6),
            ann(4, 3, [60.0, 60.0, 30.0, 20.0], [1.0, 0.0], 20.0, 0.5),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        dets[0].visibility = Some(0.95); // the bottle is believed most visible; its angle 12 degrees off
        rotate(&mut dets[0], 12.0);
        dets[1].visibility = Some(0.8);
        dets[2].visibility = Some(0.7);
        dets[3].score = 0.4; // under score_min: never picked
        dets[3].visibility = Some(1.0);
        // A ghost on empty floor, believed fully visible but barely real (0.55 x 1 = 0.55): by
        // visibility alone it would be the first pick, by score times visibility it is the fourth.
        let mut ghost = perfect(&data.file.annotations[1]);
        ghost.bbox = [200.0, 200.0, 20.0, 20.0];
        ghost.score = 0.55;
        ghost.visibility = Some(1.0);
        dets.push(ghost);
        let settings = PickSettings {
            score_min: 0.5,
            axis_px_min: 10.0,
        };
        let claims = greedy_match(&data, &dets, None, settings.axis_px_min);
        let p = pick(&data, &dets, &claims, &settings);
        assert_eq!(p.ranked_by, "score x visibility x heading confidence");
        assert_eq!((p.top1.n_picked, p.top1.n_matched), (1, 1));
        assert!((p.top1.true_visibility.expect("vis") - 0.3).abs() < 1e-12);
        assert!((p.top1.angle_error_deg.expect("angle") - 12.0).abs() < 1e-3);
        assert_eq!((p.top3.n_picked, p.top3.n_matched), (3, 3));
        assert!((p.top3.true_visibility.expect("vis") - 0.6).abs() < 1e-12);
        assert!((p.top3.angle_error_deg.expect("angle") - 4.0).abs() < 1e-3);
        // The bottle's raw vector at a fifth of a unit (heading confidence 0.6: 0.95 x 0.6 = 0.57):
        // the can (0.8) and the box (0.7) now come first, the bottle third, just above the ghost
        // (0.55); at a tenth (0.55 x 0.95 = 0.52) the ghost passes it.
        dets[0].rotation = dets[0].rotation.map(|v| v.map(|x| 0.2 * x));
        let p = pick(&data, &dets, &claims, &settings);
        assert!((p.top1.true_visibility.expect("vis") - 0.9).abs() < 1e-12);
        assert_eq!(
            (p.top3.n_picked, p.top3.n_matched),
            (3, 3),
            "the bottle is third"
        );
        dets[0].rotation = dets[0].rotation.map(|v| v.map(|x| 0.5 * x));
        let p = pick(&data, &dets, &claims, &settings);
        assert_eq!(
            (p.top3.n_picked, p.top3.n_matched),
            (3, 2),
            "now the ghost is third"
        );
        // Detections without a direction rank by score x visibility.
        for d in &mut dets {
            d.rotation = None;
        }
        assert_eq!(
            pick(&data, &dets, &claims, &settings).ranked_by,
            "score x visibility"
        );
    }
}
