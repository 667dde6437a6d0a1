//! The paper's metrics over Hungarian-matched pairs (its Table 1 and Fig. 5/6).
//!
//! Each image's detections are matched one-to-one to its ground-truth objects by the matcher of
//! `detr_pose_model::loss::matcher` with the chosen preset (the paper's Eq. 9-12: the same cost that trained the
//! model), on inputs built from the detections: boxes (cx, cy, w, h) normalised by the image size, class
//! probabilities from `probs` or from `score`/`category_id` (see [`crate::predictions`]), the rotation
//! vector and the visibility. Over the matched pairs:
//!
//! - angle error: the symmetry-aware angle between predicted and true direction (Eq. 4-7,
//!   `detr_pose_model::loss::rotation::angle_error_rad`): a can or box predicted as -v is 0 degrees off, a
//!   bottle 180; objects whose true `axis_px` is under [`PairSettings::axis_px_min`] have no defined angle,
//!   are left out of the angle means and counted in `n_angle_excluded`;
//! - centre error: Euclidean distance in pixels between the predicted and the true box centres;
//! - class error: 1 - the predicted probability of the true class, in percent;
//! - visibility error: |v' - v| (only when the detections carry `visibility`).
//!
//! The same pairs in the paper's units ([`PaperUnits`]), whose Table 1 reads differently from ours:
//! its centre error (0.06-0.13 "pixels", which no DETR box reaches in pixels) can only be in
//! normalised box coordinates, so the distance of the centres divided per axis by the image's width
//! and height; its class error (Eq. 13) reads as the soft error above, while DETR logs the top-1 error
//! of matched queries (the highest of the `num_classes + 1` scores, no object included, is not the
//! true class), so both are given; its visibility error (Eq. 14) is the signed mean of v' - v; its
//! overall angle (3.23 = (2.23 + 4.23) / 2) is the mean of the class means, not of all objects; and it
//! has no rule for objects seen end-on, so the angle means are also given with them included.
//!
//! Fig. 5 / Fig. 6: in each image the matched pairs are ranked by true (Fig. 5) or predicted (Fig. 6)
//! visibility, most visible first (rank 1; ties keep annotation order); per rank, the mean angle error
//! over pairs with a defined angle and their count.

use std::collections::BTreeMap;

use detr_pose_dataset::coco::{Annotation, Dataset, ImageInfo, Symmetry};
use detr_pose_model::loss::matcher::{MatchInput, MatchTargets, MatcherConfig, match_image};
use detr_pose_model::loss::rotation::angle_error_rad;

use crate::error::EvalError;
use crate::predictions::Detection;

/// Settings of the pair metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairSettings {
    /// Matcher weights (a preset's, usually).
    pub matcher: MatcherConfig,
    /// Objects whose projected axis is shorter than this (pixels) have an undefined angle; default 10 px,
    /// about where a one-pixel error in the axis end points moves the angle by 6 degrees.
    pub axis_px_min: f64,
    /// The model's `num_classes` (class indices = category ids, the no-object index is this).
    pub num_classes: usize,
}

/// One matched (detection, ground-truth object) pair.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchedPair {
    /// Image id.
    pub image_id: u64,
    /// Index of the detection in the detection list.
    pub detection: usize,
    /// Ground-truth annotation id.
    pub annotation_id: u64,
    /// True category id.
    pub category_id: u64,
    /// Angle error in degrees, `None` when the true axis is shorter than `axis_px_min`.
    pub angle_error_deg: Option<f64>,
    /// Centre distance, pixels.
    pub center_error_px: f64,
    /// 1 - p(true class), percent.
    pub class_error_pct: f64,
    /// Centre distance with x divided by the image width and y by its height.
    pub center_error_normalised: f64,
    /// The highest class score (no object included) is not the true class.
    pub top1_wrong: bool,
    /// Angle error in degrees, whatever the true axis length.
    pub angle_error_deg_any_axis: f64,
    /// True visibility.
    pub true_visibility: f64,
    /// Predicted visibility, when given.
    pub predicted_visibility: Option<f64>,
}

