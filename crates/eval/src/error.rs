//! Errors of the evaluation crate; every variant names the file or the input it concerns.

use std::path::PathBuf;

/// Everything that can go wrong while evaluating, plotting or writing a report.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A prediction or report file does not parse, or a field is missing or has the wrong type.
    #[error("{path}: malformed JSON at line {line}, column {column}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// serde_json's description.
        message: String,
    },
    /// One detection of a prediction file breaks a rule (unknown image, bad box, wrong `probs` length).
    #[error("{path}: detection {index}: {problem}")]
    Detection {
        /// The prediction file (or `<memory>` for detections handed over directly).
        path: PathBuf,
        /// 0-based position of the detection in the file.
        index: usize,
        /// What is wrong, with the offending value.
        problem: String,
    },
    /// The Hungarian matcher refused an image's inputs.
    #[error("image {image_id}: matcher: {source}")]
    Match {
        /// The image.
        image_id: u64,
        /// The matcher's error.
        source: detr_pose_model::loss::matcher::MatchError,
    },
    /// hotcoco failed on the COCO evaluation.
    #[error("COCO evaluation: {0}")]
    Coco(String),
    /// A figure could not be drawn or encoded.
    #[error("{path}: drawing the figure failed: {message}")]
    Plot {
        /// The figure file.
        path: PathBuf,
        /// The drawing backend's description.
        message: String,
    },
    /// An image could not be decoded (PCA baseline).
    #[error("{path}: cannot decode image: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's description.
        message: String,
    },
    /// A metric setting is out of range.
    #[error("invalid setting: {0}")]
    Setting(String),
    /// A depth image or camera needed by stage 2 is unusable.
    #[error(transparent)]
    Pose3d(#[from] detr_pose_pose3d::Pose3dError),
    /// An image of the dataset has no depth file (stage 2 needs one).
    #[error("{}: image {image_id} has no depth_file", annotations.display())]
    NoDepth {
        /// The dataset's annotations.json.
        annotations: PathBuf,
        /// The image.
        image_id: u64,
    },
}

impl EvalError {
    /// A [`EvalError::Json`] from serde_json's error, for `path`.
    pub(crate) fn json(path: &std::path::Path, err: &serde_json::Error) -> Self {
        EvalError::Json {
            path: path.to_path_buf(),
            line: err.line(),
            column: err.column(),
            message: err.to_string(),
        }
    }

    /// A [`EvalError::Io`] for `path`.
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        EvalError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
