//! The network's configuration, saved as JSON with every checkpoint: backbone, transformer sizes,
//! heads and the input size the model was trained at. Named constructors give the presets of docs/design.md ("Model presets")
//! (`r50`, `tiny`, `lite`).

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

/// One EfficientNet inverted-residual (MBConv) block.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MbConvConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Expansion ratio of the 1x1 expand (1: no expand convolution).
    pub expand_ratio: usize,
    /// Depthwise kernel side (3 or 5).
    pub kernel: usize,
    /// Depthwise stride (1 or 2).
    pub stride: usize,
}

/// EfficientNet-Lite (no squeeze-excite, ReLU6, TensorFlow SAME padding).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EfficientNetLiteConfig {
    /// Output channels of the 3x3 stride-2 stem (32 in every Lite variant).
    pub stem_width: usize,
    /// The blocks in order.
    pub blocks: Vec<MbConvConfig>,
    /// Width of the 1x1 head after the blocks (1280), or `None` to take the last block's output.
    pub head_width: Option<usize>,
    /// ImageNet classes of the classifier on the pooled head (1000), or `None` without it.
    pub classes: Option<usize>,
}

impl EfficientNetLiteConfig {
    /// EfficientNet-Lite0 without its classifier: 16 blocks in seven stages (repeats, kernel,
    /// stride, expand, channels) = (1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40),
    /// (3, 3, 2, 6, 80), (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320); stride 32,
    /// 320 output channels.
    pub fn lite0() -> Self {
        const STAGES: [(usize, usize, usize, usize, usize); 7] = [
            (1, 3, 1, 1, 16),
            (2, 3, 2, 6, 24),
            (2, 5, 2, 6, 40),
            (3, 3, 2, 6, 80),
            (3, 5, 1, 6, 112),
            (4, 5, 2, 6, 192),
            (1, 3, 1, 6, 320),
        ];
        let mut blocks = Vec::new();
        let mut channels = 32;
        for (repeats, kernel, stride, expand_ratio, out) in STAGES {
            for i in 0..repeats {
                blocks.push(MbConvConfig {
                    channels_in: channels,
                    channels_out: out,
                    expand_ratio,
                    kernel,
                    stride: if i == 0 { stride } else { 1 },
                });
                channels = out;
            }
        }
        Self {
            stem_width: 32,
            blocks,
            head_width: None,
            classes: None,
        }
    }

    /// The ImageNet classifier: [`EfficientNetLiteConfig::lite0`] with the 1280-wide head and the
    /// 1000-class layer (what the pretrained file holds in full).
    pub fn lite0_classifier() -> Self {
        Self {
            head_width: Some(1280),
            classes: Some(1000),
            ..Self::lite0()
        }
    }

    /// Channels of the map at output stride 16 (the last block there), `None` if never reached.
    pub fn channels_at_stride16(&self) -> Option<usize> {
        self.channels_at_stride(16)
    }

    /// Channels of the map at output `stride` (the last block there; the stem's 32 channels at
    /// stride 2 when no block runs there), `None` if never reached.
    pub fn channels_at_stride(&self, target: usize) -> Option<usize> {
        let mut stride = 2;
        let mut channels = (target == 2).then_some(self.stem_width);
        for block in &self.blocks {
            stride *= block.stride;
            if stride == target {
                channels = Some(block.channels_out);
            }
        }
        channels
    }

    /// Channels of the feature map (the head's width, else the last block's).
    pub fn out_channels(&self) -> usize {
        self.head_width.unwrap_or_else(|| {
            self.blocks
                .last()
                .map_or(self.stem_width, |b| b.channels_out)
        })
    }
}

/// The feature extractor in front of the transformer (output stride 32).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
#[non_exhaustive]
pub enum BackboneConfig {
    /// Bottleneck ResNet with frozen batch norm (DETR's backbone).
    ResNet(ResNetConfig),
    /// EfficientNet-Lite with frozen batch norm (the `lite` preset).
    EfficientNetLite(EfficientNetLiteConfig),
}

