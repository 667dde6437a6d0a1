//! What a scene is: the bin, the objects with their shapes, poses and materials, the lights and the camera.
//!
//! A [`Scene`] is fully determined by `(seed, image index)` and the [`crate::sample::SceneConfig`]: every random choice
//! (bin size, object dimensions, drop poses, materials, lights, camera) is made while sampling it, so the
//! renderer and the annotator are pure functions of the scene.
//!
//! Frames and units: the world frame has its origin at the centre of the bin floor, z up, metres.
//! Object frames have their origin at the object's bounding-box centre and z along the long axis
//! (towards the neck for bottles), as docs/design.md fixes for the `pose` annotation.

use detr_pose_dataset::classes::{BUILTIN_CLASSES, CategoryIds, ClassInfo};
use parry3d::math::{Pose, Vector};

use crate::objects::MeshClass;

/// Object classes: the built-in parametric ones, whose ids, names and symmetries are the class
/// table's (`detr_pose_dataset::classes::BUILTIN_CLASSES`: bottle 1, can 2, box 3), and classes
/// read from the user's meshes (`generate --objects-spec`, [`crate::objects`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ObjectClass {
    /// A bottle: body, shoulder, neck and cap; the direction points from base to neck.
    Bottle,
    /// A can: a cylinder; its direction has either sign (`flip` symmetry).
    Can,
    /// A box: a cuboid; long axis along its longest side, either sign (`flip` symmetry).
    Box,
    /// A class of the objects spec: a mesh with its own name, id and symmetry.
    Mesh(&'static MeshClass),
}

/// Rotational symmetry of a class as it matters for the 2-D direction (the category's `symmetry`).
pub use detr_pose_dataset::coco::Symmetry;

impl ObjectClass {
    /// Every built-in class, in category-id order.
    pub const ALL: [ObjectClass; 3] = [ObjectClass::Bottle, ObjectClass::Can, ObjectClass::Box];

    /// A built-in class's row of the class table ([`BUILTIN_CLASSES`], in the order of [`Self::ALL`]),
    /// or a mesh class's own entry.
    fn info(self) -> Result<&'static ClassInfo, &'static MeshClass> {
        match self {
            ObjectClass::Bottle => Ok(&BUILTIN_CLASSES[0]),
            ObjectClass::Can => Ok(&BUILTIN_CLASSES[1]),
            ObjectClass::Box => Ok(&BUILTIN_CLASSES[2]),
            ObjectClass::Mesh(class) => Err(class),
        }
    }

    /// Category id under our numbering (bottle 1, can 2, box 3; a mesh class's own).
    pub fn category_id(self) -> u32 {
        match self.info() {
            Ok(info) => info.id as u32,
            Err(mesh) => mesh.id,
        }
    }

    /// Category id under `ids` (ours, or COCO's: bottle 44, can 47, box 84; a mesh class's
    /// `coco_id`, else its own id, which `generate` refuses with COCO's numbering).
    pub fn category_id_in(self, ids: CategoryIds) -> u32 {
        match (self.info(), ids) {
            (Ok(info), _) => ids.id(info) as u32,
            (Err(mesh), CategoryIds::Own) => mesh.id,
            (Err(mesh), CategoryIds::Coco) => mesh.coco_id.unwrap_or(mesh.id),
        }
    }

    /// Category name as written in annotations.json (and accepted by `--classes` for the built-in
    /// classes).
    pub fn name(self) -> &'static str {
        match self.info() {
            Ok(info) => info.name,
            Err(mesh) => mesh.name.as_str(),
        }
    }

    /// Parses a `--classes` entry (a built-in class).
    pub fn from_name(name: &str) -> Option<ObjectClass> {
        ObjectClass::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Symmetry of the class's direction.
    pub fn symmetry(self) -> Symmetry {
        match self.info() {
            Ok(info) => info.symmetry,
            Err(mesh) => mesh.symmetry,
        }
    }
}

/// Dimensions of one object, metres. The object frame's z is the long axis.
#[derive(Clone, Debug, PartialEq)]
pub enum ObjectShape {
    /// Bottle along +z from base (z = -total/2) to cap (z = +total/2).
    Bottle {
        /// Radius of the cylindrical body.
        body_radius: f32,
        /// Height of the cylindrical body.
        body_height: f32,
        /// Height of the shoulder, a frustum from body radius to neck radius.
        shoulder_height: f32,
        /// Radius of the neck.
        neck_radius: f32,
        /// Height of the neck.
        neck_height: f32,
        /// Radius of the cap (slightly larger than the neck).
        cap_radius: f32,
        /// Height of the cap.
        cap_height: f32,
    },
    /// Upright cylinder centred on the origin, axis z.
    Can {
        /// Radius.
        radius: f32,
        /// Height along z.
        height: f32,
    },
    /// Cuboid centred on the origin; `half_extents.z` is the largest.
    Box {
        /// Half sizes along x, y, z.
        half_extents: Vector,
    },
    /// A mesh class's mesh, as placed in the object frame ([`crate::objects::model`]).
    Mesh(&'static MeshClass),
}

/// Surface appearance of one part, in linear RGB [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    /// Diffuse albedo.
    pub albedo: [f32; 3],
    /// Specular reflectance (0 = matte).
    pub specular: f32,
    /// Blinn-Phong exponent.
    pub shininess: f32,
    /// Optional label band (bottles, cans): colour and its z range in the object frame, metres.
    pub label: Option<Label>,
}

