//! The one table of checkpoint key names: for every parameter path of [`crate::nn::detr::DetrPose`] (burn's
//! module path, which is also our own checkpoint's key), the key and layout it has in each foreign
//! checkpoint kind.
//!
//! Our paths keep DETR's names (`backbone.layer1.0.conv1.weight`, `transformer.decoder.norm.gamma`,
//! `class_embed.weight`); what differs per kind:
//! - official facebookresearch/detr `.pth`: backbone under `backbone.0.body.`, `downsample.0/1`,
//!   attention q/k/v stacked in `in_proj_weight` `[3 d, d]` / `in_proj_bias` `[3 d]`, `out_proj`;
//! - Hugging Face `DetrForObjectDetection`: `model.` prefix, `q_proj/k_proj/v_proj/out_proj`,
//!   `encoder_attn`, `fc1/fc2`, `*_layer_norm`, `class_labels_classifier`, `bbox_predictor`, and the
//!   backbone under `model.backbone.conv_encoder.model.` in timm names (= torchvision's) or, with
//!   `use_timm_backbone=False`, transformers' ResNet names (`embedder.embedder.convolution`,
//!   `encoder.stages.S.layers.I.layer.K.convolution`, `shortcut`);
//! - every PyTorch Linear weight is `[out, in]`, burn's `[in, out]`; LayerNorm `weight/bias` are
//!   burn's `gamma/beta`.
//!
//! The rotation and visibility heads exist only in our own checkpoints.

/// A checkpoint's naming scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    /// Our own checkpoint: burn's module paths, burn's layouts.
    Own,
    /// facebookresearch/detr `.pth` state dict.
    Official,
    /// Hugging Face `DetrForObjectDetection` with a timm backbone (`use_timm_backbone=True`).
    HuggingFaceTimm,
    /// Hugging Face `DetrForObjectDetection` with a transformers ResNet backbone (`no_timm`).
    HuggingFaceNoTimm,
}

/// How a stored tensor becomes the parameter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Same shape and element order.
    Same,
    /// PyTorch Linear weight `[out, in]` -> burn `[in, out]`.
    Transposed,
    /// One third of an `in_proj` tensor: part 0 = query, 1 = key, 2 = value (rows of the `[3 d, d]`
    /// weight, then transposed; or elements of the `[3 d]` bias).
    InProj(usize),
}

/// Where a parameter lives in a checkpoint.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SourceRef {
    /// The key in the file.
    pub key: String,
    /// How to turn it into the parameter.
    pub layout: Layout,
}

/// Prefix of the backbone in Hugging Face files.
const HF_BACKBONE: &str = "model.backbone.conv_encoder.model.";

/// The key (and layout) of our parameter `path` (of tensor rank `rank`) in a file named by `naming`;
/// `None` where that kind of file has no such tensor (the pose heads in DETR files).
pub fn source_ref(naming: Naming, path: &str, rank: usize) -> Option<SourceRef> {
    if naming == Naming::Own {
        return Some(SourceRef {
            key: path.to_string(),
            layout: Layout::Same,
        });
    }
    if path.starts_with("rotation_head.")
        || path.starts_with("visibility_head.")
        || path.starts_with("denoising_labels.")
    {
        return None;
    }
    // Every rank-2 parameter but the query embedding is a Linear weight.
    let linear = rank == 2 && path != "query_embed.weight";
    let transposed = if linear {
        Layout::Transposed
    } else {
        Layout::Same
    };
    if let Some(rest) = path.strip_prefix("backbone.") {
        let key = match naming {
            Naming::Official => format!("backbone.0.body.{}", torchvision_resnet(rest)),
            Naming::HuggingFaceTimm => format!("{HF_BACKBONE}{}", torchvision_resnet(rest)),
            _ => format!("{HF_BACKBONE}{}", transformers_resnet(rest)?),
        };
        return Some(SourceRef {
            key,
            layout: Layout::Same,
        });
    }
    let segments: Vec<&str> = path.split('.').collect();
    let (key, layout) = match naming {
        Naming::Official => official(&segments, transposed)?,
        _ => hugging_face(&segments, transposed)?,
    };
    Some(SourceRef { key, layout })
}

