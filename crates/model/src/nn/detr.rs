//! The DETR-POSE-2D network: DETR (facebookresearch/detr `models/detr.py`, `DETR`) plus a rotation head
//! and a visibility head on the decoder output, every decoder layer producing predictions (the last
//! is the output, the earlier ones the auxiliary-loss outputs).
//!
//! Names follow DETR's (`backbone`, `input_proj`, `query_embed`, `transformer`, `class_embed`,
//! `bbox_embed`) so import reads line for line; the new heads are `rotation_head`, `visibility_head`.
//! The padding mask is brought to the feature map by nearest interpolation, exactly as PyTorch's
//! `F.interpolate(mask.float(), size).bool()` picks rows and columns.

use burn::module::{ModuleMapper, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use burn::tensor::{DType, FloatDType};

use crate::config::{BackboneConfig, DetrPoseConfig, ROI_STRIDE, VisibilityActivation};
use crate::nn::axis_lattice::{AxisLatticeConfig, AxisLatticeHead};
use crate::nn::backbone::Backbone;
use crate::nn::deformable_attention::Levels;
use crate::nn::denoising::DenoisingPlan;
use crate::nn::heads::{MlpHead, MlpHeadConfig};
use crate::nn::polarity::{PolarityConfig, PolarityHead, signed_axis};
use crate::nn::position_encoding::sine_position_encoding;
use crate::nn::query_selection::{
    FineSelectionConfig, QuerySelection, QuerySelectionConfig, zero_last_layer,
};
use crate::nn::roi_class::{RoiClassConfig, RoiClassHead};
use crate::nn::roi_rotation::{RoiMap, RoiRotationConfig, RoiRotationHead};
use crate::nn::transformer::{DeformableLevels, Transformer, TransformerConfig};

/// Maps the deformable cross-attention samples (config `deformable_points`): the encoder's memory
/// at the token stride and the backbone's stride-8 map.
pub const DEFORMABLE_LEVELS: usize = 2;

/// One decoder layer's predictions.
#[derive(Clone, Debug)]
pub struct LayerOutput {
    /// Class logits `[batch, queries, num_classes + 1]`; the last index = no object.
    pub logits: Tensor<3>,
    /// Boxes `[batch, queries, 4]`: (cx, cy, w, h) in [0, 1] of the unpadded image (sigmoid).
    pub boxes: Tensor<3>,
    /// Rotation `[batch, queries, 2]`: raw (not normalised) long-axis vector, image axes (x right,
    /// y down); `None` without the rotation head.
    pub rotation: Option<Tensor<3>>,
    /// Visibility `[batch, queries, 1]`: in [0, 1] (sigmoid), or the head's raw output with
    /// `visibility_activation = none`; `None` without the visibility head.
    pub visibility: Option<Tensor<3>>,
    /// Polarity logit `[batch, queries, 1]` with the polarity head ([`crate::nn::polarity`]): > 0
    /// when the head is at the `+axis` end of the rotation head's axis, so `rotation` (that axis
    /// times the logit's sign) points at the head with confidence `sigmoid(|polarity|)`.
    pub polarity: Option<Tensor<3>>,
}

impl LayerOutput {
    /// The first `at` queries and the rest, `[batch, at, ..]` and `[batch, queries - at, ..]`.
    fn split_queries(self, at: usize) -> (Self, Self) {
        let split = |t: Tensor<3>| {
            let [batch, queries, width] = t.dims();
            (
                t.clone().slice([0..batch, 0..at, 0..width]),
                t.slice([0..batch, at..queries, 0..width]),
            )
        };
        let (logits, logits_rest) = split(self.logits);
        let (boxes, boxes_rest) = split(self.boxes);
        let (rotation, rotation_rest) = self.rotation.map(split).unzip();
        let (visibility, visibility_rest) = self.visibility.map(split).unzip();
        let (polarity, polarity_rest) = self.polarity.map(split).unzip();
        (
            Self {
                logits,
                boxes,
                rotation,
                visibility,
                polarity,
            },
            Self {
                logits: logits_rest,
                boxes: boxes_rest,
                rotation: rotation_rest,
                visibility: visibility_rest,
                polarity: polarity_rest,
            },
        )
    }

    /// Every tensor cast to f32 (unchanged when it already is).
    fn into_f32(self) -> Self {
        Self {
            logits: tensor_f32(self.logits),
            boxes: tensor_f32(self.boxes),
            rotation: self.rotation.map(tensor_f32),
            visibility: self.visibility.map(tensor_f32),
            polarity: self.polarity.map(tensor_f32),
        }
    }
}

/// The network's output: the last decoder layer's predictions and the earlier layers' (`aux`).
#[derive(Clone, Debug)]
pub struct DetrPoseOutput {
    /// Class logits `[batch, queries, num_classes + 1]`; the last index = no object.
    pub logits: Tensor<3>,
    /// Boxes `[batch, queries, 4]`: (cx, cy, w, h) in [0, 1] of the unpadded image (sigmoid).
    pub boxes: Tensor<3>,
    /// Rotation `[batch, queries, 2]`: raw (not normalised) long-axis vector, image axes.
    pub rotation: Option<Tensor<3>>,
    /// Visibility `[batch, queries, 1]` (see [`LayerOutput::visibility`]).
    pub visibility: Option<Tensor<3>>,
    /// Polarity logit `[batch, queries, 1]` with the polarity head (see [`LayerOutput::polarity`]).
    pub polarity: Option<Tensor<3>>,
    /// Earlier decoder layers' predictions, first to last-but-one (for the auxiliary losses);
    /// empty from [`DetrPose::predict`].
    pub aux: Vec<LayerOutput>,
    /// With query selection, the kept encoder proposals (trained with the same matched losses as a
    /// decoder layer); `None` otherwise, and from [`DetrPose::predict`].
    pub encoder: Option<LayerOutput>,
    /// Every encoder token's proposal, kept or not (class logits and boxes only, `[batch, h * w,
    /// ..]`), when training asked for them ([`DetrPose::forward_training`]); `None` otherwise.
    pub encoder_dense: Option<LayerOutput>,
    /// What the rotation head on pixels read for the last layer, so that training can run it again
    /// on other boxes ([`DetrPose::rotation_on_boxes`]); `None` without that head.
    pub rotation_inputs: Option<RotationInputs>,
}

/// The inputs of the rotation head on pixels ([`crate::nn::roi_rotation`]) at the last decoder
/// layer.
#[derive(Clone, Debug)]
pub struct RotationInputs {
    /// The sampled stride-8 map.
    pub roi: RoiMap,
    /// The last layer's normalised decoder output `[batch, queries, d_model]` (selected queries
    /// only: denoising slots are left out).
    pub hidden: Tensor<3>,
}

/// `t` in f32 (unchanged when it already is).
fn tensor_f32(t: Tensor<3>) -> Tensor<3> {
    if t.dtype() == DType::F32 {
        t
    } else {
        t.cast(FloatDType::F32)
    }
}

/// What the refining decoder returns.
struct Decoded {
    /// Every decoder layer's predictions for the selected queries, first to last.
    selected: Vec<LayerOutput>,
    /// The kept encoder proposals' predictions (`None` when only the last layer's heads ran).
    encoder: Option<LayerOutput>,
    /// Every token's proposal, when asked for.
    encoder_dense: Option<LayerOutput>,
    /// With a denoising plan, every layer's predictions for its slots, first to last.
    denoising: Option<Vec<LayerOutput>>,
    /// The last layer's normalised decoder output for the selected queries.
    last_hidden: Tensor<3>,
}

/// Which layers a forward pass runs the heads on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Heads {
    /// Every decoder layer's and, with query selection, the kept proposals' (training: the
    /// auxiliary losses read them).
    EveryLayer,
    /// The last decoder layer's only (inference reads nothing else); the earlier layers still run
    /// their box heads, which refine the next layer's reference boxes.
    LastLayer,
}

/// `logit(p)` with `p` clamped to `[1e-4, 1 - 1e-4]` (the reference boxes' space).
fn inverse_sigmoid(p: Tensor<3>) -> Tensor<3> {
    let p = p.clamp(1e-4, 1.0 - 1e-4);
    (p.clone() / (p.neg() + 1.0)).log()
}

/// DETR-POSE-2D.
#[derive(Module, Debug)]
pub struct DetrPose {
    /// ResNet or EfficientNet-Lite body (stride 32).
    pub backbone: Backbone,
    /// 1x1 convolution `backbone channels -> d_model`, with bias.
    pub input_proj: Conv2d,
    /// With token stride 16: 1x1 convolution `stride-16 channels -> d_model`, with bias (the
    /// stride-32 map, projected by `input_proj`, is added to it at that resolution).
    pub input_proj_stride16: Option<Conv2d>,
    /// Learnt query positions `[queries, d_model]` (`query_embed.weight`); with query selection, the
    /// queries' learnt initial content instead (positions come from the proposals).
    pub query_embed: Embedding,
    /// Two-stage query selection (`lite`); `None` in DETR's layout.
    pub query_selection: Option<QuerySelection>,
    /// Encoder + decoder.
    pub transformer: Transformer,
    /// Class head `d_model -> num_classes + 1`.
    pub class_embed: Linear,
    /// Box MLP `d_model -> 4` (3 layers), sigmoid applied in `forward`.
    pub bbox_embed: MlpHead,
    /// Rotation MLP `d_model -> 2` (3 layers), no activation; `None` without the rotation head or
    /// when `rotation_roi` replaces it.
    pub rotation_head: Option<MlpHead>,
    /// The rotation head on the object's pixels (config `rotation_roi_grid` > 0; `lite`).
    pub rotation_roi: Option<RoiRotationHead>,
    /// Which end of the axis is the head (config `polarity_head`; [`crate::nn::polarity`]).
    pub polarity_head: Option<PolarityHead>,
    /// The class head's correction from the object's pixels (config `class_on_pixels`;
    /// [`crate::nn::roi_class`]), added to every decoder layer's class logits.
    pub class_roi: Option<RoiClassHead>,
    /// The heading's correction on a lattice along the predicted axis (config `axis_lattice`;
    /// [`crate::nn::axis_lattice`]), applied to every layer's rotation head on pixels.
    pub axis_lattice: Option<AxisLatticeHead>,
    /// Visibility MLP `d_model -> 1` (3 layers), sigmoid applied in `forward` unless
    /// `visibility_raw`.
    pub visibility_head: Option<MlpHead>,
    /// Config `visibility_activation = none`: the visibility head's output is used as it is.
    pub visibility_raw: bool,
    /// With query denoising (config `denoising`): the content each denoising query starts from,
    /// one row per class index `[num_classes + 1, d_model]`. Training only.
    pub denoising_labels: Option<Embedding>,
    /// With deformable cross-attention (config `deformable_points`): the stride-8 map's channels
    /// projected to `d_model`, the second level the decoder samples
    /// ([`crate::nn::deformable_attention`]).
    pub deformable_fine: Option<Linear>,
}

