//! The pinhole camera: rays through continuous image points and the projection of camera-frame
//! points, in the OpenCV conventions of the renderer (see the module documentation of
//! [`crate::render`]).

use parry3d::math::{Pose, Vector};

use crate::scene::{Camera, Intrinsics};

/// Farthest distance a camera ray looks, in units of its (z = 1) direction, i.e. metres of depth.
pub(super) const MAX_DEPTH_M: f32 = 100.0;

/// Camera-frame direction `((u - cx) / fx, (v - cy) / fy, 1)` through the continuous image point
/// `(u, v)`: the ray parameter along it is the depth z.
pub fn pixel_direction_camera(intrinsics: &Intrinsics, u: f32, v: f32) -> Vector {
    Vector::new(
        (u - intrinsics.cx) / intrinsics.fx,
        (v - intrinsics.cy) / intrinsics.fy,
        1.0,
    )
}

/// Projects a camera-frame point (metres, z > 0) to continuous image coordinates `[u, v]`, pixels.
pub fn project_camera_point(intrinsics: &Intrinsics, p_camera: Vector) -> [f32; 2] {
    [
        intrinsics.fx * p_camera.x / p_camera.z + intrinsics.cx,
        intrinsics.fy * p_camera.y / p_camera.z + intrinsics.cy,
    ]
}

/// Camera rays of one scene: origin and world directions for continuous image points.
pub(super) struct CameraRays {
    pub(super) origin: Vector,
    world_from_camera: Pose,
}

impl CameraRays {
    pub(super) fn new(camera: &Camera) -> CameraRays {
        CameraRays {
            origin: camera.world_from_camera.translation,
            world_from_camera: camera.world_from_camera,
        }
    }

    pub(super) fn dir(&self, intrinsics: &Intrinsics, u: f32, v: f32) -> Vector {
        self.world_from_camera
            .transform_vector(pixel_direction_camera(intrinsics, u, v))
    }
}
