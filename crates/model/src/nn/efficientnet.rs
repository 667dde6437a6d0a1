//! EfficientNet-Lite with frozen batch norm: the ImageNet network of the `lite` model, after timm's
//! `tf_efficientnet_lite0` (the reference the port is checked against) and the lukemelas
//! EfficientNet-PyTorch weights it loads.
//!
//! Lite differs from EfficientNet-B0 by what runs well on mobile CPUs: no squeeze-excite, ReLU6 instead
//! of swish, a fixed 32-wide stem and 1280-wide head. Being trained in TensorFlow, its convolutions pad
//! "SAME": the output has `ceil(size / stride)` positions and the padding `max((out - 1) * stride +
//! kernel - size, 0)` is split with the smaller half before (so a stride-2 3x3 on an even side pads 0
//! before and 1 after). Batch norm epsilon is TensorFlow's 1e-3.
//!
//! Blocks are inverted residuals (MBConv): 1x1 expand (absent when the ratio is 1), depthwise k x k
//! with the block's stride, 1x1 project without activation, and the identity added when stride is 1
//! and the channels are unchanged. Field names are lukemelas' without the leading underscore
//! (`conv_stem`, `bn0`, `blocks.N.expand_conv`, `depthwise_conv`, `project_conv`, `bn0..bn2`,
//! `conv_head`, `bn1`, `fc`), so [`crate::io::import::efficientnet`] only adds it back.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;

use crate::config::{EfficientNetLiteConfig, MbConvConfig};
use crate::nn::backbone::{FrozenBatchNorm2d, fold, maybe_bn};

/// TensorFlow's batch-norm epsilon, which EfficientNet was trained with.
pub const EFFICIENTNET_BN_EPS: f64 = 1e-3;

/// ReLU clipped at 6.
fn relu6(x: Tensor<4>) -> Tensor<4> {
    x.clamp(0.0, 6.0)
}

/// TensorFlow "SAME" padding of one side of length `size`: (before, after).
pub fn same_padding(size: usize, kernel: usize, stride: usize) -> (usize, usize) {
    let out = size.div_ceil(stride);
    let total = ((out.max(1) - 1) * stride + kernel).saturating_sub(size);
    (total / 2, total - total / 2)
}

/// `conv` applied with SAME padding, passed to the convolution per side (the module's own padding
/// is none). Flex's depthwise convolutions pad by bounds, without a zero-filled copy of the input
/// (vendor/README.md, "Asymmetric padding without a copy"); other convolutions and backends copy
/// into a padded input as before.
fn same_conv(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let [_, _, kh, kw] = conv.weight.dims();
    let padding = [
        same_padding(h, kh, conv.stride[0]),
        same_padding(w, kw, conv.stride[1]),
    ];
    let options = ConvOptions::new_with_padding(conv.stride, padding, conv.dilation, conv.groups);
    conv2d(
        x,
        conv.weight.val(),
        conv.bias.as_ref().map(|bias| bias.val()),
        options,
    )
}

