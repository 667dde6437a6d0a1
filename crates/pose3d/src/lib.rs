//! Stage 2 of DETR-POSE-2D: the 6DoF pose from depth, by fitting a plane around the detection centre and
//! lifting the 2-D direction onto it.
//!
//! The principal types: a [`Camera`] (camera.json) and a [`DepthImage`] (the dataset's uint16 PNG in
//! millimetres) are the inputs; each stage-1 [`Detection`] (class, box, 2-D direction) becomes an
//! [`ObjectPose`] through [`estimate_pose`] / [`estimate_poses`] under a [`Pose3dConfig`]: a
//! [`PoseStatus`] (Ok or why not), and on success a [`PoseFit`] with the object -> camera [`RigidPose`],
//! unique up to the class's [`PoseSymmetry`]. [`plane`] holds the SVD and robust plane fits, [`metrics`]
//! the symmetry-aware errors used by `detr-pose pose3d-eval`, and [`synthetic`] exact analytic scenes for
//! tests.
//!
//! ```
//! use detr_pose_pose3d::{estimate_pose_sized, Pose3dConfig, PoseStatus, synthetic::SyntheticScene};
//! let scene = SyntheticScene::random(1, 3);
//! let render = scene.render();
//! let truth = render.truth[0].as_ref().expect("object 0 is in view");
//! let pose = estimate_pose_sized(
//!     &truth.detection,
//!     Some(truth.half_thickness_m),
//!     &render.depth,
//!     &scene.camera,
//!     &Pose3dConfig::default(),
//! );
//! assert_eq!(pose.status, PoseStatus::Ok);
//! ```
#![warn(missing_docs)]

mod camera;
mod depth;
mod error;
mod estimate;
pub mod metrics;
pub mod plane;
pub mod synthetic;

pub use camera::{BOX_TO_PIXEL_OFFSET, Camera, box_centre_px};
pub use depth::DepthImage;
pub use error::Pose3dError;
pub use estimate::{
    ClassPrior, Detection, ObjectPose, Pose3dConfig, PoseFit, PoseStatus, PoseSymmetry, RigidPose,
    SampleRadius, ShapeKind, check_inputs, estimate_pose, estimate_pose_sized, estimate_poses,
};
pub use plane::RobustFit;