/// `layer1.0.downsample.conv.weight` -> `layer1.0.downsample.0.weight` (bn -> `.1`).
fn torchvision_resnet(rest: &str) -> String {
    rest.replace(".downsample.conv.", ".downsample.0.")
        .replace(".downsample.bn.", ".downsample.1.")
}

/// torchvision names -> transformers' `ResNetModel` names.
fn transformers_resnet(rest: &str) -> Option<String> {
    let parts: Vec<&str> = rest.split('.').collect();
    match parts.as_slice() {
        ["conv1", p] => Some(format!("embedder.embedder.convolution.{p}")),
        ["bn1", p] => Some(format!("embedder.embedder.normalization.{p}")),
        [layer, block, module, tail @ ..] => {
            let stage: usize = layer.strip_prefix("layer")?.parse().ok()?;
            let prefix = format!("encoder.stages.{}.layers.{block}", stage.checked_sub(1)?);
            let sub = match (*module, tail) {
                ("downsample", ["conv", p]) => format!("shortcut.convolution.{p}"),
                ("downsample", ["bn", p]) => format!("shortcut.normalization.{p}"),
                (m, [p]) if m.starts_with("conv") => {
                    let k: usize = m.strip_prefix("conv")?.parse().ok()?;
                    format!("layer.{}.convolution.{p}", k.checked_sub(1)?)
                }
                (m, [p]) if m.starts_with("bn") => {
                    let k: usize = m.strip_prefix("bn")?.parse().ok()?;
                    format!("layer.{}.normalization.{p}", k.checked_sub(1)?)
                }
                _ => return None,
            };
            Some(format!("{prefix}.{sub}"))
        }
        _ => None,
    }
}

/// LayerNorm parameter names: burn `gamma/beta`, PyTorch `weight/bias`.
fn torch_param(p: &str) -> &str {
    match p {
        "gamma" => "weight",
        "beta" => "bias",
        other => other,
    }
}

fn official(segments: &[&str], transposed: Layout) -> Option<(String, Layout)> {
    // Attention projections: [.., self_attn|multihead_attn, query|key|value|output, weight|bias].
    if let [head @ .., attn, proj, p] = segments
        && (*attn == "self_attn" || *attn == "multihead_attn")
    {
        let base = format!("{}.{attn}", head.join("."));
        let part = match *proj {
            "query" => 0,
            "key" => 1,
            "value" => 2,
            "output" => return Some((format!("{base}.out_proj.{p}"), transposed)),
            _ => return None,
        };
        return Some((format!("{base}.in_proj_{p}"), Layout::InProj(part)));
    }
    let (last, head) = segments.split_last()?;
    Some((
        format!("{}.{}", head.join("."), torch_param(last)),
        transposed,
    ))
}

fn hugging_face(segments: &[&str], transposed: Layout) -> Option<(String, Layout)> {
    let key = match segments {
        ["input_proj", p] => format!("model.input_projection.{p}"),
        ["query_embed", p] => format!("model.query_position_embeddings.{p}"),
        ["class_embed", p] => format!("class_labels_classifier.{p}"),
        ["bbox_embed", "layers", i, p] => format!("bbox_predictor.layers.{i}.{p}"),
        ["transformer", "decoder", "norm", p] => {
            format!("model.decoder.layernorm.{}", torch_param(p))
        }
        ["transformer", stack, "layers", i, module @ .., p] => {
            let decoder = *stack == "decoder";
            let module = match module {
                ["self_attn", proj] => format!("self_attn.{}", hf_proj(proj)?),
                ["multihead_attn", proj] => format!("encoder_attn.{}", hf_proj(proj)?),
                ["linear1"] => "fc1".to_string(),
                ["linear2"] => "fc2".to_string(),
                ["norm1"] => "self_attn_layer_norm".to_string(),
                ["norm2"] if decoder => "encoder_attn_layer_norm".to_string(),
                ["norm2"] | ["norm3"] => "final_layer_norm".to_string(),
                _ => return None,
            };
            format!("model.{stack}.layers.{i}.{module}.{}", torch_param(p))
        }
        _ => return None,
    };
    Some((key, transposed))
}

