//! The one place a `--device` string becomes a burn [`Device`]: `flex` (pure Rust CPU, always built),
//! `tch` / `tch-cuda[:N]` (LibTorch CPU / CUDA, cargo feature `tch`), `cuda[:N]` (CubeCL CUDA, feature
//! `cuda`) and `wgpu` (feature `wgpu`). `Device::default()` is never used: with `tch` compiled in it
//! silently becomes LibTorch.
//!
//! A device needs two checks: [`parse_device`] rejects unknown names and devices whose feature is not
//! compiled in (naming the feature); [`check_device`] runs one tiny operation on it and turns a backend
//! panic (a CUDA device without a driver, no Vulkan adapter) into an error.

use burn::prelude::*;

/// The environment variable the cli reads when `--device` is not given.
pub const DEVICE_ENV: &str = "DETR_POSE_DEVICE";

/// A parsed device name, independent of which features are compiled in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// burn's Flex backend (pure Rust, CPU).
    Flex,
    /// LibTorch on the CPU.
    Tch,
    /// LibTorch on CUDA device `N`.
    TchCuda(usize),
    /// CubeCL CUDA device `N`.
    Cuda(usize),
    /// wgpu, its default adapter.
    Wgpu,
}

impl DeviceChoice {
    /// The cargo feature of crates/model (and the `detr-pose` binary) the device needs; `None` for Flex.
    pub fn feature(self) -> Option<&'static str> {
        match self {
            Self::Flex => None,
            Self::Tch | Self::TchCuda(_) => Some("tch"),
            Self::Cuda(_) => Some("cuda"),
            Self::Wgpu => Some("wgpu"),
        }
    }

    /// Whether this binary was built with the device's feature.
    pub fn is_compiled_in(self) -> bool {
        match self {
            Self::Flex => true,
            Self::Tch | Self::TchCuda(_) => cfg!(feature = "tch"),
            Self::Cuda(_) => cfg!(feature = "cuda"),
            Self::Wgpu => cfg!(feature = "wgpu"),
        }
    }
}

impl std::fmt::Display for DeviceChoice {
    /// The canonical spelling (`tch-cuda:1`), which [`DeviceChoice::parse`] reads back.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Flex => write!(f, "flex"),
            Self::Tch => write!(f, "tch"),
            Self::TchCuda(index) => write!(f, "tch-cuda:{index}"),
            Self::Cuda(index) => write!(f, "cuda:{index}"),
            Self::Wgpu => write!(f, "wgpu"),
        }
    }
}

/// Why a device string could not become a usable device.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// The name is none of the known devices.
    #[error("unknown device `{given}`: expected flex, tch, tch-cuda[:N], cuda[:N] or wgpu")]
    Unknown {
        /// The string as given.
        given: String,
    },
    /// The `:N` suffix is not a non-negative integer, or the device takes no index.
    #[error("device `{given}`: {problem}")]
    BadIndex {
        /// The string as given.
        given: String,
        /// What is wrong with the index.
        problem: String,
    },
    /// The device's backend is not compiled into this binary.
    #[error(
        "device `{given}` needs the cargo feature `{feature}`, which this binary was built without \
         (rebuild with `--features {feature}`)"
    )]
    FeatureMissing {
        /// The string as given.
        given: String,
        /// The cargo feature to enable.
        feature: &'static str,
    },
    /// The backend is compiled in but failed to run on this machine (no driver, no adapter).
    #[error("device `{given}` is not usable on this machine: {reason}")]
    Unavailable {
        /// The device, canonically spelt.
        given: String,
        /// The backend's message.
        reason: String,
    },
}

impl DeviceChoice {
    /// Parses `flex|tch|tch-cuda[:N]|cuda[:N]|wgpu` (case-insensitive, surrounding spaces ignored;
    /// `N` defaults to 0).
    pub fn parse(given: &str) -> Result<Self, DeviceError> {
        let text = given.trim().to_ascii_lowercase();
        let (name, index) = match text.split_once(':') {
            Some((name, index)) => (name, Some(index)),
            None => (text.as_str(), None),
        };
        let parse_index = || -> Result<usize, DeviceError> {
            match index {
                None => Ok(0),
                Some(index) => index.parse::<usize>().map_err(|_| DeviceError::BadIndex {
                    given: given.to_string(),
                    problem: format!("`{index}` is not a device index (0, 1, ...)"),
                }),
            }
        };
        let no_index = |choice: DeviceChoice| -> Result<DeviceChoice, DeviceError> {
            match index {
                None => Ok(choice),
                Some(_) => Err(DeviceError::BadIndex {
                    given: given.to_string(),
                    problem: format!("`{name}` takes no device index"),
                }),
            }
        };
        match name {
            "flex" => no_index(Self::Flex),
            "tch" => no_index(Self::Tch),
            "wgpu" => no_index(Self::Wgpu),
            "tch-cuda" => Ok(Self::TchCuda(parse_index()?)),
            "cuda" => Ok(Self::Cuda(parse_index()?)),
            _ => Err(DeviceError::Unknown {
                given: given.to_string(),
            }),
        }
    }

    /// The burn device, or [`DeviceError::FeatureMissing`] if its backend is not compiled in.
    pub fn device(self) -> Result<Device, DeviceError> {
        if !self.is_compiled_in() {
            return Err(DeviceError::FeatureMissing {
                given: self.to_string(),
                feature: self
                    .feature()
                    .expect("only feature-gated devices can be missing"),
            });
        }
        Ok(make_device(self))
    }
}