/// Table 1's numbers over all matched pairs; means are `None` when nothing was averaged.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairMetrics {
    /// Mean angle error (degrees) per category name and `all`.
    pub angle_error_deg: BTreeMap<String, Option<f64>>,
    /// Mean centre error, pixels.
    pub center_error_px: Option<f64>,
    /// Mean class error, percent.
    pub class_error_pct: Option<f64>,
    /// Mean |v' - v|; `None` without predicted visibility.
    pub visibility_error: Option<f64>,
    /// Number of matched pairs.
    pub n_matched: usize,
    /// Matched pairs left out of the angle means (axis shorter than `axis_px_min`).
    pub n_angle_excluded: usize,
    /// The same pairs in the paper's units (see the module doc); absent in reports written before it.
    #[serde(default)]
    pub paper_units: PaperUnits,
}

/// Table 1 in the paper's units, over the same matched pairs as [`PairMetrics`].
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PaperUnits {
    /// Mean centre distance in normalised coordinates (x / width, y / height): the paper's column.
    pub center_error_normalised: Option<f64>,
    /// Matched pairs whose top-scoring class (no object included) is wrong, percent (DETR's
    /// `class_error`); the soft error `class_error_pct` is the paper's Eq. 13.
    pub class_error_top1_pct: Option<f64>,
    /// Mean of v' - v (the paper's Eq. 14); `None` without predicted visibility.
    pub visibility_error_signed: Option<f64>,
    /// Mean of the class means of `angle_error_deg` (the paper's overall angle).
    pub angle_error_deg_mean_of_classes: Option<f64>,
    /// Mean angle error per category name and `all` with every matched object, end-on ones included.
    pub angle_error_deg_every_axis: BTreeMap<String, Option<f64>>,
}

/// One point of Fig. 5/6: `(rank, mean angle error in degrees, count)`, rank 1 = most visible.
pub type RankPoint = (usize, f64, usize);

/// Matches every image's detections to its objects and measures each pair.
///
/// # Errors
/// [`EvalError::Match`] when the matcher refuses an image (e.g. a preset with a visibility cost on
/// detections without `visibility`).
pub fn match_pairs(
    dataset: &Dataset,
    detections: &[Detection],
    settings: &PairSettings,
) -> Result<Vec<MatchedPair>, EvalError> {
    let mut by_image: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
    for (i, det) in detections.iter().enumerate() {
        by_image.entry(det.image_id).or_default().push(i);
    }
    let mut pairs = Vec::new();
    for image in dataset.images() {
        let objects = dataset.annotations_of(image.id);
        let Some(indices) = by_image.get(&image.id) else {
            continue;
        };
        if objects.is_empty() {
            continue;
        }
        let dets: Vec<&Detection> = indices.iter().map(|&i| &detections[i]).collect();
        let matches = match_one_image(dataset, image, &dets, &objects, settings)?;
        for (query, target) in matches {
            let det = dets[query];
            let obj = objects[target];
            pairs.push(measure(dataset, indices[query], det, obj, settings));
        }
    }
    Ok(pairs)
}

