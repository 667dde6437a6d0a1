//! The Hungarian matcher: one-to-one assignment of queries to ground-truth objects by a weighted
//! cost, with the paper's five scenarios as presets. Follows DETR's `models/matcher.py`, plus the
//! paper's rotation and visibility terms.
//!
//! For query i and target j (docs/design.md):
//!
//! ```text
//! C[i, j] = -w_class p_i(c_j)                      class: softmax probability of the target's class
//!           + w_bbox |b_i - b_j|_1                 box: L1 over (cx, cy, w, h), normalised
//!           - w_giou GIoU(b_i, b_j)                box: generalised IoU of the xyxy boxes
//!           + w_rot dist(r_i, r_j)                 rotation: L2 or L1, min over +-r_j for flip classes
//!           + w_vis |v_i - v_j|                    visibility
//! ```
//!
//! As in DETR, the class term is -p rather than 1 - p: the constant changes every complete
//! assignment's total by the same amount, so the assignment is unchanged. Inputs are plain `f32`
//! slices per image (detached from the graph) so the same code serves training and evaluation.
//! [`match_one_to_many`] (H-DETR's repeated targets) is a training-only variant, used by the
//! criterion's one-to-many earlier layers.

use std::fmt;
use std::str::FromStr;

use burn::prelude::*;
use burn::tensor::activation::softmax;
use serde::{Deserialize, Serialize};

use crate::box_ops::generalized_iou_cxcywh;
use crate::loss::assignment::{AssignmentError, linear_sum_assignment};
use crate::loss::rotation::{RotNorm, rotation_distance};

/// Weights of the matching cost. `Default` is DETR's (class 1, bbox 5, giou 2, no extra terms),
/// the paper's scenario 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MatcherConfig {
    /// Weight of -p(class).
    pub cost_class: f32,
    /// Weight of the L1 box distance (normalised cxcywh).
    pub cost_bbox: f32,
    /// Weight of -GIoU.
    pub cost_giou: f32,
    /// Weight of the rotation-vector distance; 0 disables the term.
    pub cost_rot: f32,
    /// The rotation distance: Euclidean (L2) or Manhattan (L1).
    pub rot_norm: RotNorm,
    /// Weight of |v_pred - v_true|; 0 disables the term.
    pub cost_vis: f32,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        Preset::S1.config()
    }
}

impl MatcherConfig {
    /// True when the rotation term takes part (its weight is non-zero).
    pub fn uses_rotation(&self) -> bool {
        self.cost_rot != 0.0
    }

    /// True when the visibility term takes part (its weight is non-zero).
    pub fn uses_visibility(&self) -> bool {
        self.cost_vis != 0.0
    }
}

/// The paper's five matching scenarios (docs/design.md, "Matcher: scenarios s1..s5"); all keep DETR's 1/5/2 class/bbox/giou.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// DETR's cost only.
    #[default]
    S1,
    /// + Euclidean rotation distance, weight 1.
    S2,
    /// + Manhattan rotation distance, weight 1.
    S3,
    /// + Euclidean rotation distance, weight 1, + visibility, weight 1.
    S4,
    /// + Euclidean rotation distance, weight 5 (the paper's best).
    S5,
}

impl Preset {
    /// Every preset, s1 first.
    pub const ALL: [Preset; 5] = [Preset::S1, Preset::S2, Preset::S3, Preset::S4, Preset::S5];

    /// The matcher weights of this scenario.
    pub fn config(self) -> MatcherConfig {
        let detr = MatcherConfig {
            cost_class: 1.0,
            cost_bbox: 5.0,
            cost_giou: 2.0,
            cost_rot: 0.0,
            rot_norm: RotNorm::L2,
            cost_vis: 0.0,
        };
        match self {
            Preset::S1 => detr,
            Preset::S2 => MatcherConfig {
                cost_rot: 1.0,
                ..detr
            },
            Preset::S3 => MatcherConfig {
                cost_rot: 1.0,
                rot_norm: RotNorm::L1,
                ..detr
            },
            Preset::S4 => MatcherConfig {
                cost_rot: 1.0,
                cost_vis: 1.0,
                ..detr
            },
            Preset::S5 => MatcherConfig {
                cost_rot: 5.0,
                ..detr
            },
        }
    }
}