/// Builds the device; only called for compiled-in choices.
#[allow(deprecated)] // burn 0.22 deprecates LibTorch, still the practical NVIDIA path (issue 8)
fn make_device(choice: DeviceChoice) -> Device {
    match choice {
        #[cfg(feature = "tch")]
        DeviceChoice::Tch => Device::libtorch(),
        #[cfg(feature = "tch")]
        DeviceChoice::TchCuda(index) => Device::libtorch_cuda(index),
        #[cfg(feature = "cuda")]
        DeviceChoice::Cuda(index) => Device::cuda(index),
        #[cfg(feature = "wgpu")]
        DeviceChoice::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
        DeviceChoice::Flex => Device::flex(),
        #[allow(unreachable_patterns)]
        other => {
            unreachable!("device {other} is not compiled in; DeviceChoice::device checks first")
        }
    }
}

/// Parses a device string and builds its device: `flex|tch|tch-cuda[:N]|cuda[:N]|wgpu`.
pub fn parse_device(given: &str) -> Result<Device, DeviceError> {
    DeviceChoice::parse(given)?.device()
}

/// Runs one small operation on `device` (and reads it back), turning a backend panic into
/// [`DeviceError::Unavailable`]: a CUDA device on a machine without a driver fails here, not deep
/// inside the model. `name` is how the user spelt the device.
pub fn check_device(device: &Device, name: &str) -> Result<(), DeviceError> {
    let device = device.clone();
    let outcome = std::panic::catch_unwind(move || {
        let ones = Tensor::<1>::ones([4], &device);
        ones.sum().into_scalar::<f32>()
    });
    match outcome {
        Ok(4.0) => Ok(()),
        Ok(sum) => Err(DeviceError::Unavailable {
            given: name.to_string(),
            reason: format!("a test sum of four ones gave {sum}"),
        }),
        Err(panic) => {
            let reason = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "the backend panicked".into());
            // Backends report a missing driver in their own words ("RecvError", ...): say what to check.
            let hint = match DeviceChoice::parse(name) {
                Ok(DeviceChoice::Cuda(_) | DeviceChoice::TchCuda(_)) => {
                    " (is an NVIDIA GPU with its driver present?)"
                }
                Ok(DeviceChoice::Wgpu) => " (is a Vulkan, Metal or DirectX 12 adapter present?)",
                _ => "",
            };
            let reason = format!("{reason}{hint}");
            Err(DeviceError::Unavailable {
                given: name.to_string(),
                reason,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_spelling() {
        assert_eq!(DeviceChoice::parse("flex").unwrap(), DeviceChoice::Flex);
        assert_eq!(DeviceChoice::parse(" FLEX ").unwrap(), DeviceChoice::Flex);
        assert_eq!(DeviceChoice::parse("tch").unwrap(), DeviceChoice::Tch);
        assert_eq!(
            DeviceChoice::parse("tch-cuda").unwrap(),
            DeviceChoice::TchCuda(0)
        );
        assert_eq!(
            DeviceChoice::parse("tch-cuda:3").unwrap(),
            DeviceChoice::TchCuda(3)
        );
        assert_eq!(DeviceChoice::parse("cuda").unwrap(), DeviceChoice::Cuda(0));
        assert_eq!(
            DeviceChoice::parse("cuda:1").unwrap(),
            DeviceChoice::Cuda(1)
        );
        assert_eq!(DeviceChoice::parse("wgpu").unwrap(), DeviceChoice::Wgpu);
    }

    #[test]
    fn display_round_trips() {
        for choice in [
            DeviceChoice::Flex,
            DeviceChoice::Tch,
            DeviceChoice::TchCuda(2),
            DeviceChoice::Cuda(5),
            DeviceChoice::Wgpu,
        ] {
            assert_eq!(DeviceChoice::parse(&choice.to_string()).unwrap(), choice);
        }
    }

    #[test]
    fn rejects_unknown_names_and_bad_indices() {
        let err = DeviceChoice::parse("gpu").unwrap_err();
        assert!(matches!(err, DeviceError::Unknown { .. }));
        assert!(err.to_string().contains("`gpu`"));
        assert!(err.to_string().contains("tch-cuda[:N]"));
        let err = DeviceChoice::parse("cuda:x").unwrap_err();
        assert!(matches!(err, DeviceError::BadIndex { .. }));
        assert!(err.to_string().contains("`x`"));
        assert!(matches!(
            DeviceChoice::parse("cuda:-1"),
            Err(DeviceError::BadIndex { .. })
        ));
        assert!(matches!(
            DeviceChoice::parse("flex:0"),
            Err(DeviceError::BadIndex { .. })
        ));
        assert!(matches!(
            DeviceChoice::parse(""),
            Err(DeviceError::Unknown { .. })
        ));
    }

    #[test]
    fn features_are_named() {
        assert_eq!(DeviceChoice::Flex.feature(), None);
        assert_eq!(DeviceChoice::TchCuda(0).feature(), Some("tch"));
        assert_eq!(DeviceChoice::Cuda(0).feature(), Some("cuda"));
        assert_eq!(DeviceChoice::Wgpu.feature(), Some("wgpu"));
    }

    #[test]
    fn missing_features_give_an_error_naming_them() {
        for (name, feature, compiled) in [
            ("tch", "tch", cfg!(feature = "tch")),
            ("tch-cuda:1", "tch", cfg!(feature = "tch")),
            ("cuda", "cuda", cfg!(feature = "cuda")),
            ("wgpu", "wgpu", cfg!(feature = "wgpu")),
        ] {
            if compiled {
                continue;
            }
            let err = parse_device(name).unwrap_err();
            assert!(matches!(err, DeviceError::FeatureMissing { .. }), "{name}");
            assert!(
                err.to_string().contains(&format!("--features {feature}")),
                "{err}"
            );
        }
    }

    #[test]
    fn flex_is_built_and_works() {
        let device = parse_device("flex").unwrap();
        check_device(&device, "flex").unwrap();
    }
}