impl BackboneConfig {
    /// Channels of the feature map handed to `input_proj`.
    pub fn out_channels(&self) -> usize {
        match self {
            Self::ResNet(resnet) => resnet.out_channels(),
            Self::EfficientNetLite(net) => net.out_channels(),
        }
    }
}

/// Everything needed to build a [`crate::nn::detr::DetrPose`]; DETR's defaults unless noted.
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
    /// What the visibility head's output goes through: `sigmoid` (a fraction in [0, 1], ours) or
    /// `none` (the raw linear output, the paper's: its visibility score is not squashed and can leave
    /// [0, 1]). Checkpoints written before this field read as `sigmoid`.
    #[serde(default, skip_serializing_if = "VisibilityActivation::is_sigmoid")]
    pub visibility_activation: VisibilityActivation,
    /// Image short side the model expects, pixels (DETR: 800).
    pub image_short_side: usize,
    /// Image long side cap, pixels (DETR: 1333).
    pub image_long_side: usize,
    /// Output stride of the token map the transformer sees: 32 (DETR: the backbone's last map) or 16
    /// (EfficientNet-Lite only: the stride-16 map plus the stride-32 map brought up to it, each
    /// projected to `d_model`). Checkpoints written before this field read as 32.
    #[serde(default = "default_token_stride")]
    pub token_stride: usize,
    /// Two-stage query selection with box refinement (false = DETR's learnt query positions): every
    /// encoder token proposes a class and a box relative to its own cell, the `queries`
    /// highest-scoring proposals give the decoder its query positions (learnt content), and each
    /// decoder layer refines the box before it. See [`crate::nn::query_selection`].
    #[serde(default)]
    pub query_selection: bool,
    /// Rotation head on the object's pixels (0 = the paper's MLP on the decoder output): the side
    /// of the lattice at which the backbone's stride-8 map is sampled inside each predicted box
    /// (EfficientNet-Lite only). See [`crate::nn::roi_rotation`]. Checkpoints written before this
    /// field read as 0.
    #[serde(default)]
    pub rotation_roi_grid: usize,
    /// Heading as axis + polarity (needs the rotation head on pixels): the rotation head learns the
    /// long axis only, and a polarity head reads the stride-8 map at both ends of the predicted axis
    /// to decide which end is the head; the output heading is the axis with that sign. See
    /// [`crate::nn::polarity`]. Off (the rotation head regresses the heading alone) for checkpoints
    /// written before this field.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub polarity_head: bool,
    /// The class head's second opinion from the object's pixels (needs the rotation head on pixels
    /// and query selection): a correction to every decoder layer's class logits read from the
    /// stride-8 samples in the layer's box that the rotation head takes. See
    /// [`crate::nn::roi_class`]. Off for checkpoints written before this field.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub class_on_pixels: bool,
    /// The heading corrected on a second lattice laid along the predicted axis (needs the rotation
    /// head on pixels): [`crate::nn::axis_lattice`]. Off for checkpoints written before this field.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub axis_lattice: bool,
    /// The decoder's cross-attention as deformable attention with this many points per head and
    /// level, on the encoder's stride-16 memory and the backbone's stride-8 map, around each
    /// query's reference box ([`crate::nn::deformable_attention`]; needs query selection and the
    /// rotation head on pixels, whose map it reads). 0: DETR's attention over every token (every
    /// checkpoint written before this field).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub deformable_points: usize,
    /// How many of the `queries` query selection takes from the backbone's stride-8 map instead of
    /// the stride-16 tokens (0: none; needs query selection and the rotation head on pixels, whose
    /// map it reads). See [`crate::nn::query_selection`]. 0 for checkpoints written before this
    /// field.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub fine_queries: usize,
    /// With stride-8 proposals: a cell is kept only if its proposal box overlaps no kept token's
    /// and no kept cell's above this IoU (the region-proposal NMS of two-stage detectors), so the
    /// cells' share goes to objects the tokens missed; cells are taken by score otherwise, and the
    /// best suppressed ones fill the count when too few pass. `None`: by score alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fine_nms_iou: Option<f32>,
    /// With query selection: a stride-16 token is kept only if its proposal box overlaps no kept
    /// token's above this IoU (the first-stage NMS of two-stage detectors, as DETA's), so that an
    /// object covered by several tokens does not take several of the kept queries while a hidden
    /// neighbour gets none; the best suppressed tokens fill the count when too few pass. No tensor
    /// depends on it. `None`: by score alone (every checkpoint written before this field).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_nms_iou: Option<f32>,
    /// Contrastive query denoising while training (DN-DETR, DINO's CDN; off when `queries` is 0):
    /// noised ground-truth boxes and labels enter the decoder beside the selected queries and
    /// must be rebuilt. Needs query selection. Inference never uses it; a model trained with it
    /// carries the label embedding the noised queries start from. See
    /// [`crate::nn::denoising`]. Checkpoints written before this field read as off.
    #[serde(default, skip_serializing_if = "DenoisingConfig::is_off")]
    pub denoising: DenoisingConfig,
    /// The classes the model was trained on (its training set's `categories`: id, name, direction
    /// symmetry), so a checkpoint names what it detects. Empty for checkpoints written before this
    /// field and for foreign ones; readers then fall back to the generator's table
    /// (`detr_pose_dataset::classes::BUILTIN_CLASSES`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub categories: Vec<detr_pose_dataset::coco::Category>,
    /// The pick list's score threshold this model was calibrated with: the one that maximises F1
    /// (IoU 0.5, duplicates dropped as `predict` drops them) on a validation split, written by
    /// `detr-pose calibrate` (crates/eval/src/threshold.rs). A model trained with IoU-aware
    /// classification scores on an IoU scale, where DETR's 0.7 keeps a fraction of the objects.
    /// `None` (every checkpoint written before the field, and every training checkpoint: training
    /// moves the scores) leaves `predict`'s default, 0.7.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_threshold: Option<f32>,
}