impl From<Preset> for MatcherConfig {
    fn from(preset: Preset) -> Self {
        preset.config()
    }
}

/// A string that names no [`Preset`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown matcher preset `{0}` (expected s1, s2, s3, s4 or s5)")]
pub struct UnknownPreset(pub String);

impl FromStr for Preset {
    type Err = UnknownPreset;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "s1" => Ok(Preset::S1),
            "s2" => Ok(Preset::S2),
            "s3" => Ok(Preset::S3),
            "s4" => Ok(Preset::S4),
            "s5" => Ok(Preset::S5),
            _ => Err(UnknownPreset(s.to_string())),
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let i = Preset::ALL
            .iter()
            .position(|p| p == self)
            .expect("ALL lists every preset")
            + 1;
        write!(f, "s{i}")
    }
}

/// Why an image could not be matched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    /// An input slice has the wrong length.
    #[error("matcher input `{what}` has {found} values, expected {expected}")]
    Shape {
        /// Which input (`probs`, `target boxes`, ...).
        what: &'static str,
        /// Values expected from the other inputs.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// The config weights a term whose prediction is absent (e.g. a preset with a rotation cost
    /// on a checkpoint without a rotation head).
    #[error("matcher cost uses `{0}` but the predictions have none")]
    MissingPrediction(&'static str),
    /// A target label is not a class of the prediction.
    #[error("target label {label} is out of range for {classes} class scores")]
    LabelOutOfRange {
        /// The label.
        label: usize,
        /// Number of class scores per query (num_classes + 1).
        classes: usize,
    },
    /// Batched matching with different numbers of prediction and target images.
    #[error("{predictions} prediction images but {targets} target images")]
    BatchSize {
        /// Prediction images.
        predictions: usize,
        /// Target images.
        targets: usize,
    },
    /// The cost matrix could not be solved (a NaN prediction, usually).
    #[error("assignment: {0}")]
    Assignment(#[from] AssignmentError),
}

/// One image's predictions, as plain row-major `f32` (detached; see [`BatchPredictions`]).
#[derive(Debug, Clone, Copy)]
pub struct MatchInput<'a> {
    /// `[queries, num_classes + 1]` softmax probabilities, last = no object.
    pub probs: &'a [f32],
    /// `[queries, 4]` boxes (cx, cy, w, h), normalised to [0, 1]. Fixes `queries`.
    pub boxes: &'a [f32],
    /// `[queries, 2]` raw rotation vectors (image axes), when the model has the head.
    pub rotation: Option<&'a [f32]>,
    /// `[queries]` visibility in [0, 1], when the model has the head.
    pub visibility: Option<&'a [f32]>,
}

impl MatchInput<'_> {
    /// Number of queries (`boxes.len() / 4`).
    pub fn queries(&self) -> usize {
        self.boxes.len() / 4
    }
}

/// One image's ground truth, as plain `f32`; `n` objects.
#[derive(Debug, Clone, Copy)]
pub struct MatchTargets<'a> {
    /// `[n]` class indices (= category ids; the no-object index is never a target).
    pub labels: &'a [usize],
    /// `[n, 4]` boxes (cx, cy, w, h), normalised to [0, 1].
    pub boxes: &'a [f32],
    /// `[n, 2]` unit long-axis vectors (image axes). May be empty when the cost has no rotation term.
    pub rotation: &'a [f32],
    /// `[n]` visibility in [0, 1]. May be empty when the cost has no visibility term.
    pub visibility: &'a [f32],
    /// `[n]` true for classes with flip symmetry (v ~ -v). May be empty without a rotation term.
    pub flip: &'a [bool],
    /// `[n]` whether the target's image direction is defined (its projected axis is long enough); the
    /// rotation cost of an undefined one is 0. Empty: every direction is defined.
    pub rotation_defined: &'a [bool],
}

impl MatchTargets<'_> {
    /// Number of objects (`labels.len()`).
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when the image has no objects.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

fn check_len(what: &'static str, found: usize, expected: usize) -> Result<(), MatchError> {
    if found == expected {
        Ok(())
    } else {
        Err(MatchError::Shape {
            what,
            expected,
            found,
        })
    }
}

