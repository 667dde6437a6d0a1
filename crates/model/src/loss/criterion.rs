//! The training loss: DETR's `SetCriterion` (facebookresearch/detr `models/detr.py`) with the paper's
//! rotation and visibility terms, differentiable in burn.
//!
//! Per decoder layer (the final one and, with `aux`, every earlier one, each matched separately by
//! the Hungarian matcher and weighted alike):
//!
//! ```text
//! ce   = sum_i w_i nll_i / sum_i w_i        over all queries; w_i = eos_coef for no-object targets
//!        nll_i = -log p_i(c_i); IoU-aware: -(u_i log p_i(c_i) + (1 - u_i) log p_i(no object)) for a
//!        matched query, u_i = IoU(b_i, b*) detached
//! bbox = sum_matched |b - b*|_1 / N         N = target boxes in the batch, clamped >= 1
//! giou = sum_matched (1 - GIoU(b, b*)) / N
//! rot  = sum_matched H(r - r*) / N          H = Huber(delta 1) summed over (dx, dy); flip classes:
//!                                           min(H(r - r*), H(r + r*))
//! vis  = sum_matched H(v - v*) / N
//! pol  = sum_matched,directed BCE(l, [r . r* sign(l) > 0]) / N   with the polarity head only
//! total = sum_layers w_ce ce + w_bbox bbox + w_giou giou + w_rot rot + w_vis vis (+ w_pol pol)
//! ```
//!
//! With the polarity head ([`crate::nn::polarity`]) the network's heading is its axis times the sign
//! of the polarity logit `l`. The rotation term then takes the better of `r` and `-r` for every class
//! (it learns the axis only), and the polarity term, a binary cross-entropy on the logit, learns the
//! sign for classes with a direction: its target is whether the axis `r sign(l)` points the true way
//! (as SECOND's direction classifier, which is trained on whether the box's heading lies within 180
//! degrees of the truth).
//!
//! With `iou_aware` the class target of a matched query is soft: the IoU of its box with its object's
//! on the object's class, the rest on no object (the IoU target of the varifocal loss that RT-DETR,
//! D-FINE and DEIM train their scores with, here in DETR's softmax form: a softmax column cannot be
//! trained towards a value with a sigmoid BCE). The score then estimates how well the box is placed,
//! which is what ranks a pick list and what query selection keeps; unmatched queries are unchanged.
//!
//! With `dense_encoder` K >= 1 (query selection only) every encoder token's proposal, kept or not, is
//! scored too, one-to-many: each object is matched to K tokens (its targets repeated K times and
//! matched one-to-one by the class, box and GIoU costs, as H-DETR's hybrid branch), with the terms
//! above (ce over every token, the rest over the pairs, N = the pairs). The kept proposals alone
//! teach query selection nothing about the tokens it failed to keep; this term does, on the whole
//! map, as Co-DETR's one-to-many heads on the encoder do. Padded tokens take part as no-object
//! tokens (an image batch of one size has none).
//!
//! Differences from DETR: the loss terms are named struct fields rather than string keys; the
//! cardinality and class-error logging terms are left out (they carry no gradient); the rotation and
//! visibility terms are new. The rotation loss compares the raw (not normalised) predicted vector
//! with the unit target, so the head also learns unit length and the loss stays defined at 0.

use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use serde::{Deserialize, Serialize};

use crate::box_ops::{
    cxcywh_to_xyxy, cxcywh_to_xyxy_tensor, generalized_iou_elementwise, iou_xyxy,
};
use crate::loss::matcher::{
    BatchPredictions, MatchError, MatchTargets, MatcherConfig, match_batch, match_one_to_many,
};
use crate::loss::rotation::angle_error_rad;
use crate::nn::denoising::DenoisingPlan;
use crate::nn::detr::{DetrPoseOutput, LayerOutput};

/// Per image, the `(query, target)` pairs of one layer's matching, sorted by query.
pub type Matches = Vec<Vec<(usize, usize)>>;

/// Loss weights and the no-object weight. Defaults are DETR's for CE, box L1 and GIoU (1, 5, 2;
/// eos_coef 0.1; auxiliary losses on).
///
/// The paper gives no weights for the two new terms; the defaults are `w_rot = 5`, `w_vis = 1`:
/// - rotation: the Huber loss of the 2-vector behaves like the box L1 loss far from the target (an
///   L1 pull of slope 1 per component) and decays to 0.5 |dr|^2 near it, so giving it the box L1
///   weight (5) makes a wrong direction pull as hard as a wrong box, while small angle errors
///   (10 deg ~ |dr| 0.17 -> 0.015) do not swamp the detection terms. The paper's best matcher
///   scenario weights rotation 5 as well.
/// - visibility: a sigmoid output in [0, 1], so its Huber loss is always quadratic (at most 0.5);
///   it ranks objects for grasping rather than locating them, and weight 1 (CE's) keeps it from
///   competing with the box and direction terms. With the paper's unnormalised output
///   (`visibility_activation = none`) the same loss applies to the raw score, which is then linear
///   beyond an error of 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CriterionConfig {
    /// Object classes (the no-object index is `num_classes`; logits have `num_classes + 1`).
    pub num_classes: usize,
    /// Relative class weight of the no-object class in CE (DETR's `eos_coef`, 0.1).
    pub eos_coef: f32,
    /// Weight of the classification loss (1).
    pub w_ce: f32,
    /// Weight of the L1 box loss (5).
    pub w_bbox: f32,
    /// Weight of the GIoU box loss (2).
    pub w_giou: f32,
    /// Weight of the Huber rotation loss (5; see the struct doc).
    pub w_rot: f32,
    /// Weight of the Huber visibility loss (1; see the struct doc).
    pub w_vis: f32,
    /// Weight of the polarity loss (2, GIoU's), with the polarity head only. Chosen, not tuned: its
    /// cross-entropy is 0.69 per bottle at chance (1.4 weighted), below the 7.5 that the Huber
    /// rotation term charged a bottle pointing exactly backwards (|r - r*| = 2: 1.5, times 5), so the
    /// sign decision pulls without swamping the box and class terms.
    pub w_pol: f32,
    /// Add the same losses for every earlier decoder layer (DETR's `aux_loss`, on).
    pub aux: bool,
    /// IoU-aware classification (off): a matched query's class target is its box's IoU with the
    /// object on the object's class and the rest on no object (see the module doc).
    pub iou_aware: bool,
    /// One-to-many matching of the earlier decoder layers (0: off): with K >= 2 every earlier
    /// decoder layer is matched to its targets repeated K times (each object gets up to K queries,
    /// [`crate::loss::matcher::match_one_to_many`]), while the final layer and the encoder
    /// proposals stay one-to-one, so inference keeps one detection per object (H-DETR's hybrid
    /// layer scheme).
    pub one_to_many: usize,
    /// Weight, relative to `w_rot`, of the rotation loss of the head on pixels run again on each
    /// matched object's ground-truth box (0: off; [`crate::loss::rotation_on_truth`]).
    pub w_rot_truth: f32,
    /// One-to-many supervision of every encoder token's proposal (0: off): each object gets K
    /// tokens (see the module doc). Needs query selection and the model's dense proposals
    /// ([`crate::nn::detr::DetrPose::forward_training`]).
    pub dense_encoder: usize,
}

impl Default for CriterionConfig {
    fn default() -> Self {
        Self {
            num_classes: 4,
            eos_coef: 0.1,
            w_ce: 1.0,
            w_bbox: 5.0,
            w_giou: 2.0,
            w_rot: 5.0,
            w_vis: 1.0,
            w_pol: 2.0,
            aux: true,
            iou_aware: false,
            one_to_many: 0,
            w_rot_truth: 0.0,
            dense_encoder: 0,
        }
    }
}

/// Why the loss could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CriterionError {
    /// Different numbers of prediction and target images.
    #[error("{predictions} prediction images but {targets} target images")]
    BatchSize {
        /// Images in the predictions.
        predictions: usize,
        /// Images in the targets.
        targets: usize,
    },
    /// The logits do not have `num_classes + 1` scores.
    #[error("logits have {found} class scores, the criterion expects num_classes + 1 = {expected}")]
    Classes {
        /// `num_classes + 1`.
        expected: usize,
        /// Scores found.
        found: usize,
    },
    /// A target field of one image has the wrong length (or a label is out of range).
    #[error("targets of image {image}: `{what}` has {found} values, expected {expected}")]
    Targets {
        /// Image index in the batch.
        image: usize,
        /// Field name.
        what: &'static str,
        /// Expected values.
        expected: usize,
        /// Values found.
        found: usize,
    },
    /// A given match names a query or target that does not exist.
    #[error(
        "match of image {image}: pair (query {query}, target {target}) outside {queries} queries x {targets} targets"
    )]
    Pair {
        /// Image index in the batch.
        image: usize,
        /// Query of the pair.
        query: usize,
        /// Target of the pair.
        target: usize,
        /// Queries per image.
        queries: usize,
        /// Targets of the image.
        targets: usize,
    },
    /// `dense_encoder` is on but the output holds no dense proposals.
    #[error(
        "dense encoder supervision needs every token's proposal: a model with query selection run \
         by DetrPose::forward_training with dense proposals"
    )]
    NoDenseProposals,
    /// Matching failed (a NaN prediction, usually).
    #[error("matching: {0}")]
    Match(#[from] MatchError),
}

/// One image's ground truth; `n` objects.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageTargets {
    /// `[n]` class indices = category ids (1..=num_classes - 1 in our data; never the no-object).
    pub labels: Vec<usize>,
    /// `[n, 4]` boxes (cx, cy, w, h), normalised to [0, 1] by the unpadded image size.
    pub boxes: Vec<f32>,
    /// `[n, 2]` unit long-axis vectors, image axes (x right, y down).
    pub rotation: Vec<f32>,
    /// `[n]` visible fraction in [0, 1].
    pub visibility: Vec<f32>,
    /// `[n]` true for classes with flip symmetry (v ~ -v).
    pub flip: Vec<bool>,
    /// `[n]` whether the direction is defined (projected axis long enough): an undefined one gets no
    /// rotation loss and no rotation matching cost. Empty: every direction is defined.
    pub rotation_defined: Vec<bool>,
}

impl ImageTargets {
    /// Number of objects.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when the image has no objects.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Borrowed view for the matcher.
    pub fn as_match_targets(&self) -> MatchTargets<'_> {
        MatchTargets {
            labels: &self.labels,
            boxes: &self.boxes,
            rotation: &self.rotation,
            visibility: &self.visibility,
            flip: &self.flip,
            rotation_defined: &self.rotation_defined,
        }
    }

    fn check(&self, image: usize, num_classes: usize) -> Result<(), CriterionError> {
        let n = self.len();
        let lengths = [
            ("boxes", self.boxes.len(), n * 4),
            ("rotation", self.rotation.len(), n * 2),
            ("visibility", self.visibility.len(), n),
            ("flip", self.flip.len(), n),
        ];
        for (what, found, expected) in lengths {
            if found != expected {
                return Err(CriterionError::Targets {
                    image,
                    what,
                    expected,
                    found,
                });
            }
        }
        let defined = self.rotation_defined.len();
        if defined != 0 && defined != n {
            return Err(CriterionError::Targets {
                image,
                what: "rotation_defined",
                expected: n,
                found: defined,
            });
        }
        if let Some(&label) = self.labels.iter().find(|&&l| l >= num_classes) {
            return Err(CriterionError::Targets {
                image,
                what: "labels (a label >= num_classes)",
                expected: num_classes,
                found: label,
            });
        }
        Ok(())
    }
}

/// One decoder layer's unweighted loss terms, each a `[1]` tensor in the autodiff graph.
#[derive(Debug, Clone)]
pub struct LayerLosses {
    /// Weighted-mean cross-entropy over all queries.
    pub ce: Tensor<1>,
    /// L1 box loss per target box.
    pub bbox: Tensor<1>,
    /// 1 - GIoU per target box.
    pub giou: Tensor<1>,
    /// Huber rotation loss per target box; `None` without a rotation head.
    pub rotation: Option<Tensor<1>>,
    /// Huber visibility loss per target box; `None` without a visibility head.
    pub visibility: Option<Tensor<1>>,
    /// Polarity cross-entropy per target box; `None` without a polarity head.
    pub polarity: Option<Tensor<1>>,
}

