//! [`AppError`]: what can go wrong between an image and a pick list. Each variant names the file or
//! the setting and the problem; the command line adds which flag to change.

use std::path::PathBuf;

use detr_pose_dataset::error::DatasetError;
use detr_pose_model::device::DeviceError;
use detr_pose_model::error::ModelError;
use detr_pose_pose3d::Pose3dError;

/// An error of the application layer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AppError {
    /// The checkpoint could not be read or does not fit the network.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// An image could not be read or prepared.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A depth image or camera file is unusable.
    #[error(transparent)]
    Pose3d(#[from] Pose3dError),
    /// The compute device could not be built.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// The device does not compute in the asked float type.
    #[error("precision {precision} on device {device}: {reason}")]
    Precision {
        /// The float type asked for.
        precision: &'static str,
        /// The device, as spelt.
        device: String,
        /// The backend's message.
        reason: String,
    },
    /// A setting is outside its range.
    #[error("{setting} {value}: {expected}")]
    Setting {
        /// Which setting.
        setting: &'static str,
        /// The value given.
        value: String,
        /// What it must be.
        expected: &'static str,
    },
    /// Stage 2 needs a direction and the model predicts none.
    #[error("{weights}: the model has no rotation head, so stage 2 has no direction to lift")]
    NoRotationHead {
        /// How the weights are named.
        weights: String,
    },
    /// The image is too thin: at the network's size one side is below [`crate::predictor::MIN_NETWORK_SIDE`].
    #[error(
        "an image of {width}x{height} is {}x{} at the network's size: each side must be at least {} pixels",
        network[1], network[0], crate::predictor::MIN_NETWORK_SIDE
    )]
    ImageShape {
        /// Its width, pixels.
        width: u32,
        /// Its height, pixels.
        height: u32,
        /// `[height, width]` at the network's size.
        network: [usize; 2],
    },
    /// The network computed NaN or infinite values: reported, never read as "no objects".
    #[error(
        "the network's output is not finite: {count} of its {total} {output} values are NaN or infinite (weights too large for the float type: try --precision f32, or retrain)"
    )]
    NonFiniteOutput {
        /// Which output (`class logits`, `boxes`, `rotation`, `visibility`, `polarity`).
        output: &'static str,
        /// Values affected.
        count: usize,
        /// Values of that output.
        total: usize,
    },
    /// The image is too large for the network's memory: above [`crate::predictor::MAX_NETWORK_PIXELS`]
    /// at the network's size.
    #[error(
        "an image of {width}x{height} is {}x{} at the network's size, {} pixels: at most {} fit (the attention's memory grows with the square of the pixels); resize it first",
        network[1], network[0], network[0] * network[1], crate::predictor::MAX_NETWORK_PIXELS
    )]
    ImageTooLarge {
        /// Its width, pixels.
        width: u32,
        /// Its height, pixels.
        height: u32,
        /// `[height, width]` at the network's size.
        network: [usize; 2],
    },
    /// An output file could not be written.
    #[error("{}: {reason}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
}

impl From<detr_pose_fsio::WriteError> for AppError {
    fn from(e: detr_pose_fsio::WriteError) -> Self {
        AppError::Write {
            path: e.path,
            reason: e.source.to_string(),
        }
    }
}
