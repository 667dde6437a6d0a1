//! Two-stage query selection with box refinement, the `lite` model's way to converge on a CPU budget.
//!
//! DETR's decoder starts from learnt query positions that know nothing about the image, and
//! learning where to look is what takes it hundreds of epochs. Here the encoder tokens do the
//! looking (the idea of Deformable DETR's two-stage variant and DINO's query selection, written for
//! DETR's dense attention):
//!
//! 1. every encoder token `t`, on a cell of the token grid, has an anchor box `a_t` centred on that
//!    cell with side [`ANCHOR_SIDE`] of the unpadded image; from `m_t = LayerNorm(Linear(memory_t))`
//!    it proposes class logits `enc_class_embed(m_t)` and a box
//!    `sigmoid(enc_bbox_embed(m_t) + logit(a_t))`;
//! 2. the `queries` tokens with the highest object probability (the largest softmax probability of
//!    a real class) are kept; their proposals get the same matched losses as a decoder layer, so the
//!    proposals learn to be boxes;
//! 3. decoder layer `l` starts from a reference box `r_l` (logit space; `r_0` = the kept proposals,
//!    detached), takes `ref_point_head(sine(sigmoid(r_l)))` as its query position, and predicts
//!    `box_l = sigmoid(bbox_embed(h_l) + r_l)`; `r_{l+1}` is that box's logit, detached. The
//!    content of the queries starts as the learnt `query_embed`, as DINO's mixed query selection.
//!
//! The last layers of `enc_bbox_embed` and of the decoder's `bbox_embed` start at zero, so at
//! initialisation every proposal is its anchor and every decoder layer keeps its reference box.
//!
//! With `fine_queries` > 0 (config; `train --fine-queries N`), that many of the queries come from the
//! backbone's stride-8 map instead, four cells to each token: a stride-16 cell holds one proposal,
//! and in a full bin two or three objects' centres share one, so some objects get no proposal at all
//! (docs/training.md, "Where the objects are lost": 11 % of the test objects, a ceiling no decoder
//! passes). A stride-8 cell's features are its parent token's encoder memory plus a projection of
//! the map there, `m_c = LayerNorm(Linear(memory_parent(c) + fine_proj(map_8[c])))` with the same
//! `enc_output`, class and box heads as the tokens (one head for both levels, as RT-DETR's), and its
//! anchor is centred on its own cell. `fine_proj` starts at zero, so a fresh stride-8 cell scores as
//! its parent token and proposes its parent's box offset to its own centre; the stride-16 tokens keep
//! their `queries - fine_queries` best and the cells add their `fine_queries` best, so the cells are
//! always kept and trained (the one-to-one loss over all kept proposals teaches a cell that repeats
//! a token's object to score lower, and one on an object no token took to score higher). The dense
//! proposals (below) then hold every cell's after every token's.
//!
//! Asked for (training with `--dense-encoder`), [`QuerySelection::propose`] also returns every
//! token's proposal, kept or not ([`DenseProposals`]), so that the criterion can supervise the
//! whole map one-to-many (Co-DETR's and H-DETR's idea; [`crate::loss::criterion`]): with the kept
//! proposals alone, a token that should have been kept never learns that it should have been.

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

use crate::input::unpadded_sizes;
use crate::nn::heads::{MlpHead, MlpHeadConfig};
use crate::nn::position_encoding::{SCALE, TEMPERATURE};
use crate::nn::roi_rotation::RoiMap;

/// Side of every anchor box as a fraction of the unpadded image (both width and height): about the
/// size of a can or a bottle seen from above in a 640x480 bin image (median box 75 px, 0.12).
pub const ANCHOR_SIDE: f32 = 0.1;

/// Probabilities are clamped to `[EPS, 1 - EPS]` before the logit.
const EPS: f32 = 1e-4;

/// Sizes of a [`QuerySelection`].
#[derive(Clone, Debug, PartialEq)]
pub struct QuerySelectionConfig {
    /// Transformer width.
    pub d_model: usize,
    /// Real classes (the class head has one more, no object).
    pub num_classes: usize,
    /// Proposals from the stride-8 map: its channels and how many of the queries it gives (`None`:
    /// every query from the stride-16 tokens).
    pub fine: Option<FineSelectionConfig>,
    /// Tokens whose proposal overlaps an already kept token's above this IoU are passed over
    /// (`DetrPoseConfig::token_nms_iou`); `None`: by score alone.
    pub token_nms_iou: Option<f32>,
}

/// The stride-8 part of a [`QuerySelectionConfig`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FineSelectionConfig {
    /// Channels of the stride-8 map (EfficientNet-Lite0: 40).
    pub channels: usize,
    /// Queries taken from its cells (the rest from the tokens).
    pub queries: usize,
    /// Cells whose proposal overlaps a kept token's or a kept cell's above this IoU are passed over
    /// (`DetrPoseConfig::fine_nms_iou`); `None`: by score alone.
    pub nms_iou: Option<f32>,
}

