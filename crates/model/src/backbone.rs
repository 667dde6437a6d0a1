//! Bottleneck ResNet with frozen batch norm, after facebookresearch/detr `models/backbone.py`
//! (torchvision ResNet with `FrozenBatchNorm2d`, output of `layer4` only, stride 32).
//!
//! Differences from DETR: depths, widths and stem come from [`ResNetConfig`], so ResNet-50 and small test
//! networks are the same code; [`ResNet::fold_batch_norm`] gives an inference-only network whose
//! batch norms are folded into the convolutions (weights scaled, bias added), as frozen statistics allow.
//! Field names follow torchvision's (`conv1`, `bn1`, `layer1`.. `layer4`), so import reads line for line.

use burn::module::Param;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::config::ResNetConfig;

/// DETR's `FrozenBatchNorm2d` epsilon (torchvision's BatchNorm2d default).
pub const FROZEN_BN_EPS: f64 = 1e-5;

/// Batch norm with fixed statistics and affine: y = (x - mean) / sqrt(var + eps) * weight + bias.
///
/// All four tensors are stored (none trains: `require_grad` is off), so a checkpoint holds them
/// under torchvision's names `weight`, `bias`, `running_mean`, `running_var`.
#[derive(Module, Debug)]
pub struct FrozenBatchNorm2d {
    /// Scale (gamma) `[channels]`.
    pub weight: Param<Tensor<1>>,
    /// Shift (beta) `[channels]`.
    pub bias: Param<Tensor<1>>,
    /// Running mean `[channels]`.
    pub running_mean: Param<Tensor<1>>,
    /// Running variance `[channels]`.
    pub running_var: Param<Tensor<1>>,
}

impl FrozenBatchNorm2d {
    /// Identity statistics (weight 1, bias 0, mean 0, var 1), as torchvision initialises them.
    pub fn new(channels: usize, device: &Device) -> Self {
        let frozen = |t: Tensor<1>| Param::from_tensor(t).set_require_grad(false);
        Self {
            weight: frozen(Tensor::ones([channels], device)),
            bias: frozen(Tensor::zeros([channels], device)),
            running_mean: frozen(Tensor::zeros([channels], device)),
            running_var: frozen(Tensor::ones([channels], device)),
        }
    }

    /// Per-channel (scale, shift) with y = x * scale + shift, computed as DETR does
    /// (`scale = w * rsqrt(var + eps)`, `shift = b - mean * scale`), each `[channels]`.
    pub fn scale_shift(&self) -> (Tensor<1>, Tensor<1>) {
        let scale = self.weight.val() * (self.running_var.val() + FROZEN_BN_EPS).sqrt().recip();
        let shift = self.bias.val() - self.running_mean.val() * scale.clone();
        (scale, shift)
    }

    /// `[batch, channels, h, w]` -> same shape.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, channels, _, _] = x.dims();
        let (scale, shift) = self.scale_shift();
        x * scale.reshape([1, channels, 1, 1]) + shift.reshape([1, channels, 1, 1])
    }
}

/// A convolution followed by its frozen batch norm, or (folded) by nothing: y = conv(x) * s + t.
fn conv_bn(conv: &Conv2d, bn: &Option<FrozenBatchNorm2d>, x: Tensor<4>) -> Tensor<4> {
    let y = conv.forward(x);
    match bn {
        Some(bn) => bn.forward(y),
        None => y,
    }
}

/// Folds `bn` into `conv`: weight * scale per output channel, bias = shift (+ conv bias * scale).
fn fold(conv: Conv2d, bn: Option<FrozenBatchNorm2d>) -> (Conv2d, Option<FrozenBatchNorm2d>) {
    let Some(bn) = bn else {
        return (conv, None);
    };
    let (scale, shift) = bn.scale_shift();
    let [out, _, _, _] = conv.weight.dims();
    let weight = conv.weight.val() * scale.clone().reshape([out, 1, 1, 1]);
    let bias = match &conv.bias {
        Some(b) => b.val() * scale + shift,
        None => shift,
    };
    let mut conv = conv;
    conv.weight = Param::from_tensor(weight);
    conv.bias = Some(Param::from_tensor(bias));
    (conv, None)
}

