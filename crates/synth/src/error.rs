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
    /// The objects spec or one of its meshes is unusable (`generate --objects-spec`).
    #[error("{}: {problem}", path.display())]
    ObjectsSpec {
        /// The spec or the mesh file.
        path: PathBuf,
        /// What is wrong with it (and, for a mesh, which class of which spec reads it).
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