impl QuerySelectionConfig {
    /// Builds the proposal heads (box delta head's last layer at zero: proposals start as anchors).
    pub fn init(&self, device: &Device) -> QuerySelection {
        let d = self.d_model;
        let mut enc_bbox_embed = MlpHeadConfig::three_layers(d, 4).init(device);
        zero_last_layer(&mut enc_bbox_embed);
        QuerySelection {
            enc_output: LinearConfig::new(d, d).init(device),
            enc_output_norm: LayerNormConfig::new(d).with_epsilon(1e-5).init(device),
            enc_class_embed: LinearConfig::new(d, self.num_classes + 1).init(device),
            enc_bbox_embed,
            ref_point_head: MlpHeadConfig {
                d_input: d,
                d_hidden: d,
                d_output: d,
                num_layers: 2,
            }
            .init(device),
            fine_proj: self.fine.map(|fine| {
                let mut proj = LinearConfig::new(fine.channels, d).init(device);
                zero_linear(&mut proj);
                proj
            }),
            fine_queries: self.fine.map_or(0, |fine| fine.queries),
            fine_nms_iou: self.fine.and_then(|fine| fine.nms_iou),
            token_nms_iou: self.token_nms_iou,
        }
    }
}

/// Sets an MLP head's last Linear (weight and bias) to zero.
pub fn zero_last_layer(head: &mut MlpHead) {
    if let Some(last) = head.layers.last_mut() {
        zero_linear(last);
    }
}

/// Sets a Linear's weight and bias to zero: a new part that starts as a no-op.
pub fn zero_linear(layer: &mut Linear) {
    // New parameters (fresh ids, trainable): mapping the old ones would drop their autodiff
    // tracking.
    layer.weight = Param::from_tensor(layer.weight.val().zeros_like());
    layer.bias = layer
        .bias
        .as_ref()
        .map(|b| Param::from_tensor(b.val().zeros_like()));
}

/// The proposal heads and the reference-box position head.
#[derive(Module, Debug)]
pub struct QuerySelection {
    /// `memory -> d_model` before the proposal heads.
    pub enc_output: Linear,
    /// LayerNorm after `enc_output`.
    pub enc_output_norm: LayerNorm,
    /// Per-token class head `d_model -> num_classes + 1`.
    pub enc_class_embed: Linear,
    /// Per-token box MLP `d_model -> 4` (3 layers): a delta on the anchor's logit.
    pub enc_bbox_embed: MlpHead,
    /// Query position from a reference box: `sine(box) [d_model] -> d_model -> d_model` (2 layers).
    pub ref_point_head: MlpHead,
    /// With proposals from the stride-8 map: `channels -> d_model` on each cell, zero when new.
    pub fine_proj: Option<Linear>,
    /// How many of the queries the stride-8 cells give (0 without `fine_proj`).
    pub fine_queries: usize,
    /// The cells' suppression IoU against the kept proposals ([`FineSelectionConfig::nms_iou`]).
    pub fine_nms_iou: Option<f32>,
    /// The tokens' suppression IoU among themselves ([`QuerySelectionConfig::token_nms_iou`]).
    pub token_nms_iou: Option<f32>,
}

/// The kept proposals of a batch.
#[derive(Clone, Debug)]
pub struct Proposals {
    /// Class logits `[batch, kept, num_classes + 1]`.
    pub logits: Tensor<3>,
    /// Boxes in logit space `[batch, kept, 4]`; `sigmoid` gives (cx, cy, w, h) in [0, 1] of the
    /// unpadded image.
    pub box_logits: Tensor<3>,
    /// The kept tokens' `m_t` `[batch, kept, d_model]` (input of the rotation and visibility heads).
    pub features: Tensor<3>,
    /// Every token's proposal, when asked for ([`QuerySelection::propose`]'s `dense`).
    pub dense: Option<DenseProposals>,
}

/// Every token's proposal, kept or not (training only); with stride-8 proposals, every cell's
/// after them (`[batch, h * w + h8 * w8, ..]`).
#[derive(Clone, Debug)]
pub struct DenseProposals {
    /// Class logits `[batch, h * w, num_classes + 1]`, row-major tokens.
    pub logits: Tensor<3>,
    /// Boxes in logit space `[batch, h * w, 4]`, each relative to its own token's anchor (padded
    /// tokens' anchors clamped to the image edge, as [`anchor_logits`]).
    pub box_logits: Tensor<3>,
}