fn conv(
    channels_in: usize,
    channels_out: usize,
    kernel: usize,
    stride: usize,
    device: &Device,
) -> Conv2d {
    let pad = kernel / 2;
    Conv2dConfig::new([channels_in, channels_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(false)
        .init(device)
}

/// The 1x1 strided projection of the residual (torchvision's `downsample.0` conv, `downsample.1` bn).
#[derive(Module, Debug)]
pub struct Downsample {
    /// 1x1 convolution, stride of the block.
    pub conv: Conv2d,
    /// Its frozen batch norm (`None` once folded).
    pub bn: Option<FrozenBatchNorm2d>,
}

/// torchvision's `Bottleneck` (ResNet v1.5: the stride is in the 3x3 convolution).
#[derive(Module, Debug)]
pub struct Bottleneck {
    /// 1x1 reduce to `width`.
    pub conv1: Conv2d,
    /// Frozen batch norm after `conv1` (`None` once folded).
    pub bn1: Option<FrozenBatchNorm2d>,
    /// 3x3, stride of the block.
    pub conv2: Conv2d,
    /// Frozen batch norm after `conv2`.
    pub bn2: Option<FrozenBatchNorm2d>,
    /// 1x1 expand to `width * expansion`.
    pub conv3: Conv2d,
    /// Frozen batch norm after `conv3`.
    pub bn3: Option<FrozenBatchNorm2d>,
    /// Residual projection where channels or stride change.
    pub downsample: Option<Downsample>,
}

impl Bottleneck {
    fn new(
        channels_in: usize,
        width: usize,
        expansion: usize,
        stride: usize,
        device: &Device,
    ) -> Self {
        let channels_out = width * expansion;
        let downsample = (stride != 1 || channels_in != channels_out).then(|| Downsample {
            conv: conv(channels_in, channels_out, 1, stride, device),
            bn: Some(FrozenBatchNorm2d::new(channels_out, device)),
        });
        Self {
            conv1: conv(channels_in, width, 1, 1, device),
            bn1: Some(FrozenBatchNorm2d::new(width, device)),
            conv2: conv(width, width, 3, stride, device),
            bn2: Some(FrozenBatchNorm2d::new(width, device)),
            conv3: conv(width, channels_out, 1, 1, device),
            bn3: Some(FrozenBatchNorm2d::new(channels_out, device)),
            downsample,
        }
    }

    /// `[batch, channels_in, h, w]` -> `[batch, width * expansion, h / stride, w / stride]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(down) => conv_bn(&down.conv, &down.bn, x.clone()),
            None => x.clone(),
        };
        let y = relu(conv_bn(&self.conv1, &self.bn1, x));
        let y = relu(conv_bn(&self.conv2, &self.bn2, y));
        let y = conv_bn(&self.conv3, &self.bn3, y);
        relu(y + identity)
    }

    fn fold_batch_norm(self) -> Self {
        let (conv1, bn1) = fold(self.conv1, self.bn1);
        let (conv2, bn2) = fold(self.conv2, self.bn2);
        let (conv3, bn3) = fold(self.conv3, self.bn3);
        let downsample = self.downsample.map(|down| {
            let (conv, bn) = fold(down.conv, down.bn);
            Downsample { conv, bn }
        });
        Self {
            conv1,
            bn1,
            conv2,
            bn2,
            conv3,
            bn3,
            downsample,
        }
    }
}

/// Bottleneck ResNet body: 7x7/2 stem, 3x3/2 max pool, four stages (the first at stride 1, the
/// others halving), returning `layer4`'s output (stride 32).
#[derive(Module, Debug)]
pub struct ResNet {
    /// Stem 7x7 convolution, stride 2, `3 -> stem_width`.
    pub conv1: Conv2d,
    /// Stem frozen batch norm.
    pub bn1: Option<FrozenBatchNorm2d>,
    /// Stage 1 (stride 4 overall).
    pub layer1: Vec<Bottleneck>,
    /// Stage 2 (stride 8).
    pub layer2: Vec<Bottleneck>,
    /// Stage 3 (stride 16).
    pub layer3: Vec<Bottleneck>,
    /// Stage 4 (stride 32).
    pub layer4: Vec<Bottleneck>,
    maxpool: MaxPool2d,
}

impl ResNetConfig {
    /// Builds the ResNet with identity batch-norm statistics and burn's default conv init.
    pub fn init(&self, device: &Device) -> ResNet {
        let mut channels = self.stem_width;
        let mut stages: Vec<Vec<Bottleneck>> = Vec::with_capacity(4);
        for (stage, (&depth, &width)) in self.depths.iter().zip(&self.widths).enumerate() {
            let first_stride = if stage == 0 { 1 } else { 2 };
            let blocks = (0..depth)
                .map(|i| {
                    let stride = if i == 0 { first_stride } else { 1 };
                    let block = Bottleneck::new(channels, width, self.expansion, stride, device);
                    channels = width * self.expansion;
                    block
                })
                .collect();
            stages.push(blocks);
        }
        let mut stages = stages.into_iter();
        let mut next = || stages.next().expect("four stages were built");
        ResNet {
            conv1: conv(3, self.stem_width, 7, 2, device),
            bn1: Some(FrozenBatchNorm2d::new(self.stem_width, device)),
            layer1: next(),
            layer2: next(),
            layer3: next(),
            layer4: next(),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
        }
    }
}

