//! Errors of the train crate.

use std::path::PathBuf;

/// What can stop a training run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// Reading the dataset or one of its images failed.
    #[error(transparent)]
    Dataset(#[from] detr_pose_dataset::error::DatasetError),
    /// A setting is out of range.
    #[error("invalid {what}: {problem}")]
    InvalidConfig {
        /// The setting (the command line maps it to its flag).
        what: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// A file of the run folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Building, loading or saving the model failed.
    #[error(transparent)]
    Model(#[from] detr_pose_model::error::ModelError),
    /// The loss could not be computed at a step (bad targets, a NaN prediction in matching).
    #[error("step {step}: {problem}")]
    Loss {
        /// Optimiser step, 1-based (0: validation).
        step: usize,
        /// What went wrong.
        problem: String,
    },
    /// A loss term is NaN or infinite: the run stops rather than train on garbage.
    #[error(
        "step {step}: loss term `{term}` is {value}; likely a learning rate too high for these weights (lower --lr or --lr-backbone, keep --clip-max-norm) or weights that already overflow"
    )]
    NonFinite {
        /// Optimiser step, 1-based.
        step: usize,
        /// The first non-finite term (`ce`, `bbox`, `giou`, `rotation`, `visibility`, `polarity`,
        /// else `total`).
        term: &'static str,
        /// Its value.
        value: f32,
    },
    /// A file of the run folder is malformed or does not fit this run.
    #[error("{path}: {problem}")]
    RunFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// Another process trains in the run folder.
    #[error(
        "{path} is in use by another training (process {holder}); wait for it or choose another folder"
    )]
    RunLocked {
        /// The run folder.
        path: PathBuf,
        /// The holder's process id, as it wrote it in the lock file.
        holder: String,
    },
    /// A background loading thread stopped without a result.
    #[error("data loader thread stopped unexpectedly")]
    LoaderStopped,
}
