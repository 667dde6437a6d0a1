//! DETR's post-norm transformer (facebookresearch/detr `models/transformer.py`, `normalize_before=False`).
//!
//! As DETR, and unlike the stock transformer: positional encodings are added to queries and keys only
//! (never to values), at every layer; the decoder gets learnt query positions the same way and starts
//! from zeros; the decoder returns every layer's output through the shared final LayerNorm (the
//! auxiliary-loss outputs). There is no encoder final norm (post-norm). Dropout (DETR 0.1) on attention
//! weights, after each residual branch and inside the feed-forward acts only on an autodiff device
//! ([`crate::nn::dropout`]), so inference pays nothing for it. Attention is burn's `MultiHeadAttention`
//! layer run by [`attend`], so that its weights' dropout draws its masks the same way; inference on
//! Flex runs the same attention as one fused op.
//! Tensors are batch-first `[batch, tokens, d]`.

use burn::nn::attention::{MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{quiet_softmax, relu, softmax};
use burn::tensor::module::attention as fused_attention_op;
use burn::tensor::ops::AttentionModuleOptions;

use crate::nn::deformable_attention::{DeformableAttention, DeformableAttentionConfig, Levels};
use crate::nn::dropout::dropout;

/// Sizes of the transformer.
#[derive(Clone, Debug, PartialEq)]
pub struct TransformerConfig {
    /// Width (DETR 256).
    pub d_model: usize,
    /// Heads (DETR 8).
    pub heads: usize,
    /// Encoder layers (DETR 6).
    pub encoder_layers: usize,
    /// Decoder layers (DETR 6).
    pub decoder_layers: usize,
    /// Feed-forward width (DETR 2048).
    pub ffn: usize,
    /// Dropout while training (DETR 0.1).
    pub dropout: f64,
    /// The decoder's cross-attention as deformable attention over these levels and points
    /// ([`crate::nn::deformable_attention`]); `None`: DETR's attention over every memory token.
    pub deformable: Option<DeformableLevels>,
}

/// What a deformable cross-attention samples: `levels` maps, `points` per head and level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeformableLevels {
    /// Maps sampled.
    pub levels: usize,
    /// Points per head and level.
    pub points: usize,
}

fn attention(config: &TransformerConfig, device: &Device) -> MultiHeadAttention {
    // burn masks with a large negative score rather than -inf; exp(-1e9) is 0 in f32 either way.
    MultiHeadAttentionConfig::new(config.d_model, config.heads)
        .with_dropout(config.dropout)
        .with_min_float(-1.0e9)
        .init(device)
}

fn layer_norm(d_model: usize, device: &Device) -> LayerNorm {
    // PyTorch's default epsilon, as DETR uses.
    LayerNormConfig::new(d_model)
        .with_epsilon(1e-5)
        .init(device)
}

/// Feed-forward branch: linear2(dropout(relu(linear1(x)))).
fn feed_forward(linear1: &Linear, layer: &Dropout, linear2: &Linear, x: Tensor<3>) -> Tensor<3> {
    linear2.forward(dropout(layer, relu(linear1.forward(x))))
}