/// [`LayerLosses`] read back as numbers, for logs.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LossValues {
    /// Cross-entropy.
    pub ce: f32,
    /// L1 box loss.
    pub bbox: f32,
    /// GIoU loss.
    pub giou: f32,
    /// Rotation loss (0 without the head).
    pub rotation: f32,
    /// Visibility loss (0 without the head).
    pub visibility: f32,
    /// Polarity loss (0 without the head).
    #[serde(default)]
    pub polarity: f32,
}

impl LossValues {
    /// Term by term sum (the parts of a batch from [`Criterion::forward_part`] add up to the whole).
    pub fn add(&self, other: &LossValues) -> LossValues {
        LossValues {
            ce: self.ce + other.ce,
            bbox: self.bbox + other.bbox,
            giou: self.giou + other.giou,
            rotation: self.rotation + other.rotation,
            visibility: self.visibility + other.visibility,
            polarity: self.polarity + other.polarity,
        }
    }

    /// The terms with their names (`ce`, `bbox`, `giou`, `rotation`, `visibility`, `polarity`), for
    /// logs.
    pub fn terms(&self) -> [(&'static str, f32); 6] {
        [
            ("ce", self.ce),
            ("bbox", self.bbox),
            ("giou", self.giou),
            ("rotation", self.rotation),
            ("visibility", self.visibility),
            ("polarity", self.polarity),
        ]
    }

    /// The name and value of the first NaN or infinite term, if any (to stop training with an
    /// error that names the term).
    pub fn first_non_finite(&self) -> Option<(&'static str, f32)> {
        self.terms().into_iter().find(|(_, v)| !v.is_finite())
    }
}

fn scalar(t: &Tensor<1>) -> f32 {
    t.clone()
        .detach()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("data converted to f32 reads as f32")[0]
}

impl LayerLosses {
    /// w_ce ce + w_bbox bbox + w_giou giou (+ w_rot rot + w_vis vis), `[1]`.
    pub fn weighted(&self, config: &CriterionConfig) -> Tensor<1> {
        let mut total = self.ce.clone() * config.w_ce
            + self.bbox.clone() * config.w_bbox
            + self.giou.clone() * config.w_giou;
        if let Some(r) = &self.rotation {
            total = total + r.clone() * config.w_rot;
        }
        if let Some(v) = &self.visibility {
            total = total + v.clone() * config.w_vis;
        }
        if let Some(p) = &self.polarity {
            total = total + p.clone() * config.w_pol;
        }
        total
    }

    /// The terms as numbers (reads the tensors back; for logging).
    pub fn values(&self) -> LossValues {
        LossValues {
            ce: scalar(&self.ce),
            bbox: scalar(&self.bbox),
            giou: scalar(&self.giou),
            rotation: self.rotation.as_ref().map_or(0.0, scalar),
            visibility: self.visibility.as_ref().map_or(0.0, scalar),
            polarity: self.polarity.as_ref().map_or(0.0, scalar),
        }
    }
}

/// The denoising slots' losses ([`Criterion::denoising`]).
#[derive(Debug, Clone)]
pub struct DenoisingLosses {
    /// Sum over decoder layers of the weighted terms, `[1]` (add it to the criterion's total).
    pub total: Tensor<1>,
    /// The last decoder layer's terms.
    pub final_layer: LayerLosses,
}

/// The criterion's result.
#[derive(Debug, Clone)]
pub struct CriterionOutput {
    /// Sum over layers of the weighted terms, `[1]`: call `backward()` on this.
    pub total: Tensor<1>,
    /// The final decoder layer's terms.
    pub final_layer: LayerLosses,
    /// The earlier layers' terms, first to last-but-one, then the encoder proposals' when the model
    /// has query selection (empty when `aux` is off).
    pub aux: Vec<LayerLosses>,
    /// Every encoder token's terms, one-to-many, with [`CriterionConfig::dense_encoder`].
    pub dense_encoder: Option<LayerLosses>,
    /// The final layer's matches, per image: `(query, target)` sorted by query.
    pub matches: Matches,
    /// N: target boxes in the batch, clamped >= 1 (the box, rotation and visibility divisor).
    pub num_boxes: f32,
    /// Final layer: % of matched queries whose top-scoring class (no-object included) is not the
    /// target's (DETR's logged `class_error`); 0 without targets.
    pub class_error_pct: f32,
    /// Final layer: mean symmetry-aware angle error (radians) over matched objects, from
    /// [`angle_error_rad`]; `None` without a rotation head or without targets. Every matched
    /// object counts (targets carry no axis length to leave out near-vertical axes).
    pub angle_error_rad: Option<f32>,
}

/// Detached statistics of the final layer's matches, for logs.
struct MatchStats {
    class_error_pct: f32,
    angle_error_rad: Option<f32>,
}

impl MatchStats {
    fn new(
        pred: &BatchPredictions,
        targets: &[ImageTargets],
        matches: &[Vec<(usize, usize)>],
    ) -> Self {
        let (mut wrong, mut count, mut angle_sum) = (0usize, 0usize, 0f32);
        for (b, (pairs, t)) in matches.iter().zip(targets).enumerate() {
            let image = pred.image(b);
            for &(q, j) in pairs {
                let probs = &image.probs[q * pred.classes..(q + 1) * pred.classes];
                let top = probs
                    .iter()
                    .enumerate()
                    .fold((0, f32::NEG_INFINITY), |best, (c, &p)| {
                        if p > best.1 { (c, p) } else { best }
                    })
                    .0;
                wrong += usize::from(top != t.labels[j]);
                count += 1;
                if let Some(r) = image.rotation {
                    let truth = [t.rotation[2 * j], t.rotation[2 * j + 1]];
                    angle_sum += angle_error_rad([r[2 * q], r[2 * q + 1]], truth, t.flip[j]);
                }
            }
        }
        Self {
            class_error_pct: if count == 0 {
                0.0
            } else {
                100.0 * wrong as f32 / count as f32
            },
            angle_error_rad: (pred.rotation.is_some() && count > 0)
                .then(|| angle_sum / count as f32),
        }
    }
}

/// The set criterion: a matcher plus loss weights.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Criterion {
    /// Loss weights.
    pub config: CriterionConfig,
    /// Matching cost used for every layer.
    pub matcher: MatcherConfig,
}

/// Borrowed predictions of one decoder layer (shapes as [`LayerOutput`]).
#[derive(Debug, Clone, Copy)]
pub struct LayerPredictions<'a> {
    /// `[batch, queries, num_classes + 1]` class logits, last = no object.
    pub logits: &'a Tensor<3>,
    /// `[batch, queries, 4]` boxes (cx, cy, w, h) in [0, 1].
    pub boxes: &'a Tensor<3>,
    /// `[batch, queries, 2]` raw rotation vectors.
    pub rotation: Option<&'a Tensor<3>>,
    /// `[batch, queries, 1]` visibility in [0, 1].
    pub visibility: Option<&'a Tensor<3>>,
    /// `[batch, queries, 1]` polarity logits (with the polarity head).
    pub polarity: Option<&'a Tensor<3>>,
}

impl<'a> From<&'a LayerOutput> for LayerPredictions<'a> {
    fn from(layer: &'a LayerOutput) -> Self {
        Self {
            logits: &layer.logits,
            boxes: &layer.boxes,
            rotation: layer.rotation.as_ref(),
            visibility: layer.visibility.as_ref(),
            polarity: layer.polarity.as_ref(),
        }
    }
}

impl<'a> From<&'a DetrPoseOutput> for LayerPredictions<'a> {
    fn from(output: &'a DetrPoseOutput) -> Self {
        Self {
            logits: &output.logits,
            boxes: &output.boxes,
            rotation: output.rotation.as_ref(),
            visibility: output.visibility.as_ref(),
            polarity: output.polarity.as_ref(),
        }
    }
}

/// Elementwise Huber loss: 0.5 x^2 for |x| <= delta, delta (|x| - 0.5 delta) beyond (= PyTorch's
/// `huber_loss(reduction="none")`; with delta 1 also `smooth_l1_loss`).
pub fn huber<const D: usize>(x: Tensor<D>, delta: f32) -> Tensor<D> {
    let a = x.abs();
    // m = min(|x|, delta): 0.5 m^2 + delta (|x| - m) is both branches in one expression.
    let m = a.clone().clamp_max(delta);
    m.clone().powi_scalar(2) * 0.5 + (a - m) * delta
}

/// The targets of the matched pairs, gathered in the order of the flat query indices.
struct Gathered {
    /// Flat indices `b * queries + q` of the matched queries.
    query_index: Vec<i64>,
    boxes: Vec<f32>,
    rotation: Vec<f32>,
    visibility: Vec<f32>,
    flip: Vec<bool>,
    /// 1 where the direction is defined, 0 where it is not (no rotation loss).
    rotation_weight: Vec<f32>,
    /// `[batch * queries]` target class per query (no-object where unmatched).
    classes: Vec<i64>,
}

impl Criterion {
    /// A criterion from loss weights and a matching cost.
    pub fn new(config: CriterionConfig, matcher: MatcherConfig) -> Self {
        Self { config, matcher }
    }

    /// All losses of a model output against one [`ImageTargets`] per image.
    pub fn forward(
        &self,
        output: &DetrPoseOutput,
        targets: &[ImageTargets],
    ) -> Result<CriterionOutput, CriterionError> {
        let aux = self.aux_layers(output);
        let decoder = aux.len().min(output.aux.len());
        let dense = self.dense_layer(output)?;
        self.forward_with(
            LayerPredictions::from(output),
            &aux,
            decoder,
            dense,
            targets,
            None,
        )
    }

    /// Whether this criterion scores every encoder token's proposal, so the model must return them
    /// ([`crate::nn::detr::DetrPose::forward_training`]'s `dense_proposals`).
    pub fn wants_dense_proposals(&self) -> bool {
        self.config.dense_encoder > 0
    }

