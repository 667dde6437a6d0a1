//! Reading a Hugging Face `DetrForObjectDetection`: a folder (config.json + model.safetensors) or the
//! model.safetensors alone. The backbone naming (timm or transformers' ResNet) is told by the keys;
//! the attention head count comes from config.json when there is one.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use burn::tensor::DType;
use safetensors::{Dtype, SafeTensors};

use super::keys::Naming;
use super::{Source, SourceTensor, floats_from_bytes};
use crate::error::ModelError;

/// Key present only with transformers' own ResNet backbone (`use_timm_backbone=False`).
const NO_TIMM_STEM: &str = "model.backbone.conv_encoder.model.embedder.embedder.convolution.weight";

/// Reads a Hugging Face folder or model.safetensors: (tensors, naming, heads from config.json).
pub fn read(path: &Path) -> Result<(Source, Naming, Option<usize>), ModelError> {
    let (weights, heads) = if path.is_dir() {
        let config_path = path.join("config.json");
        let weights = path.join("model.safetensors");
        if !weights.is_file() {
            return Err(ModelError::NotACheckpoint {
                path: path.to_path_buf(),
                reason: "folder without model.safetensors".to_string(),
            });
        }
        (weights, read_heads(&config_path)?)
    } else {
        (path.to_path_buf(), None)
    };
    let source = read_safetensors(&weights)?;
    let naming = if source.tensors.contains_key(NO_TIMM_STEM) {
        Naming::HuggingFaceNoTimm
    } else {
        Naming::HuggingFaceTimm
    };
    Ok((source, naming, heads))
}

/// `encoder_attention_heads` of a config.json (an error if the decoder's differs: one count is built).
fn read_heads(config_path: &PathBuf) -> Result<Option<usize>, ModelError> {
    let text = match std::fs::read_to_string(config_path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(ModelError::Io {
                path: config_path.clone(),
                error: source,
            });
        }
    };
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| ModelError::Config {
            path: config_path.clone(),
            error: source,
        })?;
    let get = |k: &str| json.get(k).and_then(|v| v.as_u64()).map(|v| v as usize);
    let (encoder, decoder) = (
        get("encoder_attention_heads"),
        get("decoder_attention_heads"),
    );
    if let (Some(e), Some(d)) = (encoder, decoder)
        && e != d
    {
        return Err(ModelError::Architecture {
            path: config_path.clone(),
            reason: format!("encoder ({e}) and decoder ({d}) head counts differ"),
        });
    }
    Ok(encoder.or(decoder))
}

/// Every float tensor of a safetensors file, as f32.
pub fn read_safetensors(path: &Path) -> Result<Source, ModelError> {
    read_safetensors_with_metadata(path).map(|(source, _)| source)
}

/// Every float tensor of a safetensors file, as f32, and the file's string metadata.
pub fn read_safetensors_with_metadata(
    path: &Path,
) -> Result<(Source, HashMap<String, String>), ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        error: source,
    })?;
    parse_safetensors(&bytes, path)
}

/// [`read_safetensors_with_metadata`] of a file's bytes; `path` names it in errors.
pub fn parse_safetensors(
    bytes: &[u8],
    path: &Path,
) -> Result<(Source, HashMap<String, String>), ModelError> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason: format!("bad safetensors file: {e}"),
    })?;
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!("bad safetensors header: {e}"),
        })?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let mut tensors = BTreeMap::new();
    for (key, view) in file.tensors() {
        let dtype = match view.dtype() {
            Dtype::F32 => DType::F32,
            Dtype::F64 => DType::F64,
            Dtype::F16 => DType::F16,
            Dtype::BF16 => DType::BF16,
            other => {
                return Err(ModelError::DType {
                    path: path.to_path_buf(),
                    key,
                    dtype: format!("{other:?}"),
                });
            }
        };
        let data = floats_from_bytes(view.data(), dtype).unwrap_or_default();
        tensors.insert(
            key,
            SourceTensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    let source = Source {
        path: path.to_path_buf(),
        tensors,
    };
    Ok((source, metadata))
}
