//! Errors of the synth crate. Each variant carries what the user needs to fix the problem: the flag and
//! its bad value, or the path that failed.

use std::path::PathBuf;

/// Everything that can go wrong while generating a dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SynthError {
    /// A configuration value is out of range (`--objects 0`, width 0, an unknown class, ...).
    #[error("invalid {what}: {problem}")]
    InvalidConfig {
        /// The setting (`object counts`); the command line maps it to its flag.
        what: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// A file the job reads is unusable: the objects spec, a mesh, the look file, a background
    /// image, a record or a shard's file.
    #[error("{}: {problem}", path.display())]
    InvalidFile {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it (for a mesh, also which class of which spec reads it).
        problem: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error (shown in the message, not chained, so `{:#}` prints it once).
        error: std::io::Error,
    },
}

impl SynthError {
    /// [`SynthError::InvalidFile`] of `path`: `problem` names what is wrong, not the path.
    pub fn invalid_file(path: &std::path::Path, problem: impl std::fmt::Display) -> SynthError {
        SynthError::InvalidFile {
            path: path.to_path_buf(),
            problem: problem.to_string(),
        }
    }
}
