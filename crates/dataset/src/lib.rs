//! Datasets for DETR-POSE-2D: the COCO+pose reader ([`coco`]), the class table ([`classes`]), the
//! detection every stage passes on ([`detection`]), image loading, resizing and ImageNet
//! normalisation ([`image`]), padded batches with padding masks ([`batch`]) and augmentation
//! ([`augment`]). Plain `f32` buffers, no tensor framework: the model crate turns them into tensors.
#![warn(missing_docs)]

pub mod augment;
pub mod batch;
pub mod classes;
pub mod coco;
pub mod detection;
pub mod error;
pub mod image;

pub use detection::Detection;