impl DetrPoseConfig {
    /// The transformer part of this config.
    pub fn transformer(&self) -> TransformerConfig {
        TransformerConfig {
            d_model: self.d_model,
            heads: self.heads,
            encoder_layers: self.encoder_layers,
            decoder_layers: self.decoder_layers,
            ffn: self.ffn,
            dropout: self.dropout,
            deformable: (self.deformable_points > 0).then_some(DeformableLevels {
                levels: DEFORMABLE_LEVELS,
                points: self.deformable_points,
            }),
        }
    }

    /// Builds the network with burn's default initialisation (seed the device first for
    /// reproducible weights). Panics on an invalid config (see [`DetrPoseConfig::validate`]).
    pub fn init(&self, device: &Device) -> DetrPose {
        if let Err(reason) = self.validate() {
            panic!("invalid DetrPoseConfig: {reason}");
        }
        let backbone = match &self.backbone {
            BackboneConfig::ResNet(resnet) => Backbone::ResNet(resnet.init(device)),
            BackboneConfig::EfficientNetLite(net) => Backbone::EfficientNetLite(net.init(device)),
        };
        let d = self.d_model;
        let input_proj_stride16 = match (&self.backbone, self.token_stride) {
            (BackboneConfig::EfficientNetLite(net), 16) => {
                let channels = net.channels_at_stride16().expect("validated");
                Some(Conv2dConfig::new([channels, d], [1, 1]).init(device))
            }
            _ => None,
        };
        let mut bbox_embed = MlpHeadConfig::three_layers(d, 4).init(device);
        if self.query_selection {
            // Refinement: a fresh decoder layer keeps its reference box.
            zero_last_layer(&mut bbox_embed);
        }
        DetrPose {
            backbone,
            input_proj: Conv2dConfig::new([self.backbone.out_channels(), d], [1, 1]).init(device),
            input_proj_stride16,
            query_embed: EmbeddingConfig::new(self.queries, d).init(device),
            query_selection: self.query_selection.then(|| {
                QuerySelectionConfig {
                    d_model: d,
                    num_classes: self.num_classes,
                    fine: match &self.backbone {
                        BackboneConfig::EfficientNetLite(net) if self.fine_queries > 0 => {
                            Some(FineSelectionConfig {
                                channels: net.channels_at_stride(ROI_STRIDE).expect("validated"),
                                queries: self.fine_queries,
                                nms_iou: self.fine_nms_iou,
                            })
                        }
                        _ => None,
                    },
                    token_nms_iou: self.token_nms_iou,
                }
                .init(device)
            }),
            transformer: self.transformer().init(device),
            class_embed: LinearConfig::new(d, self.num_classes + 1).init(device),
            bbox_embed,
            rotation_head: (self.with_rotation && self.rotation_roi_grid == 0)
                .then(|| MlpHeadConfig::three_layers(d, 2).init(device)),
            rotation_roi: match &self.backbone {
                BackboneConfig::EfficientNetLite(net) if self.rotation_roi_grid > 0 => Some(
                    RoiRotationConfig {
                        channels: net.channels_at_stride(ROI_STRIDE).expect("validated"),
                        d_model: d,
                        grid: self.rotation_roi_grid,
                        d_hidden: 2 * d,
                    }
                    .init(device),
                ),
                _ => None,
            },
            polarity_head: match &self.backbone {
                BackboneConfig::EfficientNetLite(net) if self.polarity_head => Some(
                    PolarityConfig {
                        channels: net.channels_at_stride(ROI_STRIDE).expect("validated"),
                        d_model: d,
                        d_hidden: d,
                    }
                    .init(device),
                ),
                _ => None,
            },
            class_roi: match &self.backbone {
                BackboneConfig::EfficientNetLite(net) if self.class_on_pixels => Some(
                    RoiClassConfig {
                        d_sampled: self.rotation_roi_grid
                            * self.rotation_roi_grid
                            * net.channels_at_stride(ROI_STRIDE).expect("validated"),
                        d_model: d,
                        d_hidden: 2 * d,
                        d_output: self.num_classes + 1,
                    }
                    .init(device),
                ),
                _ => None,
            },
            axis_lattice: match &self.backbone {
                BackboneConfig::EfficientNetLite(net) if self.axis_lattice => Some(
                    AxisLatticeConfig {
                        channels: net.channels_at_stride(ROI_STRIDE).expect("validated"),
                        d_model: d,
                        d_hidden: 2 * d,
                    }
                    .init(device),
                ),
                _ => None,
            },
            visibility_head: self
                .with_visibility
                .then(|| MlpHeadConfig::three_layers(d, 1).init(device)),
            visibility_raw: self.visibility_activation == VisibilityActivation::None,
            denoising_labels: (!self.denoising.is_off())
                .then(|| EmbeddingConfig::new(self.num_classes + 1, d).init(device)),
            deformable_fine: match &self.backbone {
                BackboneConfig::EfficientNetLite(net) if self.deformable_points > 0 => Some(
                    LinearConfig::new(net.channels_at_stride(ROI_STRIDE).expect("validated"), d)
                        .init(device),
                ),
                _ => None,
            },
        }
    }
}

/// The source index that nearest-neighbour resizing from `input` to `output` samples for output
/// index `i`, as PyTorch's `F.interpolate(mode="nearest")`: `min(floor(i * (input / output)), input -
/// 1)` with the scale in f32 (the identity for equal sizes).
pub fn nearest_source(i: usize, input: usize, output: usize) -> usize {
    if input == output {
        i
    } else {
        ((i as f32 * (input as f32 / output as f32)).floor() as usize).min(input - 1)
    }
}

/// Nearest-neighbour resize of a padding mask, as PyTorch's `F.interpolate(mode="nearest")` picks
/// source indices: `min(floor(i * (in / out)), in - 1)` with the scale in f32.
///
/// `[batch, H, W]` -> `[batch, h, w]`, true = padding.
pub fn downsample_mask(mask: Tensor<3, Bool>, h: usize, w: usize) -> Tensor<3, Bool> {
    let [_, in_h, in_w] = mask.dims();
    let device = mask.device();
    let indices = |input: usize, output: usize| -> Tensor<1, Int> {
        let idx: Vec<i64> = (0..output)
            .map(|i| nearest_source(i, input, output) as i64)
            .collect();
        Tensor::from_data(TensorData::new(idx, [output]), &device)
    };
    mask.int()
        .select(1, indices(in_h, h))
        .select(2, indices(in_w, w))
        .equal_elem(1)
}