/// The cost matrix `[queries, n]`, row-major (`cost[i * n + j]`), of the formula in the module doc.
pub fn cost_matrix(
    config: &MatcherConfig,
    prediction: &MatchInput<'_>,
    targets: &MatchTargets<'_>,
) -> Result<Vec<f32>, MatchError> {
    let queries = prediction.queries();
    let n = targets.len();
    check_len("boxes", prediction.boxes.len(), queries * 4)?;
    let classes = prediction.probs.len().checked_div(queries).unwrap_or(0);
    check_len("probs", prediction.probs.len(), queries * classes)?;
    check_len("target boxes", targets.boxes.len(), n * 4)?;
    if queries > 0
        && let Some(&label) = targets.labels.iter().find(|&&l| l >= classes)
    {
        return Err(MatchError::LabelOutOfRange { label, classes });
    }
    let rotation = if config.uses_rotation() {
        let r = prediction
            .rotation
            .ok_or(MatchError::MissingPrediction("rotation"))?;
        check_len("rotation", r.len(), queries * 2)?;
        check_len("target rotation", targets.rotation.len(), n * 2)?;
        check_len("target flip", targets.flip.len(), n)?;
        Some(r)
    } else {
        None
    };
    let visibility = if config.uses_visibility() {
        let v = prediction
            .visibility
            .ok_or(MatchError::MissingPrediction("visibility"))?;
        check_len("visibility", v.len(), queries)?;
        check_len("target visibility", targets.visibility.len(), n)?;
        Some(v)
    } else {
        None
    };

    let mut cost = Vec::with_capacity(queries * n);
    for i in 0..queries {
        let pred_box = four(prediction.boxes, i);
        for j in 0..n {
            let true_box = four(targets.boxes, j);
            let p_class = prediction.probs[i * classes + targets.labels[j]];
            let l1: f32 = pred_box
                .iter()
                .zip(true_box)
                .map(|(a, b)| (a - b).abs())
                .sum();
            let giou = generalized_iou_cxcywh(pred_box, true_box);
            // C = -w_class p + w_bbox L1 - w_giou GIoU (+ w_rot dist + w_vis |dv|)
            let mut c =
                -config.cost_class * p_class + config.cost_bbox * l1 - config.cost_giou * giou;
            let defined = targets.rotation_defined.get(j).copied().unwrap_or(true);
            if let Some(r) = rotation.filter(|_| defined) {
                let d = rotation_distance(
                    two(r, i),
                    two(targets.rotation, j),
                    config.rot_norm,
                    targets.flip[j],
                );
                c += config.cost_rot * d;
            }
            if let Some(v) = visibility {
                c += config.cost_vis * (v[i] - targets.visibility[j]).abs();
            }
            cost.push(c);
        }
    }
    Ok(cost)
}

fn four(values: &[f32], i: usize) -> [f32; 4] {
    [
        values[i * 4],
        values[i * 4 + 1],
        values[i * 4 + 2],
        values[i * 4 + 3],
    ]
}

fn two(values: &[f32], i: usize) -> [f32; 2] {
    [values[i * 2], values[i * 2 + 1]]
}

/// Optimal one-to-one `(query, target)` pairs for one image, sorted by query; `min(queries, n)`
/// pairs, none when the image has no objects.
pub fn match_image(
    config: &MatcherConfig,
    prediction: &MatchInput<'_>,
    targets: &MatchTargets<'_>,
) -> Result<Vec<(usize, usize)>, MatchError> {
    if targets.is_empty() {
        return Ok(Vec::new());
    }
    let cost = cost_matrix(config, prediction, targets)?;
    Ok(linear_sum_assignment(
        &cost,
        prediction.queries(),
        targets.len(),
    )?)
}