impl QuerySelection {
    /// Scores every token and keeps the best `queries` of each image (fewer when the map has fewer
    /// tokens); padded tokens come last whatever their score, ties go to the lower token index.
    /// With `dense`, every token's proposal comes back too ([`Proposals::dense`]), and the kept
    /// proposals are its rows at the kept tokens (without it, to rounding: the box head then runs
    /// on the kept tokens alone). With stride-8 proposals (`fine_queries` > 0, `fine` the map the
    /// rotation head samples), the tokens keep their `queries - fine_queries` best and the map's
    /// cells add their `fine_queries` best after them (see the module doc).
    ///
    /// # Shapes
    /// - `memory`: `[batch, h * w, d_model]` (row-major tokens); `mask`: `[batch, h, w]`, true =
    ///   padding (bottom and right, as the image batch pads).
    /// - returns [`Proposals`] with `kept = min(queries - fine_queries, h * w) + fine_queries`.
    pub fn propose(
        &self,
        memory: Tensor<3>,
        mask: &Tensor<3, Bool>,
        queries: usize,
        dense: bool,
        fine: Option<&RoiMap>,
    ) -> Proposals {
        let [batch, tokens, d_model] = memory.dims();
        let [_, h, w] = mask.dims();
        assert_eq!(tokens, h * w, "memory and mask disagree on the token count");
        let padded: Vec<bool> = mask
            .clone()
            .into_data()
            .try_into_vec()
            .expect("a bool mask reads as bool");
        // Without the map (or the projection), every query comes from the tokens.
        let fine_kept = match (&self.fine_proj, fine) {
            (Some(_), Some(_)) => self.fine_queries,
            _ => 0,
        };
        assert!(
            fine_kept < queries,
            "fine_queries must leave tokens some queries"
        );
        let features = self
            .enc_output_norm
            .forward(self.enc_output.forward(memory.clone()));
        let coarse = self.keep(
            features,
            Grid {
                padded: &padded,
                h,
                w,
            },
            queries - fine_kept,
            dense,
            // Against nothing fixed: each kept token suppresses the ones after it.
            self.token_nms_iou
                .map(|iou| Suppression { boxes: &[], iou }),
        );
        let (Some(map), Some(proj)) = (fine.filter(|_| fine_kept > 0), &self.fine_proj) else {
            return coarse;
        };
        // Each stride-8 cell reads its parent token: cell (y, x) lies in token (y / 2, x / 2).
        let cells = map.h * map.w;
        let parent: Vec<i64> = (0..batch)
            .flat_map(|b| {
                (0..cells).map(move |c| {
                    let (y, x) = ((c / map.w / 2).min(h - 1), (c % map.w / 2).min(w - 1));
                    (b * tokens + y * w + x) as i64
                })
            })
            .collect();
        let device = memory.device();
        let parent = Tensor::<1, Int>::from_data(TensorData::new(parent, [batch * cells]), &device);
        let up = memory
            .reshape([batch * tokens, d_model])
            .select(0, parent)
            .reshape([batch, cells, d_model]);
        let detail = proj
            .forward(map.rows.clone())
            .reshape([batch, cells, d_model]);
        let fine_features = self
            .enc_output_norm
            .forward(self.enc_output.forward(up + detail));
        let kept_boxes = self
            .fine_nms_iou
            .map(|_| read_f32(burn::tensor::activation::sigmoid(coarse.box_logits.clone())));
        let cells_kept = self.keep(
            fine_features,
            Grid {
                padded: &map.padded,
                h: map.h,
                w: map.w,
            },
            fine_kept,
            dense,
            kept_boxes
                .as_deref()
                .zip(self.fine_nms_iou)
                .map(|(boxes, iou)| Suppression { boxes, iou }),
        );
        let dense = match (coarse.dense, cells_kept.dense) {
            (Some(tokens), Some(cells)) => Some(DenseProposals {
                logits: Tensor::cat(vec![tokens.logits, cells.logits], 1),
                box_logits: Tensor::cat(vec![tokens.box_logits, cells.box_logits], 1),
            }),
            _ => None,
        };
        Proposals {
            logits: Tensor::cat(vec![coarse.logits, cells_kept.logits], 1),
            box_logits: Tensor::cat(vec![coarse.box_logits, cells_kept.box_logits], 1),
            features: Tensor::cat(vec![coarse.features, cells_kept.features], 1),
            dense,
        }
    }

    /// The proposals of one grid's features `[batch, h * w, d_model]` (after `enc_output`): the
    /// best `queries` of each image kept, as [`QuerySelection::propose`] describes; with
    /// `suppress`, by [`select_suppressed`] against the boxes already kept.
    fn keep(
        &self,
        features: Tensor<3>,
        grid: Grid<'_>,
        queries: usize,
        dense: bool,
        suppress: Option<Suppression<'_>>,
    ) -> Proposals {
        let [batch, tokens, _] = features.dims();
        let Grid { padded, h, w } = grid;
        let device = features.device();
        let logits = self.enc_class_embed.forward(features.clone()); // [batch, tokens, C + 1]
        let classes = logits.dims()[2];
        let object_prob = softmax(logits.clone().detach(), 2)
            .slice([0..batch, 0..tokens, 0..classes - 1])
            .max_dim(2); // [batch, tokens, 1]
        let object_prob = read_f32(object_prob);
        let kept = queries.min(tokens);
        // Anchors of the tokens at flat indices `flat`, `[batch, n, 4]` in logit space.
        let anchors = |flat: &[i64], n: usize| {
            Tensor::<3>::from_data(
                TensorData::new(anchor_logits(padded, h, w, flat), [batch, n, 4]),
                &device,
            )
        };
        // Every proposal's box, when the dense proposals or the suppression need them: the box
        // head then runs once, on every token, and the kept boxes are its rows (the suppression
        // reads them on the host, outside the graph).
        let every_box = (dense || suppress.is_some()).then(|| {
            let every: Vec<i64> = (0..(batch * tokens) as i64).collect();
            self.enc_bbox_embed.forward(features.clone()) + anchors(&every, tokens)
        });
        let index_host = match (&suppress, &every_box) {
            (Some(suppress), Some(all)) => {
                let all = read_f32(burn::tensor::activation::sigmoid(all.clone().detach()));
                select_suppressed(&object_prob, padded, &all, suppress, batch, tokens, kept)
            }
            _ => select_tokens(&object_prob, padded, batch, tokens, kept),
        };
        let index = Tensor::<1, Int>::from_data(
            TensorData::new(index_host.clone(), [batch * kept]),
            &device,
        );
        let gather = |x: Tensor<3>| {
            let [_, _, c] = x.dims();
            x.reshape([batch * tokens, c])
                .select(0, index.clone())
                .reshape([batch, kept, c])
        };
        let kept_features = gather(features.clone());
        let box_logits = match &every_box {
            Some(all) => gather(all.clone()),
            // The box head on the kept tokens only.
            None => self.enc_bbox_embed.forward(kept_features.clone()) + anchors(&index_host, kept),
        };
        let dense = every_box.filter(|_| dense).map(|all| DenseProposals {
            logits: logits.clone(),
            box_logits: all,
        });
        Proposals {
            logits: gather(logits),
            box_logits,
            features: kept_features,
            dense,
        }
    }