/// A coloured band around a bottle body or a can, between two heights of the object frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Label {
    /// Label albedo.
    pub albedo: [f32; 3],
    /// Lower z of the band, object frame, metres.
    pub z_min: f32,
    /// Upper z of the band, object frame, metres.
    pub z_max: f32,
    /// Number of stripes drawn around the band (0 = plain), so the label has texture.
    pub stripes: u32,
}

/// One object after the physics drop.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacedObject {
    /// Class.
    pub class: ObjectClass,
    /// Dimensions.
    pub shape: ObjectShape,
    /// Settled pose: object frame -> world frame (metres).
    pub world_from_object: Pose,
    /// Main material (bottle body, can wall, box faces).
    pub material: Material,
    /// Cap / lid material (bottles: the cap; cans: the end discs).
    pub accent: Material,
}

/// The open-topped bin: a floor at z = 0 and four walls, inner dimensions in metres.
#[derive(Clone, Debug, PartialEq)]
pub struct Bin {
    /// Inner half size along world x.
    pub half_x: f32,
    /// Inner half size along world y.
    pub half_y: f32,
    /// Wall height above the floor.
    pub wall_height: f32,
    /// Wall thickness.
    pub wall_thickness: f32,
    /// Floor and wall material.
    pub material: Material,
    /// Checker size of the floor texture, metres (0 = plain).
    pub texture_cell: f32,
}

/// A point light that casts shadows.
#[derive(Clone, Debug, PartialEq)]
pub struct Light {
    /// Position, world frame, metres.
    pub position_world: Vector,
    /// Linear RGB intensity (multiplies the shading).
    pub color: [f32; 3],
}

/// Pinhole intrinsics in pixels (OpenCV convention: x right, y down, z forward).
#[derive(Clone, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// The camera: intrinsics and where it sits.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// OpenCV camera frame (x right, y down, z forward) -> world frame.
    pub world_from_camera: Pose,
}

/// A complete scene, ready to render.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// The bin.
    pub bin: Bin,
    /// Settled objects; their index is the instance id (0-based) in renders and annotations.
    pub objects: Vec<PlacedObject>,
    /// Lights (at least one).
    pub lights: Vec<Light>,
    /// Ambient light, linear RGB.
    pub ambient: [f32; 3],
    /// Camera.
    pub camera: Camera,
    /// An image laid on the table under the bin (the look file's backgrounds), if any.
    pub background: Option<TableImage>,
}

/// A background image on the table: it covers the square of side `size_m` centred on `centre_m`
/// (world x, y), turned by `angle` about the vertical.
#[derive(Clone, Debug, PartialEq)]
pub struct TableImage {
    /// The image.
    pub image: std::sync::Arc<crate::look::BackgroundImage>,
    /// Side of the square, metres.
    pub size_m: f32,
    /// Centre of the square, world x and y, metres.
    pub centre_m: [f32; 2],
    /// Turn about world z, radians.
    pub angle: f32,
}

impl TableImage {
    /// The image's colour at world point `p` on the table (linear RGB), `None` outside it.
    pub fn colour_at(&self, p: Vector) -> Option<[f32; 3]> {
        let (s, c) = self.angle.sin_cos();
        let (x, y) = (p.x - self.centre_m[0], p.y - self.centre_m[1]);
        let (u, v) = (c * x + s * y, -s * x + c * y);
        self.image.at(u / self.size_m + 0.5, v / self.size_m + 0.5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The class table's rows follow the variants.
    #[test]
    fn classes_take_their_row_of_the_class_table() {
        for (class, row) in ObjectClass::ALL.into_iter().zip(&BUILTIN_CLASSES) {
            assert_eq!(class.name(), row.name);
            assert_eq!(u64::from(class.category_id()), row.id);
        }
        assert_eq!(ObjectClass::Can.symmetry(), Symmetry::Flip);
        assert_eq!(ObjectClass::Bottle.category_id(), 1);
    }
}