/// [`match_image`] for every image of a batch (images are independent, as in DETR, which solves
/// each image's block of the batched cost matrix separately).
pub fn match_batch(
    config: &MatcherConfig,
    predictions: &[MatchInput<'_>],
    targets: &[MatchTargets<'_>],
) -> Result<Vec<Vec<(usize, usize)>>, MatchError> {
    if predictions.len() != targets.len() {
        return Err(MatchError::BatchSize {
            predictions: predictions.len(),
            targets: targets.len(),
        });
    }
    predictions
        .iter()
        .zip(targets)
        .map(|(p, t)| match_image(config, p, t))
        .collect()
}

/// One-to-many matching (as H-DETR's hybrid matching), a training-only lever: the targets are
/// repeated `copies` times and matched one-to-one, so each target gets up to `copies` distinct
/// queries (fewer when queries run out). Pairs `(query, target)` sorted by query, target indices
/// into the original targets. `copies = 1` is [`match_image`].
pub fn match_one_to_many(
    config: &MatcherConfig,
    prediction: &MatchInput<'_>,
    targets: &MatchTargets<'_>,
    copies: usize,
) -> Result<Vec<(usize, usize)>, MatchError> {
    let n = targets.len();
    if n == 0 || copies == 0 {
        return Ok(Vec::new());
    }
    // The repeated targets' cost columns are copies of the originals': build the matrix once
    // and tile it, column j of copy k = target j.
    let cost = cost_matrix(config, prediction, targets)?;
    let queries = prediction.queries();
    let wide = n * copies;
    let mut tiled = Vec::with_capacity(queries * wide);
    for row in cost.chunks(n) {
        for _ in 0..copies {
            tiled.extend_from_slice(row);
        }
    }
    let pairs = linear_sum_assignment(&tiled, queries, wide)?;
    Ok(pairs.into_iter().map(|(q, t)| (q, t % n)).collect())
}

/// A batch of predictions copied out of the graph as plain `f32` for matching: class logits are
/// turned into softmax probabilities, everything is detached.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchPredictions {
    /// Images in the batch.
    pub batch: usize,
    /// Queries per image.
    pub queries: usize,
    /// Class scores per query (num_classes + 1).
    pub classes: usize,
    /// `[batch, queries, classes]` softmax probabilities.
    pub probs: Vec<f32>,
    /// `[batch, queries, 4]` boxes (cx, cy, w, h), normalised.
    pub boxes: Vec<f32>,
    /// `[batch, queries, 2]` raw rotation vectors, when present.
    pub rotation: Option<Vec<f32>>,
    /// `[batch, queries]` visibility, when present.
    pub visibility: Option<Vec<f32>>,
}

fn tensor_to_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.detach()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("data converted to f32 reads as f32")
}

impl BatchPredictions {
    /// From the model's tensors: `logits` `[batch, queries, num_classes + 1]`, `boxes`
    /// `[batch, queries, 4]`, `rotation` `[batch, queries, 2]`, `visibility` `[batch, queries, 1]`.
    pub fn from_tensors(
        logits: Tensor<3>,
        boxes: Tensor<3>,
        rotation: Option<Tensor<3>>,
        visibility: Option<Tensor<3>>,
    ) -> Self {
        let [batch, queries, classes] = logits.dims();
        assert_eq!(boxes.dims(), [batch, queries, 4], "boxes shape");
        if let Some(r) = &rotation {
            assert_eq!(r.dims(), [batch, queries, 2], "rotation shape");
        }
        if let Some(v) = &visibility {
            assert_eq!(v.dims(), [batch, queries, 1], "visibility shape");
        }
        Self {
            batch,
            queries,
            classes,
            probs: tensor_to_f32(softmax(logits.detach(), 2)),
            boxes: tensor_to_f32(boxes),
            rotation: rotation.map(tensor_to_f32),
            visibility: visibility.map(tensor_to_f32),
        }
    }

