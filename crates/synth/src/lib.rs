//! Synthetic bin-picking datasets for DETR-POSE-2D.
//!
//! A scene is sampled from `(seed, image index)` ([`sample`]), dropped into the bin by rapier3d
//! ([`physics`]), ray cast by parry3d into RGB, depth and instance ids ([`render`]), annotated
//! ([`annotate`]) and written as COCO+pose ([`coco`]) and optionally BOP ([`bop`]); [`generate`]
//! runs the whole job in parallel. Image i depends only on (seed, i), so shards merge exactly.
//!
//! Principal types: [`sample::SceneConfig`] and [`Scene`] (what to draw), [`render::SceneGeometry`]
//! (the parts in a parry BVH) with [`render::render`] -> [`render::Render`] (sRGB, depth in metres,
//! instance ids) and [`render::render_alone`] (silhouettes for visibility),
//! [`annotate::annotate`] -> [`annotate::ObjectAnnotation`], the file types of [`coco`] and [`bop`],
//! and [`generate::GenerateConfig`] with [`generate::generate`] and [`generate::merge`].
//!
//! ```no_run
//! use detr_pose_synth::generate::{GenerateConfig, generate};
//! let config = GenerateConfig { images: 10, ..GenerateConfig::default() };
//! let report = generate(&config, std::path::Path::new("data"), |done, total| {
//!     let _ = (done, total); // progress
//! })?;
//! assert_eq!(report.rendered + report.resumed, 10);
//! # Ok::<(), detr_pose_synth::error::SynthError>(())
//! ```
#![warn(missing_docs)]

pub mod annotate;
pub mod bop;
pub mod coco;
pub mod cycles;
pub mod error;
pub mod generate;
pub mod look;
pub mod objects;
pub mod physics;
pub mod render;
pub mod rle;
pub mod sample;
pub mod scene;
pub mod shapes;

pub use scene::*;