/// Multi-head scaled dot-product attention with `mha`'s projections: per head
/// softmax((q / sqrt(d_k)) k^T) v, padded keys set to `min_float` before the softmax, the weights'
/// dropout from [`dropout`]. The operations of burn's `MultiHeadAttention::forward` (which draws its
/// dropout masks only from the device), but for the scale, taken on the queries before the product
/// as PyTorch's `multi_head_attention_forward` does (the same scores at float rounding), and the
/// padding fill, skipped when no key of the batch is padding.
///
/// # Shapes
/// - `query`: `[batch, queries, d_model]`; `key`, `value`: `[batch, keys, d_model]`.
/// - `padding`: `[batch, keys]`, true = padding.
/// - `blocked`: `[batch, 1, queries, keys]`, true = this query may not attend to this key (query
///   denoising's mask; [`crate::nn::denoising`]), set to `min_float` like padding.
/// - returns `[batch, queries, d_model]`.
pub fn attend(
    mha: &MultiHeadAttention,
    query: Tensor<3>,
    key: Tensor<3>,
    value: Tensor<3>,
    padding: Option<Tensor<2, Bool>>,
    blocked: Option<Tensor<4, Bool>>,
) -> Tensor<3> {
    let [batch, queries, d_model] = query.dims();
    let [_, keys, _] = key.dims();
    // [batch, len, d_model] -> [batch, heads, len, d_k]
    let split_heads = |x: Tensor<3>, projection: &Linear, len: usize| -> Tensor<4> {
        projection
            .forward(x)
            .reshape([batch, len, mha.n_heads, mha.d_k])
            .swap_dims(1, 2)
    };
    let q = split_heads(query, &mha.query, queries);
    let k = split_heads(key, &mha.key, keys);
    let v = split_heads(value, &mha.value, keys);
    let device = q.device();
    if !device.is_autodiff() && !mha.quiet_softmax && device == Device::flex() && fused_enabled() {
        let context = fused_attention(q, k, v, padding, blocked, mha.n_heads)
            .swap_dims(1, 2)
            .reshape([batch, queries, d_model]);
        return mha.output.forward(context);
    }
    // The scale on the queries, as PyTorch's `multi_head_attention_forward` applies it, not on the
    // scores (burn's `MultiHeadAttention`): a pass over [batch, heads, queries, d_k] instead of one
    // over [batch, heads, queries, keys], in the forward and in the backward.
    let mut scores = q.div_scalar((mha.d_k as f32).sqrt()).matmul(k.transpose());
    // A batch without padding (images of one size, as every training batch of `generate`'s data)
    // comes as `None` (decided once per forward, `DetrPose::forward`): no fill, no pass over the
    // scores for it, nor in the backward.
    if let Some(padding) = padding {
        scores = scores.mask_fill(padding.reshape([batch, 1, 1, keys]), mha.min_float);
    }
    if let Some(blocked) = blocked {
        scores = scores.mask_fill(blocked, mha.min_float);
    }
    let weights = if mha.quiet_softmax {
        quiet_softmax(scores, 3)
    } else {
        softmax(scores, 3)
    };
    let context = dropout(&mha.dropout, weights)
        .matmul(v)
        .swap_dims(1, 2)
        .reshape([batch, queries, d_model]);
    mha.output.forward(context)
}

/// Environment variable that turns the fused attention below (`fused_attention`) off (`0`):
/// inference then runs attention step by step, as training does; read once. For measuring the two
/// side by side with one binary.
pub const FUSED_ATTENTION_ENV: &str = "DETR_POSE_FUSED_ATTENTION";

/// Whether inference on Flex takes [`fused_attention`] (unless [`FUSED_ATTENTION_ENV`] is `0`).
fn fused_enabled() -> bool {
    static ENABLED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ENABLED.get_or_init(|| std::env::var(FUSED_ATTENTION_ENV).map_or(true, |v| v != "0"))
}

/// Inference on Flex: the same attention through burn's fused `attention` op, which Flex runs per
/// (image, head) without writing the scaled, masked and normalised scores as separate tensors
/// (vendor/burn-flex/src/ops/attention.rs: one score matrix per head when it is small, else tiles
/// with an online softmax). No dropout (there is none off the autodiff device) and masked keys at
/// -inf instead of `min_float`: the same weights unless every key of a query is masked, which
/// padding never does (the blocked mask exists only in training). Scale 1 / sqrt(d_k), as
/// [`attend`]'s division.
///
/// # Shapes
/// - `q`: `[batch, heads, queries, d_k]`; `k`, `v`: `[batch, heads, keys, d_k]`.
/// - `padding`, `blocked`: as [`attend`]'s.
/// - returns `[batch, heads, queries, d_k]`.
fn fused_attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    padding: Option<Tensor<2, Bool>>,
    blocked: Option<Tensor<4, Bool>>,
    heads: usize,
) -> Tensor<4> {
    let [batch, _, queries, _] = q.dims();
    let [_, _, keys, _] = k.dims();
    let shape = [batch, heads, queries, keys];
    let padding = padding.map(|p| p.reshape([batch, 1, 1, keys]).expand(shape));
    let blocked = blocked.map(|b| b.expand(shape));
    let mask = match (padding, blocked) {
        (Some(p), Some(b)) => Some(p.bool_or(b)),
        (p, b) => p.or(b),
    };
    fused_attention_op(q, k, v, mask, None, AttentionModuleOptions::default())
}