/// A bias-free convolution without padding of its own (see [`same_conv`]).
fn conv(
    channels_in: usize,
    channels_out: usize,
    kernel: usize,
    stride: usize,
    groups: usize,
    device: &Device,
) -> Conv2d {
    Conv2dConfig::new([channels_in, channels_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_groups(groups)
        .with_bias(false)
        .init(device)
}

fn bn(channels: usize, device: &Device) -> Option<FrozenBatchNorm2d> {
    Some(FrozenBatchNorm2d::with_eps(
        channels,
        EFFICIENTNET_BN_EPS,
        device,
    ))
}

/// One inverted-residual block.
#[derive(Module, Debug)]
pub struct MbConv {
    /// 1x1 expansion `in -> in * ratio` (`None` when the ratio is 1).
    pub expand_conv: Option<Conv2d>,
    /// Batch norm after the expansion (`None` without it or once folded).
    pub bn0: Option<FrozenBatchNorm2d>,
    /// Depthwise k x k convolution, the block's stride.
    pub depthwise_conv: Conv2d,
    /// Batch norm after the depthwise convolution.
    pub bn1: Option<FrozenBatchNorm2d>,
    /// 1x1 projection `in * ratio -> out`, no activation after it.
    pub project_conv: Conv2d,
    /// Batch norm after the projection.
    pub bn2: Option<FrozenBatchNorm2d>,
    /// Whether the input is added back (stride 1, same channels).
    pub residual: bool,
}

impl MbConvConfig {
    /// The block with identity batch-norm statistics.
    pub fn init(&self, device: &Device) -> MbConv {
        let inner = self.channels_in * self.expand_ratio;
        let expand = self.expand_ratio != 1;
        MbConv {
            expand_conv: expand.then(|| conv(self.channels_in, inner, 1, 1, 1, device)),
            bn0: if expand { bn(inner, device) } else { None },
            depthwise_conv: conv(inner, inner, self.kernel, self.stride, inner, device),
            bn1: bn(inner, device),
            project_conv: conv(inner, self.channels_out, 1, 1, 1, device),
            bn2: bn(self.channels_out, device),
            residual: self.stride == 1 && self.channels_in == self.channels_out,
        }
    }
}

impl MbConv {
    /// `[batch, in, h, w]` -> `[batch, out, ceil(h / stride), ceil(w / stride)]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = match &self.expand_conv {
            Some(expand) => relu6(maybe_bn(&self.bn0, expand.forward(x.clone()))),
            None => x.clone(),
        };
        let y = relu6(maybe_bn(&self.bn1, same_conv(&self.depthwise_conv, y)));
        let y = maybe_bn(&self.bn2, self.project_conv.forward(y));
        if self.residual { y + x } else { y }
    }

    fn fold_batch_norm(self) -> Self {
        let (expand_conv, bn0) = match self.expand_conv {
            Some(expand) => {
                let (c, b) = fold(expand, self.bn0);
                (Some(c), b)
            }
            None => (None, None),
        };
        let (depthwise_conv, bn1) = fold(self.depthwise_conv, self.bn1);
        let (project_conv, bn2) = fold(self.project_conv, self.bn2);
        Self {
            expand_conv,
            bn0,
            depthwise_conv,
            bn1,
            project_conv,
            bn2,
            residual: self.residual,
        }
    }
}

/// EfficientNet-Lite: stem, MBConv blocks, and optionally the classifier's 1x1 head and ImageNet layer.
#[derive(Module, Debug)]
pub struct EfficientNetLite {
    /// Stem 3x3 convolution, stride 2, `3 -> stem_width`.
    pub conv_stem: Conv2d,
    /// Stem batch norm (`None` once folded).
    pub bn0: Option<FrozenBatchNorm2d>,
    /// The blocks, first to last.
    pub blocks: Vec<MbConv>,
    /// 1x1 head `last block -> head_width` (`None` when the features are taken before it).
    pub conv_head: Option<Conv2d>,
    /// Head batch norm.
    pub bn1: Option<FrozenBatchNorm2d>,
    /// ImageNet classifier `head_width -> classes` after global average pooling.
    pub fc: Option<Linear>,
}

impl EfficientNetLiteConfig {
    /// Builds the network with identity batch-norm statistics and burn's default conv init.
    pub fn init(&self, device: &Device) -> EfficientNetLite {
        let last = self
            .blocks
            .last()
            .map_or(self.stem_width, |b| b.channels_out);
        EfficientNetLite {
            conv_stem: conv(3, self.stem_width, 3, 2, 1, device),
            bn0: bn(self.stem_width, device),
            blocks: self.blocks.iter().map(|b| b.init(device)).collect(),
            conv_head: self.head_width.map(|w| conv(last, w, 1, 1, 1, device)),
            bn1: self.head_width.and_then(|w| bn(w, device)),
            fc: match (self.head_width, self.classes) {
                (Some(w), Some(classes)) => Some(LinearConfig::new(w, classes).init(device)),
                _ => None,
            },
        }
    }
}

impl EfficientNetLite {
    /// Images scaled to [-1, 1] (`(x - 0.5) / 0.5`) `[batch, 3, H, W]` -> the last block's output
    /// `[batch, C, ceil(H / 32), ceil(W / 32)]`, or the head's when `conv_head` exists.
    pub fn forward_features(&self, images: Tensor<4>) -> Tensor<4> {
        self.run(images, &[]).1
    }

