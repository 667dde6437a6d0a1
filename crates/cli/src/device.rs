//! The `--device` flag shared by every command that runs the model: parsed once, before any work, by
//! `detr_pose_model::device`, with `DETR_POSE_DEVICE` as the default and `flex` when neither is set.

use anyhow::Context;
use burn::prelude::Device;
use burn::tensor::FloatDType;
use detr_pose_model::device::{DEVICE_ENV, DeviceChoice, check_device};

/// `--device flex|tch|tch-cuda[:N]|cuda[:N]|wgpu`, flattened into a command's arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct DeviceArg {
    /// Compute device: flex (pure Rust CPU), tch, tch-cuda[:N], cuda[:N] or wgpu (the last three need
    /// the binary's cargo features). Default: $DETR_POSE_DEVICE, else flex.
    #[arg(long, value_name = "DEVICE")]
    pub device: Option<String>,
    /// Float type the model computes in: f32, or bf16 / f16 (half the memory traffic; on a GPU the
    /// fast path). Outputs are f32 either way. Measured effect: README, "Mixed precision".
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: Precision,
}

/// `--precision`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// 32-bit floats (the reference).
    F32,
    /// bfloat16: f32's range, 8 bits of mantissa.
    Bf16,
    /// IEEE half: 11 bits of mantissa, range to 65504.
    F16,
}

impl DeviceArg {
    /// The device name in effect: the flag, else the environment variable, else `flex`.
    pub fn name(&self) -> String {
        self.device
            .clone()
            .or_else(|| {
                std::env::var(DEVICE_ENV)
                    .ok()
                    .filter(|s| !s.trim().is_empty())
            })
            .unwrap_or_else(|| "flex".to_string())
    }

    /// Parses the device, builds it and runs one small operation on it, so a missing feature or a
    /// missing driver ends the command before any file is read.
    pub fn resolve(&self) -> anyhow::Result<(Device, DeviceChoice)> {
        let name = self.name();
        let from_env = self.device.is_none() && name != "flex";
        let context = || {
            if from_env {
                format!("--device (from {DEVICE_ENV})")
            } else {
                "--device".to_string()
            }
        };
        let choice = DeviceChoice::parse(&name).with_context(context)?;
        let mut device = choice.device().with_context(context)?;
        let dtype = match self.precision {
            Precision::F32 => None,
            Precision::Bf16 => Some(FloatDType::BF16),
            Precision::F16 => Some(FloatDType::F16),
        };
        if let Some(dtype) = dtype {
            // Before any tensor exists on the device: its first operation fixes its float type.
            device.configure(dtype).map_err(|e| {
                anyhow::anyhow!("--precision {:?} on {name}: {e:?}", self.precision)
            })?;
        }
        // A backend that panics (no driver) would print the panic message before our one-line
        // error: silence the hook for the check only (no other thread runs yet).
        let previous_hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let checked = check_device(&device, &name);
        std::panic::set_hook(previous_hook);
        checked.with_context(context)?;
        Ok((device, choice))
    }
}
