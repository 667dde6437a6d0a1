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

/// The device generator behind `device.seed` and every random draw (`Tensor::random`, a module's
/// `init`) is one per process, and libtest runs the tests of this crate on parallel threads: every
/// test that makes a device (or a module or tensor that may draw) holds this lock for its whole body,
/// so a seeded test's draws are its seed's and no other test's (without it, CI once drew a polarity
/// head whose ten logits were all below 1e-4, against the one its seed gives).
#[cfg(test)]
pub(crate) mod test_rng {
    use std::sync::{Mutex, MutexGuard};

    use burn::prelude::Device;

    static DEVICE_RNG: Mutex<()> = Mutex::new(());

    /// Holds the generator without reseeding it (a test whose assertions hold for any draw).
    pub(crate) fn lock() -> MutexGuard<'static, ()> {
        DEVICE_RNG
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Holds the generator and seeds it: the draws that follow, until the guard drops, are `seed`'s.
    pub(crate) fn seed(device: &Device, seed: u64) -> MutexGuard<'static, ()> {
        let guard = lock();
        device.seed(seed);
        guard
    }

    /// The generator's next `count` uniform draws: two calls agree exactly when nothing drew
    /// between the same seed and them (how a test shows that a step drew nothing).
    pub(crate) fn next_draws(device: &Device, count: usize) -> Vec<f32> {
        burn::prelude::Tensor::<1>::random([count], burn::tensor::Distribution::Default, device)
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32")
    }
}