    /// The maps at each output stride in `strides` (the last block at that stride, `[batch, C_s,
    /// ceil(H / s), ceil(W / s)]`, `None` where the network never reaches it), in that order, and
    /// [`EfficientNetLite::forward_features`]'s map, from one pass.
    pub fn forward_strides(
        &self,
        images: Tensor<4>,
        strides: &[usize],
    ) -> (Vec<Option<Tensor<4>>>, Tensor<4>) {
        self.run(images, strides)
    }

    /// Stem and blocks (and head), keeping the map of each output stride in `keep` (the last one
    /// there).
    fn run(&self, images: Tensor<4>, keep: &[usize]) -> (Vec<Option<Tensor<4>>>, Tensor<4>) {
        let mut x = relu6(maybe_bn(&self.bn0, same_conv(&self.conv_stem, images)));
        let mut stride = 2; // the stem's
        let mut kept: Vec<Option<Tensor<4>>> = vec![None; keep.len()];
        let store = |x: &Tensor<4>, stride: usize, kept: &mut Vec<Option<Tensor<4>>>| {
            for (slot, &s) in kept.iter_mut().zip(keep) {
                if s == stride {
                    *slot = Some(x.clone());
                }
            }
        };
        for block in &self.blocks {
            let step = block.depthwise_conv.stride[0];
            if step > 1 {
                store(&x, stride, &mut kept);
            }
            x = block.forward(x);
            stride *= step;
        }
        store(&x, stride, &mut kept);
        let last = match &self.conv_head {
            Some(head) => relu6(maybe_bn(&self.bn1, head.forward(x))),
            None => x,
        };
        (kept, last)
    }

    /// ImageNet logits `[batch, classes]` (global average pool of the head, then `fc`); `None`
    /// without the classifier.
    pub fn classify(&self, images: Tensor<4>) -> Option<Tensor<2>> {
        let fc = self.fc.as_ref()?;
        self.conv_head.as_ref()?;
        let features = self.forward_features(images);
        let [batch, channels, _, _] = features.dims();
        let pooled = features.mean_dim(3).mean_dim(2).reshape([batch, channels]);
        Some(fc.forward(pooled))
    }

    /// The same function with every batch norm folded into its convolution (inference only).
    pub fn fold_batch_norm(self) -> Self {
        let (conv_stem, bn0) = fold(self.conv_stem, self.bn0);
        let (conv_head, bn1) = match self.conv_head {
            Some(head) => {
                let (c, b) = fold(head, self.bn1);
                (Some(c), b)
            }
            None => (None, None),
        };
        Self {
            conv_stem,
            bn0,
            blocks: self
                .blocks
                .into_iter()
                .map(MbConv::fold_batch_norm)
                .collect(),
            conv_head,
            bn1,
            fc: self.fc,
        }
    }

    /// Whether [`EfficientNetLite::fold_batch_norm`] was applied.
    pub fn is_folded(&self) -> bool {
        self.bn0.is_none()
    }

