use parry3d::math::Pose;

use crate::sample::scene_rng;
use crate::scene::{Bin, Material, ObjectClass, ObjectShape, PlacedObject, Scene};

pub fn plain() -> Material {
    Material {
        albedo: [0.5; 3],
        specular: 0.0,
        shininess: 1.0,
        label: None,
    }
}

pub fn bin() -> Bin {
    Bin {
        half_x: 0.3,
        half_y: 0.2,
        wall_height: 0.15,
        wall_thickness: 0.01,
        material: plain(),
        texture_cell: 0.0,
    }
}

pub fn can_at(pose: Pose) -> PlacedObject {
    PlacedObject {
        class: ObjectClass::Can,
        shape: ObjectShape::Can {
            radius: 0.03,
            height: 0.1,
        },
        world_from_object: pose,
        material: plain(),
        accent: plain(),
    }
}

pub fn scene_with(objects: Vec<PlacedObject>) -> Scene {
    let camera = crate::sample::sample_camera(64, 48, &bin(), &mut scene_rng(0, 0, 1));
    Scene {
        bin: bin(),
        objects,
        lights: vec![],
        ambient: [0.1; 3],
        camera,
        background: None,
    }
}
