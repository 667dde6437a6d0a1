//! The application layer of detr-pose: what a command, a service or a user's program calls to turn
//! images into pick lists and poses, built on the model, dataset and stage-2 crates.
//!
//! - [`Predictor`] ([`predictor`]): built once from a [`PredictorConfig`] (weights or the shipped
//!   model, device, precision, score threshold, duplicate rule, test-time mirrors, stage-2
//!   settings); [`Predictor::detect`] gives an image's detections in pick order,
//!   [`Predictor::lift`] their 6DoF poses from depth, [`Predictor::every_query`] every query (what
//!   `eval` scores).
//! - [`Weights`] ([`weights`]): a checkpoint file or the model embedded in the binary.
//! - [`device`]: the compute device and its float type.
//! - [`schema`]: the versioned files for a robot, the pick list and the pose list.
//! - [`overlay`] and [`draw`]: the Fig.-7 overlay and the raster primitives behind it; [`files`]
//!   writes a pick list and its overlay.
//!
//! Every error is an [`AppError`] naming the file or setting and the problem.
#![warn(missing_docs)]

pub mod device;
pub mod draw;
pub mod error;
pub mod files;
pub mod overlay;
pub mod predictor;
pub mod schema;
pub mod weights;

pub use detr_pose_dataset::Detection;
pub use device::Precision;
pub use error::AppError;
pub use predictor::{PosedDetection, Predictor, PredictorConfig, lift};
pub use weights::Weights;
