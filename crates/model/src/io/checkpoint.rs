//! The project's checkpoint: one safetensors file holding every parameter of [`DetrPose`] (frozen
//! batch-norm statistics included) under its burn module path, f32 (or, for shipping, f16:
//! [`Storage::F16`]) in burn's layout, with the
//! [`DetrPoseConfig`] as JSON in the metadata (`format` = [`FORMAT`], `config` = the JSON). It loads back
//! bit-exact. Written atomically (temporary file + rename).

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use burn::store::ModuleSnapshot;
use burn::tensor::DType;
use safetensors::tensor::TensorView;

use crate::config::DetrPoseConfig;
use crate::error::ModelError;
use crate::io::import::Source;
use crate::io::import::huggingface::parse_safetensors;
use crate::nn::detr::DetrPose;

/// The metadata `format` value marking our checkpoints.
pub const FORMAT: &str = "detr-pose-checkpoint-v1";
/// Metadata key of the format marker.
const FORMAT_KEY: &str = "format";
/// Metadata key of the config JSON.
const CONFIG_KEY: &str = "config";

/// How the parameters are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Storage {
    /// f32, loads back bit-exact (training checkpoints).
    #[default]
    F32,
    /// f16 (round to nearest): half the size, for a shipped model; loads back as f32.
    F16,
}

/// Writes `model` and `config` to `path` in f32 (tmp file + rename, so a crash leaves no partial
/// file). A model whose batch norms are folded is refused ([`ModelError::Folded`]).
pub fn save_checkpoint(
    model: &DetrPose,
    config: &DetrPoseConfig,
    path: &Path,
) -> Result<(), ModelError> {
    save_checkpoint_as(model, config, path, Storage::F32)
}

/// [`save_checkpoint`] with the parameters stored as `storage`.
pub fn save_checkpoint_as(
    model: &DetrPose,
    config: &DetrPoseConfig,
    path: &Path,
    storage: Storage,
) -> Result<(), ModelError> {
    if model.is_folded() {
        return Err(ModelError::Folded {
            path: path.to_path_buf(),
        });
    }
    let mut stored: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for tensor in model.collect(None, None, true) {
        if tensor.dtype != DType::F32 {
            return Err(ModelError::DType {
                path: path.to_path_buf(),
                key: tensor.name.clone(),
                dtype: format!("{:?}", tensor.dtype),
            });
        }
        let shape = tensor.shape.as_slice().to_vec();
        let name = tensor.name.clone();
        let bytes = tensor.to_bytes().map_err(|e| ModelError::Architecture {
            path: path.to_path_buf(),
            reason: format!("reading parameter `{name}`: {e}"),
        })?;
        let bytes = match storage {
            Storage::F32 => bytes.to_vec(),
            Storage::F16 => bytes
                .chunks_exact(4)
                .flat_map(|c| {
                    let value = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    burn::tensor::f16::from_f32(value).to_bits().to_le_bytes()
                })
                .collect(),
        };
        stored.push((name, shape, bytes));
    }
    let dtype = match storage {
        Storage::F32 => safetensors::Dtype::F32,
        Storage::F16 => safetensors::Dtype::F16,
    };
    let views = stored
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(dtype, shape.clone(), bytes).map(|view| (name.clone(), view))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| ModelError::Architecture {
            path: path.to_path_buf(),
            reason: format!("building the safetensors view: {e}"),
        })?;
    let json = serde_json::to_string(config).map_err(|source| ModelError::Config {
        path: path.to_path_buf(),
        error: source,
    })?;
    let metadata = HashMap::from([
        (FORMAT_KEY.to_string(), FORMAT.to_string()),
        (CONFIG_KEY.to_string(), json),
    ]);
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| e.to_string())
        .and_then(canonical_header)
        .map_err(|reason| ModelError::Architecture {
            path: path.to_path_buf(),
            reason: format!("serialising: {reason}"),
        })?;
    detr_pose_fsio::write_atomic(path, &bytes).map_err(|e| ModelError::Io {
        path: e.path,
        error: e.source,
    })
}

/// The checkpoint `bytes` (read from `src`, which names it in errors) with its config replaced by
/// `config`: the tensors' bytes are kept unchanged (the data section is not touched, only the
/// header's metadata), so the weights load back bit for bit.
///
/// # Errors
/// [`ModelError::NotACheckpoint`] when `bytes` is not one of ours (`format` marker),
/// [`ModelError::Architecture`] when `config` describes another network than the file's (only the
/// score threshold and the proposals' suppression, `fine_nms_iou` and `token_nms_iou`, which no
/// tensor depends on, may change).
pub fn with_config(
    bytes: &[u8],
    src: &Path,
    config: &DetrPoseConfig,
) -> Result<Vec<u8>, ModelError> {
    let old = read_checkpoint_config(bytes, src)?;
    let same_network = |c: &DetrPoseConfig| DetrPoseConfig {
        score_threshold: None,
        fine_nms_iou: None,
        token_nms_iou: None,
        ..c.clone()
    };
    if same_network(&old) != same_network(config) {
        return Err(ModelError::Architecture {
            path: src.to_path_buf(),
            reason: "the new config describes another network than the file's; only the score \
                     threshold, fine_nms_iou and token_nms_iou may change"
                .to_string(),
        });
    }
    let json = serde_json::to_string(config).map_err(|source| ModelError::Config {
        path: src.to_path_buf(),
        error: source,
    })?;
    let not_ours = |reason| ModelError::NotACheckpoint {
        path: src.to_path_buf(),
        reason,
    };
    let (mut header, data) = split_header(bytes).map_err(not_ours)?;
    header
        .get_mut("__metadata__")
        .and_then(serde_json::Value::as_object_mut)
        .ok_or_else(|| not_ours("no metadata in the header".to_string()))?
        .insert(CONFIG_KEY.to_string(), serde_json::Value::String(json));
    with_header(header, data).map_err(not_ours)
}