impl DetrPose {
    /// Runs the network.
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, H, W]`, ImageNet-normalised, images top-left in the padded canvas.
    /// - `padding_mask`: `[batch, H, W]`, true = padding.
    /// - returns [`DetrPoseOutput`] (boxes normalised by each image's unpadded size, as DETR), in f32
    ///   whatever the device's float type (a device configured for bf16 / f16 computes in it).
    pub fn forward(&self, images: Tensor<4>, padding_mask: Tensor<3, Bool>) -> DetrPoseOutput {
        self.forward_training(images, padding_mask, None, false).0
    }

    /// [`DetrPose::forward`] for inference: the same last-layer predictions (bit for bit), with
    /// `aux` empty and `encoder` `None`. The earlier decoder layers' class, rotation, polarity and
    /// visibility heads and the kept proposals' heads only feed training's auxiliary losses, so
    /// they are not run; on the shipped `lite` model they were about a sixth of the forward pass
    /// (docs/benchmarks.md, "Inference runs the last layer's heads only").
    ///
    /// # Shapes
    /// As [`DetrPose::forward`].
    pub fn predict(&self, images: Tensor<4>, padding_mask: Tensor<3, Bool>) -> DetrPoseOutput {
        self.run(images, padding_mask, None, false, Heads::LastLayer)
            .0
    }

    /// [`DetrPose::forward`] with the denoising queries of `plan` beside the selected ones
    /// (training; [`crate::nn::denoising`]): also returns every decoder layer's predictions for the
    /// plan's slots, first to last, each `[batch, slots, ..]`. The selected queries' outputs are
    /// those of [`DetrPose::forward`] (to rounding: the attention mask keeps the slots out of them).
    ///
    /// # Panics
    /// Without query selection or the denoising label embedding (config `denoising` off), or when
    /// the plan's batch is not the images'.
    pub fn forward_denoising(
        &self,
        images: Tensor<4>,
        padding_mask: Tensor<3, Bool>,
        plan: &DenoisingPlan,
    ) -> (DetrPoseOutput, Vec<LayerOutput>) {
        let (output, denoising) = self.forward_training(images, padding_mask, Some(plan), false);
        (output, denoising.expect("a plan gives denoising outputs"))
    }

    /// [`DetrPose::forward`] for training: with the denoising queries of `plan` when given (their
    /// predictions come back as [`DetrPose::forward_denoising`]'s), and with `dense_proposals`
    /// every encoder token's proposal in [`DetrPoseOutput::encoder_dense`] (query selection only;
    /// the other outputs are unchanged by it, to rounding).
    pub fn forward_training(
        &self,
        images: Tensor<4>,
        padding_mask: Tensor<3, Bool>,
        plan: Option<&DenoisingPlan>,
        dense_proposals: bool,
    ) -> (DetrPoseOutput, Option<Vec<LayerOutput>>) {
        self.run(
            images,
            padding_mask,
            plan,
            dense_proposals,
            Heads::EveryLayer,
        )
    }

    /// The forward pass behind [`DetrPose::forward_training`] and [`DetrPose::predict`], with the
    /// heads on the layers `heads` names.
    fn run(
        &self,
        images: Tensor<4>,
        padding_mask: Tensor<3, Bool>,
        plan: Option<&DenoisingPlan>,
        dense_proposals: bool,
        heads: Heads,
    ) -> (DetrPoseOutput, Option<Vec<LayerOutput>>) {
        let [batch, channels, height, width] = images.dims();
        assert_eq!(channels, 3, "images must be [batch, 3, H, W]");
        assert_eq!(
            padding_mask.dims(),
            [batch, height, width],
            "mask must be [batch, H, W]"
        );
        // [batch, d, h, w], [batch, h, w], and the stride-8 map for the rotation head on pixels
        let (src, mask, roi) = self.token_map(images, padding_mask);
        let roi = roi.as_ref();
        let [_, d_model, h, w] = src.dims();
        let pos = sine_position_encoding(mask.clone(), d_model); // [batch, d, h, w]
        let tokens = |x: Tensor<4>| x.flatten::<3>(2, 3).swap_dims(1, 2); // [batch, h*w, d]
        // The tokens' padding, `None` when the batch has none (images of one size): decided here
        // once, one read back to the host per forward, instead of in each attention.
        let padding = Some(mask.clone().reshape([batch, h * w]))
            .filter(|padding| padding.clone().any().into_scalar());
        let (mut layers, encoder, encoder_dense, denoising, last_hidden) =
            match &self.query_selection {
                None => {
                    assert!(plan.is_none(), "query denoising needs query selection");
                    let hidden = self.transformer.forward(
                        tokens(src),
                        tokens(pos),
                        padding,
                        self.query_embed.weight.val(),
                    );
                    let last_hidden = hidden.last().cloned();
                    let skipped = match heads {
                        Heads::EveryLayer => 0,
                        Heads::LastLayer => hidden.len().saturating_sub(1),
                    };
                    let layers: Vec<LayerOutput> = hidden
                        .into_iter()
                        .skip(skipped)
                        .map(|x| self.heads(x, roi).into_f32())
                        .collect();
                    (layers, None, None, None, last_hidden)
                }
                Some(selection) => {
                    let decoded = self.decode_selected(
                        selection,
                        tokens(src),
                        tokens(pos),
                        &mask,
                        padding,
                        roi,
                        plan,
                        dense_proposals,
                        heads,
                    );
                    (
                        decoded.selected,
                        decoded.encoder,
                        decoded.encoder_dense,
                        decoded.denoising,
                        Some(decoded.last_hidden),
                    )
                }
            };
        let rotation_inputs = match (&self.rotation_roi, roi, last_hidden) {
            (Some(_), Some(roi), Some(hidden)) => Some(RotationInputs {
                roi: roi.clone(),
                hidden,
            }),
            _ => None,
        };
        let last = layers.pop().expect("at least one decoder layer");
        let output = DetrPoseOutput {
            logits: last.logits,
            boxes: last.boxes,
            rotation: last.rotation,
            visibility: last.visibility,
            polarity: last.polarity,
            aux: layers,
            encoder,
            encoder_dense,
            rotation_inputs,
        };
        (output, denoising)
    }

    /// The backbone's map projected to `d_model`, with the padding mask brought to its size, and
    /// (with the rotation head on pixels) the stride-8 map it samples.
    ///
    /// # Shapes
    /// `[batch, 3, H, W]`, `[batch, H, W]` -> `[batch, d_model, h, w]`, `[batch, h, w]` with
    /// `h = ceil(H / s)` for the token stride s (32: the backbone's last map; 16: the stride-16 map
    /// projected by `input_proj_stride16` plus the stride-32 map projected by `input_proj` and
    /// repeated 2x2 (nearest), cropped to the stride-16 size).
    fn token_map(
        &self,
        images: Tensor<4>,
        padding_mask: Tensor<3, Bool>,
    ) -> (Tensor<4>, Tensor<3, Bool>, Option<RoiMap>) {
        let fine_stride = self.input_proj_stride16.as_ref().map(|_| 16);
        let roi_stride = self.rotation_roi.as_ref().map(|_| ROI_STRIDE);
        let (fine, coarse, roi) = match (fine_stride, roi_stride) {
            (None, None) => (None, self.backbone.forward(images), None),
            _ => {
                let strides: Vec<usize> = [fine_stride, roi_stride].into_iter().flatten().collect();
                let (mut maps, last) = self.backbone.forward_strides(images, &strides);
                let roi = roi_stride.map(|_| maps.pop().flatten().expect("validated: stride 8"));
                let fine = fine_stride.map(|_| maps.remove(0).expect("validated: stride 16"));
                (fine, last, roi)
            }
        };
        let roi = roi.map(|map| RoiMap::new(map, &padding_mask, ROI_STRIDE));
        let coarse = self.input_proj.forward(coarse);
        let (src, h, w) = match (fine, &self.input_proj_stride16) {
            (Some(fine), Some(proj16)) => {
                let [batch, _, h, w] = fine.dims();
                let [_, d, hc, wc] = coarse.dims();
                let up = coarse
                    .reshape([batch, d, hc, 1, wc, 1])
                    .expand([batch, d, hc, 2, wc, 2])
                    .reshape([batch, d, 2 * hc, 2 * wc])
                    .slice([0..batch, 0..d, 0..h, 0..w]);
                (proj16.forward(fine) + up, h, w)
            }
            _ => {
                let [_, _, h, w] = coarse.dims();
                (coarse, h, w)
            }
        };
        (src, downsample_mask(padding_mask, h, w), roi)
    }

    /// Query selection's encoder and refining decoder ([`crate::nn::query_selection`]), with the
    /// denoising slots of `plan` beside the selected queries when given.
    #[allow(clippy::too_many_arguments)]
    fn decode_selected(
        &self,
        selection: &QuerySelection,
        src: Tensor<3>,
        pos: Tensor<3>,
        mask: &Tensor<3, Bool>,
        padding: Option<Tensor<2, Bool>>,
        roi: Option<&RoiMap>,
        plan: Option<&DenoisingPlan>,
        dense_proposals: bool,
        heads: Heads,
    ) -> Decoded {
        let [batch, _, d_model] = src.dims();
        let device = src.device();
        let memory = self.transformer.encode(src, pos.clone(), padding.clone());
        let queries = self.query_embed.weight.dims()[0];
        let proposals = selection.propose(memory.clone(), mask, queries, dense_proposals, roi);
        let kept = proposals.box_logits.dims()[1];
        let encoder_dense = proposals.dense.map(|dense| {
            LayerOutput {
                logits: dense.logits,
                boxes: sigmoid(dense.box_logits),
                rotation: None,
                visibility: None,
                polarity: None,
            }
            .into_f32()
        });
        let encoder = (heads == Heads::EveryLayer).then(|| {
            self.layer_output(
                proposals.logits,
                proposals.box_logits.clone(),
                proposals.features,
                roi,
                false,
            )
            .into_f32()
        });
        let mut reference = proposals.box_logits.detach(); // [batch, kept, 4], logit space
        let mut tgt = self
            .query_embed
            .weight
            .val()
            .slice([0..kept, 0..d_model])
            .unsqueeze_dim::<3>(0)
            .expand([batch, kept, d_model]);
        let mut self_blocked = None;
        if let Some(plan) = plan {
            assert_eq!(plan.batch, batch, "the denoising plan is for another batch");
            let labels = self
                .denoising_labels
                .as_ref()
                .expect("query denoising needs the config's `denoising` (label embedding)");
            let slots = plan.slots();
            let ids = Tensor::<2, Int>::from_data(
                TensorData::new(plan.labels.clone(), [batch, slots]),
                &device,
            );
            let boxes = Tensor::<3>::from_data(
                TensorData::new(plan.boxes.clone(), [batch, slots, 4]),
                &device,
            );
            tgt = Tensor::cat(vec![tgt, labels.forward(ids)], 1);
            reference = Tensor::cat(vec![reference, inverse_sigmoid(boxes)], 1);
            let side = kept + slots;
            self_blocked = Some(Tensor::<4, Bool>::from_data(
                TensorData::new(plan.attention_mask(kept), [batch, 1, side, side]),
                &device,
            ));
        }
        let levels = self.deformable_levels(&memory, mask, padding.as_ref(), roi);
        let mut selected = Vec::with_capacity(self.transformer.decoder.layers.len());
        let mut denoising = plan.map(|_| Vec::with_capacity(selected.capacity()));
        let mut last_hidden = None;
        let layers = self.transformer.decoder.layers.len();
        for (index, layer) in self.transformer.decoder.layers.iter().enumerate() {
            let query_pos = selection.query_position(reference.clone());
            let deformable = levels.as_ref().map(|l| (l, sigmoid(reference.clone())));
            tgt = layer.forward(
                tgt,
                query_pos,
                memory.clone(),
                pos.clone(),
                padding.clone(),
                self_blocked.clone(),
                deformable,
            );
            let hidden = self.transformer.decoder.norm.forward(tgt.clone());
            let box_logits = self.bbox_embed.forward(hidden.clone()) + reference;
            reference = box_logits.clone().detach();
            if heads == Heads::LastLayer && index + 1 < layers {
                continue;
            }
            let logits = self.class_embed.forward(hidden.clone());
            last_hidden = Some(hidden.clone());
            let output = self
                .layer_output(logits, box_logits, hidden, roi, true)
                .into_f32();
            match denoising.as_mut() {
                None => selected.push(output),
                Some(rebuilt) => {
                    let (first, rest) = output.split_queries(kept);
                    selected.push(first);
                    rebuilt.push(rest);
                }
            }
        }
        Decoded {
            selected,
            encoder,
            encoder_dense,
            denoising,
            // The selected queries only (the denoising slots follow them).
            last_hidden: last_hidden.expect("at least one decoder layer").slice([
                0..batch,
                0..kept,
                0..d_model,
            ]),
        }
    }

    /// The maps the deformable cross-attention samples (`None` without it): the encoder's memory at
    /// the token stride and the backbone's stride-8 map projected by `deformable_fine`, each with its
    /// padding and every image's unpadded extent in its cells.
    fn deformable_levels(
        &self,
        memory: &Tensor<3>,
        mask: &Tensor<3, Bool>,
        padding: Option<&Tensor<2, Bool>>,
        roi: Option<&RoiMap>,
    ) -> Option<Levels> {
        let fine = self.deformable_fine.as_ref()?;
        let map = roi.expect("validated: deformable cross-attention reads the stride-8 map");
        let [batch, tokens, d_model] = memory.dims();
        let [_, h, w] = mask.dims();
        let cells = map.h * map.w;
        let device = memory.device();
        let fine_rows = fine
            .forward(map.rows.clone())
            .reshape([batch, cells, d_model]);
        let fine_padding = map.padded.iter().any(|&p| p).then(|| {
            Tensor::<2, Bool>::from_data(
                TensorData::new(map.padded.clone(), [batch, cells]),
                &device,
            )
        });
        let none_padded = |n: usize| {
            Tensor::<2, Bool>::from_data(
                TensorData::new(vec![false; batch * n], [batch, n]),
                &device,
            )
        };
        let padding = match (padding.cloned(), fine_padding) {
            (None, None) => None,
            (coarse, fine) => Some(Tensor::cat(
                vec![
                    coarse.unwrap_or_else(|| none_padded(tokens)),
                    fine.unwrap_or_else(|| none_padded(cells)),
                ],
                1,
            )),
        };
        let token_stride = if self.input_proj_stride16.is_some() {
            16.0
        } else {
            32.0
        };
        let extent = map
            .valid_px
            .iter()
            .flat_map(|&(vw, vh)| {
                [
                    [vw / token_stride, vh / token_stride],
                    [vw / map.stride, vh / map.stride],
                ]
            })
            .collect();
        Some(Levels {
            rows: Tensor::cat(vec![memory.clone(), fine_rows], 1),
            shapes: vec![(h, w), (map.h, map.w)],
            extent,
            padding,
        })
    }

    /// One layer's outputs from its class logits, its boxes in logit space and the features the
    /// rotation and visibility heads read, `hidden` `[batch, queries, d]` (and, for the rotation
    /// head on pixels, the map it samples in each box).
    fn layer_output(
        &self,
        logits: Tensor<3>,
        box_logits: Tensor<3>,
        hidden: Tensor<3>,
        roi: Option<&RoiMap>,
        decoder_layer: bool,
    ) -> LayerOutput {
        let boxes = sigmoid(box_logits);
        // The stride-8 samples in each box, taken once for the rotation and class heads on pixels.
        let sampled = match (&self.rotation_roi, roi) {
            (Some(head), Some(map)) => Some(head.sample(map, &boxes)),
            (Some(_), None) => unreachable!("token_map samples the map for rotation_roi"),
            (None, _) => None,
        };
        let rotation = match (&self.rotation_head, &self.rotation_roi, &sampled) {
            (Some(head), _, _) => Some(head.forward(hidden.clone())),
            (None, Some(head), Some(sampled)) => {
                Some(head.forward_sampled(sampled.clone(), hidden.clone()))
            }
            (None, _, _) => None,
        };
        let rotation = match (rotation, roi) {
            (Some(first), Some(map)) => {
                Some(self.axis_lattice_corrected(map, &boxes, first, hidden.clone()))
            }
            (rotation, _) => rotation,
        };
        // Decoder layers only: the encoder's proposal scores chose the queries and stay its own.
        let logits = match (&self.class_roi, sampled) {
            (Some(head), Some(sampled)) if decoder_layer => {
                logits + head.forward(sampled, hidden.clone())
            }
            _ => logits,
        };
        let (rotation, polarity) = match (rotation, &self.polarity_head, roi) {
            (Some(axis), Some(head), Some(map)) => {
                let logit = head.forward(map, &boxes, &axis, hidden.clone());
                (Some(signed_axis(axis, &logit)), Some(logit))
            }
            (rotation, _, _) => (rotation, None),
        };
        LayerOutput {
            logits,
            boxes,
            rotation,
            polarity,
            visibility: self.visibility_head.as_ref().map(|head| {
                let raw = head.forward(hidden);
                if self.visibility_raw {
                    raw
                } else {
                    sigmoid(raw)
                }
            }),
        }
    }

    /// The rotation head on pixels run again on `boxes` `[batch, queries, 4]` (cx, cy, w, h in [0, 1]
    /// of each unpadded image) with the last layer's decoder output: raw rotation vectors `[batch,
    /// queries, 2]` in f32, as [`LayerOutput::rotation`] for those boxes. Training uses it to show
    /// the head each matched object's ground-truth box (`train --rotation-on-truth`). `None`
    /// without that head.
    pub fn rotation_on_boxes(
        &self,
        inputs: &RotationInputs,
        boxes: &Tensor<3>,
    ) -> Option<Tensor<3>> {
        let head = self.rotation_roi.as_ref()?;
        let rotation = head.forward(&inputs.roi, boxes, inputs.hidden.clone());
        Some(tensor_f32(self.axis_lattice_corrected(
            &inputs.roi,
            boxes,
            rotation,
            inputs.hidden.clone(),
        )))
    }

    /// `rotation`, read on `map` in `boxes`, corrected by the axis lattice when the model has one
    /// ([`crate::nn::axis_lattice`]); as it is otherwise.
    fn axis_lattice_corrected(
        &self,
        map: &RoiMap,
        boxes: &Tensor<3>,
        rotation: Tensor<3>,
        hidden: Tensor<3>,
    ) -> Tensor<3> {
        match &self.axis_lattice {
            Some(lattice) => lattice.forward(map, boxes, rotation, hidden),
            None => rotation,
        }
    }

    /// All heads on one decoder layer's output `[batch, queries, d_model]` (DETR's layout: boxes are
    /// `sigmoid(bbox_embed(hidden))`).
    fn heads(&self, hidden: Tensor<3>, roi: Option<&RoiMap>) -> LayerOutput {
        let logits = self.class_embed.forward(hidden.clone());
        let box_logits = self.bbox_embed.forward(hidden.clone());
        self.layer_output(logits, box_logits, hidden, roi, true)
    }

    /// Every parameter cast to `dtype` (inference in bf16 / f16 on a device configured for it; the
    /// loaded weights arrive in f32).
    pub fn cast_parameters(self, dtype: FloatDType) -> Self {
        struct Cast(FloatDType);
        impl ModuleMapper for Cast {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let dtype = self.0;
                param.map(|t| {
                    if t.dtype() == dtype.into() {
                        t
                    } else {
                        t.cast(dtype)
                    }
                })
            }
        }
        self.map(&mut Cast(dtype))
    }

    /// Inference form: the backbone's frozen batch norms folded into its convolutions (same outputs
    /// to float rounding, fewer operations). A folded model cannot be saved as a checkpoint.
    pub fn fold_batch_norm(mut self) -> Self {
        self.backbone = self.backbone.fold_batch_norm();
        self
    }

    /// Whether [`DetrPose::fold_batch_norm`] was applied.
    pub fn is_folded(&self) -> bool {
        self.backbone.is_folded()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn nearest_mask_matches_pytorch_indices() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // 1 x 5 x 7 mask with padding from column 5 and row 4; to 2 x 3: rows floor(i * 2.5) = 0, 2;
        // columns floor(j * 7/3) = 0, 2, 4 -> no padding visible in rows/cols picked.
        let mut rows = vec![];
        for y in 0..5 {
            let row: Vec<bool> = (0..7).map(|x| x >= 5 || y >= 4).collect();
            rows.push(row);
        }
        let flat: Vec<bool> = rows.concat();
        let mask = Tensor::<3, Bool>::from_data(TensorData::new(flat, [1, 5, 7]), &device);
        let small: Vec<bool> = downsample_mask(mask.clone(), 2, 3)
            .into_data()
            .try_to_vec()
            .expect("bool");
        assert_eq!(small, vec![false; 6]);
        // To 5 x 4: columns floor(j * 1.75) = 0, 1, 3, 5 -> the last column is padding.
        let small: Vec<bool> = downsample_mask(mask, 5, 4)
            .into_data()
            .try_to_vec()
            .expect("bool");
        let want: Vec<bool> = (0..5)
            .flat_map(|y| (0..4).map(move |x| x == 3 || y == 4))
            .collect();
        assert_eq!(small, want);
    }

    #[test]
    fn trains_on_autodiff_device_with_frozen_batch_norm() {
        use burn::optim::GradientsParams;
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 12);
        let model = DetrPoseConfig::tiny().init(&device);
        let images = Tensor::<4>::random([1, 3, 64, 64], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 64 * 64], [1, 64, 64]),
            &device,
        );
        let a = model.forward(images.clone(), mask.clone());
        let b = model.forward(images, mask);
        // Dropout is active on the autodiff device: two passes differ.
        let diff: f32 = (a.logits.clone() - b.logits).abs().max().into_scalar();
        assert!(diff > 0.0, "no dropout while training");
        let rotation = a.rotation.expect("rotation head");
        let loss = a.logits.sum() + a.boxes.sum() + rotation.sum() + a.aux[0].boxes.clone().sum();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let has = |id| grads.get::<2>(id).is_some();
        assert!(
            has(model.class_embed.weight.id),
            "class head gets a gradient"
        );
        let resnet = model.backbone.as_resnet().expect("tiny has a ResNet");
        assert!(
            grads.get::<4>(resnet.conv1.weight.id).is_some(),
            "backbone conv trains"
        );
        let bn = resnet.bn1.as_ref().expect("unfolded");
        assert!(
            grads.get::<1>(bn.weight.id).is_none(),
            "frozen batch norm gets no gradient"
        );
        assert!(grads.get::<1>(bn.running_var.id).is_none());
    }

    /// A small EfficientNet-Lite (stride 32 in four stride-2 blocks) with query selection at token
    /// stride 16.

    #[test]
    fn query_selection_refines_the_kept_proposals() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 21);
        let config = DetrPoseConfig::tiny_lite();
        config.validate().expect("valid");
        let model = config.init(&device);
        assert!(model.input_proj_stride16.is_some());
        // 70 x 100 -> stride 16: 5 x 7 = 35 tokens; the second image is padded to 50 x 60.
        let images = Tensor::<4>::random([2, 3, 70, 100], Distribution::Normal(0.0, 1.0), &device);
        let mask: Vec<bool> = (0..2 * 70 * 100)
            .map(|i| {
                let (b, y, x) = (i / 7000, (i / 100) % 70, i % 100);
                b == 1 && (y >= 50 || x >= 60)
            })
            .collect();
        let mask = Tensor::<3, Bool>::from_data(TensorData::new(mask, [2, 70, 100]), &device);
        let out = model.forward(images, mask);
        let encoder = out.encoder.as_ref().expect("encoder proposals");
        assert_eq!(encoder.boxes.dims(), [2, 10, 4]);
        assert_eq!(out.boxes.dims(), [2, 10, 4]);
        assert_eq!(out.aux.len(), config.decoder_layers - 1);
        assert!(encoder.rotation.is_some() && encoder.visibility.is_some());
        // Fresh model: the box heads' last layers are zero, so every decoder layer returns the
        // proposal it started from, and every proposal is an anchor of side ANCHOR_SIDE.
        let read = |t: &Tensor<3>| -> Vec<f32> { t.clone().into_data().try_to_vec().expect("f32") };
        let proposals = read(&encoder.boxes);
        for layer in out.aux.iter().map(|l| &l.boxes).chain([&out.boxes]) {
            let got = read(layer);
            let diff = got
                .iter()
                .zip(&proposals)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                diff < 1e-6,
                "a fresh decoder layer moved its reference by {diff}"
            );
        }
        for b in proposals.chunks(4) {
            assert!(
                (b[2] - crate::nn::query_selection::ANCHOR_SIDE).abs() < 1e-5,
                "{b:?}"
            );
            assert!((0.0..1.0).contains(&b[0]) && (0.0..1.0).contains(&b[1]));
        }
        // The padded image has 4 x 5 real tokens of 5 x 7 (nearest mask), so its 10 kept anchors
        // are real ones: centres (x + 0.5) / 5 and (y + 0.5) / 4 stay below 1 (a padded cell's
        // would be clamped to the edge).
        for b in proposals[40..].chunks(4) {
            assert!(
                b[0] <= 0.9 + 1e-5 && b[1] <= 0.875 + 1e-5,
                "a padded token was kept: {b:?}"
            );
        }
    }

    #[test]
    fn training_forward_adds_every_tokens_proposal_and_changes_nothing_else() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 22);
        let config = DetrPoseConfig::tiny_lite();
        let model = config.init(&device);
        // 70 x 100 -> stride 16: 5 x 7 = 35 tokens.
        let images = Tensor::<4>::random([2, 3, 70, 100], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 70 * 100], [2, 70, 100]),
            &device,
        );
        let read = |t: &Tensor<3>| -> Vec<f32> { t.clone().into_data().try_to_vec().expect("f32") };
        let plain = model.forward(images.clone(), mask.clone());
        assert!(plain.encoder_dense.is_none());
        let (out, denoising) = model.forward_training(images, mask, None, true);
        assert!(denoising.is_none());
        let dense = out.encoder_dense.as_ref().expect("asked for");
        assert_eq!(dense.logits.dims(), [2, 35, config.num_classes + 1]);
        assert_eq!(dense.boxes.dims(), [2, 35, 4]);
        assert!(dense.rotation.is_none() && dense.visibility.is_none());
        assert_eq!(read(&out.boxes), read(&plain.boxes));
        assert_eq!(read(&out.logits), read(&plain.logits));
        // The kept proposals are among the dense ones (fresh: every box is its token's anchor).
        let all = read(&dense.boxes);
        for kept in read(&out.encoder.expect("kept").boxes).chunks(4) {
            assert!(
                all.chunks(4).any(|b| b == kept),
                "kept proposal {kept:?} is no token's"
            );
        }
    }

    #[test]
    fn query_selection_heads_get_gradients() {
        use burn::optim::GradientsParams;
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 22);
        let model = DetrPoseConfig::tiny_lite().init(&device);
        let images = Tensor::<4>::random([1, 3, 64, 96], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 64 * 96], [1, 64, 96]),
            &device,
        );
        let out = model.forward(images, mask);
        let encoder = out.encoder.expect("encoder proposals");
        let loss = out.boxes.sum() + out.logits.sum() + encoder.boxes.sum() + encoder.logits.sum();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let selection = model.query_selection.as_ref().expect("selection");
        let has2 = |id| grads.get::<2>(id).is_some();
        assert!(has2(selection.enc_class_embed.weight.id));
        assert!(has2(selection.enc_bbox_embed.layers[2].weight.id));
        assert!(has2(selection.ref_point_head.layers[0].weight.id));
        assert!(
            has2(model.query_embed.weight.id),
            "learnt query content trains"
        );
        let proj16 = model.input_proj_stride16.as_ref().expect("stride 16");
        assert!(grads.get::<4>(proj16.weight.id).is_some());
        assert!(grads.get::<4>(model.input_proj.weight.id).is_some());
    }

    /// Two images' targets for denoising tests: 2 objects and 1.
    fn denoising_targets() -> Vec<crate::loss::criterion::ImageTargets> {
        let image = |boxes: &[[f32; 4]], labels: &[usize]| crate::loss::criterion::ImageTargets {
            labels: labels.to_vec(),
            boxes: boxes.concat(),
            rotation: [0.0, 1.0].repeat(boxes.len()),
            visibility: vec![0.8; boxes.len()],
            flip: vec![false; boxes.len()],
            rotation_defined: Vec::new(),
        };
        vec![
            image(&[[0.3, 0.3, 0.2, 0.1], [0.7, 0.6, 0.1, 0.3]], &[1, 2]),
            image(&[[0.5, 0.4, 0.3, 0.2]], &[2]),
        ]
    }

    #[test]
    fn denoising_queries_leave_the_selected_queries_as_they_were() {
        use crate::config::DenoisingConfig;
        use crate::nn::denoising::DenoisingPlan;
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 25);
        let config = DetrPoseConfig {
            rotation_roi_grid: 3,
            denoising: DenoisingConfig::with_queries(8),
            ..DetrPoseConfig::tiny_lite()
        };
        config.validate().expect("valid");
        let model = config.init(&device);
        let images = Tensor::<4>::random([2, 3, 64, 96], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 64 * 96], [2, 64, 96]),
            &device,
        );
        let targets = denoising_targets();
        let plan = DenoisingPlan::new(&config.denoising, 4, &targets, 2, 2, 9, 0).expect("plan");
        let plain = model.forward(images.clone(), mask.clone());
        let (with, rebuilt) = model.forward_denoising(images.clone(), mask.clone(), &plan);
        let read = |t: &Tensor<3>| -> Vec<f32> { t.clone().into_data().try_to_vec().expect("f32") };
        let worst = |a: &Tensor<3>, b: &Tensor<3>| {
            read(a)
                .iter()
                .zip(read(b))
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        let layers = |o: &DetrPoseOutput| -> Vec<LayerOutput> {
            let mut all = o.aux.clone();
            all.push(LayerOutput {
                logits: o.logits.clone(),
                boxes: o.boxes.clone(),
                rotation: o.rotation.clone(),
                visibility: o.visibility.clone(),
                polarity: o.polarity.clone(),
            });
            all
        };
        for (a, b) in layers(&plain).iter().zip(layers(&with).iter()) {
            for (x, y) in [
                (&a.logits, &b.logits),
                (&a.boxes, &b.boxes),
                (
                    a.rotation.as_ref().expect("rot"),
                    b.rotation.as_ref().expect("rot"),
                ),
                (
                    a.visibility.as_ref().expect("vis"),
                    b.visibility.as_ref().expect("vis"),
                ),
            ] {
                let off = worst(x, y);
                assert!(off < 1e-5, "a selected query's output moved by {off}");
            }
        }
        assert_eq!(rebuilt.len(), config.decoder_layers);
        assert_eq!(rebuilt[0].boxes.dims(), [2, plan.slots(), 4]);
        assert_eq!(
            rebuilt[0].rotation.as_ref().map(|r| r.dims()),
            Some([2, plan.slots(), 2])
        );
        // The slots are kept apart by group: moving group 1's boxes leaves group 0's outputs (slots
        // 0..4) alone and moves group 1's (slots 4..8).
        let mut moved = plan.clone();
        for b in 0..2 {
            for slot in 4..8 {
                let flat = b * plan.slots() + slot;
                moved.boxes[4 * flat] = (moved.boxes[4 * flat] + 0.3).min(0.95);
            }
        }
        let (_, again) = model.forward_denoising(images, mask, &moved);
        let last = |o: &[LayerOutput], slots: std::ops::Range<usize>| {
            o.last()
                .expect("layers")
                .boxes
                .clone()
                .slice([0..2, slots, 0..4])
        };
        assert!(worst(&last(&rebuilt, 0..4), &last(&again, 0..4)) < 1e-5);
        assert!(worst(&last(&rebuilt, 4..8), &last(&again, 4..8)) > 1e-3);
    }

    #[test]
    fn denoising_loss_trains_the_label_embedding_and_the_decoder() {
        use crate::config::DenoisingConfig;
        use crate::loss::criterion::{Criterion, CriterionConfig};
        use crate::loss::matcher::Preset;
        use crate::nn::denoising::DenoisingPlan;
        use burn::optim::GradientsParams;
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 26);
        let config = DetrPoseConfig {
            denoising: DenoisingConfig::with_queries(8),
            ..DetrPoseConfig::tiny_lite()
        };
        let model = config.init(&device);
        let images = Tensor::<4>::random([2, 3, 64, 96], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 64 * 96], [2, 64, 96]),
            &device,
        );
        let targets = denoising_targets();
        let plan = DenoisingPlan::new(&config.denoising, 4, &targets, 2, 2, 9, 0).expect("plan");
        let (_, rebuilt) = model.forward_denoising(images, mask, &plan);
        let criterion = Criterion::new(CriterionConfig::default(), Preset::S1.config());
        let losses = criterion
            .denoising(&rebuilt, &targets, &plan, None)
            .expect("losses");
        let grads = GradientsParams::from_grads(losses.total.backward(), &model);
        let labels = model.denoising_labels.as_ref().expect("label embedding");
        assert!(grads.get::<2>(labels.weight.id).is_some());
        assert!(grads.get::<2>(model.class_embed.weight.id).is_some());
        // The selected queries' learnt content is not in the denoising loss's graph... except
        // through self-attention, which lets a slot see the selected queries: it gets a gradient.
        assert!(grads.get::<2>(model.query_embed.weight.id).is_some());
    }

    #[test]
    fn rotation_on_pixels_replaces_the_mlp_and_trains_the_backbone() {
        use burn::optim::GradientsParams;
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 23);
        let config = DetrPoseConfig {
            rotation_roi_grid: 3,
            ..DetrPoseConfig::tiny_lite()
        };
        config.validate().expect("valid");
        let model = config.init(&device);
        assert!(model.rotation_head.is_none());
        let head = model.rotation_roi.as_ref().expect("rotation on pixels");
        // The small backbone's stride-8 map has 12 channels: 3 x 3 samples of 12.
        assert_eq!(head.roi_proj.weight.dims(), [9 * 12, 64]);
        let images = Tensor::<4>::random([2, 3, 64, 96], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 64 * 96], [2, 64, 96]),
            &device,
        );
        let out = model.forward(images, mask);
        let rotation = out.rotation.expect("rotation");
        assert_eq!(rotation.dims(), [2, 10, 2]);
        let encoder = out.encoder.expect("encoder proposals");
        let loss = rotation.sum() + encoder.rotation.expect("encoder rotation").sum();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        assert!(grads.get::<2>(head.roi_proj.weight.id).is_some());
        assert!(grads.get::<2>(head.query_proj.weight.id).is_some());
        let Backbone::EfficientNetLite(net) = &model.backbone else {
            panic!("EfficientNet-Lite")
        };
        assert!(
            grads.get::<4>(net.conv_stem.weight.id).is_some(),
            "the sampled map trains the backbone"
        );
        // Without the rotation head the config is refused.
        let refused = DetrPoseConfig {
            with_rotation: false,
            ..config.clone()
        };
        assert!(refused.validate().is_err());
        let resnet = DetrPoseConfig {
            rotation_roi_grid: 3,
            ..DetrPoseConfig::tiny()
        };
        assert!(resnet.validate().unwrap_err().contains("EfficientNet-Lite"));
    }

    #[test]
    fn loading_an_mlp_checkpoint_with_rotation_on_pixels_keeps_all_but_the_rotation_head() {
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 24);
        let config = DetrPoseConfig::tiny_lite();
        let model = config.init(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("mlp.safetensors");
        save_checkpoint(&model, &config, &path).expect("saved");
        let request = LoadRequest {
            rotation_roi_grid: Some(3),
            ..LoadRequest::default()
        };
        let (loaded, loaded_config, report) = load_model(&path, &request, &device).expect("loads");
        assert_eq!(loaded_config.rotation_roi_grid, 3);
        assert!(loaded.rotation_head.is_none() && loaded.rotation_roi.is_some());
        assert!(!report.initialised.is_empty());
        assert!(
            report
                .initialised
                .iter()
                .all(|p| p.starts_with("rotation_roi.")),
            "only the new head is fresh: {:?}",
            report.initialised
        );
        assert!(
            !report.unused.is_empty()
                && report
                    .unused
                    .iter()
                    .all(|k| k.starts_with("rotation_head.")),
            "only the old head is left: {:?}",
            report.unused
        );
        let read = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec().expect("f32") };
        assert_eq!(
            read(loaded.class_embed.weight.val()),
            read(model.class_embed.weight.val())
        );
        // As the file: the MLP stays.
        let (kept, kept_config, _) =
            load_model(&path, &LoadRequest::default(), &device).expect("loads");
        assert_eq!(kept_config.rotation_roi_grid, 0);
        assert!(kept.rotation_head.is_some() && kept.rotation_roi.is_none());
    }

    /// The same weights give the same bytes every time (the metadata was a `HashMap` whose order
    /// changed between saves), and the file still loads.
    #[test]
    fn checkpoints_are_byte_reproducible() {
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 5);
        let config = DetrPoseConfig::tiny_lite();
        let model = config.init(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let first = dir.path().join("first.safetensors");
        save_checkpoint(&model, &config, &first).expect("saved");
        let bytes = std::fs::read(&first).expect("read");
        for i in 0..16 {
            let again = dir.path().join(format!("again-{i}.safetensors"));
            save_checkpoint(&model, &config, &again).expect("saved");
            assert!(
                std::fs::read(&again).expect("read") == bytes,
                "save {i} differs"
            );
        }
        let header = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        assert_eq!(header % 8, 0, "header padded to 8 bytes");
        let text = std::str::from_utf8(&bytes[8..8 + header]).expect("JSON");
        let at = |key: &str| text.find(&format!("\"{key}\"")).expect(key);
        assert!(at("__metadata__") < at("query_embed.weight"), "keys sorted");
        assert!(at("config") < at("format"), "metadata keys sorted");
        let (_, loaded_config, report) =
            load_model(&first, &LoadRequest::default(), &device).expect("loads");
        assert_eq!(loaded_config, config);
        assert!(report.initialised.is_empty());
    }

    #[test]
    fn loading_with_more_queries_extends_the_query_content_and_keeps_the_rest() {
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 31);
        let config = DetrPoseConfig::tiny_lite();
        let model = config.init(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("q.safetensors");
        save_checkpoint(&model, &config, &path).expect("saved");
        let read = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec().expect("f32") };
        let rows = |m: &DetrPose| read(m.query_embed.weight.val());
        let (n, d) = (config.queries, config.d_model);
        for wanted in [2 * n + 1, n - 1] {
            let request = LoadRequest {
                queries: Some(wanted),
                ..LoadRequest::default()
            };
            let (grown, grown_config, report) =
                load_model(&path, &request, &device).expect("loads");
            assert_eq!(grown_config.queries, wanted);
            assert_eq!(report.resized, vec!["query_embed.weight".to_string()]);
            assert!(report.initialised.is_empty() && report.unused.is_empty());
            let (file, got) = (rows(&model), rows(&grown));
            assert_eq!(got.len(), wanted * d);
            for q in 0..wanted {
                let source = q.min(n - 1);
                assert_eq!(got[q * d..(q + 1) * d], file[source * d..(source + 1) * d]);
            }
            assert_eq!(
                read(grown.class_embed.weight.val()),
                read(model.class_embed.weight.val())
            );
            // The grown model runs and scores `wanted` queries (a 160x160 image has 100 tokens).
            let images = Tensor::<4>::zeros([1, 3, 160, 160], &device);
            let mask = Tensor::<3, Bool>::from_data(
                TensorData::new(vec![false; 160 * 160], [1, 160, 160]),
                &device,
            );
            let out = grown.forward(images, mask);
            assert_eq!(out.logits.dims()[1], wanted);
        }
        // Without a request the file's count stands, and a plain load never resizes.
        let (_, kept, report) = load_model(&path, &LoadRequest::default(), &device).expect("loads");
        assert_eq!(kept.queries, n);
        assert!(report.resized.is_empty());
        // DETR's learnt positions are not resized: the request is refused, naming the file.
        let detr = DetrPoseConfig::tiny();
        let plain = dir.path().join("detr.safetensors");
        save_checkpoint(&detr.init(&device), &detr, &plain).expect("saved");
        let request = LoadRequest {
            queries: Some(detr.queries + 5),
            ..LoadRequest::default()
        };
        let message = load_model(&plain, &request, &device)
            .expect_err("refused")
            .to_string();
        assert!(
            message.contains("detr.safetensors") && message.contains("query selection"),
            "{message}"
        );
    }

    #[test]
    fn more_queries_for_a_model_with_stride8_cells_keep_the_cells_content() {
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 32);
        // 10 queries: 6 tokens', then 4 cells'.
        let config = DetrPoseConfig {
            rotation_roi_grid: 3,
            fine_queries: 4,
            ..DetrPoseConfig::tiny_lite()
        };
        let model = config.init(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("cells.safetensors");
        save_checkpoint(&model, &config, &path).expect("saved");
        let request = LoadRequest {
            queries: Some(14),
            ..LoadRequest::default()
        };
        let (grown, grown_config, report) = load_model(&path, &request, &device).expect("loads");
        assert_eq!((grown_config.queries, grown_config.fine_queries), (14, 4));
        assert_eq!(report.resized, vec!["query_embed.weight".to_string()]);
        let rows = |m: &DetrPose| -> Vec<Vec<f32>> {
            let values: Vec<f32> = m
                .query_embed
                .weight
                .val()
                .into_data()
                .try_to_vec()
                .expect("f32");
            values.chunks(config.d_model).map(<[f32]>::to_vec).collect()
        };
        let (file, got) = (rows(&model), rows(&grown));
        // Tokens 0-5 as in the file, 6-9 the file's last token's; the cells 10-13 the file's 6-9.
        let source = [0, 1, 2, 3, 4, 5, 5, 5, 5, 5, 6, 7, 8, 9];
        for (q, &s) in source.iter().enumerate() {
            assert_eq!(got[q], file[s], "query {q}");
        }
    }

    /// A small selecting model with the rotation head on pixels (seeded), saved, and loaded again
    /// with `request`: the file's model and config, the loaded model, its config and the load's
    /// report, and the folder of the file (`file.safetensors`).
    fn grow(
        device: &Device,
        seed: u64,
        request: &crate::io::import::LoadRequest,
    ) -> (
        DetrPose,
        DetrPoseConfig,
        DetrPose,
        DetrPoseConfig,
        crate::io::import::LoadReport,
        tempfile::TempDir,
    ) {
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::load_model;
        device.seed(seed);
        let config = DetrPoseConfig {
            rotation_roi_grid: 3,
            ..DetrPoseConfig::tiny_lite()
        };
        let model = config.init(device);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("file.safetensors");
        save_checkpoint(&model, &config, &path).expect("saved");
        let (grown, grown_config, report) = load_model(&path, request, device).expect("loads");
        (model, config, grown, grown_config, report, dir)
    }

    /// [`grow`] without the report, asserting that the parts the load initialised afresh are
    /// exactly those under `fresh_prefix`.
    fn grown_checkpoint(
        device: &Device,
        seed: u64,
        request: &crate::io::import::LoadRequest,
        fresh_prefix: &str,
    ) -> (
        DetrPose,
        DetrPoseConfig,
        DetrPose,
        DetrPoseConfig,
        tempfile::TempDir,
    ) {
        let (model, config, grown, grown_config, report, dir) = grow(device, seed, request);
        assert!(
            !report.initialised.is_empty()
                && report
                    .initialised
                    .iter()
                    .all(|p| p.starts_with(fresh_prefix)),
            "only the new part is fresh: {:?}",
            report.initialised
        );
        (model, config, grown, grown_config, dir)
    }

    /// Two random 96 x 128 images without padding (6 x 8 tokens at stride 16).
    fn random_images(device: &Device) -> (Tensor<4>, Tensor<3, Bool>) {
        let images = Tensor::<4>::random([2, 3, 96, 128], Distribution::Normal(0.0, 1.0), device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 96 * 128], [2, 96, 128]),
            device,
        );
        (images, mask)
    }

    #[test]
    fn a_polarity_head_added_to_a_checkpoint_only_signs_its_rotation_axis() {
        let _rng = crate::test_rng::lock();
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let request = LoadRequest {
            polarity_head: Some(true),
            ..LoadRequest::default()
        };
        let (model, config, mut signed, signed_config, dir) =
            grown_checkpoint(&device, 41, &request, "polarity_head.");
        assert!(signed_config.polarity_head && signed.polarity_head.is_some());
        let (images, mask) = random_images(&device);
        let plain = model.forward(images.clone(), mask.clone());
        // A fresh head starts at logit 0 (crate::nn::polarity): the file's directions as they were.
        let fresh = signed.forward(images.clone(), mask.clone());
        assert_eq!(
            fresh.rotation.as_ref().expect("rotation").to_data(),
            plain.rotation.as_ref().expect("rotation").to_data()
        );
        // As training would leave it: the last layer drawn at random.
        signed.polarity_head.as_mut().expect("head").mlp.layers[1] =
            burn::nn::LinearConfig::new(config.d_model, 1).init(&device);
        let out = signed.forward(images, mask);
        let read = |t: &Tensor<3>| -> Vec<f32> { t.to_data().try_to_vec().expect("f32") };
        let polarity = out.polarity.as_ref().expect("polarity logits");
        assert_eq!(polarity.dims(), [2, config.queries, 1]);
        assert!(
            out.aux
                .iter()
                .chain(out.encoder.as_ref())
                .all(|l| l.polarity.is_some())
        );
        let (axis, heading, logit) = (
            read(plain.rotation.as_ref().expect("rotation")),
            read(out.rotation.as_ref().expect("rotation")),
            read(polarity),
        );
        let mut turned = 0;
        for (q, l) in logit.iter().enumerate() {
            let sign = if *l < 0.0 { -1.0 } else { 1.0 };
            for c in 0..2 {
                assert!((heading[2 * q + c] - sign * axis[2 * q + c]).abs() < 1e-5);
            }
            turned += usize::from(*l < 0.0);
        }
        assert!(
            turned > 0 && turned < logit.len(),
            "a fresh head turns some axes: {turned}"
        );
        // Saved and loaded again as the file: the head is kept (a plain load never drops it).
        let again = dir.path().join("signed.safetensors");
        save_checkpoint(&signed, &signed_config, &again).expect("saved");
        let (_, kept, report) =
            load_model(&again, &LoadRequest::default(), &device).expect("loads");
        assert!(kept.polarity_head && report.initialised.is_empty());
        // Without the rotation head on pixels the config is refused.
        let refused = DetrPoseConfig {
            polarity_head: true,
            ..DetrPoseConfig::tiny_lite()
        };
        assert!(refused.validate().unwrap_err().contains("polarity"));
    }

    #[test]
    fn deformable_attention_grown_from_a_checkpoint_borrows_its_value_and_output_projections() {
        use crate::io::import::{LoadRequest, load_model};
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let request = LoadRequest {
            deformable_points: Some(2),
            ..LoadRequest::default()
        };
        let (model, _, grown, grown_config, report, dir) = grow(&device, 53, &request);
        let path = dir.path().join("file.safetensors");
        assert_eq!(grown_config.deformable_points, 2);
        // Fresh: the stride-8 level's projection and each layer's offsets and weights.
        assert!(
            report
                .initialised
                .iter()
                .all(|p| p.starts_with("deformable_fine.")
                    || p.contains(".deformable_attn.sampling_offsets.")
                    || p.contains(".deformable_attn.attention_weights.")),
            "{:?}",
            report.initialised
        );
        // Unused: the old attention's query and key projections only.
        assert!(
            !report.unused.is_empty()
                && report
                    .unused
                    .iter()
                    .all(|k| k.contains(".multihead_attn.query.")
                        || k.contains(".multihead_attn.key.")),
            "{:?}",
            report.unused
        );
        for (old, new) in model
            .transformer
            .decoder
            .layers
            .iter()
            .zip(&grown.transformer.decoder.layers)
        {
            let (mha, deformable) = (
                old.multihead_attn.as_ref().expect("DETR's attention"),
                new.deformable_attn.as_ref().expect("deformable attention"),
            );
            assert!(new.multihead_attn.is_none());
            assert_eq!(
                deformable.value_proj.weight.val().to_data(),
                mha.value.weight.val().to_data()
            );
            assert_eq!(
                deformable.output_proj.weight.val().to_data(),
                mha.output.weight.val().to_data()
            );
        }
        // It trains: a loss on the boxes reaches the offsets (through the bilinear weights), the
        // points' weights and the stride-8 level's projection.
        let ad = device.clone().autodiff();
        let (grown, _, _) = load_model(&path, &request, &ad).expect("loads for training");
        let (images, mask) = random_images(&ad);
        let out = grown.forward(images, mask);
        assert!(!out.boxes.clone().is_nan().any().into_scalar::<bool>());
        let grads = (out.boxes.sum() + out.rotation.expect("rotation").sum()).backward();
        let first = grown.transformer.decoder.layers[0]
            .deformable_attn
            .as_ref()
            .expect("deformable");
        for (what, grad) in [
            ("offsets", first.sampling_offsets.weight.val().grad(&grads)),
            ("weights", first.attention_weights.weight.val().grad(&grads)),
            (
                "stride-8 projection",
                grown
                    .deformable_fine
                    .as_ref()
                    .expect("fine")
                    .weight
                    .val()
                    .grad(&grads),
            ),
        ] {
            let norm: f32 = grad.expect("a gradient").abs().sum().into_scalar();
            assert!(norm > 0.0, "no gradient reaches the {what}");
        }
    }

    #[test]
    fn an_axis_lattice_added_to_a_checkpoint_moves_only_the_headings() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let request = crate::io::import::LoadRequest {
            axis_lattice: Some(true),
            ..crate::io::import::LoadRequest::default()
        };
        let (model, config, mut grown, grown_config, _dir) =
            grown_checkpoint(&device, 47, &request, "axis_lattice.");
        assert!(grown_config.axis_lattice && grown.axis_lattice.is_some());
        let (images, mask) = random_images(&device);
        let plain = model.forward(images.clone(), mask.clone());
        let rotation = |o: &DetrPoseOutput| o.rotation.as_ref().expect("rotation").to_data();
        // A fresh head is a zero correction: the file's headings, bit for bit.
        let fresh = grown.forward(images.clone(), mask.clone());
        assert_eq!(rotation(&fresh), rotation(&plain));
        // As training would leave it: the output layer drawn at random.
        grown.axis_lattice.as_mut().expect("head").mlp.layers[1] =
            LinearConfig::new(2 * config.d_model, 2).init(&device);
        let out = grown.forward(images, mask);
        let moved = (out.rotation.clone().expect("rotation")
            - plain.rotation.clone().expect("rotation"))
        .abs()
        .max()
        .into_scalar::<f32>();
        assert!(moved > 1e-4, "the headings move: {moved}");
        assert!(
            out.aux.iter().zip(&plain.aux).all(|(a, p)| {
                let (a, p) = (
                    a.rotation.clone().expect("r"),
                    p.rotation.clone().expect("r"),
                );
                (a - p).abs().max().into_scalar::<f32>() > 1e-4
            }),
            "every decoder layer's headings move"
        );
        // Nothing else does.
        assert_eq!(out.boxes.to_data(), plain.boxes.to_data());
        assert_eq!(out.logits.to_data(), plain.logits.to_data());
        assert_eq!(
            out.visibility.expect("visibility").to_data(),
            plain.visibility.expect("visibility").to_data()
        );
    }

    #[test]
    fn a_class_head_on_pixels_added_to_a_checkpoint_moves_only_the_decoder_logits() {
        let _rng = crate::test_rng::lock();
        use crate::io::checkpoint::save_checkpoint;
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let request = LoadRequest {
            class_on_pixels: Some(true),
            ..LoadRequest::default()
        };
        let (model, config, mut grown, grown_config, dir) =
            grown_checkpoint(&device, 43, &request, "class_roi.");
        assert!(grown_config.class_on_pixels && grown.class_roi.is_some());
        let (images, mask) = random_images(&device);
        let plain = model.forward(images.clone(), mask.clone());
        // A fresh head is a zero correction: the file's predictions, bit for bit.
        let fresh = grown.forward(images.clone(), mask.clone());
        assert_eq!(fresh.logits.to_data(), plain.logits.to_data());
        // As training would leave it: the output layer drawn at random.
        let classes = config.num_classes + 1;
        grown.class_roi.as_mut().expect("head").out =
            LinearConfig::new(2 * config.d_model, classes).init(&device);
        let out = grown.forward(images, mask);
        let differs = |a: &Tensor<3>, b: &Tensor<3>| {
            (a.clone() - b.clone()).abs().max().into_scalar::<f32>() > 1e-4
        };
        assert!(
            differs(&out.logits, &plain.logits),
            "the last layer's logits move"
        );
        assert!(
            out.aux
                .iter()
                .zip(&plain.aux)
                .all(|(a, p)| differs(&a.logits, &p.logits)),
            "every decoder layer's logits move"
        );
        // Boxes, headings and the encoder's proposal scores (which chose the queries) do not.
        assert_eq!(out.boxes.to_data(), plain.boxes.to_data());
        assert_eq!(
            out.rotation.as_ref().expect("rotation").to_data(),
            plain.rotation.as_ref().expect("rotation").to_data()
        );
        let encoder = |o: &DetrPoseOutput| o.encoder.as_ref().expect("encoder").logits.to_data();
        assert_eq!(encoder(&out), encoder(&plain));
        // Saved and loaded as the file: the head is kept, trained values included.
        let again = dir.path().join("grown.safetensors");
        save_checkpoint(&grown, &grown_config, &again).expect("saved");
        let (kept, kept_config, report) =
            load_model(&again, &LoadRequest::default(), &device).expect("loads");
        assert!(kept_config.class_on_pixels && report.initialised.is_empty());
        assert_eq!(
            kept.class_roi.expect("head").out.weight.val().to_data(),
            grown
                .class_roi
                .as_ref()
                .expect("head")
                .out
                .weight
                .val()
                .to_data()
        );
        // Without the rotation head on pixels, or without query selection, the config is refused.
        for refused in [
            DetrPoseConfig {
                class_on_pixels: true,
                ..DetrPoseConfig::tiny_lite()
            },
            DetrPoseConfig {
                class_on_pixels: true,
                ..DetrPoseConfig::tiny()
            },
        ] {
            assert!(
                refused
                    .validate()
                    .unwrap_err()
                    .contains("class head on pixels")
            );
        }
    }

    #[test]
    fn stride8_proposals_added_to_a_checkpoint_start_from_its_tokens_and_learn() {
        let _rng = crate::test_rng::lock();
        use crate::io::import::{LoadRequest, load_model};
        let device = Device::flex();
        let request = LoadRequest {
            fine_queries: Some(4),
            ..LoadRequest::default()
        };
        let (model, config, grown, grown_config, dir) =
            grown_checkpoint(&device, 44, &request, "query_selection.fine_proj.");
        assert_eq!(grown_config.fine_queries, 4);
        // 96 x 128: 6 x 8 tokens, 12 x 16 stride-8 cells; 10 queries, the last 4 from the cells.
        let (images, mask) = random_images(&device);
        let out = grown.forward(images.clone(), mask.clone());
        assert_eq!(
            out.logits.dims(),
            [2, config.queries, config.num_classes + 1]
        );
        // The first 6 queries are the tokens' 6 best, as in a model without the cells: their
        // proposals (the encoder output) are the file's model's first 6.
        let plain = model.forward(images.clone(), mask.clone());
        let first = |o: &DetrPoseOutput, n: usize| -> Vec<f32> {
            o.encoder
                .as_ref()
                .expect("encoder output")
                .boxes
                .clone()
                .slice([0..2, 0..n, 0..4])
                .into_data()
                .try_to_vec()
                .expect("f32")
        };
        assert_eq!(first(&out, 6), first(&plain, 6));
        // Trained, the projection gets a gradient at once (it starts at zero, its inputs do not)
        // through the proposals' loss (the decoder reads their boxes detached).
        let autodiff = device.clone().autodiff();
        let path = dir.path().join("file.safetensors");
        let (trainable, _, _) = load_model(&path, &request, &autodiff).expect("loads");
        let out = trainable.forward(images, mask);
        let grads = out.encoder.expect("encoder output").logits.sum().backward();
        let proj = trainable
            .query_selection
            .as_ref()
            .and_then(|s| s.fine_proj.as_ref())
            .expect("projection");
        let norm = proj
            .weight
            .grad(&grads)
            .map(|g| g.abs().sum().into_scalar::<f32>())
            .unwrap_or(0.0);
        assert!(norm > 0.0, "the stride-8 projection learns");
        // Too many, or without the rotation head's map, is refused.
        for refused in [
            DetrPoseConfig {
                fine_queries: 10,
                ..config.clone()
            },
            DetrPoseConfig {
                fine_queries: 2,
                ..DetrPoseConfig::tiny_lite()
            },
            DetrPoseConfig {
                fine_nms_iou: Some(0.5),
                ..config.clone()
            },
        ] {
            assert!(refused.validate().unwrap_err().contains("fine_queries"));
        }
        let bad_iou = DetrPoseConfig {
            fine_queries: 4,
            fine_nms_iou: Some(1.5),
            ..config.clone()
        };
        assert!(bad_iou.validate().unwrap_err().contains("fine_nms_iou 1.5"));
        let good = DetrPoseConfig {
            fine_queries: 4,
            fine_nms_iou: Some(0.7),
            ..config.clone()
        };
        good.validate().expect("valid");
    }

    #[test]
    fn tiny_forward_shapes_and_ranges() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 11);
        let config = DetrPoseConfig::tiny();
        let model = config.init(&device);
        let images = Tensor::<4>::random([2, 3, 96, 128], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 96 * 128], [2, 96, 128]),
            &device,
        );
        let out = model.forward(images, mask);
        assert_eq!(out.logits.dims(), [2, 20, 5]);
        assert_eq!(out.boxes.dims(), [2, 20, 4]);
        assert_eq!(out.rotation.as_ref().map(|t| t.dims()), Some([2, 20, 2]));
        assert_eq!(out.visibility.as_ref().map(|t| t.dims()), Some([2, 20, 1]));
        assert_eq!(out.aux.len(), config.decoder_layers - 1);
        let boxes: Vec<f32> = out.boxes.into_data().try_to_vec().expect("f32");
        assert!(boxes.iter().all(|b| (0.0..=1.0).contains(b)));
    }

    /// Every float parameter moved by a draw of N(0, 0.05): the zero-initialised last layers of
    /// the box, class-on-pixels and polarity heads then change what they read, as trained ones do.
    fn jittered(model: DetrPose, device: &Device) -> DetrPose {
        struct Jitter<'a>(&'a Device);
        impl ModuleMapper for Jitter<'_> {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let device = self.0;
                param.map(|t| {
                    let noise = Tensor::random(t.dims(), Distribution::Normal(0.0, 0.05), device);
                    t + noise
                })
            }
        }
        model.map(&mut Jitter(device))
    }

    #[test]
    fn predict_returns_the_last_layer_of_forward_without_the_earlier_heads() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 27);
        let layouts = [
            // The shipped layout in small: query selection with stride-8 cells, every head on
            // pixels, the polarity head.
            DetrPoseConfig {
                rotation_roi_grid: 3,
                fine_queries: 4,
                class_on_pixels: true,
                polarity_head: true,
                ..DetrPoseConfig::tiny_lite()
            },
            // The heading corrected on the lattice along the axis.
            DetrPoseConfig {
                rotation_roi_grid: 3,
                axis_lattice: true,
                ..DetrPoseConfig::tiny_lite()
            },
            // DETR's layout: learnt queries, the heads on every layer's output.
            DetrPoseConfig::tiny(),
        ];
        for config in layouts {
            config.validate().expect("valid");
            let model = jittered(config.init(&device), &device);
            let (images, mask) = random_images(&device);
            let full = model.forward(images.clone(), mask.clone());
            let last = model.predict(images, mask);
            let data = |t: &Tensor<3>| t.to_data();
            let optional = |t: &Option<Tensor<3>>| t.as_ref().map(|t| t.to_data());
            assert_eq!(data(&last.logits), data(&full.logits));
            assert_eq!(data(&last.boxes), data(&full.boxes));
            assert!(full.rotation.is_some() && full.visibility.is_some());
            assert_eq!(optional(&last.rotation), optional(&full.rotation));
            assert_eq!(optional(&last.visibility), optional(&full.visibility));
            assert_eq!(optional(&last.polarity), optional(&full.polarity));
            assert_eq!(config.polarity_head, full.polarity.is_some());
            assert!(last.aux.is_empty() && last.encoder.is_none());
            assert_eq!(full.aux.len(), config.decoder_layers - 1);
            // The earlier layers' boxes differ from the last's: with query selection the last
            // layer's boxes are refinements of theirs, so leaving their box heads out would show.
            let moved: f32 = (full.aux[0].boxes.clone() - full.boxes.clone())
                .abs()
                .max()
                .into_scalar();
            assert!(
                moved > 1e-4,
                "the decoder layers' boxes all alike ({moved})"
            );
        }
    }

    #[test]
    fn unnormalised_visibility_is_the_sigmoids_input() {
        // The same weights with each activation: the sigmoid model's visibility is the sigmoid of
        // the raw model's, every layer, and the raw one leaves [0, 1] once the head's bias says so
        // (the paper's score can exceed 1). One model, copied, so no other test's seeding between
        // two inits can make their weights differ.
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 5);
        let raw_config = DetrPoseConfig {
            visibility_activation: VisibilityActivation::None,
            ..DetrPoseConfig::tiny()
        };
        let raw_model = raw_config.init(&device);
        assert!(raw_model.visibility_raw);
        assert!(!DetrPoseConfig::tiny().init(&device).visibility_raw);
        let images = Tensor::<4>::random([1, 3, 64, 96], Distribution::Normal(0.0, 1.0), &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 64 * 96], [1, 64, 96]),
            &device,
        );
        let forward = |activation: VisibilityActivation, bias: f32| {
            let mut model = raw_model.clone();
            model.visibility_raw = activation == VisibilityActivation::None;
            let head = model.visibility_head.as_mut().expect("head");
            let last = head.layers.last_mut().expect("layers");
            let shifted = last.bias.clone().expect("bias").val() + bias;
            last.bias = Some(Param::from_tensor(shifted));
            let out = model.forward(images.clone(), mask.clone());
            let values = |t: Option<Tensor<3>>| -> Vec<f32> {
                t.expect("visibility")
                    .into_data()
                    .try_to_vec()
                    .expect("f32")
            };
            let mut all = values(out.visibility);
            for layer in out.aux {
                all.extend(values(layer.visibility));
            }
            all
        };
        let squashed = forward(VisibilityActivation::Sigmoid, 0.0);
        let raw = forward(VisibilityActivation::None, 0.0);
        assert_eq!(squashed.len(), raw.len());
        for (s, r) in squashed.iter().zip(&raw) {
            assert!(
                (s - 1.0 / (1.0 + (-r).exp())).abs() < 1e-6,
                "{s} vs sigmoid({r})"
            );
        }
        let high = forward(VisibilityActivation::None, 4.0);
        assert!(high.iter().all(|v| *v > 1.0), "{high:?}");
        assert!(
            forward(VisibilityActivation::Sigmoid, 4.0)
                .iter()
                .all(|v| *v < 1.0)
        );
        // The field is written only when it is not the default.
        let json = serde_json::to_value(DetrPoseConfig {
            visibility_activation: VisibilityActivation::None,
            ..DetrPoseConfig::tiny()
        })
        .expect("json");
        assert_eq!(json["visibility_activation"], "none");
        let default = serde_json::to_value(DetrPoseConfig::tiny()).expect("json");
        assert!(default.get("visibility_activation").is_none());
    }
}
