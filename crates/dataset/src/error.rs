//! Errors of the dataset crate. Every variant that concerns a file carries its path, so the cli prints one
//! line naming the file and the problem.

use std::path::PathBuf;

/// Everything that can go wrong while reading images and datasets or building batches.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// Reading a file failed (missing, unreadable).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file was read but is not a decodable image (corrupt, truncated, unsupported format).
    #[error("{path}: not a readable image: {problem}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// What the decoder reported.
        problem: String,
    },
    /// An image has a zero width or height.
    #[error("{path}: empty image ({width}x{height})")]
    EmptyImage {
        /// The file, or a description of where the image came from.
        path: PathBuf,
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// A setting is out of range (a zero resize side, an empty batch, ...).
    #[error("invalid {what}: {problem}")]
    InvalidConfig {
        /// The setting, as the user knows it (`short side`).
        what: &'static str,
        /// What is wrong with it.
        problem: String,
    },
}