    /// Every token's proposals when [`CriterionConfig::dense_encoder`] asks for them.
    fn dense_layer<'a>(
        &self,
        output: &'a DetrPoseOutput,
    ) -> Result<Option<LayerPredictions<'a>>, CriterionError> {
        if !self.wants_dense_proposals() {
            return Ok(None);
        }
        output
            .encoder_dense
            .as_ref()
            .map(|layer| Some(LayerPredictions::from(layer)))
            .ok_or(CriterionError::NoDenseProposals)
    }

    /// The layers scored besides the final one: every earlier decoder layer, then query selection's
    /// kept encoder proposals (matched and scored like one more layer); none with `aux` off.
    fn aux_layers<'a>(&self, output: &'a DetrPoseOutput) -> Vec<LayerPredictions<'a>> {
        if !self.config.aux {
            return Vec::new();
        }
        output
            .aux
            .iter()
            .chain(output.encoder.as_ref())
            .map(LayerPredictions::from)
            .collect()
    }

    /// [`Criterion::forward`] for one part of a batch (a shard of data-parallel training):
    /// `whole_batch` holds the target count of every image of the whole batch, this part's included.
    /// The divisors are the whole batch's (N for the box, rotation and visibility sums, as DETR's
    /// all-reduced `num_boxes`; the total class weight for CE), so the parts' `total`s, their terms
    /// and their gradients add up to those of the whole batch in one call.
    pub fn forward_part(
        &self,
        output: &DetrPoseOutput,
        targets: &[ImageTargets],
        whole_batch: &[usize],
    ) -> Result<CriterionOutput, CriterionError> {
        if whole_batch.len() < targets.len() {
            return Err(CriterionError::BatchSize {
                predictions: whole_batch.len(),
                targets: targets.len(),
            });
        }
        let aux = self.aux_layers(output);
        let decoder = aux.len().min(output.aux.len());
        let dense = self.dense_layer(output)?;
        self.forward_with(
            LayerPredictions::from(output),
            &aux,
            decoder,
            dense,
            targets,
            Some(whole_batch),
        )
    }

    /// [`Criterion::forward`] on borrowed layers: `final_layer` and `aux` (first to
    /// last-but-one decoder layers; pass none to skip auxiliary losses).
    pub fn forward_layers(
        &self,
        final_layer: LayerPredictions<'_>,
        aux: &[LayerPredictions<'_>],
        targets: &[ImageTargets],
    ) -> Result<CriterionOutput, CriterionError> {
        self.forward_with(final_layer, aux, aux.len(), None, targets, None)
    }

    /// The losses with the divisors of `whole_batch` (target counts per image) when given, else of
    /// `targets`. The first `decoder` of `aux` are earlier decoder layers (matched one-to-many
    /// when [`CriterionConfig::one_to_many`] asks), the rest encoder proposals; `dense` is every
    /// token's proposal, scored one-to-many ([`CriterionConfig::dense_encoder`]).
    fn forward_with(
        &self,
        final_layer: LayerPredictions<'_>,
        aux: &[LayerPredictions<'_>],
        decoder: usize,
        dense: Option<LayerPredictions<'_>>,
        targets: &[ImageTargets],
        whole_batch: Option<&[usize]>,
    ) -> Result<CriterionOutput, CriterionError> {
        let [batch, _, _] = final_layer.logits.dims();
        if batch != targets.len() {
            return Err(CriterionError::BatchSize {
                predictions: batch,
                targets: targets.len(),
            });
        }
        for (image, t) in targets.iter().enumerate() {
            t.check(image, self.config.num_classes)?;
        }
        // DETR: num_boxes = targets in the batch, clamped >= 1, shared by every layer.
        // A part of a batch divides by the whole batch's sums; a whole batch by its own (the CE
        // weight summed over its queries, as PyTorch does).
        let counts: Vec<usize> = targets.iter().map(ImageTargets::len).collect();
        let counts = whole_batch.unwrap_or(&counts);
        let num_boxes = (counts.iter().sum::<usize>() as f32).max(1.0);
        let divisors = |layer: &LayerPredictions<'_>| Divisors {
            num_boxes,
            class_weight: whole_batch
                .and_then(|whole| self.class_weight_sum(layer.logits.dims()[1], whole)),
        };
        let (final_detached, matches) = self.match_layer(final_layer, targets)?;
        let final_losses =
            self.layer_losses(final_layer, targets, &matches, divisors(&final_layer), None)?;
        let stats = MatchStats::new(&final_detached, targets, &matches);
        let mut total = final_losses.weighted(&self.config);
        let mut aux_losses = Vec::with_capacity(aux.len());
        let copies = self.config.one_to_many;
        for (index, layer) in aux.iter().enumerate() {
            let (layer_matches, layer_divisors) = if index < decoder && copies >= 2 {
                let queries = layer.logits.dims()[1];
                let matches =
                    self.match_layer_one_to_many(&self.matcher, *layer, targets, copies)?;
                (
                    matches,
                    self.one_to_many_divisors(queries, counts, copies, whole_batch.is_some()),
                )
            } else {
                (self.match_layer(*layer, targets)?.1, divisors(layer))
            };
            let losses =
                self.layer_losses(*layer, targets, &layer_matches, layer_divisors, None)?;
            total = total + losses.weighted(&self.config);
            aux_losses.push(losses);
        }
        let dense_losses = match dense {
            Some(layer) => {
                let k = self.config.dense_encoder;
                // Its proposals carry no rotation or visibility: DETR's three costs only.
                let matcher = MatcherConfig {
                    cost_rot: 0.0,
                    cost_vis: 0.0,
                    ..self.matcher
                };
                let matches = self.match_layer_one_to_many(&matcher, layer, targets, k)?;
                let tokens = layer.logits.dims()[1];
                let divisors = self.one_to_many_divisors(tokens, counts, k, whole_batch.is_some());
                let losses = self.layer_losses(layer, targets, &matches, divisors, None)?;
                total = total + losses.weighted(&self.config);
                Some(losses)
            }
            None => None,
        };
        Ok(CriterionOutput {
            total,
            final_layer: final_losses,
            aux: aux_losses,
            dense_encoder: dense_losses,
            matches,
            num_boxes,
            class_error_pct: stats.class_error_pct,
            angle_error_rad: stats.angle_error_rad,
        })
    }

    /// One-to-many matching of one layer by `matcher`: each image's targets repeated `copies` times.
    fn match_layer_one_to_many(
        &self,
        matcher: &MatcherConfig,
        layer: LayerPredictions<'_>,
        targets: &[ImageTargets],
        copies: usize,
    ) -> Result<Matches, CriterionError> {
        self.detached(layer)?
            .images()
            .iter()
            .zip(targets)
            .map(|(prediction, t)| {
                // Sorted by query, as the one-to-one matches are.
                Ok(match_one_to_many(
                    matcher,
                    prediction,
                    &t.as_match_targets(),
                    copies,
                )?)
            })
            .collect()
    }

    /// The divisors of a one-to-many layer for images with these target counts: N = the pairs
    /// (each object counts once per query it gets, `min(n K, queries)` per image, as H-DETR divides
    /// by its repeated targets) and, for a part of a batch, the whole batch's CE weight with those
    /// pairs matched.
    fn one_to_many_divisors(
        &self,
        queries: usize,
        counts: &[usize],
        copies: usize,
        part: bool,
    ) -> Divisors {
        let matched = |n: usize| (n * copies).min(queries);
        let pairs: usize = counts.iter().map(|&n| matched(n)).sum();
        let class_weight = part.then(|| {
            counts
                .iter()
                .map(|&n| self.image_class_weight(queries, matched(n)))
                .sum()
        });
        Divisors {
            num_boxes: (pairs as f32).max(1.0),
            class_weight,
        }
    }

    /// Hungarian matching of one layer (on detached predictions); also returns those predictions.
    fn match_layer(
        &self,
        layer: LayerPredictions<'_>,
        targets: &[ImageTargets],
    ) -> Result<(BatchPredictions, Matches), CriterionError> {
        let detached = self.detached(layer)?;
        let match_targets: Vec<MatchTargets> =
            targets.iter().map(ImageTargets::as_match_targets).collect();
        let matches = match_batch(&self.matcher, &detached.images(), &match_targets)?;
        Ok((detached, matches))
    }

    /// One layer's predictions copied out of the graph for matching (its class count checked).
    fn detached(&self, layer: LayerPredictions<'_>) -> Result<BatchPredictions, CriterionError> {
        let [_, _, classes] = layer.logits.dims();
        if classes != self.config.num_classes + 1 {
            return Err(CriterionError::Classes {
                expected: self.config.num_classes + 1,
                found: classes,
            });
        }
        Ok(BatchPredictions::from_tensors(
            layer.logits.clone(),
            layer.boxes.clone(),
            layer.rotation.cloned(),
            layer.visibility.cloned(),
        ))
    }

    /// One layer's terms for given matches (`(query, target)` per image), without matching: for
    /// queries whose targets are known by construction (query denoising) or matched by the caller
    /// (grouped matching: match each group, offset its query indices, concatenate). `num_boxes` is
    /// the divisor N of the box, rotation and visibility sums (DETR: targets in the batch, >= 1).
    pub fn losses_for_matches(
        &self,
        layer: LayerPredictions<'_>,
        targets: &[ImageTargets],
        matches: &[Vec<(usize, usize)>],
        num_boxes: f32,
    ) -> Result<LayerLosses, CriterionError> {
        let divisors = Divisors {
            num_boxes,
            class_weight: None,
        };
        self.layer_losses(layer, targets, matches, divisors, None)
    }

    /// The losses of the denoising slots of `plan` ([`crate::nn::denoising`]), every decoder
    /// layer's `layers` (first to last) scored alike on the plan's known pairs: positives against
    /// their object, negatives as no object, padding slots left out. The divisors are DINO's: N
    /// times the groups for the box, rotation and visibility sums (each group weighs as much as the
    /// selected queries), and the whole batch's CE class weight (`whole_batch`: target counts per
    /// image of the whole batch when `targets` is a part of it, else `targets`' own).
    pub fn denoising(
        &self,
        layers: &[LayerOutput],
        targets: &[ImageTargets],
        plan: &DenoisingPlan,
        whole_batch: Option<&[usize]>,
    ) -> Result<DenoisingLosses, CriterionError> {
        let counts: Vec<usize> = targets.iter().map(ImageTargets::len).collect();
        let objects = whole_batch.unwrap_or(&counts).iter().sum::<usize>() as f32;
        let groups = plan.groups as f32;
        let divisors = Divisors {
            num_boxes: (objects * groups).max(1.0),
            // Every object has one positive (weight 1) and one negative (eos_coef) per group.
            class_weight: Some(objects * groups * (1.0 + self.config.eos_coef)),
        };
        let mut per_layer = Vec::with_capacity(layers.len());
        for layer in layers {
            let losses = self.layer_losses(
                LayerPredictions::from(layer),
                targets,
                &plan.matches,
                divisors,
                Some(&plan.padding),
            )?;
            per_layer.push(losses);
        }
        let total = per_layer
            .iter()
            .map(|l| l.weighted(&self.config))
            .reduce(|a, b| a + b)
            .expect("at least one decoder layer");
        let final_layer = per_layer.pop().expect("at least one decoder layer");
        Ok(DenoisingLosses { total, final_layer })
    }

    /// The total CE class weight of a batch with these target counts per image, when every
    /// target is matched (queries >= targets, as the Hungarian matching then does): matched queries
    /// weigh 1, the others `eos_coef`. `None` when an image has more targets than queries.
    fn class_weight_sum(&self, queries: usize, target_counts: &[usize]) -> Option<f32> {
        target_counts
            .iter()
            .map(|&n| (n <= queries).then(|| self.image_class_weight(queries, n)))
            .sum()
    }

    /// One image's total CE class weight with `matched` of its `queries` matched: 1 each, the
    /// others `eos_coef`.
    fn image_class_weight(&self, queries: usize, matched: usize) -> f32 {
        matched as f32 + (queries - matched) as f32 * self.config.eos_coef
    }

    /// [`Criterion::losses_for_matches`] with its divisors; `left_out` (`[batch * queries]`, true =
    /// no loss at all, CE included) marks queries that stand for nothing (denoising padding).
    fn layer_losses(
        &self,
        layer: LayerPredictions<'_>,
        targets: &[ImageTargets],
        matches: &[Vec<(usize, usize)>],
        divisors: Divisors,
        left_out: Option<&[bool]>,
    ) -> Result<LayerLosses, CriterionError> {
        let Divisors {
            num_boxes,
            class_weight,
        } = divisors;
        let [batch, queries, classes] = layer.logits.dims();
        if classes != self.config.num_classes + 1 {
            return Err(CriterionError::Classes {
                expected: self.config.num_classes + 1,
                found: classes,
            });
        }
        if batch != targets.len() || batch != matches.len() {
            return Err(CriterionError::BatchSize {
                predictions: batch,
                targets: targets.len().min(matches.len()),
            });
        }
        for (image, (pairs, t)) in matches.iter().zip(targets).enumerate() {
            t.check(image, self.config.num_classes)?;
            if let Some(&(q, j)) = pairs.iter().find(|&&(q, j)| q >= queries || j >= t.len()) {
                return Err(CriterionError::Pair {
                    image,
                    query: q,
                    target: j,
                    queries,
                    targets: t.len(),
                });
            }
        }
        let device = layer.logits.device();
        let gathered = gather(matches, targets, queries, self.config.num_classes);
        let n = gathered.query_index.len();

        if let Some(left_out) = left_out {
            assert_eq!(left_out.len(), batch * queries, "one flag per query");
        }
        let quality = (self.config.iou_aware && n > 0).then(|| matched_iou(layer.boxes, &gathered));
        let ce = self.classification_loss(
            layer.logits.clone(),
            &gathered,
            quality.as_deref(),
            class_weight,
            left_out,
        );
        let losses = if n == 0 {
            // No targets: every matched-pair sum is empty, so 0 (DETR: 0 / max(N, 1)).
            let zero = || Tensor::<1>::zeros([1], &device);
            LayerLosses {
                ce,
                bbox: zero(),
                giou: zero(),
                rotation: layer.rotation.map(|_| zero()),
                visibility: layer.visibility.map(|_| zero()),
                polarity: layer.polarity.map(|_| zero()),
            }
        } else {
            let index = Tensor::<1, Int>::from_data(
                TensorData::new(gathered.query_index.clone(), [n]),
                &device,
            );
            let pick = |t: &Tensor<3>, width: usize| -> Tensor<2> {
                t.clone()
                    .reshape([batch * queries, width])
                    .select(0, index.clone()) // [n, width]
            };
            let target = |values: &[f32], width: usize| -> Tensor<2> {
                Tensor::<2>::from_data(TensorData::new(values.to_vec(), [n, width]), &device)
            };
            let src_boxes = pick(layer.boxes, 4);
            let tgt_boxes = target(&gathered.boxes, 4);
            let bbox = (src_boxes.clone() - tgt_boxes.clone()).abs().sum() / num_boxes;
            let giou = generalized_iou_elementwise(
                cxcywh_to_xyxy_tensor(src_boxes),
                cxcywh_to_xyxy_tensor(tgt_boxes),
            );
            let giou = (giou.neg() + 1.0).sum() / num_boxes;
            // With the polarity head the rotation head learns the axis only: every class flips.
            let axis_only = layer.polarity.is_some();
            let rotation = layer
                .rotation
                .map(|r| rotation_term(pick(r, 2), &gathered, axis_only, num_boxes));
            let polarity = match (layer.polarity, layer.rotation) {
                (Some(l), Some(r)) => {
                    let logit = pick(l, 1); // [n, 1]
                    let heading = pick(r, 2).detach();
                    let tgt = target(&gathered.rotation, 2);
                    // The heading is axis * sign(l): the axis points the true way when the
                    // heading's agreement with the truth has the logit's sign.
                    let agrees = (heading * tgt).sum_dim(1).greater_elem(0.0);
                    let positive = logit.clone().detach().greater_equal_elem(0.0);
                    let y = agrees.equal(positive).float();
                    let directed: Vec<f32> = gathered
                        .flip
                        .iter()
                        .zip(&gathered.rotation_weight)
                        .map(|(&flip, &w)| if flip { 0.0 } else { w })
                        .collect();
                    let weight = target(&directed, 1);
                    Some((binary_cross_entropy_with_logits(logit, y) * weight).sum() / num_boxes)
                }
                _ => None,
            };
            let visibility = layer.visibility.map(|v| {
                let src = pick(v, 1);
                let tgt = target(&gathered.visibility, 1);
                huber(src - tgt, 1.0).sum() / num_boxes
            });
            LayerLosses {
                ce,
                bbox,
                giou,
                rotation,
                visibility,
                polarity,
            }
        };
        Ok(losses)
    }

    /// The rotation term alone for `rotation` `[batch, queries, 2]` and given matches, as
    /// [`LayerLosses::rotation`] of a layer with those vectors (`axis_only`: the model has the
    /// polarity head, so every class flips); divisor `num_boxes`. For predictions of the rotation
    /// head made apart from a layer ([`crate::loss::rotation_on_truth`]); matches as the criterion
    /// made them for that layer.
    pub fn rotation_loss_for_matches(
        &self,
        rotation: &Tensor<3>,
        axis_only: bool,
        targets: &[ImageTargets],
        matches: &[Vec<(usize, usize)>],
        num_boxes: f32,
    ) -> Tensor<1> {
        let [batch, queries, _] = rotation.dims();
        let gathered = gather(matches, targets, queries, self.config.num_classes);
        let n = gathered.query_index.len();
        if n == 0 {
            return Tensor::<1>::zeros([1], &rotation.device());
        }
        let index = Tensor::<1, Int>::from_data(
            TensorData::new(gathered.query_index.clone(), [n]),
            &rotation.device(),
        );
        let src = rotation
            .clone()
            .reshape([batch * queries, 2])
            .select(0, index);
        rotation_term(src, &gathered, axis_only, num_boxes)
    }

    /// CE over all queries with class weights (1, .., 1, eos_coef):
    /// sum_i w_{c_i} (-log softmax(x_i)_{c_i}) / sum_i w_{c_i}, as PyTorch's weighted
    /// `F.cross_entropy` (DETR's `empty_weight`); `weight_sum` replaces the denominator (the whole
    /// batch's when these queries are a part of it). `quality` (one IoU per matched query, in
    /// `gathered`'s order) makes the matched queries' targets soft: `u` on the class, `1 - u` on no
    /// object, the same weight 1.
    fn classification_loss(
        &self,
        logits: Tensor<3>,
        gathered: &Gathered,
        quality: Option<&[f32]>,
        weight_sum: Option<f32>,
        left_out: Option<&[bool]>,
    ) -> Tensor<1> {
        let target_classes = &gathered.classes;
        let [batch, queries, classes] = logits.dims();
        let device = logits.device();
        let rows = batch * queries;
        let no_object = self.config.num_classes as i64;
        let weights: Vec<f32> = target_classes
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                if left_out.is_some_and(|out| out[i]) {
                    0.0
                } else if c == no_object {
                    self.config.eos_coef
                } else {
                    1.0
                }
            })
            .collect();
        let weight_sum: f32 = weight_sum.unwrap_or_else(|| weights.iter().sum());
        let weights = Tensor::<1>::from_data(TensorData::new(weights, [rows]), &device);
        let log_probs = log_softmax(logits.reshape([rows, classes]), 1); // [rows, classes]
        let nll = match quality {
            None => {
                let index = Tensor::<2, Int>::from_data(
                    TensorData::new(target_classes.to_vec(), [rows, 1]),
                    &device,
                );
                log_probs.gather(1, index).reshape([rows]).neg() // [rows]
            }
            Some(quality) => {
                // The target distribution, one row per query: one-hot, except the matched rows.
                let mut target = vec![0f32; rows * classes];
                for (row, &c) in target_classes.iter().enumerate() {
                    target[row * classes + c as usize] = 1.0;
                }
                for (&flat, &u) in gathered.query_index.iter().zip(quality) {
                    let row = flat as usize;
                    let c = target_classes[row] as usize;
                    target[row * classes + c] = u;
                    target[row * classes + no_object as usize] = 1.0 - u;
                }
                let target =
                    Tensor::<2>::from_data(TensorData::new(target, [rows, classes]), &device);
                (log_probs * target).sum_dim(1).reshape([rows]).neg() // [rows]
            }
        };
        (nll * weights).sum() / weight_sum.max(f32::MIN_POSITIVE)
    }
}

