//! The model crate's error type: every variant names the file and the problem, so the cli prints one
//! line (`{path}: ...`) and exits non-zero.

use std::path::PathBuf;

/// What went wrong while loading, importing or saving weights.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error (in the message, not chained, so it prints once).
        error: std::io::Error,
    },
    /// The file is none of the checkpoint kinds (or is corrupt / truncated).
    #[error("{path}: not a checkpoint: {reason}")]
    NotACheckpoint {
        /// The file.
        path: PathBuf,
        /// Why it was rejected (e.g. "safetensors header truncated").
        reason: String,
    },
    /// A tensor the model needs is not in the file.
    #[error("{path}: no tensor `{key}` (needed for `{target}`)")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The key looked up in the file.
        key: String,
        /// The model parameter it would fill.
        target: String,
    },
    /// A tensor has another shape than the model's parameter.
    #[error("{path}: tensor `{key}` has shape {found:?}, the model expects {expected:?}")]
    Shape {
        /// The file.
        path: PathBuf,
        /// The key in the file.
        key: String,
        /// The shape the model needs (in the file's layout).
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor is stored in a dtype the importer does not read.
    #[error("{path}: tensor `{key}` has dtype {dtype}, expected a float type")]
    DType {
        /// The file.
        path: PathBuf,
        /// The key in the file.
        key: String,
        /// The dtype found.
        dtype: String,
    },
    /// A tensor holds NaN or infinite values (a diverged run, or a damaged file): refused at load,
    /// since such a network answers "nothing found" or nonsense without any other sign.
    #[error(
        "{path}: tensor `{key}` holds {count} non-finite value(s) (NaN or infinity), the first at \
         flat index {first}: the weights are damaged or come from a diverged training run"
    )]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The key in the file.
        key: String,
        /// How many of its values are not finite.
        count: usize,
        /// Flat (row-major) index of the first.
        first: usize,
    },
    /// The architecture could not be inferred from the file, or the config is invalid.
    #[error("{path}: {reason}")]
    Architecture {
        /// The file.
        path: PathBuf,
        /// What is inconsistent (e.g. "d_model 250 is not divisible by 8 heads").
        reason: String,
    },
    /// The config stored in (or beside) the checkpoint is not valid JSON for [`crate::config::DetrPoseConfig`].
    #[error("{path}: bad config: {error}")]
    Config {
        /// The file.
        path: PathBuf,
        /// The JSON error (in the message, not chained, so it prints once).
        error: serde_json::Error,
    },
    /// A model whose batch norms were folded into the convolutions cannot be saved as a checkpoint.
    #[error("{path}: cannot save a model whose batch norms are folded (inference-only)")]
    Folded {
        /// The file that was to be written.
        path: PathBuf,
    },
    /// The ImageNet weights a `lite` model starts from were not found.
    #[error(
        "{path}: EfficientNet-Lite0 ImageNet weights not found; run `bash scripts/get_efficientnet_lite0.sh` \
         or set DETR_POSE_LITE0_WEIGHTS to the file"
    )]
    BackboneWeightsMissing {
        /// Where they were looked for.
        path: PathBuf,
    },
}