    /// The decoder's query position for reference boxes given in logit space `[batch, q, 4]`.
    pub fn query_position(&self, reference_logits: Tensor<3>) -> Tensor<3> {
        let d_model = self.enc_output.weight.dims()[0];
        let boxes = burn::tensor::activation::sigmoid(reference_logits);
        self.ref_point_head
            .forward(sine_box_embedding(boxes, d_model))
    }
}

/// The boxes a grid's proposals must not repeat: (cx, cy, w, h) in [0, 1], `[batch, n, 4]` row-major,
/// and the IoU above which a proposal repeats one.
#[derive(Clone, Copy)]
struct Suppression<'a> {
    boxes: &'a [f32],
    iou: f32,
}

/// Flat indices of `kept` proposals of each image, as [`select_tokens`] orders them (real before
/// padded, then by falling probability, then by index), passing over any whose box
/// (`boxes`, (cx, cy, w, h) `[batch * tokens * 4]`) overlaps one of `suppress.boxes` or an already
/// kept one above `suppress.iou`; when too few pass, the best of those passed over fill the count,
/// in the same order. Deterministic.
fn select_suppressed(
    object_prob: &[f32],
    padded: &[bool],
    boxes: &[f32],
    suppress: &Suppression<'_>,
    batch: usize,
    tokens: usize,
    kept: usize,
) -> Vec<i64> {
    let corners = |b: &[f32]| crate::box_ops::cxcywh_to_xyxy([b[0], b[1], b[2], b[3]]);
    let fixed = suppress.boxes.len() / 4 / batch.max(1);
    let order = select_tokens(object_prob, padded, batch, tokens, tokens);
    let mut index = Vec::with_capacity(batch * kept);
    for b in 0..batch {
        let mut taken: Vec<[f32; 4]> = (0..fixed)
            .map(|k| corners(&suppress.boxes[(b * fixed + k) * 4..(b * fixed + k + 1) * 4]))
            .collect();
        let (mut chosen, mut passed) = (Vec::with_capacity(kept), Vec::new());
        for &flat in &order[b * tokens..(b + 1) * tokens] {
            if chosen.len() == kept {
                break;
            }
            let f = flat as usize;
            let candidate = corners(&boxes[f * 4..f * 4 + 4]);
            if taken
                .iter()
                .any(|t| crate::box_ops::iou_xyxy(*t, candidate) > suppress.iou)
            {
                passed.push(flat);
            } else {
                taken.push(candidate);
                chosen.push(flat);
            }
        }
        let missing = kept - chosen.len();
        chosen.extend(passed.into_iter().take(missing));
        index.extend(chosen);
    }
    index
}

/// A grid of proposals: its padding flags `[batch * h * w]` (true = padding) and its size.
#[derive(Clone, Copy)]
struct Grid<'a> {
    padded: &'a [bool],
    h: usize,
    w: usize,
}

/// A float tensor's values as f32, whatever the device's float type.
fn read_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("data converted to f32 reads as f32")
}

/// Flat indices `b * tokens + t` of the `kept` best tokens of each image: real tokens before padded
/// ones, then by falling probability, then by rising index (deterministic).
pub fn select_tokens(
    object_prob: &[f32],
    padded: &[bool],
    batch: usize,
    tokens: usize,
    kept: usize,
) -> Vec<i64> {
    let mut index = Vec::with_capacity(batch * kept);
    for b in 0..batch {
        let range = b * tokens..(b + 1) * tokens;
        let (prob, pad) = (&object_prob[range.clone()], &padded[range]);
        let mut order: Vec<usize> = (0..tokens).collect();
        order.sort_by(|&i, &j| {
            pad[i]
                .cmp(&pad[j])
                .then(prob[j].total_cmp(&prob[i]))
                .then(i.cmp(&j))
        });
        index.extend(order[..kept].iter().map(|&t| (b * tokens + t) as i64));
    }
    index
}