/// Builds the matcher's plain inputs for one image and solves the assignment.
fn match_one_image(
    dataset: &Dataset,
    image: &ImageInfo,
    dets: &[&Detection],
    objects: &[&Annotation],
    settings: &PairSettings,
) -> Result<Vec<(usize, usize)>, EvalError> {
    let (width, height) = (f64::from(image.width), f64::from(image.height));
    let normalise = |b: [f64; 4]| {
        [
            ((b[0] + b[2] / 2.0) / width) as f32,
            ((b[1] + b[3] / 2.0) / height) as f32,
            (b[2] / width) as f32,
            (b[3] / height) as f32,
        ]
    };
    let probs: Vec<f32> = dets
        .iter()
        .flat_map(|d| d.class_probs(settings.num_classes))
        .map(|p| p as f32)
        .collect();
    let boxes: Vec<f32> = dets.iter().flat_map(|d| normalise(d.bbox)).collect();
    let rotation: Vec<f32> = dets
        .iter()
        .flat_map(|d| d.direction().map(|v| v as f32))
        .collect();
    let visibility: Option<Vec<f32>> = dets
        .iter()
        .map(|d| d.visibility.map(|v| v as f32))
        .collect();
    let labels: Vec<usize> = objects.iter().map(|o| o.category_id as usize).collect();
    let target_boxes: Vec<f32> = objects.iter().flat_map(|o| normalise(o.bbox)).collect();
    let target_rotation: Vec<f32> = objects
        .iter()
        .flat_map(|o| o.rotation.map(|v| v as f32))
        .collect();
    let target_visibility: Vec<f32> = objects.iter().map(|o| o.visibility as f32).collect();
    let flip: Vec<bool> = objects.iter().map(|o| is_flip(dataset, o)).collect();
    let input = MatchInput {
        probs: &probs,
        boxes: &boxes,
        rotation: Some(&rotation),
        visibility: visibility.as_deref(),
    };
    let targets = MatchTargets {
        labels: &labels,
        boxes: &target_boxes,
        rotation: &target_rotation,
        visibility: &target_visibility,
        flip: &flip,
        // Table 1 matches with every term, as the paper; undefined angles are only left out of the means.
        rotation_defined: &[],
    };
    match_image(&settings.matcher, &input, &targets).map_err(|source| EvalError::Match {
        image_id: image.id,
        source,
    })
}

/// True when the object's category has `flip` symmetry.
pub(crate) fn is_flip(dataset: &Dataset, object: &Annotation) -> bool {
    dataset
        .category(object.category_id)
        .is_some_and(|c| c.symmetry == Symmetry::Flip)
}

/// The symmetry-aware angle error in degrees, `None` when the object's axis is too short.
pub(crate) fn angle_error_deg(
    dataset: &Dataset,
    det: &Detection,
    object: &Annotation,
    axis_px_min: f64,
) -> Option<f64> {
    if object.axis_px < axis_px_min {
        return None;
    }
    let pred = det.direction().map(|v| v as f32);
    let truth = object.rotation.map(|v| v as f32);
    let flip = is_flip(dataset, object);
    Some(f64::from(angle_error_rad(pred, truth, flip)).to_degrees())
}

/// The per-pair errors of one match.
fn measure(
    dataset: &Dataset,
    index: usize,
    det: &Detection,
    obj: &Annotation,
    settings: &PairSettings,
) -> MatchedPair {
    let [px, py] = det.center_px();
    let (tx, ty) = (
        obj.bbox[0] + obj.bbox[2] / 2.0,
        obj.bbox[1] + obj.bbox[3] / 2.0,
    );
    let probs = det.class_probs(settings.num_classes);
    let p_true = probs.get(obj.category_id as usize).copied().unwrap_or(0.0);
    // The first of equal highest scores, as argmax.
    let top = probs
        .iter()
        .enumerate()
        .fold((usize::MAX, f64::NEG_INFINITY), |best, (c, &p)| {
            if p > best.1 { (c, p) } else { best }
        })
        .0;
    let image = dataset.image(obj.image_id);
    let (width, height) = image.map_or((1.0, 1.0), |i| (f64::from(i.width), f64::from(i.height)));
    MatchedPair {
        image_id: obj.image_id,
        detection: index,
        annotation_id: obj.id,
        category_id: obj.category_id,
        angle_error_deg: angle_error_deg(dataset, det, obj, settings.axis_px_min),
        center_error_px: (px - tx).hypot(py - ty),
        class_error_pct: 100.0 * (1.0 - p_true),
        center_error_normalised: ((px - tx) / width).hypot((py - ty) / height),
        top1_wrong: top != obj.category_id as usize,
        angle_error_deg_any_axis: angle_error_deg(dataset, det, obj, 0.0).expect("no axis bound"),
        true_visibility: obj.visibility,
        predicted_visibility: det.visibility,
    }
}