/// The IoU of each matched query's box with its object's (detached, on the host), in `gathered`'s
/// order: the soft class target of IoU-aware classification.
fn matched_iou(boxes: &Tensor<3>, gathered: &Gathered) -> Vec<f32> {
    let predicted = boxes
        .clone()
        .detach()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("data converted to f32 reads as f32");
    gathered
        .query_index
        .iter()
        .zip(gathered.boxes.chunks_exact(4))
        .map(|(&flat, truth)| {
            let p = &predicted[flat as usize * 4..flat as usize * 4 + 4];
            iou_xyxy(
                cxcywh_to_xyxy([p[0], p[1], p[2], p[3]]),
                cxcywh_to_xyxy([truth[0], truth[1], truth[2], truth[3]]),
            )
            .clamp(0.0, 1.0)
        })
        .collect()
}

/// Elementwise `-(y log sigmoid(x) + (1 - y) log(1 - sigmoid(x)))`, in the stable form
/// `max(x, 0) - x y + log(1 + exp(-|x|))` (PyTorch's `binary_cross_entropy_with_logits`).
pub fn binary_cross_entropy_with_logits<const D: usize>(x: Tensor<D>, y: Tensor<D>) -> Tensor<D> {
    let softplus_neg_abs = (x.clone().abs().neg().exp() + 1.0).log();
    x.clone().clamp_min(0.0) - x * y + softplus_neg_abs
}

/// Huber loss of the matched queries' raw rotation vectors `src` `[n, 2]` against their objects'
/// directions, the better of `r` and `-r` for flip-symmetric classes (every class when
/// `axis_only`), undefined directions weighted 0, summed and divided by `num_boxes`.
fn rotation_term(
    src: Tensor<2>,
    gathered: &Gathered,
    axis_only: bool,
    num_boxes: f32,
) -> Tensor<1> {
    let device = src.device();
    let n = gathered.query_index.len();
    let host = |values: &[f32], width: usize| {
        Tensor::<2>::from_data(TensorData::new(values.to_vec(), [n, width]), &device)
    };
    let tgt = host(&gathered.rotation, 2);
    let flips: Vec<bool> = gathered.flip.iter().map(|&f| f || axis_only).collect();
    let flip = Tensor::<2, Bool>::from_data(TensorData::new(flips, [n, 1]), &device);
    let direct = huber(src.clone() - tgt.clone(), 1.0).sum_dim(1); // [n, 1]
    let opposite = huber(src + tgt, 1.0).sum_dim(1); // [n, 1]
    let per_object = direct.clone().mask_where(flip, direct.min_pair(opposite));
    let weight = host(&gathered.rotation_weight, 1);
    (per_object * weight).sum() / num_boxes
}

/// The divisors of one layer's loss sums.
#[derive(Clone, Copy, Debug)]
struct Divisors {
    /// N: target boxes in the (whole) batch, clamped >= 1.
    num_boxes: f32,
    /// The (whole) batch's total CE class weight; `None`: this call's own.
    class_weight: Option<f32>,
}

