//! The network's configuration, saved as JSON with every checkpoint: backbone, transformer sizes,
//! heads and the input size the model was trained at. Named constructors give the presets of DESIGN.md
//! (`r50`, `tiny`; `lite` arrives with its EfficientNet backbone).

use serde::{Deserialize, Serialize};

/// A bottleneck ResNet (torchvision / DETR layout: stride in the 3x3 conv, 1x1 strided downsample).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// Output channels of the 7x7 stem convolution (64 for every torchvision / timm ResNet).
    pub stem_width: usize,
    /// Bottleneck blocks per stage, `layer1..layer4` (ResNet-50: [3, 4, 6, 3]).
    pub depths: [usize; 4],
    /// Inner (3x3) width per stage; a block outputs `expansion` times this (ResNet-50: [64, 128, 256, 512]).
    pub widths: [usize; 4],
    /// Bottleneck expansion (4 in every ResNet-50-like network).
    pub expansion: usize,
}

impl ResNetConfig {
    /// ResNet-50: depths [3, 4, 6, 3], widths [64, 128, 256, 512], 2048 output channels.
    pub fn resnet50() -> Self {
        Self {
            stem_width: 64,
            depths: [3, 4, 6, 3],
            widths: [64, 128, 256, 512],
            expansion: 4,
        }
    }

    /// Channels of the last stage's output (`layer4`), the input of `input_proj`.
    pub fn out_channels(&self) -> usize {
        self.widths[3] * self.expansion
    }
}

/// The feature extractor in front of the transformer (output stride 32).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
#[non_exhaustive]
pub enum BackboneConfig {
    /// Bottleneck ResNet with frozen batch norm (DETR's backbone).
    ResNet(ResNetConfig),
}

impl BackboneConfig {
    /// Channels of the feature map handed to `input_proj`.
    pub fn out_channels(&self) -> usize {
        match self {
            Self::ResNet(resnet) => resnet.out_channels(),
        }
    }
}

/// Everything needed to build a [`crate::detr::DetrPose`]; DETR's defaults unless noted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetrPoseConfig {
    /// The backbone.
    pub backbone: BackboneConfig,
    /// Transformer width (DETR: 256).
    pub d_model: usize,
    /// Attention heads (DETR: 8); `d_model` must be divisible by it.
    pub heads: usize,
    /// Encoder layers (DETR: 6).
    pub encoder_layers: usize,
    /// Decoder layers (DETR: 6).
    pub decoder_layers: usize,
    /// Feed-forward width (DETR: 2048).
    pub ffn: usize,
    /// Object queries (DETR: 100).
    pub queries: usize,
    /// Classes; the class head has `num_classes + 1` outputs, the last = no object. Class index =
    /// category id (index 0 unused), so 4 for bottle 1, can 2, box 3; COCO DETR: 91.
    pub num_classes: usize,
    /// Dropout in the transformer while training (DETR: 0.1); never applied off the autodiff device.
    pub dropout: f64,
    /// Whether the rotation head (2-D long-axis vector) exists.
    pub with_rotation: bool,
    /// Whether the visibility head exists.
    pub with_visibility: bool,
    /// Image short side the model expects, pixels (DETR: 800).
    pub image_short_side: usize,
    /// Image long side cap, pixels (DETR: 1333).
    pub image_long_side: usize,
}

impl DetrPoseConfig {
    /// The paper's model: DETR-R50 (ResNet-50, d 256, 8 heads, 6+6 layers, ffn 2048, 100 queries,
    /// dropout 0.1, 800/1333 input) with both pose heads, for our 3 categories (num_classes 4).
    pub fn r50() -> Self {
        Self {
            backbone: BackboneConfig::ResNet(ResNetConfig::resnet50()),
            d_model: 256,
            heads: 8,
            encoder_layers: 6,
            decoder_layers: 6,
            ffn: 2048,
            queries: 100,
            num_classes: 4,
            dropout: 0.1,
            with_rotation: true,
            with_visibility: true,
            image_short_side: 800,
            image_long_side: 1333,
        }
    }

    /// A small model for tests: bottleneck ResNet (stem 16, widths [8, 16, 32, 64], one block per
    /// stage), d 64, 8 heads, 2+2 layers, ffn 128, 20 queries, short side 160 (long 267).
    pub fn tiny() -> Self {
        Self {
            backbone: BackboneConfig::ResNet(ResNetConfig {
                stem_width: 16,
                depths: [1, 1, 1, 1],
                widths: [8, 16, 32, 64],
                expansion: 4,
            }),
            d_model: 64,
            heads: 8,
            encoder_layers: 2,
            decoder_layers: 2,
            ffn: 128,
            queries: 20,
            num_classes: 4,
            dropout: 0.1,
            with_rotation: true,
            with_visibility: true,
            image_short_side: 160,
            image_long_side: 267,
        }
    }

    /// Why this config cannot build a network, if it cannot (zero sizes, `d_model` not divisible by
    /// `heads` or odd, which the sine encoding needs).
    pub fn validate(&self) -> Result<(), String> {
        let BackboneConfig::ResNet(resnet) = &self.backbone;
        if resnet.stem_width == 0
            || resnet.expansion == 0
            || resnet.depths.contains(&0)
            || resnet.widths.contains(&0)
        {
            return Err(format!("backbone has a zero size: {resnet:?}"));
        }
        if self.d_model == 0 || self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(format!(
                "d_model {} is not divisible by {} heads",
                self.d_model, self.heads
            ));
        }
        if !self.d_model.is_multiple_of(4) {
            return Err(format!(
                "d_model {} must be a multiple of 4 (sine position encoding)",
                self.d_model
            ));
        }
        if self.decoder_layers == 0 || self.queries == 0 || self.ffn == 0 {
            return Err("decoder_layers, queries and ffn must be positive".to_string());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} is outside [0, 1)", self.dropout));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for config in [DetrPoseConfig::r50(), DetrPoseConfig::tiny()] {
            config.validate().expect("preset is valid");
            let json = serde_json::to_string(&config).expect("serialises");
            let back: DetrPoseConfig = serde_json::from_str(&json).expect("parses");
            assert_eq!(back, config);
        }
        assert_eq!(DetrPoseConfig::r50().backbone.out_channels(), 2048);
        assert_eq!(DetrPoseConfig::tiny().backbone.out_channels(), 256);
    }

    #[test]
    fn validate_rejects_indivisible_heads() {
        let mut config = DetrPoseConfig::tiny();
        config.heads = 7;
        assert!(config.validate().unwrap_err().contains("not divisible"));
    }
}