/// Mean of the values, `None` when there are none.
pub(crate) fn mean(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values
        .into_iter()
        .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// `part` over `whole`, `None` when `whole` is 0.
pub(crate) fn share(part: usize, whole: usize) -> Option<f64> {
    (whole > 0).then(|| part as f64 / whole as f64)
}

/// The share of angle errors (degrees) over 90: directions reversed, a bottle's neck for its base.
/// `None` without errors.
pub(crate) fn reversed_share(errors: &[f64]) -> Option<f64> {
    share(errors.iter().filter(|&&e| e > 90.0).count(), errors.len())
}

/// Table 1's means over the pairs; every category of the dataset gets an `angle_error_deg` entry.
pub fn pair_metrics(dataset: &Dataset, pairs: &[MatchedPair]) -> PairMetrics {
    let angle_error_deg = per_category_means(dataset, pairs, |p| p.angle_error_deg);
    let with_visibility: Option<Vec<f64>> = pairs
        .iter()
        .map(|p| {
            p.predicted_visibility
                .map(|v| (v - p.true_visibility).abs())
        })
        .collect();
    let class_means: Vec<f64> = dataset
        .categories()
        .iter()
        .filter_map(|c| angle_error_deg.get(&c.name).copied().flatten())
        .collect();
    let every_axis = per_category_means(dataset, pairs, |p| Some(p.angle_error_deg_any_axis));
    let signed: Option<Vec<f64>> = pairs
        .iter()
        .map(|p| p.predicted_visibility.map(|v| v - p.true_visibility))
        .collect();
    let paper_units = PaperUnits {
        center_error_normalised: mean(pairs.iter().map(|p| p.center_error_normalised)),
        class_error_top1_pct: mean(pairs.iter().map(|p| if p.top1_wrong { 100.0 } else { 0.0 })),
        visibility_error_signed: signed.and_then(mean),
        angle_error_deg_mean_of_classes: mean(class_means),
        angle_error_deg_every_axis: every_axis,
    };
    PairMetrics {
        angle_error_deg,
        center_error_px: mean(pairs.iter().map(|p| p.center_error_px)),
        class_error_pct: mean(pairs.iter().map(|p| p.class_error_pct)),
        visibility_error: with_visibility.and_then(mean),
        n_matched: pairs.len(),
        n_angle_excluded: pairs.iter().filter(|p| p.angle_error_deg.is_none()).count(),
        paper_units,
    }
}

/// The mean of `value` over the pairs of each category of the dataset (by name) and over all
/// pairs (`all`), pairs whose value is `None` left out; `None` where nothing was averaged.
fn per_category_means(
    dataset: &Dataset,
    pairs: &[MatchedPair],
    value: impl Fn(&MatchedPair) -> Option<f64>,
) -> BTreeMap<String, Option<f64>> {
    let mut means: BTreeMap<String, Option<f64>> = dataset
        .categories()
        .iter()
        .map(|category| {
            let values = pairs
                .iter()
                .filter(|p| p.category_id == category.id)
                .filter_map(&value);
            (category.name.clone(), mean(values))
        })
        .collect();
    means.insert("all".to_string(), mean(pairs.iter().filter_map(&value)));
    means
}

/// Which visibility ranks the pairs of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RankBy {
    /// The ground truth's visibility (Fig. 5).
    TrueVisibility,
    /// The detection's predicted visibility (Fig. 6).
    PredictedVisibility,
}

