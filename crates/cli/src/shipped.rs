//! The model that ships inside the binary: models/lite/detr-pose-lite.safetensors (the `lite`
//! preset trained by scripts/train_lite_cpu.sh, stored in f32; its card is models/lite/README.md).
//! `predict`, `eval`, `pose3d` and `demo` use it when `--weights` is not given, so one `cargo run`
//! on a fresh machine has a model without a download.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::detr::DetrPose;
use detr_pose_model::error::ModelError;
use detr_pose_model::import::{LoadReport, LoadRequest, load_own_bytes};

/// Where the embedded model lives in the repository (and how errors and reports name it).
pub const SHIPPED_PATH: &str = "models/lite/detr-pose-lite.safetensors";

/// The checkpoint's bytes, embedded at build time.
static SHIPPED: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/lite/detr-pose-lite.safetensors"
));

/// The weights a command runs: the file the user named, or the embedded model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Weights {
    /// A checkpoint of any kind `forward` reads.
    File(PathBuf),
    /// The embedded `lite` model.
    Shipped,
}

impl Weights {
    /// `--weights` if given, else the shipped model.
    pub fn or_shipped(flag: Option<&Path>) -> Self {
        flag.map_or(Self::Shipped, |p| Self::File(p.to_path_buf()))
    }

    /// How to name these weights in messages and reports.
    pub fn display_name(&self) -> String {
        match self {
            Self::File(path) => path.display().to_string(),
            Self::Shipped => format!("{SHIPPED_PATH} (shipped)"),
        }
    }

    /// The file (for the shipped model, its place in the repository).
    pub fn path(&self) -> PathBuf {
        match self {
            Self::File(path) => path.clone(),
            Self::Shipped => PathBuf::from(SHIPPED_PATH),
        }
    }
}

/// Loads the embedded model onto `device`.
pub fn load_shipped(
    request: &LoadRequest,
    device: &Device,
) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
    load_own_bytes(SHIPPED, Path::new(SHIPPED_PATH), request, device)
}
