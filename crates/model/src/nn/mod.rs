//! The network: backbones, position encoding, transformer, query selection, heads and the model
//! that joins them ([`detr::DetrPose`]).

pub mod axis_lattice;
pub mod backbone;
pub mod deformable_attention;
pub mod denoising;
pub mod detr;
pub mod dropout;
pub mod efficientnet;
pub mod heads;
pub mod polarity;
pub mod position_encoding;
pub mod query_selection;
pub mod resnet;
pub mod roi_class;
pub mod roi_rotation;
pub mod transformer;
