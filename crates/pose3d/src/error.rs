//! Errors of the pose3d crate: reading the camera and the depth image. Per-object fitting problems are not
//! errors but a [`crate::PoseStatus`] on the object's result, so one bad detection never stops an image.

use std::path::PathBuf;

/// What can go wrong before any object is fitted: the inputs themselves are unusable.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Pose3dError {
    /// A file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// camera.json is not valid JSON of the expected shape.
    #[error(
        "{path}: not a camera JSON object {{fx, fy, cx, cy, width, height, depth_scale}}: {source}"
    )]
    CameraJson {
        /// The file.
        path: PathBuf,
        /// The parse error.
        source: serde_json::Error,
    },
    /// The camera parses but a value is unusable (non-positive focal length, zero size, ...).
    #[error("{path}: invalid camera: {problem}")]
    InvalidCamera {
        /// The file (or `<memory>` for cameras built in code).
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// The depth image could not be decoded.
    #[error("{path}: cannot decode depth PNG: {source}")]
    DepthDecode {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// The depth image is not single-channel 16-bit.
    #[error("{path}: depth must be a 16-bit single-channel PNG, found {found}")]
    DepthFormat {
        /// The file.
        path: PathBuf,
        /// The colour type found, as the decoder names it.
        found: String,
    },
    /// The depth image's size disagrees with the camera, or the pixel buffer with the stated size.
    #[error(
        "{path}: depth image is {found_width}x{found_height}, expected {expected_width}x{expected_height}"
    )]
    DepthSize {
        /// The file (or `<memory>`).
        path: PathBuf,
        /// Width found, pixels.
        found_width: u32,
        /// Height found, pixels.
        found_height: u32,
        /// Width expected, pixels.
        expected_width: u32,
        /// Height expected, pixels.
        expected_height: u32,
    },
}
