//! Reading the official facebookresearch/detr `.pth` (a pickled dict whose `model` entry is the state
//! dict; a bare state dict is accepted too) into f32 tensors, via burn-store's PyTorch reader.

use std::collections::BTreeMap;
use std::path::Path;

use burn::store::pytorch_reader::{DType as TorchDType, PytorchReader};
use burn::tensor::DType;

use super::{Source, SourceTensor, floats_from_bytes};
use crate::error::ModelError;

/// All tensors of a `.pth` by state-dict key, as f32.
pub fn read_pth(path: &Path) -> Result<Source, ModelError> {
    let not_pth = |reason: String| ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason,
    };
    let reader = match PytorchReader::with_top_level_key(path, "model") {
        Ok(reader) => reader,
        Err(with_key) => PytorchReader::new(path)
            .map_err(|e| not_pth(format!("unreadable PyTorch file ({with_key}; {e})")))?,
    };
    let mut tensors = BTreeMap::new();
    for (key, tensor) in reader.into_tensors() {
        let dtype = match tensor.dtype() {
            TorchDType::F32 => DType::F32,
            TorchDType::F64 => DType::F64,
            TorchDType::F16 => DType::F16,
            TorchDType::BF16 => DType::BF16,
            // Integer buffers (e.g. BatchNorm's num_batches_tracked) are not weights: skipped.
            _ => continue,
        };
        let bytes = tensor
            .read()
            .map_err(|e| not_pth(format!("tensor `{key}`: {e}")))?;
        let data = floats_from_bytes(&bytes, dtype).ok_or_else(|| ModelError::DType {
            path: path.to_path_buf(),
            key: key.clone(),
            dtype: format!("{dtype:?}"),
        })?;
        let shape = tensor.shape().to_vec();
        if data.len() != shape.iter().product::<usize>() {
            return Err(not_pth(format!("tensor `{key}` is truncated")));
        }
        tensors.insert(key, SourceTensor { shape, data });
    }
    if tensors.is_empty() {
        return Err(not_pth("no float tensors in the state dict".to_string()));
    }
    Ok(Source {
        path: path.to_path_buf(),
        tensors,
    })
}