    /// The stem and every block whose output stride is at most `stride` marked as not trained.
    pub fn freeze_up_to_stride(self, stride: usize) -> Self {
        let mut net = self;
        net.conv_stem = net.conv_stem.no_grad();
        let mut reached = 2; // the stem's stride
        net.blocks = net
            .blocks
            .into_iter()
            .map(|block| {
                reached *= block.depthwise_conv.stride[0];
                if reached <= stride {
                    block.no_grad()
                } else {
                    block
                }
            })
            .collect();
        net
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::tensor::Distribution;

    #[test]
    fn same_padding_matches_tensorflow() {
        // Stride 1: symmetric (k - 1) / 2.
        assert_eq!(same_padding(10, 3, 1), (1, 1));
        assert_eq!(same_padding(10, 5, 1), (2, 2));
        // Stride 2, 3x3: even sides pad only after, odd sides both.
        assert_eq!(same_padding(224, 3, 2), (0, 1));
        assert_eq!(same_padding(97, 3, 2), (1, 1));
        // Stride 2, 5x5.
        assert_eq!(same_padding(28, 5, 2), (1, 2));
        assert_eq!(same_padding(7, 5, 2), (2, 2));
    }

    /// ReLU6 is one clamp node on the autodiff device (vendor/burn-autodiff's patch): its values and
    /// gradients equal those of the two clamps it replaced (`clamp_max` then `clamp_min`, burn's
    /// default), the gradient kept at the bounds themselves and zero outside them.
    #[test]
    fn relu6_gives_the_two_clamps_values_and_gradients() {
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 4);
        let mut values = vec![-1.0f32, 0.0, 3.0, 6.0, 7.5, -0.0];
        values.extend(
            Tensor::<1>::random([90], Distribution::Uniform(-3.0, 9.0), &device)
                .into_data()
                .try_into_vec::<f32>()
                .expect("f32"),
        );
        let x = Tensor::<4>::from_data(TensorData::new(values, [2, 3, 4, 4]), &device);
        let w = Tensor::<4>::random([2, 3, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let run = |clamp: &dyn Fn(Tensor<4>) -> Tensor<4>| -> (Vec<f32>, Vec<f32>) {
            let x = x.clone().require_grad();
            let y = clamp(x.clone());
            let out = y.clone().into_data().try_into_vec::<f32>().expect("f32");
            let grads = (y * w.clone()).sum().backward();
            let grad = x.grad(&grads).expect("a gradient");
            (out, grad.into_data().try_into_vec::<f32>().expect("f32"))
        };
        let (fused, fused_grad) = run(&relu6);
        let (two, two_grad) = run(&|x| x.clamp_max(6.0).clamp_min(0.0));
        assert_eq!(fused, two);
        assert_eq!(fused_grad, two_grad);
        // The bounds pass the gradient; below 0 and above 6 it is zero.
        let w0 = w.into_data().try_into_vec::<f32>().expect("f32");
        assert_eq!(&fused_grad[..5], &[0.0, w0[1], w0[2], w0[3], 0.0]);
    }

    fn randomise(bn: &mut Option<FrozenBatchNorm2d>, device: &Device) {
        if let Some(bn) = bn.as_mut() {
            let [c] = bn.weight.dims();
            let set = |d| Param::from_tensor(Tensor::<1>::random([c], d, device));
            bn.weight = set(Distribution::Uniform(0.5, 1.5));
            bn.bias = set(Distribution::Normal(0.0, 0.2));
            bn.running_mean = set(Distribution::Normal(0.0, 0.2));
            bn.running_var = set(Distribution::Uniform(0.5, 2.0));
        }
    }

    #[test]
    fn lite0_shapes_and_folding() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 3);
        let mut net = EfficientNetLiteConfig::lite0().init(&device);
        assert_eq!(net.blocks.len(), 16);
        assert!(
            !net.blocks[0].residual
                && net.blocks[2].residual
                && net.blocks[0].expand_conv.is_none()
        );
        randomise(&mut net.bn0, &device);
        for block in &mut net.blocks {
            for bn in [&mut block.bn0, &mut block.bn1, &mut block.bn2] {
                randomise(bn, &device);
            }
        }
        let images = Tensor::<4>::random([1, 3, 65, 96], Distribution::Uniform(-1.0, 1.0), &device);
        let reference = net.forward_features(images.clone());
        assert_eq!(reference.dims(), [1, 320, 3, 3]);
        let folded = net.fold_batch_norm();
        assert!(folded.is_folded());
        let out = folded.forward_features(images);
        let scale: f32 = reference.clone().abs().max().into_scalar();
        let diff: f32 = (out - reference).abs().max().into_scalar();
        assert!(scale > 0.1, "activations vanished: {scale}");
        assert!(
            diff <= 1e-4 * scale.max(1.0),
            "fold changed the output by {diff}"
        );
    }

    #[test]
    fn freezing_stops_at_stride_four() {
        let _rng = crate::test_rng::lock();
        // Only parameters on an autodiff device require gradients at all.
        let device = Device::flex().autodiff();
        let net = EfficientNetLiteConfig::lite0()
            .init(&device)
            .freeze_up_to_stride(4);
        let trains = |b: &MbConv| b.project_conv.weight.is_require_grad();
        assert!(!net.conv_stem.weight.is_require_grad());
        // Blocks 0 (stride 2), 1 and 2 (stride 4) frozen; block 3 (stride 8) on trains.
        assert!(!trains(&net.blocks[0]) && !trains(&net.blocks[2]));
        assert!(trains(&net.blocks[3]) && trains(&net.blocks[15]));
    }
}
