//! Synthetic bin-picking datasets for DETR-POSE-2D.
//!
//! A scene is sampled from `(seed, image index)` ([`sample`]), dropped into the bin by rapier3d
//! ([`physics`]), ray cast by parry3d into RGB, depth and instance ids ([`render`]), annotated
//! ([`annotate`]) and written as COCO+pose ([`coco`]) and optionally BOP ([`bop`]); [`generate`]
//! runs the whole job in parallel. Image i depends only on (seed, i), so shards merge exactly.
#![warn(missing_docs)]

pub mod annotate;
pub mod bop;
pub mod coco;
pub mod error;
pub mod generate;
pub mod physics;
pub mod render;
pub mod rle;
pub mod sample;
pub mod scene;
pub mod shapes;

pub use scene::*;
