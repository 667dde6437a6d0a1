//! The feature extractor in front of the transformer, and what its kinds share: batch norm with frozen
//! statistics (DETR's `FrozenBatchNorm2d`) and folding it into the preceding convolution.
//!
//! [`Backbone`] is the choice the config makes: DETR's bottleneck ResNet ([`crate::nn::resnet`]) or
//! EfficientNet-Lite ([`crate::nn::efficientnet`]). Either maps normalised images `[batch, 3, H, W]` to a
//! stride-32 feature map. The enum's variant names are not part of parameter paths: checkpoints and the
//! key table use `backbone.conv1.weight`, `backbone.blocks.3.depthwise_conv.weight`, ... (collect and
//! apply skip enum variants).

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::prelude::*;

use crate::nn::efficientnet::EfficientNetLite;
use crate::nn::resnet::ResNet;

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
    /// Added to the variance (1e-5 in torchvision / DETR, 1e-3 in TensorFlow-trained EfficientNets).
    pub eps: f64,
}

impl FrozenBatchNorm2d {
    /// Identity statistics (weight 1, bias 0, mean 0, var 1), as torchvision initialises them, with
    /// DETR's epsilon.
    pub fn new(channels: usize, device: &Device) -> Self {
        Self::with_eps(channels, FROZEN_BN_EPS, device)
    }

    /// Identity statistics with epsilon `eps`.
    pub fn with_eps(channels: usize, eps: f64, device: &Device) -> Self {
        let frozen = |t: Tensor<1>| Param::from_tensor(t).set_require_grad(false);
        Self {
            weight: frozen(Tensor::ones([channels], device)),
            bias: frozen(Tensor::zeros([channels], device)),
            running_mean: frozen(Tensor::zeros([channels], device)),
            running_var: frozen(Tensor::ones([channels], device)),
            eps,
        }
    }

    /// Per-channel (scale, shift) with y = x * scale + shift, computed as DETR does
    /// (`scale = w * rsqrt(var + eps)`, `shift = b - mean * scale`), each `[channels]`.
    pub fn scale_shift(&self) -> (Tensor<1>, Tensor<1>) {
        let scale = self.weight.val() * (self.running_var.val() + self.eps).sqrt().recip();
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

/// A batch norm applied after a convolution, or (folded) nothing.
pub(crate) fn maybe_bn(bn: &Option<FrozenBatchNorm2d>, y: Tensor<4>) -> Tensor<4> {
    match bn {
        Some(bn) => bn.forward(y),
        None => y,
    }
}

/// A convolution followed by its frozen batch norm, or (folded) by nothing: y = conv(x) * s + t.
pub(crate) fn conv_bn(conv: &Conv2d, bn: &Option<FrozenBatchNorm2d>, x: Tensor<4>) -> Tensor<4> {
    maybe_bn(bn, conv.forward(x))
}

/// Folds `bn` into `conv`: weight * scale per output channel, bias = shift (+ conv bias * scale).
pub(crate) fn fold(
    conv: Conv2d,
    bn: Option<FrozenBatchNorm2d>,
) -> (Conv2d, Option<FrozenBatchNorm2d>) {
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

/// ImageNet mean and standard deviation per RGB channel: what [`Backbone::forward`] receives
/// (DETR's and torchvision's input normalisation).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// ImageNet-normalised images -> `(x - 0.5) / 0.5` units, EfficientNet-Lite's training input:
/// `x * 2 std + (2 mean - 1)` per channel.
fn imagenet_to_unit_range(images: Tensor<4>) -> Tensor<4> {
    let device = images.device();
    let scale = IMAGENET_STD.map(|s| 2.0 * s);
    let shift = IMAGENET_MEAN.map(|m| 2.0 * m - 1.0);
    let scale = Tensor::<1>::from_floats(scale, &device).reshape([1, 3, 1, 1]);
    let shift = Tensor::<1>::from_floats(shift, &device).reshape([1, 3, 1, 1]);
    images * scale + shift
}

/// The backbone of a [`crate::nn::detr::DetrPose`].
// One per model, never in a collection: the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Backbone {
    /// DETR's bottleneck ResNet (torchvision layout).
    ResNet(ResNet),
    /// EfficientNet-Lite (TensorFlow SAME padding, ReLU6), trained on inputs scaled to [-1, 1].
    EfficientNetLite(EfficientNetLite),
}

impl Backbone {
    /// ImageNet-normalised images `[batch, 3, H, W]` -> features `[batch, C, ceil(H/32), ceil(W/32)]`
    /// (ResNet: the floor-ish sizes of torchvision's padding; see each network).
    ///
    /// EfficientNet-Lite was trained on `(x - 0.5) / 0.5`, so its input is first taken from ImageNet
    /// normalisation to that: `x * 2 std + (2 mean - 1)` per channel (padding, 0 in ImageNet units,
    /// becomes the mean colour there too).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        match self {
            Self::ResNet(net) => net.forward(images),
            Self::EfficientNetLite(net) => net.forward_features(imagenet_to_unit_range(images)),
        }
    }

