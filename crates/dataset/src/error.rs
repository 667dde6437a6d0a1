//! Errors of the dataset crate. Every variant carries the file it concerns, so the command line prints
//! one line that names the file and the problem.

use std::path::PathBuf;

/// Everything that can go wrong while reading a dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// A file could not be read (missing, unreadable).
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A JSON file does not parse, or a field has the wrong type or is missing.
    #[error("{path}: malformed JSON at line {line}, column {column}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line of the problem.
        line: usize,
        /// 1-based column of the problem.
        column: usize,
        /// serde_json's description.
        message: String,
    },
    /// One annotation breaks a rule (unknown category, missing image, non-unit rotation, ...).
    #[error("{path}: annotation {id}: {problem}")]
    Annotation {
        /// The annotations file.
        path: PathBuf,
        /// The annotation's `id`.
        id: u64,
        /// What is wrong, with the offending value.
        problem: String,
    },
    /// One image entry breaks a rule (duplicate id, missing file, bad size).
    #[error("{path}: image {id}: {problem}")]
    Image {
        /// The annotations file.
        path: PathBuf,
        /// The image's `id`.
        id: u64,
        /// What is wrong, with the offending value.
        problem: String,
    },
    /// A rule about the file as a whole (duplicate category id, ...).
    #[error("{path}: {problem}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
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