    /// Image `b`'s slices.
    pub fn image(&self, b: usize) -> MatchInput<'_> {
        let q = self.queries;
        MatchInput {
            probs: &self.probs[b * q * self.classes..(b + 1) * q * self.classes],
            boxes: &self.boxes[b * q * 4..(b + 1) * q * 4],
            rotation: self
                .rotation
                .as_ref()
                .map(|r| &r[b * q * 2..(b + 1) * q * 2]),
            visibility: self.visibility.as_ref().map(|v| &v[b * q..(b + 1) * q]),
        }
    }

    /// Every image's slices, in batch order.
    pub fn images(&self) -> Vec<MatchInput<'_>> {
        (0..self.batch).map(|b| self.image(b)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::box_ops::{cxcywh_to_xyxy, generalized_iou_xyxy};
    use crate::loss::rotation::vector_distance;

    /// A reproducible generator (splitmix64) so the random cases need no extra dependency.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f32 {
            self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
        }
        fn range(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * self.uniform()
        }
    }

    struct Owned {
        probs: Vec<f32>,
        boxes: Vec<f32>,
        rotation: Vec<f32>,
        visibility: Vec<f32>,
        labels: Vec<usize>,
        t_boxes: Vec<f32>,
        t_rotation: Vec<f32>,
        t_visibility: Vec<f32>,
        flip: Vec<bool>,
    }

    impl Owned {
        fn random(rng: &mut Rng, queries: usize, n: usize, classes: usize) -> Self {
            let mut probs = Vec::new();
            for _ in 0..queries {
                let raw: Vec<f32> = (0..classes).map(|_| rng.range(0.01, 1.0)).collect();
                let s: f32 = raw.iter().sum();
                probs.extend(raw.iter().map(|x| x / s));
            }
            let mut random_boxes = |count: usize| -> Vec<f32> {
                (0..count)
                    .flat_map(|_| {
                        [
                            rng.range(0.2, 0.8),
                            rng.range(0.2, 0.8),
                            rng.range(0.05, 0.4),
                            rng.range(0.05, 0.4),
                        ]
                    })
                    .collect()
            };
            let boxes = random_boxes(queries);
            let t_boxes = random_boxes(n);
            let rotation: Vec<f32> = (0..queries * 2).map(|_| rng.range(-1.2, 1.2)).collect();
            let t_rotation: Vec<f32> = (0..n)
                .flat_map(|_| {
                    let a = rng.range(-std::f32::consts::PI, std::f32::consts::PI);
                    [a.cos(), a.sin()]
                })
                .collect();
            let visibility = (0..queries).map(|_| rng.uniform()).collect();
            let t_visibility = (0..n).map(|_| rng.uniform()).collect();
            let labels = (0..n)
                .map(|_| 1 + (rng.uniform() * (classes - 1) as f32) as usize % (classes - 1))
                .collect::<Vec<_>>();
            let flip = labels.iter().map(|&l| l != 1).collect();
            Self {
                probs,
                boxes,
                rotation,
                visibility,
                labels,
                t_boxes,
                t_rotation,
                t_visibility,
                flip,
            }
        }
        fn input(&self) -> MatchInput<'_> {
            MatchInput {
                probs: &self.probs,
                boxes: &self.boxes,
                rotation: Some(&self.rotation),
                visibility: Some(&self.visibility),
            }
        }
        fn targets(&self) -> MatchTargets<'_> {
            MatchTargets {
                labels: &self.labels,
                boxes: &self.t_boxes,
                rotation: &self.t_rotation,
                visibility: &self.t_visibility,
                flip: &self.flip,
                rotation_defined: &[],
            }
        }
    }

    /// The pair cost written out independently of `cost_matrix`, term by term.
    fn pair_cost(c: &MatcherConfig, o: &Owned, classes: usize, i: usize, j: usize) -> f32 {
        let pb = four(&o.boxes, i);
        let tb = four(&o.t_boxes, j);
        let l1 = (0..4).map(|k| (pb[k] - tb[k]).abs()).sum::<f32>();
        let giou = generalized_iou_xyxy(cxcywh_to_xyxy(pb), cxcywh_to_xyxy(tb));
        let pr = two(&o.rotation, i);
        let tr = two(&o.t_rotation, j);
        let mut rot = vector_distance(pr, tr, c.rot_norm);
        if o.flip[j] {
            rot = rot.min(vector_distance(pr, [-tr[0], -tr[1]], c.rot_norm));
        }
        let vis = (o.visibility[i] - o.t_visibility[j]).abs();
        -c.cost_class * o.probs[i * classes + o.labels[j]] + c.cost_bbox * l1 - c.cost_giou * giou
            + c.cost_rot * rot
            + c.cost_vis * vis
    }

    /// Lowest total over every injective map targets -> queries.
    fn brute_force(c: &MatcherConfig, o: &Owned, classes: usize, queries: usize) -> f32 {
        fn go(
            c: &MatcherConfig,
            o: &Owned,
            classes: usize,
            queries: usize,
            j: usize,
            used: &mut [bool],
        ) -> f32 {
            if j == o.labels.len() {
                return 0.0;
            }
            let mut best = f32::INFINITY;
            for i in 0..queries {
                if !used[i] {
                    used[i] = true;
                    let rest = go(c, o, classes, queries, j + 1, used);
                    best = best.min(pair_cost(c, o, classes, i, j) + rest);
                    used[i] = false;
                }
            }
            best
        }
        go(c, o, classes, queries, 0, &mut vec![false; queries])
    }

    #[test]
    fn matcher_equals_brute_force_for_every_preset() {
        let _rng = crate::test_rng::lock();
        let (queries, classes) = (5, 4);
        let mut rng = Rng(7);
        for preset in Preset::ALL {
            let config = preset.config();
            for n in 0..=4 {
                for _ in 0..15 {
                    let o = Owned::random(&mut rng, queries, n, classes);
                    let pairs = match_image(&config, &o.input(), &o.targets()).expect("valid");
                    assert_eq!(pairs.len(), n);
                    let mut used_q = [false; 5];
                    let mut used_t = [false; 5];
                    for &(q, t) in &pairs {
                        assert!(!used_q[q] && !used_t[t], "one-to-one");
                        used_q[q] = true;
                        used_t[t] = true;
                    }
                    let total: f32 = pairs
                        .iter()
                        .map(|&(q, t)| pair_cost(&config, &o, classes, q, t))
                        .sum();
                    let best = brute_force(&config, &o, classes, queries);
                    assert!(
                        (total - best).abs() < 1e-4,
                        "{preset} n={n}: {total} vs {best}"
                    );
                }
            }
        }
    }

    #[test]
    fn flip_target_is_matched_by_its_opposite_vector() {
        // Two queries with identical boxes and classes; only the rotation differs.
        // Query 0 points along -v, query 1 is 60 degrees off v. For a can (flip), query 0 is
        // exact; for a bottle, -v is the worst direction, so query 1 wins.
        let v = [0.6f32, 0.8];
        let rotation = [-0.6, -0.8, 0.6 * 0.5 - 0.8 * 0.866, 0.6 * 0.866 + 0.8 * 0.5];
        let probs = [0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0];
        let boxes = [0.5, 0.5, 0.2, 0.2, 0.5, 0.5, 0.2, 0.2];
        let input = MatchInput {
            probs: &probs,
            boxes: &boxes,
            rotation: Some(&rotation),
            visibility: None,
        };
        for (flip, want) in [(true, 0), (false, 1)] {
            let targets = MatchTargets {
                labels: &[2],
                boxes: &[0.5, 0.5, 0.2, 0.2],
                rotation: &v,
                visibility: &[],
                flip: &[flip],
                rotation_defined: &[],
            };
            for preset in [Preset::S2, Preset::S3, Preset::S5] {
                let pairs = match_image(&preset.config(), &input, &targets).expect("valid");
                assert_eq!(pairs, vec![(want, 0)], "{preset} flip={flip}");
            }
        }
    }

    #[test]
    fn cost_terms_by_hand() {
        // One query, one target: p(class 1) = 0.7, L1 = 0.05 + 0.05 = 0.1, boxes [0.4,0.4,0.6,0.6]
        // vs [0.45,0.35,0.65,0.55]: inter 0.15*0.15 = 0.0225, union 0.08 - 0.0225 = 0.0575,
        // enclosing 0.25*0.25 = 0.0625 -> GIoU = 0.0225/0.0575 - 0.005/0.0625.
        let probs = [0.1, 0.7, 0.2];
        let boxes = [0.5, 0.5, 0.2, 0.2];
        let rotation = [0.0, 2.0];
        let input = MatchInput {
            probs: &probs,
            boxes: &boxes,
            rotation: Some(&rotation),
            visibility: Some(&[0.25]),
        };
        let targets = MatchTargets {
            labels: &[1],
            boxes: &[0.55, 0.45, 0.2, 0.2],
            rotation: &[0.0, -1.0],
            visibility: &[0.75],
            flip: &[false],
            rotation_defined: &[],
        };
        let giou = 0.0225f32 / 0.0575 - 0.005 / 0.0625;
        let s1 = cost_matrix(&Preset::S1.config(), &input, &targets).expect("valid")[0];
        assert!((s1 - (-0.7 + 5.0 * 0.1 - 2.0 * giou)).abs() < 1e-5);
        // s4 adds |(0,2)-(0,-1)|_2 = 3 and |0.25-0.75| = 0.5.
        let s4 = cost_matrix(&Preset::S4.config(), &input, &targets).expect("valid")[0];
        assert!((s4 - s1 - 3.5).abs() < 1e-5);
        // s5: 5 * 3; flip: min(3, |(0,2)-(0,1)|) = 1.
        let s5 = cost_matrix(&Preset::S5.config(), &input, &targets).expect("valid")[0];
        assert!((s5 - s1 - 15.0).abs() < 1e-5);
        let flipped = MatchTargets {
            flip: &[true],
            ..targets
        };
        let s5f = cost_matrix(&Preset::S5.config(), &input, &flipped).expect("valid")[0];
        assert!((s5f - s1 - 5.0).abs() < 1e-5);
        // An undefined direction (axis too short) costs nothing.
        let undefined = MatchTargets {
            rotation_defined: &[false],
            ..targets
        };
        let s5u = cost_matrix(&Preset::S5.config(), &input, &undefined).expect("valid")[0];
        assert!((s5u - s1).abs() < 1e-5);
    }

    #[test]
    fn batched_equals_per_image_with_an_empty_image() {
        let _rng = crate::test_rng::lock();
        let (queries, classes) = (6, 4);
        let mut rng = Rng(99);
        let images: Vec<Owned> = [3, 0, 4, 1]
            .iter()
            .map(|&n| Owned::random(&mut rng, queries, n, classes))
            .collect();
        let inputs: Vec<MatchInput> = images.iter().map(Owned::input).collect();
        let targets: Vec<MatchTargets> = images.iter().map(Owned::targets).collect();
        for preset in Preset::ALL {
            let config = preset.config();
            let batched = match_batch(&config, &inputs, &targets).expect("valid");
            assert_eq!(batched.len(), 4);
            assert!(batched[1].is_empty());
            for (b, pairs) in batched.iter().enumerate() {
                let single = match_image(&config, &inputs[b], &targets[b]).expect("valid");
                assert_eq!(pairs, &single);
                assert_eq!(pairs.len(), targets[b].len());
            }
        }
        assert!(matches!(
            match_batch(&Preset::S1.config(), &inputs[..2], &targets),
            Err(MatchError::BatchSize { .. })
        ));
    }

    #[test]
    fn errors_name_the_problem() {
        let _rng = crate::test_rng::lock();
        let o = Owned::random(&mut Rng(1), 3, 2, 4);
        let no_rot = MatchInput {
            rotation: None,
            ..o.input()
        };
        // s1 ignores the missing head; s2 needs it.
        assert!(match_image(&Preset::S1.config(), &no_rot, &o.targets()).is_ok());
        assert_eq!(
            match_image(&Preset::S2.config(), &no_rot, &o.targets()),
            Err(MatchError::MissingPrediction("rotation"))
        );
        let mut nan = o.probs.clone();
        nan[0] = f32::NAN;
        let labels = [0usize, 1];
        let bad = MatchInput {
            probs: &nan,
            ..o.input()
        };
        let t = MatchTargets {
            labels: &labels,
            ..o.targets()
        };
        assert!(matches!(
            match_image(&Preset::S1.config(), &bad, &t),
            Err(MatchError::Assignment(AssignmentError::NonFinite { .. }))
        ));
        let t = MatchTargets {
            labels: &[4, 1],
            ..o.targets()
        };
        assert_eq!(
            match_image(&Preset::S1.config(), &o.input(), &t),
            Err(MatchError::LabelOutOfRange {
                label: 4,
                classes: 4
            })
        );
        let t = MatchTargets {
            boxes: &o.t_boxes[..7],
            ..o.targets()
        };
        assert!(matches!(
            match_image(&Preset::S1.config(), &o.input(), &t),
            Err(MatchError::Shape {
                what: "target boxes",
                ..
            })
        ));
    }

    #[test]
    fn one_to_many_gives_each_target_k_queries_at_least_cost() {
        let _rng = crate::test_rng::lock();
        let (queries, classes) = (5, 4);
        let mut rng = Rng(11);
        let config = Preset::S2.config();
        for (n, copies) in [(2, 2), (2, 3), (1, 5), (3, 1)] {
            let o = Owned::random(&mut rng, queries, n, classes);
            let pairs =
                match_one_to_many(&config, &o.input(), &o.targets(), copies).expect("valid");
            assert_eq!(pairs.len(), (n * copies).min(queries));
            let mut per_target = vec![0; n];
            for w in pairs.windows(2) {
                assert!(w[0].0 < w[1].0, "distinct queries, sorted");
            }
            for &(_, t) in &pairs {
                per_target[t] += 1;
            }
            assert!(per_target.iter().all(|&c| c <= copies));
            // Brute force: the best injective map of n * copies target copies into queries.
            let copied = Owned {
                labels: o.labels.repeat(copies),
                t_boxes: o.t_boxes.repeat(copies),
                t_rotation: o.t_rotation.repeat(copies),
                t_visibility: o.t_visibility.repeat(copies),
                flip: o.flip.repeat(copies),
                probs: o.probs.clone(),
                boxes: o.boxes.clone(),
                rotation: o.rotation.clone(),
                visibility: o.visibility.clone(),
            };
            if n * copies <= queries {
                let total: f32 = pairs
                    .iter()
                    .map(|&(q, t)| pair_cost(&config, &o, classes, q, t))
                    .sum();
                let best = brute_force(&config, &copied, classes, queries);
                assert!((total - best).abs() < 1e-4, "n={n} copies={copies}");
                assert!(per_target.iter().all(|&c| c == copies));
            }
        }
        let o = Owned::random(&mut rng, queries, 3, classes);
        assert_eq!(
            match_one_to_many(&config, &o.input(), &o.targets(), 1).expect("valid"),
            match_image(&config, &o.input(), &o.targets()).expect("valid")
        );
    }

    #[test]
    fn presets_parse_print_and_serialise() {
        for (i, preset) in Preset::ALL.iter().enumerate() {
            let name = format!("s{}", i + 1);
            assert_eq!(name.parse::<Preset>(), Ok(*preset));
            assert_eq!(preset.to_string(), name);
            assert_eq!(
                serde_json::to_string(preset).expect("json"),
                format!("\"{name}\"")
            );
        }
        assert!("s6".parse::<Preset>().is_err());
        assert_eq!(MatcherConfig::default(), Preset::S1.config());
        let s3 = Preset::S3.config();
        assert_eq!(
            (s3.cost_rot, s3.rot_norm, s3.cost_vis),
            (1.0, RotNorm::L1, 0.0)
        );
        let s5 = Preset::S5.config();
        assert_eq!(
            (s5.cost_class, s5.cost_bbox, s5.cost_giou, s5.cost_rot),
            (1.0, 5.0, 2.0, 5.0)
        );
        let json = serde_json::to_string(&Preset::S4.config()).expect("json");
        let back: MatcherConfig = serde_json::from_str(&json).expect("json");
        assert_eq!(back, Preset::S4.config());
    }

    #[test]
    fn batch_predictions_from_tensors() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let logits =
            Tensor::<1>::from_floats([0.0, 1.0, 2.0, 0.0, 0.0, 0.0], &device).reshape([1, 2, 3]);
        let boxes = Tensor::<1>::from_floats([0.5, 0.5, 0.2, 0.2, 0.3, 0.3, 0.1, 0.1], &device)
            .reshape([1, 2, 4]);
        let p = BatchPredictions::from_tensors(logits, boxes, None, None);
        assert_eq!((p.batch, p.queries, p.classes), (1, 2, 3));
        let e = [1.0f32, 1f32.exp(), 2f32.exp()];
        let s: f32 = e.iter().sum();
        for (k, ek) in e.iter().enumerate() {
            assert!((p.probs[k] - ek / s).abs() < 1e-6);
            assert!((p.probs[3 + k] - 1.0 / 3.0).abs() < 1e-6);
        }
        let img = p.image(0);
        assert_eq!(img.queries(), 2);
        assert_eq!(img.boxes[4], 0.3);
        assert!(img.rotation.is_none());
    }
}
