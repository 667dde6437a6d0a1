//! The weights a [`crate::Predictor`] runs: a checkpoint file of any kind the model crate reads (this
//! project's safetensors with its config, the official DETR `.pth`, a Hugging Face DETR folder or
//! `model.safetensors`), or the model that ships inside the binary: models/lite/detr-pose-lite.safetensors,
//! the `lite` preset trained by scripts/train_lite_cpu.sh, stored in f32 (its card is
//! models/lite/README.md), so that a fresh machine has a model without a download.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::error::ModelError;
use detr_pose_model::io::import::{LoadReport, LoadRequest, load_model, load_own_bytes};
use detr_pose_model::nn::detr::DetrPose;
use sha2::{Digest, Sha256};

/// Where the embedded model lives in the repository (and how errors and reports name it).
pub const SHIPPED_PATH: &str = "models/lite/detr-pose-lite.safetensors";

/// The checkpoint's bytes, embedded at build time.
static SHIPPED: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/lite/detr-pose-lite.safetensors"
));

/// The weights to run: a file the user named, or the embedded model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Weights {
    /// A checkpoint of any kind the model crate reads.
    File(PathBuf),
    /// The embedded `lite` model.
    Shipped,
}

impl Weights {
    /// The file if one is named, else the shipped model.
    pub fn or_shipped(file: Option<&Path>) -> Self {
        file.map_or(Self::Shipped, |p| Self::File(p.to_path_buf()))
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

    /// The SHA-256 of the checkpoint's bytes, lower-case hex: the file, a folder's
    /// `model.safetensors`, or the embedded model. What a service reports as its model id.
    pub fn sha256(&self) -> Result<String, ModelError> {
        let digest = Sha256::digest(self.bytes()?);
        Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
    }

    /// The file's bytes (a Hugging Face folder's `model.safetensors`), or the embedded model's.
    pub fn bytes(&self) -> Result<std::borrow::Cow<'static, [u8]>, ModelError> {
        match self {
            Self::Shipped => Ok(std::borrow::Cow::Borrowed(SHIPPED)),
            Self::File(path) => {
                let file = if path.is_dir() {
                    path.join("model.safetensors")
                } else {
                    path.clone()
                };
                std::fs::read(&file)
                    .map(std::borrow::Cow::Owned)
                    .map_err(|error| ModelError::Io { path: file, error })
            }
        }
    }

    /// Loads the weights onto `device` as they are (batch norms unfolded, f32): for training and
    /// export as much as for inference.
    pub fn load(
        &self,
        request: &LoadRequest,
        device: &Device,
    ) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
        match self {
            Self::File(path) => load_model(path, request, device),
            Self::Shipped => load_own_bytes(SHIPPED, Path::new(SHIPPED_PATH), request, device),
        }
    }

    /// Loads the weights for inference: batch norms folded, and the parameters cast to the float
    /// type `device` computes in (a no-op on an f32 device).
    pub fn load_for_inference(
        &self,
        device: &Device,
    ) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
        let (model, config, report) = self.load(&LoadRequest::default(), device)?;
        let model = model
            .fold_batch_norm()
            .cast_parameters(device.settings().float_dtype);
        Ok((model, config, report))
    }
}

/// One line (and up to two more) describing a load: kind, tensors loaded, initialised, unused.
pub fn describe_load(weights: &Weights, report: &LoadReport) -> String {
    let mut text = format!(
        "{}: {} checkpoint, {} tensors loaded, {} initialised, {} unused",
        weights.display_name(),
        report
            .kind
            .map(|k| format!("{k:?}"))
            .unwrap_or_else(|| "unknown".into()),
        report.loaded.len(),
        report.initialised.len(),
        report.unused.len()
    );
    if !report.initialised.is_empty() {
        text.push_str(&format!(
            "\n  initialised afresh (untrained): {}",
            report.initialised.join(", ")
        ));
    }
    if !report.unused.is_empty() {
        text.push_str(&format!(
            "\n  unused keys in the file: {}",
            report.unused.join(", ")
        ));
    }
    text
}
