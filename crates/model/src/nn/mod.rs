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

/// Environment variable that turns inference's host sampling off (`0`): the deformable
/// attention's points ([`deformable_attention::sample_on_host`]) and the heads' lattices
/// ([`roi_rotation::SamplePlan::gather_on_host`]) are then sampled with tensor ops, as training
/// samples them; read once. For measuring the two side by side with one binary.
pub const HOST_SAMPLING_ENV: &str = "DETR_POSE_HOST_SAMPLING";

/// Whether inference on Flex samples on the host (unless [`HOST_SAMPLING_ENV`] is `0`).
pub(crate) fn host_sampling_enabled() -> bool {
    static ENABLED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ENABLED.get_or_init(|| std::env::var(HOST_SAMPLING_ENV).map_or(true, |v| v != "0"))
}