/// The anchor boxes of the tokens at flat indices `index` (`b * h * w + t`), in logit space, 4 values
/// each: centre `((x + 0.5) / valid_w, (y + 0.5) / valid_h)` of the token's cell, where the valid
/// extents are counted from the padding mask `[batch, h, w]` (so boxes are fractions of the unpadded
/// image, as the targets), and side [`ANCHOR_SIDE`]. Padded cells (centres beyond 1) are clamped to
/// the image edge.
pub fn anchor_logits(padded: &[bool], h: usize, w: usize, index: &[i64]) -> Vec<f32> {
    let logit = |p: f32| {
        let p = p.clamp(EPS, 1.0 - EPS);
        (p / (1.0 - p)).ln()
    };
    let side = logit(ANCHOR_SIDE);
    let tokens = h * w;
    let valid = unpadded_sizes(padded, h, w);
    let mut values = Vec::with_capacity(index.len() * 4);
    for &flat in index {
        let (b, t) = (flat as usize / tokens, flat as usize % tokens);
        let (valid_w, valid_h) = valid[b];
        let cx = ((t % w) as f32 + 0.5) / valid_w as f32;
        let cy = ((t / w) as f32 + 0.5) / valid_h as f32;
        values.extend([logit(cx), logit(cy), side, side]);
    }
    values
}

