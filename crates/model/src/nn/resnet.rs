//! Bottleneck ResNet with frozen batch norm, after facebookresearch/detr `models/backbone.py`
//! (torchvision ResNet with `FrozenBatchNorm2d`, output of `layer4` only, stride 32).
//!
//! Differences from DETR: depths, widths and stem come from [`ResNetConfig`], so ResNet-50 and small test
//! networks are the same code; [`ResNet::fold_batch_norm`] gives an inference-only network whose
//! batch norms are folded into the convolutions (weights scaled, bias added), as frozen statistics allow.
//! Field names follow torchvision's (`conv1`, `bn1`, `layer1`.. `layer4`), so import reads line for line.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::config::ResNetConfig;
use crate::nn::backbone::{FrozenBatchNorm2d, conv_bn, fold};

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
    use burn::module::Param;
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
    fn folded_backbone_equals_unfolded() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 7);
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