/// Fig. 5 or Fig. 6 data: per rank (1 = most visible in its image), the mean angle error over pairs with
/// a defined angle and their count; ranks without such pairs are left out. Empty for
/// [`RankBy::PredictedVisibility`] when any pair lacks a predicted visibility.
pub fn rank_curve(pairs: &[MatchedPair], by: RankBy) -> Vec<RankPoint> {
    let mut by_image: BTreeMap<u64, Vec<&MatchedPair>> = BTreeMap::new();
    for pair in pairs {
        by_image.entry(pair.image_id).or_default().push(pair);
    }
    let mut sums: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
    for image_pairs in by_image.values_mut() {
        let mut keyed = Vec::with_capacity(image_pairs.len());
        for pair in image_pairs.iter() {
            let key = match by {
                RankBy::TrueVisibility => pair.true_visibility,
                RankBy::PredictedVisibility => match pair.predicted_visibility {
                    Some(v) => v,
                    None => return Vec::new(),
                },
            };
            keyed.push((key, pair.annotation_id, *pair));
        }
        // Most visible first; equal visibility keeps annotation order.
        keyed.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for (rank0, (_, _, pair)) in keyed.iter().enumerate() {
            if let Some(err) = pair.angle_error_deg {
                let entry = sums.entry(rank0 + 1).or_insert((0.0, 0));
                entry.0 += err;
                entry.1 += 1;
            }
        }
    }
    sums.into_iter()
        .map(|(rank, (sum, n))| (rank, sum / n as f64, n))
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use detr_pose_model::loss::matcher::Preset;
    use serde_json::json;

    /// A dataset of one 100x100 image (id 1) with the given annotations (bottle 1, can 2, box 3), and a
    /// second empty image (id 2). Returns the folder too, which must outlive the dataset's use.
    pub(crate) fn dataset_with(annotations: serde_json::Value) -> (tempfile::TempDir, Dataset) {
        let dir = tempfile::tempdir().expect("temporary folder");
        std::fs::create_dir(dir.path().join("images")).expect("images folder");
        for name in ["a.png", "b.png"] {
            image::RgbImage::new(100, 100)
                .save(dir.path().join("images").join(name))
                .expect("image file");
        }
        let file = json!({
            "images": [{"id": 1, "file_name": "a.png", "width": 100, "height": 100},
                       {"id": 2, "file_name": "b.png", "width": 100, "height": 100}],
            "annotations": annotations,
            "categories": [{"id": 1, "name": "bottle", "symmetry": "none"},
                           {"id": 2, "name": "can", "symmetry": "flip"},
                           {"id": 3, "name": "box", "symmetry": "flip"}]
        });
        std::fs::write(dir.path().join("annotations.json"), file.to_string()).expect("write");
        let dataset = detr_pose_dataset::coco::load_dataset(dir.path()).expect("valid dataset");
        (dir, dataset)
    }

    /// An annotation value: `(id, category, bbox, rotation, axis_px, visibility)`.
    pub(crate) fn ann(
        id: u64,
        category: u64,
        bbox: [f64; 4],
        rotation: [f64; 2],
        axis_px: f64,
        visibility: f64,
    ) -> serde_json::Value {
        json!({"id": id, "image_id": 1, "category_id": category, "bbox": bbox, "area": bbox[2] * bbox[3],
               "iscrowd": 0, "rotation": rotation, "axis_px": axis_px, "visibility": visibility})
    }

    /// The detection that reproduces an annotation exactly, with score 1 and its visibility.
    pub(crate) fn perfect(a: &Annotation) -> Detection {
        let mut probs = vec![0.0; 5];
        probs[a.category_id as usize] = 1.0;
        Detection {
            image_id: a.image_id,
            category_id: a.category_id,
            bbox: a.bbox,
            score: 1.0,
            rotation: Some(a.rotation),
            visibility: Some(a.visibility),
            polarity: None,
            probs: Some(probs),
            query: None,
        }
    }

    pub(crate) fn settings() -> PairSettings {
        PairSettings {
            matcher: Preset::S5.config(),
            axis_px_min: 10.0,
            num_classes: 4,
        }
    }

    fn three_objects() -> (tempfile::TempDir, Dataset) {
        dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
            ann(3, 3, [10.0, 60.0, 30.0, 20.0], [1.0, 0.0], 5.0, 0.7),
        ]))
    }

    #[test]
    fn perfect_predictions_give_zero_errors() {
        let (_dir, data) = three_objects();
        let dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        let m = pair_metrics(&data, &pairs);
        assert_eq!(m.n_matched, 3);
        assert_eq!(m.n_angle_excluded, 1, "the box's axis is 5 px < 10 px");
        assert!(m.angle_error_deg["all"].expect("angles") < 1e-3);
        assert!(m.angle_error_deg["box"].is_none());
        assert_eq!(m.center_error_px, Some(0.0));
        assert_eq!(m.class_error_pct, Some(0.0));
        assert_eq!(m.visibility_error, Some(0.0));
        // every detection went to its own object
        assert!(pairs.iter().all(|p| dets[p.detection].bbox
            == data.file.annotations[(p.annotation_id - 1) as usize].bbox));
    }

    #[test]
    fn flipped_vectors_cost_a_can_nothing_and_a_bottle_180() {
        let (_dir, data) = three_objects();
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        for det in &mut dets {
            det.rotation = det.rotation.map(|[x, y]| [-x, -y]);
        }
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        let m = pair_metrics(&data, &pairs);
        assert!((m.angle_error_deg["bottle"].expect("bottle") - 180.0).abs() < 1e-3);
        assert!(m.angle_error_deg["can"].expect("can") < 1e-3);
        assert!((m.angle_error_deg["all"].expect("all") - 90.0).abs() < 1e-3);
    }

    #[test]
    fn known_errors_are_measured() {
        let (_dir, data) = three_objects();
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        // bottle: rotated by 30 degrees, centre moved by (3, 4) px, p(bottle) 0.75, visibility 0.6 (0.3 off)
        let (s, c) = 30f64.to_radians().sin_cos();
        dets[0].rotation = Some([-s, c]);
        dets[0].bbox[0] += 3.0;
        dets[0].bbox[1] += 4.0;
        dets[0].probs = Some(vec![0.0, 0.75, 0.0, 0.0, 0.25]);
        dets[0].visibility = Some(0.6);
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        let m = pair_metrics(&data, &pairs);
        assert!((m.angle_error_deg["bottle"].expect("bottle") - 30.0).abs() < 1e-3);
        assert!((m.angle_error_deg["all"].expect("all") - 15.0).abs() < 1e-3);
        assert!((m.center_error_px.expect("centre") - 5.0 / 3.0).abs() < 1e-9);
        assert!((m.class_error_pct.expect("class") - 25.0 / 3.0).abs() < 1e-9);
        assert!((m.visibility_error.expect("visibility") - 0.1).abs() < 1e-9);
    }

    #[test]
    fn paper_units_by_hand() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
            ann(3, 3, [10.0, 60.0, 30.0, 20.0], [1.0, 0.0], 5.0, 0.7),
            ann(4, 2, [60.0, 60.0, 20.0, 20.0], [1.0, 0.0], 15.0, 0.8),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        // Bottle: 30 degrees off, centre moved by (3, 4) px of a 100 x 100 image, visibility 0.3 low.
        let (s, c) = 30f64.to_radians().sin_cos();
        dets[0].rotation = Some([-s, c]);
        dets[0].bbox[0] += 3.0;
        dets[0].bbox[1] += 4.0;
        dets[0].visibility = Some(0.6);
        // Can 2: right box, but no object scores highest (soft error 70 %, top-1 wrong).
        dets[1].probs = Some(vec![0.0, 0.1, 0.3, 0.0, 0.6]);
        // Box: seen end-on (axis 5 px), 20 degrees off: only in the every-axis means.
        let (s, c) = 20f64.to_radians().sin_cos();
        dets[2].rotation = Some([c, s]);
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        let m = pair_metrics(&data, &pairs);
        let paper = &m.paper_units;
        // Angles go through f32 (about 1e-6 relative).
        let close = |a: Option<f64>, b: f64| (a.expect("a mean") - b).abs() < 1e-4;
        assert!(close(paper.center_error_normalised, 0.05 / 4.0));
        assert!(close(m.center_error_px, 5.0 / 4.0));
        assert!(close(paper.class_error_top1_pct, 100.0 / 4.0));
        assert!(close(m.class_error_pct, 70.0 / 4.0));
        assert!(close(paper.visibility_error_signed, -0.3 / 4.0));
        assert!(close(m.visibility_error, 0.3 / 4.0));
        // Objects' mean (30 + 0 + 0) / 3 = 10; classes' mean (30 + 0) / 2 = 15 (the box has none).
        assert!(close(m.angle_error_deg["all"], 10.0));
        assert!(close(paper.angle_error_deg_mean_of_classes, 15.0));
        // With the end-on box: (30 + 0 + 20 + 0) / 4.
        assert!(close(paper.angle_error_deg_every_axis["all"], 12.5));
        assert!(close(paper.angle_error_deg_every_axis["box"], 20.0));
    }

    #[test]
    fn class_error_from_score_and_extra_queries_unmatched() {
        let (_dir, data) = three_objects();
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        dets[1].probs = None;
        dets[1].score = 0.6;
        // a far-away background query must stay unmatched
        let mut extra = perfect(&data.file.annotations[0]);
        extra.bbox = [80.0, 80.0, 5.0, 5.0];
        extra.probs = Some(vec![0.0, 0.0, 0.0, 0.0, 1.0]);
        dets.push(extra);
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        assert_eq!(pairs.len(), 3);
        assert!(pairs.iter().all(|p| p.detection != 3));
        let can = pairs.iter().find(|p| p.category_id == 2).expect("can pair");
        assert!((can.class_error_pct - 40.0).abs() < 1e-9);
    }

    #[test]
    fn visibility_preset_without_visibility_is_an_error() {
        let (_dir, data) = three_objects();
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        for det in &mut dets {
            det.visibility = None;
        }
        let mut s4 = settings();
        s4.matcher = Preset::S4.config();
        let err = match_pairs(&data, &dets, &s4).expect_err("no visibility");
        assert!(err.to_string().contains("image 1: matcher"), "{err}");
        let pairs = match_pairs(&data, &dets, &settings()).expect("s5 needs no visibility");
        assert_eq!(pair_metrics(&data, &pairs).visibility_error, None);
        assert!(rank_curve(&pairs, RankBy::PredictedVisibility).is_empty());
    }

    #[test]
    fn rank_curves_order_by_visibility() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.2),
            ann(2, 1, [50.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(3, 1, [10.0, 55.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.5),
        ]));
        let mut dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        // angle errors 10, 20, 30 degrees for annotations 1, 2, 3
        for (det, deg) in dets.iter_mut().zip([10f64, 20.0, 30.0]) {
            let (s, c) = deg.to_radians().sin_cos();
            det.rotation = Some([-s, c]);
        }
        // predicted visibility reverses the true order
        dets[0].visibility = Some(0.9);
        dets[1].visibility = Some(0.1);
        dets[2].visibility = Some(0.5);
        let pairs = match_pairs(&data, &dets, &settings()).expect("match");
        let fig5 = rank_curve(&pairs, RankBy::TrueVisibility);
        let fig6 = rank_curve(&pairs, RankBy::PredictedVisibility);
        let close = |curve: &[RankPoint], want: [f64; 3]| {
            curve.len() == 3
                && curve
                    .iter()
                    .zip(want)
                    .enumerate()
                    .all(|(i, (p, w))| p.0 == i + 1 && (p.1 - w).abs() < 1e-3 && p.2 == 1)
        };
        assert!(close(&fig5, [20.0, 30.0, 10.0]), "{fig5:?}");
        assert!(close(&fig6, [10.0, 30.0, 20.0]), "{fig6:?}");
    }
}