/// One encoder layer (DETR's `TransformerEncoderLayer.forward_post`).
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Self-attention.
    pub self_attn: MultiHeadAttention,
    /// Feed-forward in.
    pub linear1: Linear,
    /// Feed-forward out.
    pub linear2: Linear,
    /// Norm after attention.
    pub norm1: LayerNorm,
    /// Norm after the feed-forward.
    pub norm2: LayerNorm,
    dropout: Dropout,
}

impl EncoderLayer {
    fn new(config: &TransformerConfig, device: &Device) -> Self {
        Self {
            self_attn: attention(config, device),
            linear1: LinearConfig::new(config.d_model, config.ffn).init(device),
            linear2: LinearConfig::new(config.ffn, config.d_model).init(device),
            norm1: layer_norm(config.d_model, device),
            norm2: layer_norm(config.d_model, device),
            dropout: DropoutConfig::new(config.dropout).init(),
        }
    }

    /// # Shapes
    /// - `src`, `pos`: `[batch, tokens, d_model]`; `padding`: `[batch, tokens]`, true = padding
    ///   (`None`: no token is padding).
    /// - returns `[batch, tokens, d_model]`.
    pub fn forward(
        &self,
        src: Tensor<3>,
        pos: Tensor<3>,
        padding: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let q = src.clone() + pos;
        let attended = attend(&self.self_attn, q.clone(), q, src.clone(), padding, None);
        let src = self.norm1.forward(src + dropout(&self.dropout, attended));
        let branch = feed_forward(&self.linear1, &self.dropout, &self.linear2, src.clone());
        self.norm2.forward(src + dropout(&self.dropout, branch))
    }
}

/// One decoder layer (DETR's `TransformerDecoderLayer.forward_post`).
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Self-attention among the queries.
    pub self_attn: MultiHeadAttention,
    /// Cross-attention from the queries to the encoder memory (DETR's; `None` with
    /// `deformable_attn`).
    pub multihead_attn: Option<MultiHeadAttention>,
    /// Deformable cross-attention around each query's reference box (config `deformable`).
    pub deformable_attn: Option<DeformableAttention>,
    /// Feed-forward in.
    pub linear1: Linear,
    /// Feed-forward out.
    pub linear2: Linear,
    /// Norm after self-attention.
    pub norm1: LayerNorm,
    /// Norm after cross-attention.
    pub norm2: LayerNorm,
    /// Norm after the feed-forward.
    pub norm3: LayerNorm,
    dropout: Dropout,
}

impl DecoderLayer {
    fn new(config: &TransformerConfig, device: &Device) -> Self {
        Self {
            self_attn: attention(config, device),
            multihead_attn: config
                .deformable
                .is_none()
                .then(|| attention(config, device)),
            deformable_attn: config.deformable.map(|d| {
                DeformableAttentionConfig {
                    d_model: config.d_model,
                    heads: config.heads,
                    levels: d.levels,
                    points: d.points,
                }
                .init(device)
            }),
            linear1: LinearConfig::new(config.d_model, config.ffn).init(device),
            linear2: LinearConfig::new(config.ffn, config.d_model).init(device),
            norm1: layer_norm(config.d_model, device),
            norm2: layer_norm(config.d_model, device),
            norm3: layer_norm(config.d_model, device),
            dropout: DropoutConfig::new(config.dropout).init(),
        }
    }