/// Sine encoding of boxes in [0, 1] `[batch, q, 4]` -> `[batch, q, d_model]`: each coordinate
/// (cx, cy, w, h in that order) gets `d_model / 4` channels, channel `2k` = `sin(2 pi v / T^(2k /
/// (d_model / 4)))` and `2k + 1` the cosine, T = 10000 (DETR's position encoding, applied to a box).
pub fn sine_box_embedding(boxes: Tensor<3>, d_model: usize) -> Tensor<3> {
    let [batch, queries, coords] = boxes.dims();
    assert_eq!(coords, 4, "boxes must be [batch, q, 4]");
    assert!(
        d_model.is_multiple_of(8),
        "d_model {d_model} must be a multiple of 8"
    );
    let device = boxes.device();
    let features = d_model / 4;
    let dim_t: Vec<f32> = (0..features)
        .map(|i| TEMPERATURE.powf((2 * (i / 2)) as f32 / features as f32))
        .collect();
    let even: Vec<f32> = (0..features).map(|i| ((i + 1) % 2) as f32).collect();
    let dim_t = Tensor::<1>::from_floats(dim_t.as_slice(), &device).reshape([1, 1, 1, features]);
    let even = Tensor::<1>::from_floats(even.as_slice(), &device).reshape([1, 1, 1, features]);
    let odd = even.clone().neg() + 1.0;
    let phase = boxes.unsqueeze_dim::<4>(3) * SCALE / dim_t; // [batch, q, 4, features]
    (phase.clone().sin() * even + phase.cos() * odd).reshape([batch, queries, d_model])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn selection_prefers_real_tokens_then_probability_then_index() {
        // One image, 5 tokens; token 4 is padding with the highest probability.
        let prob = [0.2, 0.9, 0.2, 0.5, 0.99];
        let padded = [false, false, false, false, true];
        assert_eq!(select_tokens(&prob, &padded, 1, 5, 3), vec![1, 3, 0]);
        // Two images: indices are offset by the image's first token.
        let prob2 = [0.1, 0.2, 0.3, 0.3, 0.2, 0.1];
        assert_eq!(
            select_tokens(&prob2, &[false; 6], 2, 3, 2),
            vec![2, 1, 3, 4]
        );
        // More queries than real tokens: the padded ones fill up.
        assert_eq!(select_tokens(&prob, &padded, 1, 5, 5), vec![1, 3, 0, 2, 4]);
    }

    #[test]
    fn anchors_centre_on_cells_of_the_unpadded_image() {
        // 1 image, 2 x 3 tokens, last column padded: valid width 2, height 2.
        let padded = [false, false, true, false, false, true];
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let anchors = anchor_logits(&padded, 2, 3, &[0, 1, 2, 3, 4, 5]);
        let token =
            |t: usize| -> Vec<f32> { anchors[4 * t..4 * t + 4].iter().map(|&v| sig(v)).collect() };
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
        let t4 = token(4); // row 1, column 1
        assert!(close(t4[0], 0.75) && close(t4[1], 0.75), "{t4:?}");
        assert!(close(t4[2], ANCHOR_SIDE) && close(t4[3], ANCHOR_SIDE));
        let t0 = token(0);
        assert!(close(t0[0], 0.25) && close(t0[1], 0.25), "{t0:?}");
        // The padded column's centre (1.25) is clamped inside (0, 1).
        assert!(token(2)[0] < 1.0 && token(2)[0] > 0.99);
    }

    #[test]
    fn sine_box_embedding_layout() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let boxes = Tensor::<3>::from_data(
            TensorData::new(vec![0.25f32, 0.5, 0.1, 0.2], [1, 1, 4]),
            &device,
        );
        let e = read_f32(sine_box_embedding(boxes, 16)); // 4 channels per coordinate
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
        let two_pi = 2.0 * std::f32::consts::PI;
        // cx = 0.25: channel 0 = sin(2 pi 0.25) = 1, channel 1 = cos = 0.
        assert!(close(e[0], 1.0) && close(e[1], 0.0), "{:?}", &e[..4]);
        // channel 2: frequency T^(2/4) = 100.
        assert!(close(e[2], (two_pi * 0.25 / 100.0).sin()));
        // cy = 0.5 starts at channel 4: sin(pi) = 0, cos(pi) = -1.
        assert!(close(e[4], 0.0) && close(e[5], -1.0));
        // h = 0.2 at channel 12.
        assert!(close(e[12], (two_pi * 0.2).sin()));
    }

    #[test]
    fn fresh_proposals_are_the_anchors_of_the_best_tokens() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 5);
        let selection = QuerySelectionConfig {
            d_model: 16,
            num_classes: 2,
            fine: None,
            token_nms_iou: None,
        }
        .init(&device);
        let memory = Tensor::<3>::random([2, 6, 16], Distribution::Normal(0.0, 1.0), &device);
        let mask =
            Tensor::<3, Bool>::from_data(TensorData::new(vec![false; 12], [2, 2, 3]), &device);
        let p = selection.propose(memory.clone(), &mask, 4, false, None);
        assert!(p.dense.is_none());
        assert_eq!(p.logits.dims(), [2, 4, 3]);
        assert_eq!(p.box_logits.dims(), [2, 4, 4]);
        assert_eq!(p.features.dims(), [2, 4, 16]);
        // The zero-initialised delta head: each proposal is exactly its token's anchor, and the
        // kept logits are the best tokens' logits.
        let feats = selection
            .enc_output_norm
            .forward(selection.enc_output.forward(memory));
        let all_logits = read_f32(selection.enc_class_embed.forward(feats));
        let kept_logits = read_f32(p.logits);
        let every_token: Vec<i64> = (0..12).collect();
        let anchors = anchor_logits(&[false; 12], 2, 3, &every_token);
        let boxes = read_f32(p.box_logits);
        for b in 0..2 {
            // Recompute the kept token of each slot by matching its logits.
            for k in 0..4 {
                let slot = &kept_logits[(b * 4 + k) * 3..(b * 4 + k + 1) * 3];
                let t = (0..6)
                    .find(|&t| &all_logits[(b * 6 + t) * 3..(b * 6 + t + 1) * 3] == slot)
                    .expect("kept logits come from a token");
                assert_eq!(
                    &boxes[(b * 4 + k) * 4..(b * 4 + k + 1) * 4],
                    &anchors[(b * 6 + t) * 4..(b * 6 + t + 1) * 4]
                );
            }
        }
        assert_eq!(
            selection
                .query_position(Tensor::zeros([2, 4, 4], &device))
                .dims(),
            [2, 4, 16]
        );
    }

    /// A selection with stride-8 proposals (`fine` of the queries) and a 4 x 6 stride-8 map of an
    /// input of 32 x 48 pixels (2 x 3 tokens at stride 16), its last `padded_columns` pixel columns
    /// padding.
    fn fine_setup(
        device: &Device,
        fine: usize,
        padded_columns: usize,
        nms_iou: Option<f32>,
    ) -> (QuerySelection, Tensor<3>, Tensor<3, Bool>, RoiMap) {
        let selection = QuerySelectionConfig {
            d_model: 16,
            num_classes: 2,
            fine: Some(FineSelectionConfig {
                channels: 3,
                queries: fine,
                nms_iou,
            }),
            token_nms_iou: None,
        }
        .init(device);
        let memory = Tensor::<3>::random([1, 6, 16], Distribution::Normal(0.0, 1.0), device);
        let pixels: Vec<bool> = (0..32 * 48)
            .map(|i| i % 48 >= 48 - padded_columns)
            .collect();
        let full = Tensor::<3, Bool>::from_data(TensorData::new(pixels, [1, 32, 48]), device);
        let tokens = crate::nn::detr::downsample_mask(full.clone(), 2, 3);
        let map = Tensor::<4>::random([1, 3, 4, 6], Distribution::Normal(0.0, 1.0), device);
        let map = RoiMap::new(map, &full, 8);
        (selection, memory, tokens, map)
    }

    #[test]
    fn fresh_stride8_cells_score_as_their_token_and_start_on_their_own_anchors() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 7);
        let (selection, memory, mask, map) = fine_setup(&device, 2, 0, None);
        let p = selection.propose(memory.clone(), &mask, 5, false, Some(&map));
        assert_eq!(p.logits.dims(), [1, 5, 3]);
        assert_eq!(p.features.dims(), [1, 5, 16]);
        // The tokens' part is what selection without the map keeps (3 of the 5 queries).
        let plain = selection.propose(memory.clone(), &mask, 3, false, None);
        let (logits, plain_logits) = (read_f32(p.logits), read_f32(plain.logits));
        assert_eq!(logits[..9], plain_logits[..]);
        // A fresh projection is zero: every cell scores as its parent token (to the rounding of
        // a matrix product of another size), so the two cells kept are two of the best token's
        // four, each on its own cell's anchor.
        let token_logits = read_f32(
            selection.enc_class_embed.forward(
                selection
                    .enc_output_norm
                    .forward(selection.enc_output.forward(memory)),
            ),
        );
        let best = plain_logits[..3].to_vec();
        let t = (0..6)
            .find(|&t| token_logits[3 * t..3 * t + 3] == best[..])
            .expect("the best kept token");
        let (y, x) = (t / 3, t % 3);
        let children: Vec<i64> = [(0, 0), (0, 1), (1, 0), (1, 1)]
            .map(|(dy, dx)| ((2 * y + dy) * 6 + 2 * x + dx) as i64)
            .to_vec();
        let anchors = anchor_logits(&map.padded, 4, 6, &children);
        let boxes = read_f32(p.box_logits);
        let mut kept_children = Vec::new();
        for slot in 3..5 {
            for c in 0..3 {
                assert!((logits[3 * slot + c] - best[c]).abs() < 1e-5, "slot {slot}");
            }
            let child = (0..4)
                .find(|&k| boxes[4 * slot..4 * slot + 4] == anchors[4 * k..4 * k + 4])
                .expect("a cell of the best token, on its own anchor");
            kept_children.push(child);
        }
        assert_ne!(kept_children[0], kept_children[1], "two different cells");
    }

    #[test]
    fn the_stride8_detail_moves_only_the_cells_and_padded_cells_come_last() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 8);
        // The right 16 pixel columns are padding: 2 of the map's 6 columns, 1 of the 3 tokens'.
        let (mut selection, memory, mask, map) = fine_setup(&device, 20, 16, None);
        assert_eq!(map.padded.iter().filter(|&&p| p).count(), 8);
        let fresh = selection.propose(memory.clone(), &mask, 22, false, Some(&map));
        let proj = selection.fine_proj.as_mut().expect("stride-8 projection");
        proj.weight = Param::from_tensor(Tensor::random(
            proj.weight.dims(),
            Distribution::Normal(0.0, 1.0),
            &device,
        ));
        let trained = selection.propose(memory.clone(), &mask, 22, false, Some(&map));
        // The tokens keep 22 - 20 = 2, the cells 20.
        assert_eq!(trained.logits.dims(), [1, 22, 3]);
        let (a, b) = (read_f32(fresh.logits), read_f32(trained.logits));
        assert_eq!(a[..6], b[..6], "the tokens' proposals do not change");
        assert_ne!(a[6..], b[6..], "the cells' do");
        // 16 real cells and 20 kept: the last 4 are padded cells, whose anchors sit at the edge
        // (centre x clamped to the image, beyond the 4 valid columns).
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let boxes = read_f32(trained.box_logits);
        let slot_cx = |slot: usize| sig(boxes[4 * slot]);
        for slot in 2..18 {
            assert!(slot_cx(slot) < 1.0, "slot {slot}: a real cell first");
        }
        for slot in 18..22 {
            assert!(
                slot_cx(slot) > 1.0 - 1e-3,
                "slot {slot}: a padded cell last"
            );
        }
        // Every proposal asked for: the 6 tokens' and then the 24 cells', the kept ones among them.
        let p = selection.propose(memory, &mask, 22, true, Some(&map));
        let every = p.dense.expect("asked for");
        assert_eq!(every.logits.dims(), [1, 30, 3]);
        let (all, kept) = (read_f32(every.logits), read_f32(p.logits));
        for slot in 0..22 {
            let row = &kept[3 * slot..3 * slot + 3];
            let mut from = if slot < 2 { 0..6 } else { 6..30 };
            assert!(
                from.any(|t| &all[3 * t..3 * t + 3] == row),
                "slot {slot} is a row of its own level"
            );
        }
    }

    #[test]
    fn suppression_passes_over_repeats_of_kept_boxes_and_fills_the_count() {
        // One image, 4 proposals: two repeat the kept box (IoU 1 and about 0.8), one is elsewhere.
        let boxes = [
            0.5, 0.5, 0.2, 0.2, // 0: the kept box itself
            0.51, 0.5, 0.2, 0.2, // 1: nearly it
            0.1, 0.1, 0.1, 0.1, // 2: elsewhere
            0.8, 0.8, 0.1, 0.1, // 3: elsewhere, the lowest score
        ];
        let prob = [0.9, 0.8, 0.3, 0.2];
        let kept = [0.5, 0.5, 0.2, 0.2];
        let suppress = Suppression {
            boxes: &kept,
            iou: 0.7,
        };
        let pick = |n| select_suppressed(&prob, &[false; 4], &boxes, &suppress, 1, 4, n);
        assert_eq!(pick(2), vec![2, 3], "the repeats are passed over");
        assert_eq!(
            pick(3),
            vec![2, 3, 0],
            "then the best of them fill the count"
        );
        // Kept cells suppress each other too: 1 repeats 0 once 0 is taken.
        let none = Suppression {
            boxes: &[],
            iou: 0.7,
        };
        assert_eq!(
            select_suppressed(&prob, &[false; 4], &boxes, &none, 1, 4, 2),
            vec![0, 2]
        );
        // Through `propose`: with suppression on, no kept cell overlaps a kept token's proposal
        // above the IoU (24 cells leave enough free of the 2 kept tokens).
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 9);
        let (selection, memory, mask, map) = fine_setup(&device, 4, 0, Some(0.5));
        let p = selection.propose(memory, &mask, 6, false, Some(&map));
        let sig = burn::tensor::activation::sigmoid;
        let boxes = read_f32(sig(p.box_logits));
        let corners = |k: usize| {
            crate::box_ops::cxcywh_to_xyxy([
                boxes[4 * k],
                boxes[4 * k + 1],
                boxes[4 * k + 2],
                boxes[4 * k + 3],
            ])
        };
        for cell in 2..6 {
            for token in 0..2 {
                let iou = crate::box_ops::iou_xyxy(corners(token), corners(cell));
                assert!(
                    iou <= 0.5,
                    "cell slot {cell} repeats token slot {token}: {iou}"
                );
            }
        }
    }

    #[test]
    fn dense_proposals_hold_every_token_and_agree_with_the_kept_ones() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 6);
        let mut selection = QuerySelectionConfig {
            d_model: 16,
            num_classes: 2,
            fine: None,
            token_nms_iou: None,
        }
        .init(&device);
        // One image of 2 x 3 tokens, its last column padded; one more, unpadded.
        let mut padding = vec![false, false, true, false, false, true];
        padding.extend([false; 6]);
        let mask =
            Tensor::<3, Bool>::from_data(TensorData::new(padding.clone(), [2, 2, 3]), &device);
        let memory = Tensor::<3>::random([2, 6, 16], Distribution::Normal(0.0, 1.0), &device);
        // Fresh: every token's box is its own anchor, padded ones included.
        let fresh = selection.propose(memory.clone(), &mask, 3, true, None);
        let dense = fresh.dense.expect("asked for");
        assert_eq!(dense.logits.dims(), [2, 6, 3]);
        let every: Vec<i64> = (0..12).collect();
        assert_eq!(
            read_f32(dense.box_logits),
            anchor_logits(&padding, 2, 3, &every)
        );
        // Trained (a non-zero box delta): the kept proposals are the dense ones at the kept tokens.
        let last = selection
            .enc_bbox_embed
            .layers
            .last_mut()
            .expect("3 layers");
        last.weight = Param::from_tensor(Tensor::random(
            last.weight.dims(),
            Distribution::Normal(0.0, 0.5),
            &device,
        ));
        let p = selection.propose(memory, &mask, 3, true, None);
        let dense = p.dense.expect("asked for");
        let (all_logits, all_boxes) = (read_f32(dense.logits), read_f32(dense.box_logits));
        let (kept_logits, kept_boxes) = (read_f32(p.logits), read_f32(p.box_logits));
        for slot in 0..6 {
            let (b, logits) = (slot / 3, &kept_logits[slot * 3..slot * 3 + 3]);
            let t = (0..6)
                .find(|&t| &all_logits[(b * 6 + t) * 3..(b * 6 + t + 1) * 3] == logits)
                .expect("kept logits come from a token");
            for c in 0..4 {
                let (kept, all) = (kept_boxes[slot * 4 + c], all_boxes[(b * 6 + t) * 4 + c]);
                assert!(
                    (kept - all).abs() < 1e-5,
                    "slot {slot} coord {c}: {kept} vs {all}"
                );
            }
        }
    }

    #[test]
    fn suppressed_tokens_spread_the_kept_queries_over_the_rows() {
        let _rng = crate::test_rng::lock();
        // One image of 2 x 3 tokens whose proposals are boxes 0.98 wide and 0.1 high (centres at
        // x = 1/6, 1/2, 5/6 and y = 1/4, 3/4): within a row the IoU is about 0.49 between
        // neighbours and 0.19 between the ends, across the rows 0. The class head is zero, so
        // every token scores alike and ties go to the lower index: no draw decides anything.
        let device = Device::flex();
        let memory = Tensor::<3>::ones([1, 6, 16], &device);
        let mask =
            Tensor::<3, Bool>::from_data(TensorData::new(vec![false; 6], [1, 2, 3]), &device);
        let mut plain = QuerySelectionConfig {
            d_model: 16,
            num_classes: 2,
            fine: None,
            token_nms_iou: None,
        }
        .init(&device);
        zero_linear(&mut plain.enc_class_embed);
        let last = plain.enc_bbox_embed.layers.last_mut().expect("3 layers");
        let logit = |p: f32| (p / (1.0 - p)).ln();
        let bias = vec![0.0, 0.0, logit(0.98) - logit(ANCHOR_SIDE), 0.0];
        last.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(bias, [4]),
            &device,
        )));
        let suppressing = QuerySelection {
            token_nms_iou: Some(0.15),
            ..plain.clone()
        };
        let centres = |p: Proposals| -> Vec<(f32, f32)> {
            let boxes = read_f32(burn::tensor::activation::sigmoid(p.box_logits));
            boxes.chunks(4).map(|b| (b[0], b[1])).collect()
        };
        let near = |got: &[(f32, f32)], want: &[(f32, f32)]| {
            got.len() == want.len()
                && got
                    .iter()
                    .zip(want)
                    .all(|(g, w)| (g.0 - w.0).abs() < 1e-4 && (g.1 - w.1).abs() < 1e-4)
        };
        let (left, mid, right) = (1.0 / 6.0, 0.5, 5.0 / 6.0);
        // By score alone: tokens 0 and 1, both of the top row.
        let by_score = centres(plain.propose(memory.clone(), &mask, 2, false, None));
        assert!(
            near(&by_score, &[(left, 0.25), (mid, 0.25)]),
            "{by_score:?}"
        );
        // Suppressed: token 0, then the first of the other row (1 and 2 repeat 0).
        let spread = centres(suppressing.propose(memory.clone(), &mask, 2, false, None));
        assert!(near(&spread, &[(left, 0.25), (left, 0.75)]), "{spread:?}");
        // Asked for more than pass, the best passed-over tokens fill the count, in score order.
        let filled = centres(suppressing.propose(memory, &mask, 4, false, None));
        let want = [(left, 0.25), (left, 0.75), (mid, 0.25), (right, 0.25)];
        assert!(near(&filled, &want), "{filled:?}");
    }
}