/// The visibility head's output activation ([`DetrPoseConfig::visibility_activation`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VisibilityActivation {
    /// `sigmoid(v)`: a visible fraction in [0, 1] (the default).
    #[default]
    Sigmoid,
    /// The head's raw output, as the paper has it: trained toward the same [0, 1] targets by the
    /// same Huber loss, but free to overshoot (scores above 1 or below 0 are kept, not clamped).
    None,
}

impl VisibilityActivation {
    /// Whether this is the default (for `skip_serializing_if`).
    pub fn is_sigmoid(&self) -> bool {
        *self == Self::Sigmoid
    }
}

/// Contrastive query denoising ([`crate::nn::denoising`]), DINO's settings by default.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DenoisingConfig {
    /// Denoising queries per image (DINO's `dn_number`, 100): each group holds a positive and a
    /// negative query per object of the batch's fullest image, and there are as many groups as
    /// fit (at least one). 0 = off.
    pub queries: usize,
    /// Share of the noised labels drawn afresh (DINO's `dn_label_noise_ratio` 0.5: half of
    /// them, i.e. a quarter of all, replaced by a uniformly drawn class).
    pub label_noise: f32,
    /// Box noise `lambda` (DINO's `dn_box_noise_scale` 0.4): each corner moves by up to `lambda`
    /// times the half width or height; positives by a fraction in [0, 1) of that, negatives by one
    /// in [1, 2).
    pub box_noise: f32,
}

impl Default for DenoisingConfig {
    fn default() -> Self {
        Self {
            queries: 0,
            label_noise: 0.5,
            box_noise: 0.4,
        }
    }
}

impl DenoisingConfig {
    /// DINO's settings with `queries` denoising queries per image.
    pub fn with_queries(queries: usize) -> Self {
        Self {
            queries,
            ..Self::default()
        }
    }

    /// Whether denoising is off (no queries).
    pub fn is_off(&self) -> bool {
        self.queries == 0
    }
}