    /// # Shapes
    /// - `tgt`, `query_pos`: `[batch, queries, d_model]`.
    /// - `memory`, `pos`: `[batch, tokens, d_model]`; `padding`: `[batch, tokens]`, true = padding.
    /// - `self_blocked`: `[batch, 1, queries, queries]`, true = the row's query may not attend to the
    ///   column's in self-attention (query denoising); `None`: every query sees every other.
    /// - `deformable`: for a layer with deformable cross-attention, the maps it samples and each
    ///   query's reference box `[batch, queries, 4]` (`(cx, cy, w, h)` in [0, 1], detached); then
    ///   `memory`, `pos` and `padding` are not read.
    /// - returns `[batch, queries, d_model]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        tgt: Tensor<3>,
        query_pos: Tensor<3>,
        memory: Tensor<3>,
        pos: Tensor<3>,
        padding: Option<Tensor<2, Bool>>,
        self_blocked: Option<Tensor<4, Bool>>,
        deformable: Option<(&Levels, Tensor<3>)>,
    ) -> Tensor<3> {
        let q = tgt.clone() + query_pos.clone();
        let attended = attend(
            &self.self_attn,
            q.clone(),
            q,
            tgt.clone(),
            None,
            self_blocked,
        );
        let tgt = self.norm1.forward(tgt + dropout(&self.dropout, attended));
        let attended = match (&self.multihead_attn, &self.deformable_attn, deformable) {
            (_, Some(layer), Some((levels, reference))) => {
                layer.forward(tgt.clone() + query_pos, reference, levels)
            }
            (Some(mha), None, _) => attend(
                mha,
                tgt.clone() + query_pos,
                memory.clone() + pos,
                memory,
                padding,
                None,
            ),
            _ => panic!("a deformable decoder layer needs its levels and reference boxes"),
        };
        let tgt = self.norm2.forward(tgt + dropout(&self.dropout, attended));
        let branch = feed_forward(&self.linear1, &self.dropout, &self.linear2, tgt.clone());
        self.norm3.forward(tgt + dropout(&self.dropout, branch))
    }
}

/// The encoder stack (no final norm: DETR's post-norm encoder has none).
#[derive(Module, Debug)]
pub struct Encoder {
    /// Layers, first to last.
    pub layers: Vec<EncoderLayer>,
}

/// The decoder stack with its shared final norm.
#[derive(Module, Debug)]
pub struct Decoder {
    /// Layers, first to last.
    pub layers: Vec<DecoderLayer>,
    /// LayerNorm applied to every layer's output.
    pub norm: LayerNorm,
}

/// Encoder + decoder.
#[derive(Module, Debug)]
pub struct Transformer {
    /// Encoder.
    pub encoder: Encoder,
    /// Decoder.
    pub decoder: Decoder,
}

impl TransformerConfig {
    /// Builds the transformer with burn's default initialisation.
    pub fn init(&self, device: &Device) -> Transformer {
        Transformer {
            encoder: Encoder {
                layers: (0..self.encoder_layers)
                    .map(|_| EncoderLayer::new(self, device))
                    .collect(),
            },
            decoder: Decoder {
                layers: (0..self.decoder_layers)
                    .map(|_| DecoderLayer::new(self, device))
                    .collect(),
                norm: layer_norm(self.d_model, device),
            },
        }
    }
}