    /// EfficientNet-Lite's maps at each output stride in `strides` and its last map, from one pass
    /// ([`EfficientNetLite::forward_strides`]). Panics for a ResNet (the config validation rules
    /// that out).
    pub fn forward_strides(
        &self,
        images: Tensor<4>,
        strides: &[usize],
    ) -> (Vec<Option<Tensor<4>>>, Tensor<4>) {
        match self {
            Self::ResNet(_) => panic!("multi-stride maps are built for EfficientNet-Lite only"),
            Self::EfficientNetLite(net) => {
                net.forward_strides(imagenet_to_unit_range(images), strides)
            }
        }
    }

    /// Every frozen batch norm folded into its convolution (inference only).
    pub fn fold_batch_norm(self) -> Self {
        match self {
            Self::ResNet(net) => Self::ResNet(net.fold_batch_norm()),
            Self::EfficientNetLite(net) => Self::EfficientNetLite(net.fold_batch_norm()),
        }
    }

    /// Whether [`Backbone::fold_batch_norm`] was applied.
    pub fn is_folded(&self) -> bool {
        match self {
            Self::ResNet(net) => net.is_folded(),
            Self::EfficientNetLite(net) => net.is_folded(),
        }
    }

    /// The same backbone with its early, generic layers marked as not trained, as DETR's
    /// `train_backbone` does: the ResNet's stem and `layer1`, EfficientNet-Lite's stem and the
    /// blocks up to stride 4 (the first three).
    pub fn freeze_early_layers(self) -> Self {
        match self {
            Self::ResNet(mut net) => {
                net.conv1 = net.conv1.no_grad();
                net.layer1 = net.layer1.into_iter().map(|b| b.no_grad()).collect();
                Self::ResNet(net)
            }
            Self::EfficientNetLite(net) => Self::EfficientNetLite(net.freeze_up_to_stride(4)),
        }
    }

    /// The ResNet, if this is one.
    pub fn as_resnet(&self) -> Option<&ResNet> {
        match self {
            Self::ResNet(net) => Some(net),
            Self::EfficientNetLite(_) => None,
        }
    }

    /// The EfficientNet-Lite, if this is one.
    pub fn as_efficientnet(&self) -> Option<&EfficientNetLite> {
        match self {
            Self::EfficientNetLite(net) => Some(net),
            Self::ResNet(_) => None,
        }
    }

    /// The EfficientNet-Lite, mutably, if this is one.
    pub fn as_efficientnet_mut(&mut self) -> Option<&mut EfficientNetLite> {
        match self {
            Self::EfficientNetLite(net) => Some(net),
            Self::ResNet(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frozen_bn_matches_formula() {
        let _rng = crate::test_rng::lock();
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
}