/// Output stride of the map the rotation head on the object's pixels samples.
pub const ROI_STRIDE: usize = 8;

fn default_token_stride() -> usize {
    32
}

impl DetrPoseConfig {
    /// The resize rule of the model's input: short side `image_short_side`, long side at most
    /// `image_long_side`.
    pub fn resize(&self) -> detr_pose_dataset::image::ResizeConfig {
        detr_pose_dataset::image::ResizeConfig {
            short_side: self.image_short_side,
            max_long_side: Some(self.image_long_side),
        }
    }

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
            visibility_activation: VisibilityActivation::Sigmoid,
            image_short_side: 800,
            image_long_side: 1333,
            token_stride: 32,
            query_selection: false,
            rotation_roi_grid: 0,
            polarity_head: false,
            class_on_pixels: false,
            axis_lattice: false,
            deformable_points: 0,
            fine_queries: 0,
            fine_nms_iou: None,
            token_nms_iou: None,
            denoising: DenoisingConfig::default(),
            categories: Vec::new(),
            score_threshold: None,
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
            visibility_activation: VisibilityActivation::Sigmoid,
            image_short_side: 160,
            image_long_side: 267,
            token_stride: 32,
            query_selection: false,
            rotation_roi_grid: 0,
            polarity_head: false,
            class_on_pixels: false,
            axis_lattice: false,
            deformable_points: 0,
            fine_queries: 0,
            fine_nms_iou: None,
            token_nms_iou: None,
            denoising: DenoisingConfig::default(),
            categories: Vec::new(),
            score_threshold: None,
        }
    }

    /// A small model of the `lite` layout for tests: five MBConv blocks (widths 8-24, expansion 2)
    /// to stride 32, tokens at stride 16, query selection, d 32, 4 heads, 10 queries, the rest as
    /// [`DetrPoseConfig::tiny`] (no rotation head on pixels: set `rotation_roi_grid` for it).
    pub fn tiny_lite() -> Self {
        let block = |channels_in, channels_out, stride| MbConvConfig {
            channels_in,
            channels_out,
            expand_ratio: 2,
            kernel: 3,
            stride,
        };
        Self {
            backbone: BackboneConfig::EfficientNetLite(EfficientNetLiteConfig {
                stem_width: 8,
                blocks: vec![
                    block(8, 8, 2),
                    block(8, 12, 2),
                    block(12, 16, 2),
                    block(16, 16, 1),
                    block(16, 24, 2),
                ],
                head_width: None,
                classes: None,
            }),
            d_model: 32,
            heads: 4,
            token_stride: 16,
            query_selection: true,
            queries: 10,
            ..Self::tiny()
        }
    }

    /// The CPU-trainable model: ImageNet EfficientNet-Lite0 (no head) feeding tokens at stride 16
    /// (its 112-channel stride-16 map plus the 320-channel stride-32 map), two-stage query selection
    /// with box refinement, and a narrow transformer sized by measurement on 2 cores (docs/training.md, "The
    /// lite model"): d 128, 8 heads, 3+3 layers, ffn 512, 64 queries (bins hold up to 50 objects),
    /// short side 320 (long 427: 640x480 images at half size).
    pub fn lite() -> Self {
        Self {
            backbone: BackboneConfig::EfficientNetLite(EfficientNetLiteConfig::lite0()),
            d_model: 128,
            heads: 8,
            encoder_layers: 3,
            decoder_layers: 3,
            ffn: 512,
            queries: 64,
            num_classes: 4,
            dropout: 0.1,
            with_rotation: true,
            with_visibility: true,
            visibility_activation: VisibilityActivation::Sigmoid,
            image_short_side: 320,
            image_long_side: 427,
            token_stride: 16,
            query_selection: true,
            rotation_roi_grid: 7,
            polarity_head: false,
            class_on_pixels: false,
            axis_lattice: false,
            deformable_points: 0,
            fine_queries: 0,
            fine_nms_iou: None,
            token_nms_iou: None,
            denoising: DenoisingConfig::default(),
            categories: Vec::new(),
            score_threshold: None,
        }
    }

    /// Why this config cannot build a network, if it cannot (zero sizes, `d_model` not divisible by
    /// `heads` or odd, which the sine encoding needs).
    pub fn validate(&self) -> Result<(), String> {
        match &self.backbone {
            BackboneConfig::ResNet(resnet) => {
                if resnet.stem_width == 0
                    || resnet.expansion == 0
                    || resnet.depths.contains(&0)
                    || resnet.widths.contains(&0)
                {
                    return Err(format!("backbone has a zero size: {resnet:?}"));
                }
            }
            BackboneConfig::EfficientNetLite(net) => {
                let bad = |b: &MbConvConfig| {
                    b.channels_in == 0
                        || b.channels_out == 0
                        || b.expand_ratio == 0
                        || b.kernel == 0
                        || !(1..=2).contains(&b.stride)
                };
                if net.stem_width == 0 || net.blocks.is_empty() || net.blocks.iter().any(bad) {
                    return Err(
                        "EfficientNet-Lite backbone has a zero size or a stride outside 1..2"
                            .to_string(),
                    );
                }
                let chained = net
                    .blocks
                    .windows(2)
                    .all(|w| w[0].channels_out == w[1].channels_in);
                if net.blocks[0].channels_in != net.stem_width || !chained {
                    return Err(
                        "EfficientNet-Lite blocks do not chain (channels in != previous out)"
                            .to_string(),
                    );
                }
            }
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
        match (self.token_stride, &self.backbone) {
            (32, _) => {}
            (16, BackboneConfig::EfficientNetLite(net)) if net.channels_at_stride16().is_some() => {
            }
            (16, _) => {
                return Err("token_stride 16 needs an EfficientNet-Lite backbone".to_string());
            }
            (other, _) => return Err(format!("token_stride {other} is not 16 or 32")),
        }
        if self.query_selection && !self.d_model.is_multiple_of(8) {
            return Err(format!(
                "d_model {} must be a multiple of 8 (query selection's box encoding)",
                self.d_model
            ));
        }
        if self.rotation_roi_grid > 0 {
            let stride8 = match &self.backbone {
                BackboneConfig::EfficientNetLite(net) => net.channels_at_stride(ROI_STRIDE),
                BackboneConfig::ResNet(_) => None,
            };
            if stride8.is_none() || !self.with_rotation {
                return Err(format!(
                    "rotation_roi_grid {} needs the rotation head and an EfficientNet-Lite backbone \
                     with a stride-{ROI_STRIDE} map",
                    self.rotation_roi_grid
                ));
            }
        }
        if self.fine_queries > 0 {
            if self.rotation_roi_grid == 0 || !self.query_selection {
                return Err(
                    "stride-8 proposals (fine_queries) need query selection and the rotation head \
                     on pixels (rotation_roi_grid > 0)"
                        .to_string(),
                );
            }
            if let Some(iou) = self.fine_nms_iou
                && !(iou > 0.0 && iou <= 1.0)
            {
                return Err(format!("fine_nms_iou {iou} is not in (0, 1]"));
            }
            if self.fine_queries >= self.queries {
                return Err(format!(
                    "fine_queries {} must be fewer than the {} queries (the tokens keep the rest)",
                    self.fine_queries, self.queries
                ));
            }
        }
        if self.fine_nms_iou.is_some() && self.fine_queries == 0 {
            return Err("fine_nms_iou needs stride-8 proposals (fine_queries > 0)".to_string());
        }
        if let Some(iou) = self.token_nms_iou {
            if !self.query_selection {
                return Err("token_nms_iou needs query selection".to_string());
            }
            if !(iou > 0.0 && iou <= 1.0) {
                return Err(format!("token_nms_iou {iou} is not in (0, 1]"));
            }
        }
        if self.class_on_pixels && (self.rotation_roi_grid == 0 || !self.query_selection) {
            return Err(
                "the class head on pixels needs the rotation head on pixels (rotation_roi_grid > 0) \
                 and query selection"
                    .to_string(),
            );
        }
        if self.axis_lattice && self.rotation_roi_grid == 0 {
            return Err(
                "the axis lattice needs the rotation head on pixels (rotation_roi_grid > 0)"
                    .to_string(),
            );
        }
        if self.deformable_points > 0 && (self.rotation_roi_grid == 0 || !self.query_selection) {
            return Err(
                "deformable cross-attention needs query selection (its reference boxes) and the \
                 rotation head on pixels (rotation_roi_grid > 0, the stride-8 map it samples)"
                    .to_string(),
            );
        }
        if self.polarity_head && self.rotation_roi_grid == 0 {
            return Err(
                "the polarity head needs the rotation head on pixels (rotation_roi_grid > 0)"
                    .to_string(),
            );
        }
        if !self.denoising.is_off() {
            let dn = &self.denoising;
            if !self.query_selection {
                return Err("query denoising needs query selection (the lite layout)".to_string());
            }
            if !(0.0..=1.0).contains(&dn.label_noise) {
                return Err(format!(
                    "denoising label noise {} is outside [0, 1]",
                    dn.label_noise
                ));
            }
            if !(dn.box_noise.is_finite() && dn.box_noise >= 0.0) {
                return Err(format!(
                    "denoising box noise {} must be a finite number >= 0",
                    dn.box_noise
                ));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} is outside [0, 1)", self.dropout));
        }
        Ok(())
    }
}