impl Transformer {
    /// Encodes the flattened feature map and decodes the queries.
    ///
    /// # Shapes
    /// - `src`, `pos`: `[batch, tokens, d_model]` (tokens = h * w, row-major); `padding`: `[batch, tokens]`.
    /// - `query_pos`: `[queries, d_model]` (the learnt `query_embed`).
    /// - returns one `[batch, queries, d_model]` per decoder layer, first to last, each through the
    ///   decoder's final norm.
    pub fn forward(
        &self,
        src: Tensor<3>,
        pos: Tensor<3>,
        padding: Option<Tensor<2, Bool>>,
        query_pos: Tensor<2>,
    ) -> Vec<Tensor<3>> {
        let [batch, _, d_model] = src.dims();
        let [queries, _] = query_pos.dims();
        let memory = self.encode(src, pos.clone(), padding.clone());
        let query_pos = query_pos
            .unsqueeze_dim::<3>(0)
            .expand([batch, queries, d_model]);
        let mut tgt = Tensor::<3>::zeros([batch, queries, d_model], &memory.device());
        let mut outputs = Vec::with_capacity(self.decoder.layers.len());
        for layer in &self.decoder.layers {
            tgt = layer.forward(
                tgt,
                query_pos.clone(),
                memory.clone(),
                pos.clone(),
                padding.clone(),
                None,
                None,
            );
            outputs.push(self.decoder.norm.forward(tgt.clone()));
        }
        outputs
    }

