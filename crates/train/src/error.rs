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
        /// The flag or setting.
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
    /// A background loading thread stopped without a result.
    #[error("data loader thread stopped unexpectedly")]
    LoaderStopped,
}