/// serde's `skip_serializing_if` for counts that are off at 0.
fn is_zero(n: &usize) -> bool {
    *n == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for config in [
            DetrPoseConfig::r50(),
            DetrPoseConfig::tiny(),
            DetrPoseConfig::lite(),
        ] {
            config.validate().expect("preset is valid");
            let json = serde_json::to_string(&config).expect("serialises");
            let back: DetrPoseConfig = serde_json::from_str(&json).expect("parses");
            assert_eq!(back, config);
        }
        assert_eq!(DetrPoseConfig::r50().backbone.out_channels(), 2048);
        assert_eq!(DetrPoseConfig::tiny().backbone.out_channels(), 256);
        assert_eq!(DetrPoseConfig::lite().backbone.out_channels(), 320);
        assert_eq!(
            EfficientNetLiteConfig::lite0().channels_at_stride16(),
            Some(112)
        );
        assert_eq!(
            EfficientNetLiteConfig::lite0_classifier().out_channels(),
            1280
        );
    }

    #[test]
    fn validate_rejects_indivisible_heads() {
        let mut config = DetrPoseConfig::tiny();
        config.heads = 7;
        assert!(config.validate().unwrap_err().contains("not divisible"));
    }

    #[test]
    fn token_suppression_needs_query_selection_and_an_iou_in_range() {
        let with = |base: DetrPoseConfig, iou| DetrPoseConfig {
            token_nms_iou: Some(iou),
            ..base
        };
        with(DetrPoseConfig::lite(), 0.7).validate().expect("valid");
        with(DetrPoseConfig::lite(), 1.0)
            .validate()
            .expect("1 suppresses only exact repeats");
        for bad in [0.0, 1.5, f32::NAN] {
            let reason = with(DetrPoseConfig::lite(), bad).validate().unwrap_err();
            assert!(reason.contains("token_nms_iou"), "{reason}");
        }
        let reason = with(DetrPoseConfig::r50(), 0.7).validate().unwrap_err();
        assert!(reason.contains("needs query selection"), "{reason}");
        // Written only when set: older files and their readers see the same JSON.
        let plain = serde_json::to_string(&DetrPoseConfig::lite()).expect("serialises");
        assert!(!plain.contains("token_nms_iou"));
        let json = serde_json::to_string(&with(DetrPoseConfig::lite(), 0.6)).expect("serialises");
        let back: DetrPoseConfig = serde_json::from_str(&json).expect("parses");
        assert_eq!(back.token_nms_iou, Some(0.6));
    }
}
