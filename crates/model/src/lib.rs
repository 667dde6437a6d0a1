//! DETR-POSE-2D in burn: a DETR (backbone, sine position encoding, post-norm transformer, class and box
//! heads) with a rotation head (unit long-axis vector in the image) and a visibility head.
#![warn(missing_docs)]

pub mod assignment;
pub mod backbone;
pub mod box_ops;
pub mod checkpoint;
pub mod config;
pub mod criterion;
pub mod detr;
pub mod device;
pub mod dropout;
pub mod efficientnet;
pub mod error;
pub mod flip_tta;
pub mod heads;
pub mod import;
pub mod input;
pub mod matcher;
pub mod position_encoding;
pub mod postprocess;
pub mod query_selection;
pub mod resnet;
pub mod roi_rotation;
pub mod rotation;
pub mod transformer;