fn hf_proj(proj: &str) -> Option<&'static str> {
    Some(match proj {
        "query" => "q_proj",
        "key" => "k_proj",
        "value" => "v_proj",
        "output" => "out_proj",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(naming: Naming, path: &str, rank: usize) -> (String, Layout) {
        let r = source_ref(naming, path, rank).expect("mapped");
        (r.key, r.layout)
    }

    #[test]
    fn official_names_match_the_reference_key_list() {
        use Layout::*;
        use Naming::Official as O;
        let cases = [
            (
                "backbone.conv1.weight",
                4,
                "backbone.0.body.conv1.weight",
                Same,
            ),
            (
                "backbone.layer2.0.downsample.bn.running_var",
                1,
                "backbone.0.body.layer2.0.downsample.1.running_var",
                Same,
            ),
            (
                "transformer.encoder.layers.3.self_attn.key.weight",
                2,
                "transformer.encoder.layers.3.self_attn.in_proj_weight",
                InProj(1),
            ),
            (
                "transformer.decoder.layers.0.multihead_attn.value.bias",
                1,
                "transformer.decoder.layers.0.multihead_attn.in_proj_bias",
                InProj(2),
            ),
            (
                "transformer.decoder.layers.5.self_attn.output.weight",
                2,
                "transformer.decoder.layers.5.self_attn.out_proj.weight",
                Transposed,
            ),
            (
                "transformer.decoder.norm.gamma",
                1,
                "transformer.decoder.norm.weight",
                Same,
            ),
            ("query_embed.weight", 2, "query_embed.weight", Same),
            (
                "bbox_embed.layers.2.weight",
                2,
                "bbox_embed.layers.2.weight",
                Transposed,
            ),
        ];
        let listed = include_str!("../../../tests/fixtures/detr-r50-state-dict-keys.tsv");
        for (path, rank, want, layout) in cases {
            assert_eq!(key(O, path, rank), (want.to_string(), layout), "{path}");
            assert!(
                listed.lines().any(|l| l.split('\t').next() == Some(want)),
                "{want} is not in the official key list"
            );
        }
        assert_eq!(source_ref(O, "rotation_head.layers.0.weight", 2), None);
    }

    #[test]
    fn hugging_face_names() {
        use Naming::*;
        assert_eq!(
            key(HuggingFaceNoTimm, "backbone.layer3.1.bn2.running_mean", 1).0,
            "model.backbone.conv_encoder.model.encoder.stages.2.layers.1.layer.1.normalization.running_mean"
        );
        assert_eq!(
            key(
                HuggingFaceNoTimm,
                "backbone.layer1.0.downsample.conv.weight",
                4
            )
            .0,
            "model.backbone.conv_encoder.model.encoder.stages.0.layers.0.shortcut.convolution.weight"
        );
        assert_eq!(
            key(
                HuggingFaceTimm,
                "backbone.layer1.0.downsample.conv.weight",
                4
            )
            .0,
            "model.backbone.conv_encoder.model.layer1.0.downsample.0.weight"
        );
        assert_eq!(
            key(
                HuggingFaceTimm,
                "transformer.decoder.layers.1.norm2.beta",
                1
            )
            .0,
            "model.decoder.layers.1.encoder_attn_layer_norm.bias"
        );
        assert_eq!(
            key(
                HuggingFaceTimm,
                "transformer.encoder.layers.1.norm2.gamma",
                1
            )
            .0,
            "model.encoder.layers.1.final_layer_norm.weight"
        );
        assert_eq!(
            key(
                HuggingFaceTimm,
                "transformer.decoder.layers.0.multihead_attn.query.weight",
                2
            ),
            (
                "model.decoder.layers.0.encoder_attn.q_proj.weight".to_string(),
                Layout::Transposed
            )
        );
        assert_eq!(
            key(HuggingFaceTimm, "class_embed.bias", 1).0,
            "class_labels_classifier.bias"
        );
    }
}