impl ResNet {
    /// Normalised images `[batch, 3, H, W]` -> features `[batch, out_channels, ~H/32, ~W/32]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        let x = relu(conv_bn(&self.conv1, &self.bn1, images));
        let mut x = self.maxpool.forward(x);
        for block in self
            .layer1
            .iter()
            .chain(&self.layer2)
            .chain(&self.layer3)
            .chain(&self.layer4)
        {
            x = block.forward(x);
        }
        x
    }

    /// The same function with every frozen batch norm folded into its convolution (inference only:
    /// the folded network has conv biases and no batch norms, and cannot be saved as a checkpoint).
    pub fn fold_batch_norm(self) -> Self {
        let (conv1, bn1) = fold(self.conv1, self.bn1);
        let fold_stage =
            |s: Vec<Bottleneck>| s.into_iter().map(Bottleneck::fold_batch_norm).collect();
        Self {
            conv1,
            bn1,
            layer1: fold_stage(self.layer1),
            layer2: fold_stage(self.layer2),
            layer3: fold_stage(self.layer3),
            layer4: fold_stage(self.layer4),
            maxpool: self.maxpool,
        }
    }

    /// Whether [`ResNet::fold_batch_norm`] was applied.
    pub fn is_folded(&self) -> bool {
        self.bn1.is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn randomise_bn(bn: &mut Option<FrozenBatchNorm2d>, device: &Device) {
        let bn = bn.as_mut().expect("unfolded");
        let [c] = bn.weight.dims();
        let set = |d| Param::from_tensor(Tensor::<1>::random([c], d, device));
        bn.weight = set(Distribution::Uniform(0.5, 1.5));
        bn.bias = set(Distribution::Normal(0.0, 0.2));
        bn.running_mean = set(Distribution::Normal(0.0, 0.2));
        bn.running_var = set(Distribution::Uniform(0.5, 2.0));
    }

    #[test]
    fn frozen_bn_matches_formula() {
        let device = Device::flex();
        let mut bn = Some(FrozenBatchNorm2d::new(2, &device));
        let inner = bn.as_mut().expect("just built");
        let t = |v: [f32; 2]| Param::from_tensor(Tensor::<1>::from_floats(v, &device));
        inner.weight = t([2.0, 0.5]);
        inner.bias = t([1.0, -1.0]);
        inner.running_mean = t([0.5, 0.0]);
        inner.running_var = t([4.0 - 1e-5, 1.0 - 1e-5]);
        let x = Tensor::<4>::from_floats([[[[1.5]], [[3.0]]]], &device);
        let y: Vec<f32> = bn
            .expect("set")
            .forward(x)
            .into_data()
            .try_to_vec()
            .expect("f32");
        // (1.5 - 0.5) / 2 * 2 + 1 = 2;  (3 - 0) / 1 * 0.5 - 1 = 0.5
        assert!((y[0] - 2.0).abs() < 1e-5, "{y:?}");
        assert!((y[1] - 0.5).abs() < 1e-5, "{y:?}");
    }

    #[test]
    fn folded_backbone_equals_unfolded() {
        let device = Device::flex();
        device.seed(7);
        let config = ResNetConfig {
            stem_width: 8,
            depths: [2, 1, 1, 1],
            widths: [4, 8, 8, 16],
            expansion: 4,
        };
        let mut net = config.init(&device);
        randomise_bn(&mut net.bn1, &device);
        for block in net
            .layer1
            .iter_mut()
            .chain(&mut net.layer2)
            .chain(&mut net.layer3)
            .chain(&mut net.layer4)
        {
            for bn in [&mut block.bn1, &mut block.bn2, &mut block.bn3] {
                randomise_bn(bn, &device);
            }
            if let Some(down) = &mut block.downsample {
                randomise_bn(&mut down.bn, &device);
            }
        }
        let images = Tensor::<4>::random([2, 3, 70, 45], Distribution::Normal(0.0, 1.0), &device);
        let reference = net.forward(images.clone());
        assert_eq!(reference.dims(), [2, 64, 3, 2]);
        let folded = net.fold_batch_norm();
        assert!(folded.is_folded());
        let out = folded.forward(images);
        let scale: f32 = reference.clone().abs().max().into_scalar();
        let diff: f32 = (out - reference).abs().max().into_scalar();
        assert!(scale > 0.1, "activations vanished: {scale}");
        assert!(
            diff <= 1e-5 * scale.max(1.0),
            "fold changed the output by {diff}"
        );
    }
}
