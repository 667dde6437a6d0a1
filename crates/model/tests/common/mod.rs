//! What the reference tests share.

use burn::prelude::Device;

/// The device these tests run on: `$DETR_POSE_TEST_DEVICE` (scripts/test_tch.sh sets `tch` in a
/// `--features tch` build), else flex.
pub fn test_device() -> Device {
    let name = std::env::var("DETR_POSE_TEST_DEVICE").unwrap_or_else(|_| "flex".to_string());
    detr_pose_model::device::parse_device(&name)
        .unwrap_or_else(|e| panic!("DETR_POSE_TEST_DEVICE={name}: {e}"))
}
