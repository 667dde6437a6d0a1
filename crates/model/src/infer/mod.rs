//! Inference: raw outputs to detections in pixels ([`postprocess`]) and test-time mirrors
//! ([`flip_tta`]).

pub mod flip_tta;
pub mod postprocess;