    /// The encoder alone: `[batch, tokens, d_model]` -> memory of the same shape.
    pub fn encode(
        &self,
        src: Tensor<3>,
        pos: Tensor<3>,
        padding: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let mut x = src;
        for layer in &self.encoder.layers {
            x = layer.forward(x, pos.clone(), padding.clone());
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn config() -> TransformerConfig {
        TransformerConfig {
            d_model: 16,
            heads: 4,
            encoder_layers: 2,
            decoder_layers: 3,
            ffn: 32,
            dropout: 0.1,
            deformable: None,
        }
    }

    #[test]
    fn fused_inference_attention_matches_the_step_by_step_one() {
        // The same weights and inputs on Flex (the fused op) and on Flex's autodiff device (the
        // score, mask, softmax and product as separate ops; dropout off), with padded keys and a
        // blocked pair.
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 5);
        let mha = MultiHeadAttentionConfig::new(16, 4)
            .with_dropout(0.0)
            .with_min_float(-1.0e9)
            .init(&device);
        let query = Tensor::<3>::random([2, 5, 16], Distribution::Normal(0.0, 1.0), &device);
        let key = Tensor::<3>::random([2, 7, 16], Distribution::Normal(0.0, 1.0), &device);
        let value = Tensor::<3>::random([2, 7, 16], Distribution::Normal(0.0, 1.0), &device);
        let mut pad = vec![false; 14];
        pad[5] = true;
        pad[6] = true;
        pad[13] = true;
        let padding = Tensor::<2, Bool>::from_data(TensorData::new(pad, [2, 7]), &device);
        let mut block = vec![false; 2 * 5 * 7];
        block[2 * 7 + 1] = true;
        let blocked = Tensor::<4, Bool>::from_data(TensorData::new(block, [2, 1, 5, 7]), &device);
        let ad = device.clone().autodiff();
        let on = |t: &Tensor<3>| Tensor::<3>::from_data(t.to_data(), &ad);
        let mha_ad = mha.clone().fork(&ad);
        for blocked in [None, Some(blocked)] {
            let fused = attend(
                &mha,
                query.clone(),
                key.clone(),
                value.clone(),
                Some(padding.clone()),
                blocked.clone(),
            );
            let stepwise = attend(
                &mha_ad,
                on(&query),
                on(&key),
                on(&value),
                Some(Tensor::from_data(padding.to_data(), &ad)),
                blocked.map(|b| Tensor::from_data(b.to_data(), &ad)),
            );
            let stepwise = Tensor::<3>::from_data(stepwise.to_data(), &device);
            let diff: f32 = (fused - stepwise).abs().max().into_scalar();
            assert!(diff < 1e-5, "fused against step by step: {diff}");
        }
    }

    /// The softmax's gradient on the autodiff device (one node, vendor/burn-autodiff's patch) equals
    /// that of the composite it replaced (detached max, exp, sum, divide: burn-backend's default),
    /// along the last dimension as attention takes it and along an inner one.
    #[test]
    fn the_softmax_gradient_is_the_composite_ones() {
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 17);
        let x = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 3.0), &device);
        let w = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        for dim in [3, 1] {
            let grad_of = |composite: bool| -> (Vec<f32>, Vec<f32>) {
                let x = x.clone().detach().require_grad();
                let y = if composite {
                    let shifted = x.clone() - x.clone().detach().max_dim(dim);
                    let e = shifted.exp();
                    e.clone() / e.sum_dim(dim)
                } else {
                    softmax(x.clone(), dim)
                };
                let values = y.clone().into_data().try_into_vec::<f32>().expect("f32");
                let grads = (y * w.clone()).sum().backward();
                let grad = x.grad(&grads).expect("a gradient");
                (values, grad.into_data().try_into_vec::<f32>().expect("f32"))
            };
            let (fused, fused_grad) = grad_of(false);
            let (composite, composite_grad) = grad_of(true);
            let gap = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max)
            };
            assert!(gap(&fused, &composite) < 1e-6, "dim {dim}: values apart");
            let scale = composite_grad.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            assert!(scale > 1e-2, "dim {dim}: a gradient to compare");
            assert!(
                gap(&fused_grad, &composite_grad) < 1e-6 * scale.max(1.0),
                "dim {dim}: gradients apart by {}",
                gap(&fused_grad, &composite_grad)
            );
        }
    }

    #[test]
    fn returns_every_decoder_layer_and_ignores_padded_tokens() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 3);
        let transformer = config().init(&device);
        let src = Tensor::<3>::random([1, 6, 16], Distribution::Normal(0.0, 1.0), &device);
        let pos = Tensor::<3>::random([1, 6, 16], Distribution::Normal(0.0, 1.0), &device);
        let query = Tensor::<2>::random([5, 16], Distribution::Normal(0.0, 1.0), &device);
        let padding = Some(Tensor::<2, Bool>::from_data(
            TensorData::from([[false, false, false, false, true, true]]),
            &device,
        ));
        let out = transformer.forward(src.clone(), pos.clone(), padding.clone(), query.clone());
        assert_eq!(out.len(), 3);
        assert_eq!(out[2].dims(), [1, 5, 16]);
        // Changing the padded tokens must change nothing the real tokens / queries see.
        let noise = Tensor::<3>::random([1, 2, 16], Distribution::Normal(0.0, 5.0), &device);
        let changed = src.slice_assign([0..1, 4..6, 0..16], noise);
        let again = transformer.forward(changed, pos, padding, query);
        let diff: f32 = (again[2].clone() - out[2].clone())
            .abs()
            .max()
            .into_scalar();
        assert!(diff < 1e-5, "padded tokens leaked into the output: {diff}");
        // Different layers give different outputs (the list is not one tensor repeated).
        let layer_diff: f32 = (out[0].clone() - out[2].clone()).abs().max().into_scalar();
        assert!(layer_diff > 1e-3);
    }

    #[test]
    fn dropout_only_on_autodiff_device() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 4);
        let transformer = config().init(&device);
        let src = Tensor::<3>::random([1, 4, 16], Distribution::Normal(0.0, 1.0), &device);
        let pos = Tensor::<3>::zeros([1, 4, 16], &device);
        let query = Tensor::<2>::random([3, 16], Distribution::Normal(0.0, 1.0), &device);
        let padding = None;
        let a = transformer.forward(src.clone(), pos.clone(), padding.clone(), query.clone());
        let b = transformer.forward(src, pos, padding, query);
        let diff: f32 = (a[2].clone() - b[2].clone()).abs().max().into_scalar();
        assert_eq!(diff, 0.0, "inference must be deterministic (no dropout)");
    }
}
