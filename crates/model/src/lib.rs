//! DETR-POSE-2D in burn: a DETR (backbone, sine position encoding, post-norm transformer, class and box
//! heads) with a rotation head (the long-axis vector of each object in the image) and a visibility
//! head, its training losses, its inference and its checkpoints.
//!
//! - [`nn`]: the network. [`nn::detr::DetrPose`] (built from [`config::DetrPoseConfig`]) holds a
//!   backbone ([`nn::resnet`], [`nn::efficientnet`], frozen batch norm in [`nn::backbone`]), the
//!   [`nn::position_encoding`], the [`nn::transformer`], [`nn::query_selection`] (two-stage queries with
//!   box refinement), the [`nn::heads`] and the [`nn::roi_rotation`] head on pixels; [`nn::dropout`]
//!   draws its masks from the device seed.
//! - [`loss`]: training. [`loss::matcher`] (the paper's costs and scenarios s1..s5) pairs queries and
//!   objects with the Hungarian solver of [`loss::assignment`]; [`loss::criterion`] sums the losses;
//!   [`loss::rotation`] holds the flip-symmetric angle error.
//! - [`infer`]: inference. [`infer::postprocess`] turns raw outputs into detections in pixels;
//!   [`infer::flip_tta`] runs and merges test-time mirrors.
//! - [`io`]: weights. [`io::import`] reads the official DETR `.pth`, Hugging Face DETR and our own
//!   checkpoints; [`io::checkpoint`] writes ours.
//! - At the top: [`config`], [`box_ops`] (box formats, IoU, GIoU), [`input`] (tensors from image
//!   batches), [`device`] (`--device` names to burn devices), [`allocator`] (glibc's allocator tuned
//!   for tensor work, called first by every binary) and [`error`].
#![warn(missing_docs)]

pub mod allocator;
pub mod box_ops;
pub mod config;
pub mod device;
pub mod error;
pub mod infer;
pub mod input;
pub mod io;
pub mod loss;
pub mod nn;
