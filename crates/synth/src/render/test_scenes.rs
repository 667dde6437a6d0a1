use parry3d::math::{Pose, Rotation, Vector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::scene::{
    Bin, Camera, Intrinsics, Light, Material, ObjectClass, ObjectShape, PlacedObject, Scene,
};

/// A matte material of one colour.
pub fn matte(albedo: [f32; 3]) -> Material {
    Material {
        albedo,
        specular: 0.2,
        shininess: 20.0,
        label: None,
    }
}

/// An empty 0.6 x 0.4 m bin seen straight down from `height` m above the floor centre by a
/// `width x height_px` camera with focal length `f` px and the principal point at the centre.
pub fn empty_scene(width: u32, height_px: u32, f: f32, height: f32) -> Scene {
    // Camera axes in world: x -> +x, y -> -y, z -> -z (a half turn about x).
    let world_from_camera = Pose::from_parts(
        Vector::new(0.0, 0.0, height),
        Rotation::from_rotation_x(std::f32::consts::PI),
    );
    Scene {
        bin: Bin {
            half_x: 0.3,
            half_y: 0.2,
            wall_height: 0.15,
            wall_thickness: 0.01,
            material: matte([0.5, 0.5, 0.55]),
            texture_cell: 0.05,
        },
        objects: Vec::new(),
        lights: vec![Light {
            position_world: Vector::new(0.3, 0.2, 1.5),
            color: [0.8, 0.8, 0.8],
        }],
        ambient: [0.15, 0.15, 0.15],
        camera: Camera {
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: 0.5 * width as f32,
                cy: 0.5 * height_px as f32,
                width,
                height: height_px,
            },
            world_from_camera,
        },
        background: None,
    }
}

/// A box of half extents `half` (z the largest) at `pose` (object -> world).
pub fn cuboid(half: Vector, pose: Pose) -> PlacedObject {
    PlacedObject {
        class: ObjectClass::Box,
        shape: ObjectShape::Box { half_extents: half },
        world_from_object: pose,
        material: matte([0.8, 0.3, 0.2]),
        accent: matte([0.8, 0.3, 0.2]),
    }
}

/// A 0.25 m bottle at `pose`.
pub fn bottle(pose: Pose) -> PlacedObject {
    PlacedObject {
        class: ObjectClass::Bottle,
        shape: ObjectShape::Bottle {
            body_radius: 0.035,
            body_height: 0.15,
            shoulder_height: 0.04,
            neck_radius: 0.013,
            neck_height: 0.04,
            cap_radius: 0.015,
            cap_height: 0.02,
        },
        world_from_object: pose,
        material: matte([0.2, 0.6, 0.3]),
        accent: matte([0.9, 0.9, 0.9]),
    }
}

/// A can of `radius` and `height` at `pose`.
pub fn can(radius: f32, height: f32, pose: Pose) -> PlacedObject {
    PlacedObject {
        class: ObjectClass::Can,
        shape: ObjectShape::Can { radius, height },
        world_from_object: pose,
        material: matte([0.7, 0.1, 0.1]),
        accent: matte([0.8, 0.8, 0.8]),
    }
}

/// Deterministic pseudo-random numbers in [-1, 1] for the ray tests.
pub fn uniform(rng: &mut ChaCha8Rng) -> f32 {
    rng.random::<f32>() * 2.0 - 1.0
}