fn gather(
    matches: &[Vec<(usize, usize)>],
    targets: &[ImageTargets],
    queries: usize,
    num_classes: usize,
) -> Gathered {
    let mut g = Gathered {
        query_index: Vec::new(),
        boxes: Vec::new(),
        rotation: Vec::new(),
        visibility: Vec::new(),
        flip: Vec::new(),
        rotation_weight: Vec::new(),
        classes: vec![num_classes as i64; matches.len() * queries],
    };
    for (b, (pairs, t)) in matches.iter().zip(targets).enumerate() {
        for &(q, j) in pairs {
            let flat = b * queries + q;
            g.query_index.push(flat as i64);
            g.classes[flat] = t.labels[j] as i64;
            g.boxes.extend_from_slice(&t.boxes[j * 4..j * 4 + 4]);
            g.rotation.extend_from_slice(&t.rotation[j * 2..j * 2 + 2]);
            g.visibility.push(t.visibility[j]);
            g.flip.push(t.flip[j]);
            let defined = t.rotation_defined.get(j).copied().unwrap_or(true);
            g.rotation_weight.push(if defined { 1.0 } else { 0.0 });
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::matcher::Preset;
    use serde_json::Value;

    fn tensor3(values: &[f32], shape: [usize; 3], device: &Device) -> Tensor<3> {
        Tensor::<3>::from_data(TensorData::new(values.to_vec(), shape), device)
    }

    fn value(t: &Tensor<1>) -> f32 {
        scalar(t)
    }

    fn floats(t: Tensor<3>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 data")
    }

    /// One image, `queries` queries with the given per-query values, no aux layers.
    fn output(
        logits: &[f32],
        boxes: &[f32],
        rotation: &[f32],
        visibility: &[f32],
        device: &Device,
    ) -> DetrPoseOutput {
        let q = boxes.len() / 4;
        DetrPoseOutput {
            logits: tensor3(logits, [1, q, logits.len() / q], device),
            boxes: tensor3(boxes, [1, q, 4], device),
            rotation: Some(tensor3(rotation, [1, q, 2], device)),
            polarity: None,
            visibility: Some(tensor3(visibility, [1, q, 1], device)),
            aux: Vec::new(),
            encoder: None,
            encoder_dense: None,
            rotation_inputs: None,
        }
    }

    fn one_target(label: usize, boxes: [f32; 4], rotation: [f32; 2], vis: f32) -> ImageTargets {
        ImageTargets {
            labels: vec![label],
            boxes: boxes.to_vec(),
            rotation: rotation.to_vec(),
            visibility: vec![vis],
            flip: vec![label != 1],
            rotation_defined: Vec::new(),
        }
    }

    #[test]
    fn denoising_losses_use_the_known_pairs_and_leave_padding_out() {
        let _rng = crate::test_rng::lock();
        use crate::config::DenoisingConfig;
        let device = Device::flex();
        let two = ImageTargets {
            labels: vec![1, 2],
            boxes: vec![0.3, 0.3, 0.2, 0.1, 0.7, 0.6, 0.1, 0.3],
            rotation: vec![1.0, 0.0, 0.0, 1.0],
            visibility: vec![0.9, 0.5],
            flip: vec![false, true],
            rotation_defined: Vec::new(),
        };
        let targets = vec![two, one_target(2, [0.5, 0.4, 0.3, 0.2], [0.6, 0.8], 1.0)];
        let config = DenoisingConfig::with_queries(8);
        let plan = DenoisingPlan::new(&config, 4, &targets, 2, 2, 5, 0).expect("plan");
        let slots = plan.slots();
        // Predictions: every slot's box is its noised input box, fixed logits.
        let logits: Vec<f32> = (0..2 * slots * 5)
            .map(|i| ((i * 7) % 5) as f32 * 0.3)
            .collect();
        let layer = |logits: &[f32]| LayerOutput {
            logits: tensor3(logits, [2, slots, 5], &device),
            boxes: tensor3(&plan.boxes, [2, slots, 4], &device),
            rotation: Some(tensor3(
                &[0.5, 0.5].repeat(2 * slots),
                [2, slots, 2],
                &device,
            )),
            polarity: None,
            visibility: Some(tensor3(&vec![0.7; 2 * slots], [2, slots, 1], &device)),
        };
        let criterion = Criterion::new(CriterionConfig::default(), Preset::S1.config());
        let losses = criterion
            .denoising(&[layer(&logits)], &targets, &plan, None)
            .expect("losses");
        // N = 3 objects x 2 groups.
        let mut l1 = 0.0;
        for (b, pairs) in plan.matches.iter().enumerate() {
            for &(slot, j) in pairs {
                let flat = b * slots + slot;
                for c in 0..4 {
                    l1 += (plan.boxes[4 * flat + c] - targets[b].boxes[4 * j + c]).abs();
                }
            }
        }
        assert!((value(&losses.final_layer.bbox) - l1 / 6.0).abs() < 1e-5);
        // CE by hand: positives (weight 1) their label, negatives (0.1) no object, padding left out.
        let mut nll_sum = 0.0;
        for (b, image_targets) in targets.iter().enumerate().take(2) {
            for slot in 0..slots {
                let flat = b * slots + slot;
                if plan.padding[flat] {
                    continue;
                }
                let row = &logits[5 * flat..5 * flat + 5];
                let lse = row.iter().map(|v| v.exp()).sum::<f32>().ln();
                let positive = plan.matches[b].iter().find(|&&(s, _)| s == slot);
                let (class, weight) = match positive {
                    Some(&(_, j)) => (image_targets.labels[j], 1.0),
                    None => (4, 0.1),
                };
                nll_sum += weight * (lse - row[class]);
            }
        }
        let want = nll_sum / (6.0 * 1.1);
        assert!((value(&losses.final_layer.ce) - want).abs() < 1e-5);
        // The padding slots' predictions change nothing.
        let mut changed = logits.clone();
        for (flat, _) in plan.padding.iter().enumerate().filter(|(_, p)| **p) {
            changed[5 * flat] += 3.0;
        }
        let again = criterion
            .denoising(&[layer(&changed)], &targets, &plan, None)
            .expect("losses");
        assert_eq!(value(&again.total), value(&losses.total));
        // Two layers: each weighs alike in the total.
        let twice = criterion
            .denoising(&[layer(&logits), layer(&logits)], &targets, &plan, None)
            .expect("losses");
        assert!((value(&twice.total) - 2.0 * value(&losses.total)).abs() < 1e-4);
    }

    #[test]
    fn huber_at_and_around_delta() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let x = Tensor::<1>::from_floats([0.0, 0.5, -0.999, 1.0, 1.001, 1.5, -2.0], &device);
        let got: Vec<f32> = huber(x, 1.0)
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32");
        let want = [0.0, 0.125, 0.4990005, 0.5, 0.501, 1.0, 1.5];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
        // Another delta: 0.5 -> 0.5 * 0.5^2 = 0.125 at delta, 0.5 (2 - 0.25) = 0.875 at 2.
        let x = Tensor::<1>::from_floats([0.5, 2.0], &device);
        let got: Vec<f32> = huber(x, 0.5)
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32");
        assert!((got[0] - 0.125).abs() < 1e-6 && (got[1] - 0.875).abs() < 1e-6);
    }

    #[test]
    fn can_as_minus_v_costs_nothing_and_a_bottle_does() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let v = [0.6, 0.8];
        let b = [0.5, 0.5, 0.2, 0.3];
        let logits = [0.0, 1.0, 1.0, 1.0, 0.0];
        let out = output(&logits, &b, &[-0.6, -0.8], &[0.5], &device);
        for preset in Preset::ALL {
            let criterion = Criterion::new(CriterionConfig::default(), preset.config());
            let can = criterion
                .forward(&out, &[one_target(2, b, v, 0.5)])
                .expect("valid");
            let rot = value(can.final_layer.rotation.as_ref().expect("head"));
            assert!(rot.abs() < 1e-7, "{preset}: can as -v costs {rot}");
            // Bottle: r - r* = (-1.2, -1.6), both beyond delta 1: (1.2 - 0.5) + (1.6 - 0.5).
            let bottle = criterion
                .forward(&out, &[one_target(1, b, v, 0.5)])
                .expect("valid");
            let rot = value(bottle.final_layer.rotation.as_ref().expect("head"));
            assert!(
                (rot - 1.8).abs() < 1e-6,
                "{preset}: bottle as -v costs {rot}"
            );
            // Logged statistics: the angle error folds for the can, not for the bottle; the top
            // class (a tie of 1, 2, 3 resolves to the first, 1) is right for the bottle only.
            assert!(can.angle_error_rad.expect("head") < 1e-6);
            let bottle_angle = bottle.angle_error_rad.expect("head");
            assert!((bottle_angle - std::f32::consts::PI).abs() < 1e-5);
            assert_eq!((can.class_error_pct, bottle.class_error_pct), (100.0, 0.0));
            assert!(value(&bottle.final_layer.bbox).abs() < 1e-7);
            assert!(value(&bottle.final_layer.giou).abs() < 1e-6);
        }
    }

    #[test]
    fn with_the_polarity_head_the_axis_flips_and_the_sign_is_a_cross_entropy() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let v = [0.6, 0.8];
        let b = [0.5, 0.5, 0.2, 0.3];
        let logits = [0.0, 1.0, 1.0, 1.0, 0.0];
        let criterion = Criterion::new(CriterionConfig::default(), Preset::S1.config());
        let run = |heading: [f32; 2], l: f32, label: usize| {
            let mut out = output(&logits, &b, &heading, &[0.5], &device);
            out.polarity = Some(tensor3(&[l], [1, 1, 1], &device));
            let got = criterion
                .forward(&out, &[one_target(label, b, v, 0.5)])
                .expect("valid");
            let rot = value(got.final_layer.rotation.as_ref().expect("head"));
            let pol = value(got.final_layer.polarity.as_ref().expect("polarity head"));
            (rot, pol)
        };
        let bce = |x: f32, y: f32| {
            -(y * (1.0 / (1.0 + (-x).exp())).ln()
                + (1.0 - y) * (1.0 - 1.0 / (1.0 + (-x).exp())).ln())
        };
        // A bottle reported the wrong way: no axis loss, and a large polarity loss whichever sign
        // the logit has (the heading is axis * sign(l), so the logit chose the wrong end).
        for l in [3.0f32, -3.0] {
            let (rot, pol) = run([-0.6, -0.8], l, 1);
            assert!(rot.abs() < 1e-7, "the axis is right: {rot}");
            assert!((pol - bce(l.abs(), 0.0)).abs() < 1e-5, "l {l}: {pol}");
            assert!(pol > 3.0);
        }
        // Reported the right way: the small loss of a confident right answer.
        for l in [3.0f32, -3.0] {
            let (rot, pol) = run(v, l, 1);
            assert!(rot.abs() < 1e-7);
            assert!((pol - bce(l.abs(), 1.0)).abs() < 1e-5, "l {l}: {pol}");
        }
        // Undecided (l = 0, heading as the axis): ln 2.
        let (_, pol) = run(v, 0.0, 1);
        assert!((pol - std::f32::consts::LN_2).abs() < 1e-6);
        // A can has no direction: no polarity loss at all.
        let (rot, pol) = run([-0.6, -0.8], 3.0, 2);
        assert!(rot.abs() < 1e-7 && pol == 0.0);
        // The weighted total carries w_pol times the term.
        let mut out = output(&logits, &b, &[-0.6, -0.8], &[0.5], &device);
        let without = criterion
            .forward(&out, &[one_target(1, b, v, 0.5)])
            .expect("valid");
        out.polarity = Some(tensor3(&[3.0], [1, 1, 1], &device));
        let with = criterion
            .forward(&out, &[one_target(1, b, v, 0.5)])
            .expect("valid");
        let c = CriterionConfig::default();
        let rot_without = value(without.final_layer.rotation.as_ref().expect("head"));
        let expected = value(&without.total) - c.w_rot * rot_without + c.w_pol * bce(3.0, 0.0);
        assert!((value(&with.total) - expected).abs() < 1e-4);
        // The stable form against the naive one, far into both tails too.
        for (x, y) in [
            (0.3f32, 1.0f32),
            (-2.0, 0.0),
            (5.0, 1.0),
            (-40.0, 1.0),
            (40.0, 0.0),
        ] {
            let got = binary_cross_entropy_with_logits(
                Tensor::<1>::from_floats([x], &device),
                Tensor::<1>::from_floats([y], &device),
            )
            .into_scalar::<f32>();
            let want = if x.abs() > 30.0 { x.abs() } else { bce(x, y) };
            assert!(
                (got - want).abs() < 1e-4 * want.max(1.0),
                "({x}, {y}): {got} vs {want}"
            );
        }
    }

    #[test]
    fn terms_by_hand_with_eos_weighting() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // Query 0 sits on the target (class 1, box off by L1 0.1); query 1 is far away and so
        // unmatched: its CE target is the no-object class 4 with weight eos_coef.
        let logits = [0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let boxes = [0.5, 0.5, 0.2, 0.2, 0.1, 0.9, 0.05, 0.05];
        let rotation = [0.5, 0.0, 0.0, 1.0];
        let visibility = [0.25, 0.9];
        let out = output(&logits, &boxes, &rotation, &visibility, &device);
        let target = one_target(1, [0.55, 0.45, 0.2, 0.2], [1.0, 0.0], 0.75);
        let config = CriterionConfig::default();
        let criterion = Criterion::new(config, Preset::S1.config());
        let got = criterion.forward(&out, &[target]).expect("valid");
        assert_eq!(got.matches, vec![vec![(0, 0)]]);
        let e = 1f32.exp();
        let e2 = 2f32.exp();
        let nll0 = -(e2 / (e2 + 4.0)).ln();
        let nll1 = -(e / (e + 4.0)).ln();
        let ce = (nll0 + 0.1 * nll1) / 1.1;
        let giou = 0.0225f32 / 0.0575 - 0.005 / 0.0625;
        let terms = got.final_layer.values();
        assert!((terms.ce - ce).abs() < 1e-6, "ce {} vs {ce}", terms.ce);
        assert!((terms.bbox - 0.1).abs() < 1e-6);
        assert!((terms.giou - (1.0 - giou)).abs() < 1e-6);
        // Bottle, r - r* = (-0.5, 0): 0.5 * 0.25; visibility 0.5 * 0.5^2.
        assert!((terms.rotation - 0.125).abs() < 1e-6);
        assert!((terms.visibility - 0.125).abs() < 1e-6);
        let total = ce + 5.0 * 0.1 + 2.0 * (1.0 - giou) + 5.0 * 0.125 + 0.125;
        assert!((value(&got.total) - total).abs() < 1e-5);
        assert_eq!(got.num_boxes, 1.0);
        // The same object seen end-on (direction undefined): no rotation loss, the rest unchanged.
        let mut end_on = one_target(1, [0.55, 0.45, 0.2, 0.2], [1.0, 0.0], 0.75);
        end_on.rotation_defined = vec![false];
        let without = criterion.forward(&out, &[end_on]).expect("valid");
        let terms_without = without.final_layer.values();
        assert_eq!(terms_without.rotation, 0.0);
        assert!((terms_without.bbox - terms.bbox).abs() < 1e-7);
        assert!((value(&without.total) - (total - 5.0 * 0.125)).abs() < 1e-5);
        // Without the no-object down-weighting CE is the plain mean.
        let plain = Criterion::new(
            CriterionConfig {
                eos_coef: 1.0,
                ..config
            },
            Preset::S1.config(),
        );
        let target = one_target(1, [0.55, 0.45, 0.2, 0.2], [1.0, 0.0], 0.75);
        let got = plain.forward(&out, &[target]).expect("valid");
        assert!((value(&got.final_layer.ce) - (nll0 + nll1) / 2.0).abs() < 1e-6);
    }

    /// IoU-aware classification, by hand: the matched query's target is IoU on its class and the
    /// rest on no object; the unmatched query's is unchanged. The loss and its gradient with respect
    /// to the logits (softmax minus target, times the row weight over the weight sum) are computed
    /// here in f64 from the formula, independently of the tensor code.
    #[test]
    fn iou_aware_class_targets_by_hand() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex().autodiff();
        let logits = [0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let boxes = [0.5, 0.5, 0.2, 0.2, 0.1, 0.9, 0.05, 0.05];
        let mut out = output(
            &logits,
            &boxes,
            &[0.5, 0.0, 0.0, 1.0],
            &[0.25, 0.9],
            &device,
        );
        out.logits = out.logits.require_grad();
        let target = one_target(1, [0.55, 0.45, 0.2, 0.2], [1.0, 0.0], 0.75);
        let config = CriterionConfig {
            iou_aware: true,
            ..CriterionConfig::default()
        };
        let criterion = Criterion::new(config, Preset::S1.config());
        let got = criterion
            .forward(&out, std::slice::from_ref(&target))
            .expect("valid");
        assert_eq!(got.matches, vec![vec![(0, 0)]]);
        // Boxes 0.2 x 0.2 shifted by (0.05, -0.05): IoU 0.15^2 / (0.08 - 0.15^2).
        let u = 0.0225f64 / 0.0575;
        let softmax = |x: &[f32]| -> Vec<f64> {
            let e: Vec<f64> = x.iter().map(|&v| f64::from(v).exp()).collect();
            let sum: f64 = e.iter().sum();
            e.iter().map(|v| v / sum).collect()
        };
        let p0 = softmax(&logits[..5]);
        let p1 = softmax(&logits[5..]);
        let t0 = [0.0, u, 0.0, 0.0, 1.0 - u];
        let t1 = [0.0, 0.0, 0.0, 0.0, 1.0];
        let nll = |p: &[f64], t: &[f64]| -> f64 {
            -p.iter().zip(t).map(|(p, t)| t * p.ln()).sum::<f64>()
        };
        let ce = (nll(&p0, &t0) + 0.1 * nll(&p1, &t1)) / 1.1;
        let terms = got.final_layer.values();
        assert!(
            (f64::from(terms.ce) - ce).abs() < 1e-6,
            "ce {} vs {ce}",
            terms.ce
        );
        // The other terms are those of the hard target.
        let hard = Criterion::new(CriterionConfig::default(), Preset::S1.config())
            .forward(&out, std::slice::from_ref(&target))
            .expect("valid")
            .final_layer
            .values();
        assert!(
            hard.ce < terms.ce,
            "a soft target costs more at this output"
        );
        assert_eq!((hard.bbox, hard.giou), (terms.bbox, terms.giou));
        // d ce / d logits = w_i (p_i - t_i) / sum w (the only term that reads the logits).
        let grads = got.final_layer.ce.backward();
        let g = floats(
            out.logits
                .grad(&grads)
                .expect("gradient reaches the logits"),
        );
        for (row, (p, t, w)) in [(&p0, &t0, 1.0), (&p1, &t1, 0.1)].into_iter().enumerate() {
            for c in 0..5 {
                let want = w * (p[c] - t[c]) / 1.1;
                let have = f64::from(g[row * 5 + c]);
                assert!(
                    (have - want).abs() < 1e-6,
                    "row {row} class {c}: {have} vs {want}"
                );
            }
        }
        // A perfect box gives the hard target back.
        let on_target = one_target(1, [0.5, 0.5, 0.2, 0.2], [1.0, 0.0], 0.75);
        let soft = criterion
            .forward(&out, std::slice::from_ref(&on_target))
            .expect("valid");
        let hard = Criterion::new(CriterionConfig::default(), Preset::S1.config())
            .forward(&out, &[on_target])
            .expect("valid");
        let (a, b) = (value(&soft.final_layer.ce), value(&hard.final_layer.ce));
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }

    /// Hybrid layers by hand: with `one_to_many` 2 the earlier decoder layer gives the one object
    /// its two nearest queries (both trained towards it, the divisor two pairs), while the final
    /// layer keeps one.
    #[test]
    fn one_to_many_earlier_layers_by_hand() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // Query 0 on the target, query 1 near it (box L1 0.2 off), query 2 far away; all three
        // say bottle with logit 2, no object with logit 1 for query 2.
        let logits = [
            0.0, 2.0, 0.0, 0.0, 0.0, //
            0.0, 2.0, 0.0, 0.0, 0.0, //
            0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let boxes = [
            0.5, 0.5, 0.2, 0.2, //
            0.55, 0.45, 0.25, 0.2, //
            0.1, 0.9, 0.05, 0.05,
        ];
        let rotation = [1.0, 0.0, 1.0, 0.0, 0.0, 1.0];
        let visibility = [0.75, 0.75, 0.9];
        let layer = output(&logits, &boxes, &rotation, &visibility, &device);
        let out = DetrPoseOutput {
            aux: vec![LayerOutput {
                logits: layer.logits.clone(),
                boxes: layer.boxes.clone(),
                rotation: layer.rotation.clone(),
                polarity: None,
                visibility: layer.visibility.clone(),
            }],
            ..layer
        };
        let target = one_target(1, [0.5, 0.5, 0.2, 0.2], [1.0, 0.0], 0.75);
        let config = CriterionConfig {
            one_to_many: 2,
            ..CriterionConfig::default()
        };
        let got = Criterion::new(config, Preset::S1.config())
            .forward(&out, std::slice::from_ref(&target))
            .expect("valid");
        assert_eq!(got.matches, vec![vec![(0, 0)]]);
        let e = 1f32.exp();
        let e2 = 2f32.exp();
        let nll_bottle = -(e2 / (e2 + 4.0)).ln();
        let nll_empty = -(e / (e + 4.0)).ln();
        // Final layer: query 0 matched (CE weights 1, 0.1, 0.1), box exact.
        let final_terms = got.final_layer.values();
        // Query 1, unmatched, says bottle: its no-object probability is 1 / (e^2 + 4).
        let nll_q1_empty = (e2 + 4.0).ln();
        let ce_final = (nll_bottle + 0.1 * nll_q1_empty + 0.1 * nll_empty) / 1.2;
        assert!(
            (final_terms.ce - ce_final).abs() < 1e-6,
            "{} vs {ce_final}",
            final_terms.ce
        );
        assert!(final_terms.bbox.abs() < 1e-7);
        // Earlier layer: queries 0 and 1 matched (weights 1, 1, 0.1), divisor 2 pairs.
        let aux = got.aux[0].values();
        let ce_aux = (2.0 * nll_bottle + 0.1 * nll_empty) / 2.1;
        assert!((aux.ce - ce_aux).abs() < 1e-6, "{} vs {ce_aux}", aux.ce);
        // Query 1's box is 0.05 + 0.05 + 0.05 + 0 off in L1.
        assert!((aux.bbox - 0.15 / 2.0).abs() < 1e-6, "{}", aux.bbox);
        assert!(aux.visibility.abs() < 1e-7 && aux.rotation.abs() < 1e-7);
        // One-to-one everywhere without the setting: the earlier layer's CE is the final one's.
        let plain = Criterion::new(CriterionConfig::default(), Preset::S1.config())
            .forward(&out, &[target])
            .expect("valid");
        assert!((plain.aux[0].values().ce - ce_final).abs() < 1e-6);
    }

    /// With one-to-many layers, the parts of a batch still add up to the whole (the pairs and the
    /// class weight of each image depend on its own target count only).
    #[test]
    fn one_to_many_parts_add_up_to_the_whole() {
        let (doc, config, targets) = reference_fixture();
        let config = CriterionConfig {
            one_to_many: 3,
            ..config
        };
        let (batch, aux, last) = fixture_layers(&doc, &config);
        let criterion = Criterion::new(config, Preset::S5.config());
        let whole = criterion
            .forward(&two_layer_output(&last, aux.clone()), &targets)
            .expect("valid");
        let counts: Vec<usize> = targets.iter().map(ImageTargets::len).collect();
        let (mut total, mut aux_ce) = (0.0, 0.0);
        for images in [0..1, 1..batch] {
            let output = two_layer_output(
                &slice_images(&last, images.clone()),
                slice_images(&aux, images.clone()),
            );
            let got = criterion
                .forward_part(&output, &targets[images], &counts)
                .expect("valid");
            total += value(&got.total);
            aux_ce += got.aux[0].values().ce;
        }
        assert!(
            (total - value(&whole.total)).abs() < 1e-5,
            "{total} vs {}",
            value(&whole.total)
        );
        assert!((aux_ce - whole.aux[0].values().ce).abs() < 1e-6);
        // The earlier layer differs from one-to-one matching (more queries are positives).
        let one_to_one = Criterion::new(
            CriterionConfig {
                one_to_many: 0,
                ..config
            },
            Preset::S5.config(),
        )
        .forward(&two_layer_output(&last, aux), &targets)
        .expect("valid");
        assert!((one_to_one.aux[0].values().ce - whole.aux[0].values().ce).abs() > 1e-4);
    }

    /// Every encoder token scored one-to-many: the K best tokens of each object are its positives,
    /// CE runs over every token, the box terms divide by the pairs, and the total gains the layer.
    #[test]
    fn dense_encoder_tokens_by_hand() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // The final layer: one query on the target (as `one_to_many_earlier_layers_by_hand`).
        let final_layer = output(
            &[0.0, 2.0, 0.0, 0.0, 0.0],
            &[0.5, 0.5, 0.2, 0.2],
            &[1.0, 0.0],
            &[0.75],
            &device,
        );
        // Four tokens: 0 on the target, 1 near it (L1 0.15 off), 2 and 3 far away; 0-2 say
        // bottle with logit 2, 3 says no object with logit 1.
        let logits = [
            0.0, 2.0, 0.0, 0.0, 0.0, //
            0.0, 2.0, 0.0, 0.0, 0.0, //
            0.0, 2.0, 0.0, 0.0, 0.0, //
            0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let boxes = [
            0.5, 0.5, 0.2, 0.2, //
            0.55, 0.45, 0.25, 0.2, //
            0.1, 0.9, 0.05, 0.05, //
            0.9, 0.1, 0.05, 0.05,
        ];
        let dense = LayerOutput {
            logits: tensor3(&logits, [1, 4, 5], &device),
            boxes: tensor3(&boxes, [1, 4, 4], &device),
            rotation: None,
            visibility: None,
            polarity: None,
        };
        let out = DetrPoseOutput {
            encoder_dense: Some(dense),
            ..final_layer.clone()
        };
        let target = one_target(1, [0.5, 0.5, 0.2, 0.2], [1.0, 0.0], 0.75);
        let config = CriterionConfig {
            dense_encoder: 2,
            ..CriterionConfig::default()
        };
        // The training matcher s5 has rotation and visibility costs; the dense layer has neither
        // and is matched on DETR's three.
        let got = Criterion::new(config, Preset::S5.config())
            .forward(&out, std::slice::from_ref(&target))
            .expect("valid");
        let terms = got.dense_encoder.as_ref().expect("scored").values();
        let e = 1f32.exp();
        let e2 = 2f32.exp();
        let nll_bottle = -(e2 / (e2 + 4.0)).ln();
        let nll_bottle_as_empty = (e2 + 4.0).ln();
        let nll_empty = -(e / (e + 4.0)).ln();
        // Tokens 0 and 1 are the positives (weights 1, 1), 2 and 3 no object (0.1 each).
        let ce = (2.0 * nll_bottle + 0.1 * nll_bottle_as_empty + 0.1 * nll_empty) / 2.2;
        assert!((terms.ce - ce).abs() < 1e-6, "{} vs {ce}", terms.ce);
        assert!((terms.bbox - 0.15 / 2.0).abs() < 1e-6, "{}", terms.bbox);
        assert_eq!((terms.rotation, terms.visibility), (0.0, 0.0));
        // The total is the plain one plus this layer's weighted terms.
        let plain = Criterion::new(CriterionConfig::default(), Preset::S5.config())
            .forward(&out, std::slice::from_ref(&target))
            .expect("valid");
        assert!(plain.dense_encoder.is_none());
        let weighted = value(&got.dense_encoder.expect("scored").weighted(&config));
        assert!((value(&got.total) - value(&plain.total) - weighted).abs() < 1e-5);
        // K 1: the best token alone.
        let one = Criterion::new(
            CriterionConfig {
                dense_encoder: 1,
                ..config
            },
            Preset::S5.config(),
        )
        .forward(&out, std::slice::from_ref(&target))
        .expect("valid");
        let one = one.dense_encoder.expect("scored").values();
        assert!(one.bbox.abs() < 1e-7, "{}", one.bbox);
        // Asked for without the model's dense proposals: an error, not a silent skip.
        let err = Criterion::new(config, Preset::S5.config())
            .forward(&final_layer, &[target])
            .expect_err("no dense proposals");
        assert_eq!(err, CriterionError::NoDenseProposals);
    }

    /// With dense encoder supervision, the parts of a batch still add up to the whole.
    #[test]
    fn dense_encoder_parts_add_up_to_the_whole() {
        let (doc, config, targets) = reference_fixture();
        let config = CriterionConfig {
            dense_encoder: 3,
            ..config
        };
        let (batch, aux, last) = fixture_layers(&doc, &config);
        // The earlier layer's class logits and boxes stand for the token map.
        let tokens = LayerOutput {
            rotation: None,
            visibility: None,
            polarity: None,
            ..aux.clone()
        };
        let with_dense =
            |last: LayerOutput, aux: LayerOutput, tokens: LayerOutput| DetrPoseOutput {
                encoder_dense: Some(tokens),
                ..two_layer_output(&last, aux)
            };
        let criterion = Criterion::new(config, Preset::S5.config());
        let whole = criterion
            .forward(
                &with_dense(last.clone(), aux.clone(), tokens.clone()),
                &targets,
            )
            .expect("valid");
        let counts: Vec<usize> = targets.iter().map(ImageTargets::len).collect();
        let (mut total, mut dense_ce, mut dense_bbox) = (0.0, 0.0, 0.0);
        for images in [0..1, 1..batch] {
            let output = with_dense(
                slice_images(&last, images.clone()),
                slice_images(&aux, images.clone()),
                slice_images(&tokens, images.clone()),
            );
            let got = criterion
                .forward_part(&output, &targets[images], &counts)
                .expect("valid");
            total += value(&got.total);
            let terms = got.dense_encoder.expect("scored").values();
            dense_ce += terms.ce;
            dense_bbox += terms.bbox;
        }
        let whole_dense = whole.dense_encoder.as_ref().expect("scored").values();
        assert!(
            (total - value(&whole.total)).abs() < 1e-5,
            "{total} vs {}",
            value(&whole.total)
        );
        assert!((dense_ce - whole_dense.ce).abs() < 1e-6);
        assert!((dense_bbox - whole_dense.bbox).abs() < 1e-6);
        assert!(whole_dense.bbox > 0.0);
    }

    #[test]
    fn given_matches_by_hand() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let logits = [0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let boxes = [0.5, 0.5, 0.2, 0.2, 0.55, 0.45, 0.2, 0.2];
        let out = output(
            &logits,
            &boxes,
            &[0.5, 0.0, 0.0, 2.0],
            &[0.25, 0.9],
            &device,
        );
        let targets = [one_target(1, [0.55, 0.45, 0.2, 0.2], [1.0, 0.0], 0.75)];
        let criterion = Criterion::default();
        let layer = LayerPredictions::from(&out);
        // Query 1 imposed as the match (the matcher picks it too: its box is exact).
        let got = criterion
            .losses_for_matches(layer, &targets, &[vec![(1, 0)]], 1.0)
            .expect("valid")
            .values();
        let e = 1f32.exp();
        let e2 = 2f32.exp();
        // Query 1 now targets class 1 (weight 1), query 0 no-object (weight 0.1).
        let ce = (-(1.0 / (e + 4.0)).ln() + 0.1 * -(1.0 / (e2 + 4.0)).ln()) / 1.1;
        assert!((got.ce - ce).abs() < 1e-6, "{} vs {ce}", got.ce);
        assert!(got.bbox.abs() < 1e-7 && got.giou.abs() < 1e-6);
        // (0, 2) - (1, 0) = (-1, 2): 0.5 + 1.5; visibility 0.5 * 0.15^2.
        assert!((got.rotation - 2.0).abs() < 1e-6);
        assert!((got.visibility - 0.01125).abs() < 1e-6);
        // N divides the matched sums: N = 4 gives a quarter; CE is unaffected.
        let quarter = criterion
            .losses_for_matches(layer, &targets, &[vec![(1, 0)]], 4.0)
            .expect("valid")
            .values();
        assert!((quarter.rotation - 0.5).abs() < 1e-6 && (quarter.ce - ce).abs() < 1e-6);
        // forward = losses_for_matches(its own matches).
        let full = criterion.forward(&out, &targets).expect("valid");
        assert_eq!(full.matches, vec![vec![(1, 0)]]);
        assert!((value(&full.final_layer.ce) - ce).abs() < 1e-6);
        assert!(matches!(
            criterion.losses_for_matches(layer, &targets, &[vec![(2, 0)]], 1.0),
            Err(CriterionError::Pair { query: 2, .. })
        ));
        assert!(matches!(
            criterion.losses_for_matches(layer, &targets, &[vec![(0, 1)]], 1.0),
            Err(CriterionError::Pair { target: 1, .. })
        ));
    }

    #[test]
    fn empty_targets_leave_only_no_object_ce() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let logits = [0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let boxes = [0.5, 0.5, 0.2, 0.2, 0.1, 0.9, 0.05, 0.05];
        let out = output(&logits, &boxes, &[0.0; 4], &[0.5, 0.5], &device);
        let criterion = Criterion::default();
        let got = criterion
            .forward(&out, &[ImageTargets::default()])
            .expect("valid");
        assert!(got.matches[0].is_empty());
        let e = 1f32.exp();
        let e2 = 2f32.exp();
        let ce = (-(1.0 / (e2 + 4.0)).ln() - (e / (e + 4.0)).ln()) / 2.0;
        let terms = got.final_layer.values();
        assert!((terms.ce - ce).abs() < 1e-6);
        assert_eq!((terms.bbox, terms.giou, terms.rotation), (0.0, 0.0, 0.0));
        assert!((value(&got.total) - ce).abs() < 1e-6);
        assert_eq!((got.class_error_pct, got.angle_error_rad), (0.0, None));
        assert_eq!(terms.first_non_finite(), None);
        let bad = LossValues {
            giou: f32::NAN,
            visibility: f32::INFINITY,
            ..terms
        };
        let (name, v) = bad.first_non_finite().expect("a NaN term");
        assert_eq!(name, "giou");
        assert!(v.is_nan());
        assert_eq!(bad.terms()[4], ("visibility", f32::INFINITY));
    }

    #[test]
    fn bad_targets_are_errors() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let out = output(
            &[0.0; 5],
            &[0.5, 0.5, 0.1, 0.1],
            &[1.0, 0.0],
            &[0.5],
            &device,
        );
        let criterion = Criterion::default();
        let mut t = one_target(2, [0.5, 0.5, 0.1, 0.1], [1.0, 0.0], 0.5);
        t.rotation.pop();
        assert!(matches!(
            criterion.forward(&out, &[t]),
            Err(CriterionError::Targets {
                image: 0,
                what: "rotation",
                ..
            })
        ));
        let t = one_target(2, [0.5, 0.5, 0.1, 0.1], [1.0, 0.0], 0.5);
        assert!(matches!(
            criterion.forward(&out, &[t.clone(), t.clone()]),
            Err(CriterionError::BatchSize { .. })
        ));
        let wrong_classes = Criterion::new(
            CriterionConfig {
                num_classes: 3,
                ..CriterionConfig::default()
            },
            Preset::S1.config(),
        );
        assert!(matches!(
            wrong_classes.forward(&out, &[one_target(2, [0.5; 4], [1.0, 0.0], 0.5)]),
            Err(CriterionError::Classes {
                expected: 4,
                found: 5
            })
        ));
    }

    fn f32s(v: &Value) -> Vec<f32> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number") as f32)
            .collect()
    }

    fn layer_from_json(
        v: &Value,
        batch: usize,
        queries: usize,
        classes: usize,
        device: &Device,
        require_grad: bool,
    ) -> LayerOutput {
        let make = |key: &str, width: usize| {
            let t = tensor3(&f32s(&v[key]), [batch, queries, width], device);
            if require_grad { t.require_grad() } else { t }
        };
        LayerOutput {
            logits: make("logits", classes),
            boxes: make("boxes", 4),
            rotation: Some(make("rotation", 2)),
            polarity: None,
            visibility: Some(make("visibility", 1)),
        }
    }

    /// A model output of two decoder layers: `last` (cloned, so its tensors keep their gradients)
    /// after `aux`.
    fn two_layer_output(last: &LayerOutput, aux: LayerOutput) -> DetrPoseOutput {
        DetrPoseOutput {
            logits: last.logits.clone(),
            boxes: last.boxes.clone(),
            rotation: last.rotation.clone(),
            polarity: None,
            visibility: last.visibility.clone(),
            aux: vec![aux],
            encoder: None,
            encoder_dense: None,
            rotation_inputs: None,
        }
    }

    /// tests/data/criterion_reference.json, made by scripts/make_criterion_fixture.py: the document,
    /// the criterion settings it was made with and its targets.
    fn reference_fixture() -> (Value, CriterionConfig, Vec<ImageTargets>) {
        let doc: Value =
            serde_json::from_str(include_str!("../../tests/data/criterion_reference.json"))
                .expect("fixture is JSON");
        let num_classes = doc["num_classes"].as_u64().expect("int") as usize;
        let w = &doc["weights"];
        let config = CriterionConfig {
            num_classes,
            eos_coef: doc["eos_coef"].as_f64().expect("number") as f32,
            w_ce: w["w_ce"].as_f64().expect("number") as f32,
            w_bbox: w["w_bbox"].as_f64().expect("number") as f32,
            w_giou: w["w_giou"].as_f64().expect("number") as f32,
            w_rot: w["w_rot"].as_f64().expect("number") as f32,
            w_vis: w["w_vis"].as_f64().expect("number") as f32,
            // The reference has no polarity head, hard class targets, one-to-one matching.
            w_pol: 0.0,
            aux: true,
            iou_aware: false,
            one_to_many: 0,
            w_rot_truth: 0.0,
            dense_encoder: 0,
        };
        let targets: Vec<ImageTargets> = doc["targets"]
            .as_array()
            .expect("array")
            .iter()
            .map(|t| ImageTargets {
                labels: t["labels"]
                    .as_array()
                    .expect("array")
                    .iter()
                    .map(|l| l.as_u64().expect("int") as usize)
                    .collect(),
                boxes: f32s(&t["boxes"]),
                rotation: f32s(&t["rotation"]),
                visibility: f32s(&t["visibility"]),
                rotation_defined: Vec::new(),
                flip: t["flip"]
                    .as_array()
                    .expect("array")
                    .iter()
                    .map(|f| f.as_bool().expect("bool"))
                    .collect(),
            })
            .collect();
        (doc, config, targets)
    }

    /// Against PyTorch: DETR's matcher and SetCriterion plus the rotation and visibility terms:
    /// matches, every term of both layers, the total and its gradients to the final layer's inputs.
    /// The reference fixture's batch size and its two layers (earlier, last), on Flex.
    fn fixture_layers(doc: &Value, config: &CriterionConfig) -> (usize, LayerOutput, LayerOutput) {
        let device = Device::flex();
        let batch = doc["batch"].as_u64().expect("int") as usize;
        let queries = doc["queries"].as_u64().expect("int") as usize;
        let classes = config.num_classes + 1;
        let layers = doc["layers"].as_array().expect("array");
        let layer = |i: usize| layer_from_json(&layers[i], batch, queries, classes, &device, false);
        (batch, layer(0), layer(1))
    }

    /// The images `images` of every tensor of a layer (a part of a batch).
    fn slice_images(layer: &LayerOutput, images: std::ops::Range<usize>) -> LayerOutput {
        let part = |t: &Tensor<3>| {
            let [_, queries, _] = t.dims();
            t.clone().slice([images.clone(), 0..queries])
        };
        LayerOutput {
            logits: part(&layer.logits),
            boxes: part(&layer.boxes),
            rotation: layer.rotation.as_ref().map(part),
            polarity: layer.polarity.as_ref().map(part),
            visibility: layer.visibility.as_ref().map(part),
        }
    }

    #[test]
    fn equals_pytorch_reference() {
        let _rng = crate::test_rng::lock();
        let (doc, config, targets) = reference_fixture();
        let device = Device::flex().autodiff();
        let num_classes = config.num_classes;
        let batch = doc["batch"].as_u64().expect("int") as usize;
        let queries = doc["queries"].as_u64().expect("int") as usize;
        let layers = doc["layers"].as_array().expect("array");
        let cases = doc["cases"].as_array().expect("array");
        assert_eq!(cases.len(), 4);
        for case in cases {
            let preset: Preset = case["preset"]
                .as_str()
                .expect("str")
                .parse()
                .expect("preset");
            let aux = layer_from_json(&layers[0], batch, queries, num_classes + 1, &device, false);
            let last = layer_from_json(&layers[1], batch, queries, num_classes + 1, &device, true);
            let output = two_layer_output(&last, aux);
            let criterion = Criterion::new(config, preset.config());
            let got = criterion.forward(&output, &targets).expect("valid");
            let want_layers = case["layers"].as_array().expect("array");
            let got_layers = [&got.aux[0], &got.final_layer];
            for (l, (g, want)) in got_layers.iter().zip(want_layers).enumerate() {
                let v = g.values();
                for (name, got_value) in [
                    ("ce", v.ce),
                    ("bbox", v.bbox),
                    ("giou", v.giou),
                    ("rotation", v.rotation),
                    ("visibility", v.visibility),
                ] {
                    let w = want[name].as_f64().expect("number") as f32;
                    assert!(
                        (got_value - w).abs() < 1e-5,
                        "{preset} layer {l} {name}: {got_value} vs {w}"
                    );
                }
                if l == 1 {
                    let want_matches: Vec<Vec<(usize, usize)>> = want["matches"]
                        .as_array()
                        .expect("array")
                        .iter()
                        .map(|img| {
                            img.as_array()
                                .expect("array")
                                .iter()
                                .map(|p| {
                                    (
                                        p[0].as_u64().expect("int") as usize,
                                        p[1].as_u64().expect("int") as usize,
                                    )
                                })
                                .collect()
                        })
                        .collect();
                    assert_eq!(got.matches, want_matches, "{preset} final matches");
                }
            }
            let total = value(&got.total);
            let want_total = case["total"].as_f64().expect("number") as f32;
            assert!(
                (total - want_total).abs() < 1e-5,
                "{preset} total {total} vs {want_total}"
            );
            let grads = got.total.backward();
            let grad_want = &case["grad_final"];
            for (name, t) in [
                ("logits", &last.logits),
                ("boxes", &last.boxes),
                ("rotation", last.rotation.as_ref().expect("head")),
                ("visibility", last.visibility.as_ref().expect("head")),
            ] {
                let g = floats(t.grad(&grads).expect("gradient reaches the input"));
                let w = f32s(&grad_want[name]);
                assert_eq!(g.len(), w.len());
                assert!(
                    g.iter().any(|x| x.abs() > 1e-4),
                    "{preset} {name} gradient is zero"
                );
                for (i, (a, b)) in g.iter().zip(&w).enumerate() {
                    assert!(
                        (a - b).abs() < 1e-5,
                        "{preset} d total / d {name}[{i}]: {a} vs {b}"
                    );
                }
            }
        }
    }

    /// A batch cut into parts (data-parallel shards), each part's losses divided by the whole batch's
    /// sums: the parts' totals and terms add up to PyTorch's for the whole batch, and each part's
    /// gradient is the whole batch's gradient for its images.
    #[test]
    fn parts_of_a_batch_add_up_to_the_pytorch_whole() {
        let _rng = crate::test_rng::lock();
        let (doc, config, targets) = reference_fixture();
        let device = Device::flex().autodiff();
        let classes = config.num_classes + 1;
        let batch = doc["batch"].as_u64().expect("int") as usize;
        let queries = doc["queries"].as_u64().expect("int") as usize;
        let layers = doc["layers"].as_array().expect("array");
        let whole: Vec<usize> = targets.iter().map(ImageTargets::len).collect();
        // The fixture's images hold 2, 0 and 2 targets: parts {0} and {1, 2}.
        assert_eq!(whole, [2, 0, 2]);
        for case in doc["cases"].as_array().expect("array") {
            let preset: Preset = case["preset"]
                .as_str()
                .expect("str")
                .parse()
                .expect("preset");
            let criterion = Criterion::new(config, preset.config());
            let grad_want = &case["grad_final"];
            let mut total = 0.0;
            let mut terms = [0.0f32; 5];
            for images in [0..1, 1..batch] {
                let slice = |layer: &LayerOutput, require_grad: bool| {
                    let part = |t: &Tensor<3>| {
                        let t = t.clone().slice([images.clone(), 0..queries]).detach();
                        if require_grad { t.require_grad() } else { t }
                    };
                    LayerOutput {
                        logits: part(&layer.logits),
                        boxes: part(&layer.boxes),
                        rotation: layer.rotation.as_ref().map(part),
                        polarity: None,
                        visibility: layer.visibility.as_ref().map(part),
                    }
                };
                let aux = layer_from_json(&layers[0], batch, queries, classes, &device, false);
                let last = layer_from_json(&layers[1], batch, queries, classes, &device, false);
                let (aux, last) = (slice(&aux, false), slice(&last, true));
                let output = two_layer_output(&last, aux);
                let got = criterion
                    .forward_part(&output, &targets[images.clone()], &whole)
                    .expect("valid");
                total += value(&got.total);
                for (sum, (_, v)) in terms.iter_mut().zip(got.final_layer.values().terms()) {
                    *sum += v;
                }
                let grads = got.total.backward();
                for (name, t, width) in [
                    ("logits", &last.logits, classes),
                    ("boxes", &last.boxes, 4),
                    ("rotation", last.rotation.as_ref().expect("head"), 2),
                    ("visibility", last.visibility.as_ref().expect("head"), 1),
                ] {
                    let g = floats(t.grad(&grads).expect("gradient reaches the input"));
                    let per_image = queries * width;
                    let w =
                        &f32s(&grad_want[name])[images.start * per_image..images.end * per_image];
                    for (i, (a, b)) in g.iter().zip(w).enumerate() {
                        assert!(
                            (a - b).abs() < 1e-5,
                            "{preset} {name}[{i}] of part {images:?}: {a} vs {b}"
                        );
                    }
                }
            }
            let want_total = case["total"].as_f64().expect("number") as f32;
            assert!(
                (total - want_total).abs() < 1e-5,
                "{preset} total {total} vs {want_total}"
            );
            let want = &case["layers"][1];
            for ((name, want_name), got) in ["ce", "bbox", "giou", "rotation", "visibility"]
                .iter()
                .map(|n| (n, want[*n].as_f64().expect("number") as f32))
                .zip(terms)
            {
                assert!(
                    (got - want_name).abs() < 1e-5,
                    "{preset} {name}: {got} vs {want_name}"
                );
            }
        }
    }

    #[test]
    fn a_part_needs_the_whole_batch_counts() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let out = output(
            &[0.0; 10],
            &[0.5; 8],
            &[1.0, 0.0, 1.0, 0.0],
            &[0.5; 2],
            &device,
        );
        let target = one_target(1, [0.5, 0.5, 0.2, 0.2], [1.0, 0.0], 1.0);
        let criterion = without_aux();
        // One image of a batch of two, the other image with 3 targets: N is 4, not 1.
        let part = criterion
            .forward_part(&out, std::slice::from_ref(&target), &[1, 3])
            .unwrap();
        let alone = criterion
            .forward(&out, std::slice::from_ref(&target))
            .unwrap();
        assert_eq!(part.num_boxes, 4.0);
        let ratio = part.final_layer.values().bbox / alone.final_layer.values().bbox;
        assert!((ratio - 0.25).abs() < 1e-6, "{ratio}");
        assert!(matches!(
            criterion.forward_part(&out, &[target], &[]),
            Err(CriterionError::BatchSize { .. })
        ));
    }

    /// The default criterion with the auxiliary losses off.
    fn without_aux() -> Criterion {
        Criterion::new(
            CriterionConfig {
                aux: false,
                ..CriterionConfig::default()
            },
            MatcherConfig::default(),
        )
    }

    #[test]
    fn aux_off_uses_the_final_layer_only() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let b = [0.5, 0.5, 0.2, 0.3];
        let mut out = output(&[0.0, 1.0, 0.0, 0.0, 0.0], &b, &[0.6, 0.8], &[0.5], &device);
        out.aux = vec![LayerOutput {
            logits: out.logits.clone(),
            boxes: out.boxes.clone() * 0.9,
            rotation: out.rotation.clone(),
            polarity: None,
            visibility: out.visibility.clone(),
        }];
        let t = [one_target(1, b, [0.6, 0.8], 0.5)];
        let with_aux = Criterion::default().forward(&out, &t).expect("valid");
        let without = without_aux().forward(&out, &t).expect("valid");
        assert_eq!(with_aux.aux.len(), 1);
        assert!(without.aux.is_empty());
        let cfg = CriterionConfig::default();
        let final_only = value(&without.final_layer.weighted(&cfg));
        assert!((value(&without.total) - final_only).abs() < 1e-6);
        let aux_part = value(&with_aux.aux[0].weighted(&cfg));
        assert!(aux_part > value(&with_aux.final_layer.weighted(&cfg)));
        assert!((value(&with_aux.total) - final_only - aux_part).abs() < 1e-5);
    }

    #[test]
    fn encoder_proposals_are_scored_after_the_decoder_layers() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let b = [0.5, 0.5, 0.2, 0.3];
        let mut out = output(&[0.0, 1.0, 0.0, 0.0, 0.0], &b, &[0.6, 0.8], &[0.5], &device);
        let layer = |scale: f32, rot: &Option<Tensor<3>>| LayerOutput {
            logits: out.logits.clone(),
            boxes: out.boxes.clone() * scale,
            rotation: rot.clone(),
            polarity: None,
            visibility: out.visibility.clone(),
        };
        let aux = layer(0.9, &out.rotation);
        // The proposals point the other way: a larger rotation term than the decoder layer's.
        let encoder = layer(0.7, &out.rotation.clone().map(|r| r.neg()));
        out.aux = vec![aux];
        out.encoder = Some(encoder);
        let t = [one_target(1, b, [0.6, 0.8], 0.5)];
        let got = Criterion::default().forward(&out, &t).expect("valid");
        assert_eq!(got.aux.len(), 2, "one decoder layer, then the proposals");
        let cfg = CriterionConfig::default();
        let parts: f32 = [&got.final_layer, &got.aux[0], &got.aux[1]]
            .iter()
            .map(|l| value(&l.weighted(&cfg)))
            .sum();
        assert!((value(&got.total) - parts).abs() < 1e-5);
        let rotation = |l: &LayerLosses| value(l.rotation.as_ref().expect("rotation term"));
        assert!(rotation(&got.aux[1]) > rotation(&got.aux[0]) + 0.1);
        // Off with the auxiliary losses, as the decoder layers.
        let without = without_aux().forward(&out, &t).expect("valid");
        assert!(without.aux.is_empty());
    }
}
