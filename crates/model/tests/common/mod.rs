//! What the reference tests share. Each test file compiles its own copy; a helper one of them does
//! not call is not dead code.
#![allow(dead_code)]

use burn::prelude::{Device, Tensor};
use serde_json::Value;

/// The device these tests run on: `$DETR_POSE_TEST_DEVICE` (scripts/test_tch.sh sets `tch` in a
/// `--features tch` build), else flex.
pub fn test_device() -> Device {
    let name = std::env::var("DETR_POSE_TEST_DEVICE").unwrap_or_else(|_| "flex".to_string());
    detr_pose_model::device::parse_device(&name)
        .unwrap_or_else(|e| panic!("DETR_POSE_TEST_DEVICE={name}: {e}"))
}

/// A tensor's values, read back to the host.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32")
}

/// A JSON array of numbers as f32.
pub fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number") as f32)
        .collect()
}

/// Largest difference relative to the reference's largest magnitude (at least 1).
pub fn relative_error(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0f32, f32::max)
        / scale
}
