//! Opening the compute device a [`crate::Predictor`] runs on: its name (`flex`, `tch`,
//! `tch-cuda[:N]`, `cuda[:N]`, `wgpu`), the float type it computes in, and one small operation on
//! it, so that a missing feature or driver is an error before any file is read.

use burn::prelude::Device;
use burn::tensor::FloatDType;
use detr_pose_model::device::{DEVICE_ENV, DeviceChoice, check_device};

use crate::error::AppError;

/// The float type the model computes in. Outputs are f32 either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// 32-bit floats (the reference).
    #[default]
    F32,
    /// bfloat16: f32's range, 8 bits of mantissa.
    Bf16,
    /// IEEE half: 11 bits of mantissa, range to 65504.
    F16,
}

impl Precision {
    /// The name as written (`f32`, `bf16`, `f16`).
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }
}

/// The device name in effect: `given`, else `$DETR_POSE_DEVICE`, else `flex`. The second value says
/// whether it came from the environment.
pub fn device_name(given: Option<&str>) -> (String, bool) {
    if let Some(name) = given {
        return (name.to_string(), false);
    }
    match std::env::var(DEVICE_ENV) {
        Ok(name) if !name.trim().is_empty() => (name, true),
        _ => ("flex".to_string(), false),
    }
}

/// Parses the device, builds it, sets its float type and runs one small operation on it.
pub fn open_device(name: &str, precision: Precision) -> Result<(Device, DeviceChoice), AppError> {
    let choice = DeviceChoice::parse(name)?;
    let mut device = choice.device()?;
    let dtype = match precision {
        Precision::F32 => None,
        Precision::Bf16 => Some(FloatDType::BF16),
        Precision::F16 => Some(FloatDType::F16),
    };
    if let Some(dtype) = dtype {
        // Before any tensor exists on the device: its first operation fixes its float type.
        device.configure(dtype).map_err(|e| AppError::Precision {
            precision: precision.name(),
            device: name.to_string(),
            reason: format!("{e:?}"),
        })?;
    }
    // A backend that panics (no driver) would print the panic message before our one-line error:
    // silence the hook for the check only.
    let previous_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let checked = check_device(&device, name);
    std::panic::set_hook(previous_hook);
    checked?;
    Ok((device, choice))
}