/// A serialised safetensors file with its JSON header's keys sorted (the tensors' entries and the
/// metadata's): `safetensors::serialize` takes the metadata as a `HashMap`, whose order changes
/// from one process to the next, so the same weights gave different bytes.
fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>, String> {
    let (header, data) = split_header(&bytes)?;
    with_header(header, data)
}

/// A safetensors file's JSON header and its data section.
fn split_header(bytes: &[u8]) -> Result<(serde_json::Value, &[u8]), String> {
    let length = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("eight bytes")) as usize)
        .ok_or("no header length")?;
    let header = bytes.get(8..8 + length).ok_or("header past the end")?;
    let value = serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    Ok((value, &bytes[8 + length..]))
}

/// A safetensors file of `header` (its keys sorted at every depth, padded with spaces to a multiple
/// of 8 bytes, as the format recommends) and the data section `data` (unchanged: its offsets are
/// relative to it).
fn with_header(header: serde_json::Value, data: &[u8]) -> Result<Vec<u8>, String> {
    let mut json = serde_json::to_vec(&sorted(header)).map_err(|e| format!("header: {e}"))?;
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + json.len() + data.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(data);
    Ok(out)
}

/// `value` with every object's keys in sorted order, at every depth.
fn sorted(value: serde_json::Value) -> serde_json::Value {
    match value {
        serde_json::Value::Object(map) => {
            let ordered: std::collections::BTreeMap<String, serde_json::Value> =
                map.into_iter().map(|(k, v)| (k, sorted(v))).collect();
            serde_json::Value::Object(ordered.into_iter().collect())
        }
        serde_json::Value::Array(items) => {
            serde_json::Value::Array(items.into_iter().map(sorted).collect())
        }
        other => other,
    }
}

/// Whether `path` is a safetensors file with our `format` marker (reads the header only).
pub fn is_own_checkpoint(path: &Path) -> Result<bool, ModelError> {
    let io = |source| ModelError::Io {
        path: path.to_path_buf(),
        error: source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(io)?;
    let len = u64::from_le_bytes(len);
    let file_len = file.metadata().map_err(io)?.len();
    if len > 100_000_000 || len + 8 > file_len {
        return Err(ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!(
                "safetensors header of {len} bytes does not fit a {file_len}-byte file"
            ),
        });
    }
    let mut header = vec![0u8; len as usize];
    file.read_exact(&mut header).map_err(io)?;
    let Ok(json) = serde_json::from_slice::<serde_json::Value>(&header) else {
        return Ok(false);
    };
    let format = json
        .get("__metadata__")
        .and_then(|m| m.get(FORMAT_KEY))
        .and_then(|f| f.as_str());
    Ok(format == Some(FORMAT))
}

/// Reads our checkpoint: its tensors (burn paths and layouts) and its config.
pub fn read_checkpoint(path: &Path) -> Result<(Source, DetrPoseConfig), ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        error: source,
    })?;
    read_checkpoint_bytes(&bytes, path)
}

/// [`read_checkpoint`] of a file's bytes (an embedded model); `path` names it in errors.
pub fn read_checkpoint_bytes(
    bytes: &[u8],
    path: &Path,
) -> Result<(Source, DetrPoseConfig), ModelError> {
    let (source, metadata) = parse_safetensors(bytes, path)?;
    Ok((source, config_from_metadata(&metadata, path)?))
}

/// The config of the checkpoint `bytes` (`path` names it in errors), from the header alone: the
/// tensors are neither read nor checked.
pub fn read_checkpoint_config(bytes: &[u8], path: &Path) -> Result<DetrPoseConfig, ModelError> {
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!("bad safetensors header: {e}"),
        })?;
    config_from_metadata(&header.metadata().clone().unwrap_or_default(), path)
}

/// Our checkpoint's config from a safetensors file's metadata: the `format` marker, then the
/// config JSON.
fn config_from_metadata(
    metadata: &HashMap<String, String>,
    path: &Path,
) -> Result<DetrPoseConfig, ModelError> {
    if metadata.get(FORMAT_KEY).map(String::as_str) != Some(FORMAT) {
        return Err(ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!("safetensors without the `{FORMAT}` marker"),
        });
    }
    let json = metadata
        .get(CONFIG_KEY)
        .ok_or_else(|| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: "no config in the metadata".to_string(),
        })?;
    serde_json::from_str(json).map_err(|source| ModelError::Config {
        path: path.to_path_buf(),
        error: source,
    })
}
