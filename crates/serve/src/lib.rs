//! detr-pose's HTTP service (`detr-pose serve`): a long-running process a bin-picking cell asks for
//! pick lists and 6DoF poses, so that no image pays for starting a binary and loading a model.
//!
//! ```text
//!  client --HTTP--> axum handlers (tokio) --decode on the blocking pool-->
//!       bounded Queue --batches of one network size--> worker thread: Predictor::raw_batch
//!       <--oneshot answer-- post-processing, stage 2 (blocking pool) --> JSON
//! ```
//!
//! - [`config`]: [`ServeConfig`], the address and the limits.
//! - [`routes`]: the endpoints, their query and the answer's extra fields.
//! - [`queue`]: the bounded queue and how batches form; [`worker`]: the thread that owns the model.
//! - [`body`]: bodies read to their end under the limit and the deadline; [`decode`]: bytes to
//!   pixels under the pixel limit.
//! - [`auth`]: the optional bearer token; [`observe`]: the request log; [`metrics`]: `/metrics`.
//! - [`server`]: [`Service`], bind, run, drain on [`shutdown_signal`].
//! - [`error`]: [`ServeError`] stops the service, [`ApiError`] answers one request.
//!
//! The model is the CLI's: a [`detr_pose_app::Predictor`], built from the same
//! [`detr_pose_app::PredictorConfig`], so an answer equals `predict`'s for the same file.
#![warn(missing_docs)]

pub mod auth;
pub mod body;
pub mod config;
pub mod decode;
pub mod error;
pub mod metrics;
pub mod observe;
pub mod queue;
pub mod routes;
pub mod server;
pub mod worker;

pub use config::ServeConfig;
pub use error::{ApiError, ErrorBody, ServeError};
pub use routes::{Served, Timings};
pub use server::{Service, shutdown_signal};
pub use worker::ModelInfo;
