//! Whether an object lies inside the bin, on the true (rendered) geometry: within the inner
//! footprint and not below the floor, by the support points of its convex parts.

use parry3d::math::{Pose, Vector};

use crate::scene::{Bin, PlacedObject, Scene};
use crate::shapes::{ShapePart, parts};

/// Tolerance of [`inside_bin`]: how far (metres) an object may reach past a wall's inner face or
/// below the floor's top and still count as inside (contacts resolve to within a fraction of it).
pub const INSIDE_TOLERANCE_M: f32 = 0.002;

/// Extent of an object's parts along world direction `dir` (unit): the largest `dir . p` over its
/// points p, metres.
pub(super) fn support_extent(
    world_from_object: &Pose,
    parts: &[crate::shapes::ShapePart],
    dir: Vector,
) -> f32 {
    parts
        .iter()
        .map(|part| {
            let pose = world_from_object * part.object_from_part;
            let support = part
                .shape
                .as_support_map()
                .expect("object parts are convex support-map shapes");
            support.support_point(&pose, dir).dot(dir)
        })
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Whether `object` at `world_from_object` lies within the inner footprint of `bin` and on or above
/// its floor, to [`INSIDE_TOLERANCE_M`]. Exact for the convex parts (support points, not AABBs).
pub(super) fn inside_footprint(bin: &Bin, parts: &[ShapePart], world_from_object: &Pose) -> bool {
    let reach = |dir: Vector| support_extent(world_from_object, parts, dir);
    let tol = INSIDE_TOLERANCE_M;
    reach(Vector::X) <= bin.half_x + tol
        && reach(-Vector::X) <= bin.half_x + tol
        && reach(Vector::Y) <= bin.half_y + tol
        && reach(-Vector::Y) <= bin.half_y + tol
        && reach(-Vector::Z) <= tol
}

/// Whether `object` (at its settled pose) lies inside `scene`'s bin: within the inner footprint and
/// not below the floor, to [`INSIDE_TOLERANCE_M`]. Height is not limited: a pile may rise above the
/// walls.
pub fn inside_bin(scene: &Scene, object: &PlacedObject) -> bool {
    inside_footprint(&scene.bin, &parts(&object.shape), &object.world_from_object)
}

#[cfg(test)]
mod tests {
    use parry3d::math::Rotation;

    use super::*;
    use crate::physics::test_scenes::*;

    #[test]
    fn inside_bin_checks_every_wall_and_the_floor() {
        let upright = |x: f32, y: f32, z: f32| can_at(Pose::from_translation(Vector::new(x, y, z)));
        let scene = scene_with(vec![]);
        // Standing on the floor in a corner, touching two walls: inside.
        assert!(inside_bin(&scene, &upright(0.27, 0.17, 0.05)));
        assert!(inside_bin(&scene, &upright(-0.27, -0.17, 0.05)));
        // High above the floor but over the footprint: inside (a pile may rise above the walls).
        assert!(inside_bin(&scene, &upright(0.0, 0.0, 0.5)));
        // 5 mm through a wall, or sunk 5 mm into the floor: outside.
        assert!(!inside_bin(&scene, &upright(0.275, 0.0, 0.05)));
        assert!(!inside_bin(&scene, &upright(0.0, -0.175, 0.05)));
        assert!(!inside_bin(&scene, &upright(0.0, 0.0, 0.045)));
        // Lying along x, centre inside, but its end over the +x wall: outside. The same can lying
        // along y fits.
        let along_x = Rotation::from_rotation_y(std::f32::consts::FRAC_PI_2);
        let lying = |x: f32, rotation: Rotation| {
            can_at(Pose::from_parts(Vector::new(x, 0.0, 0.03), rotation))
        };
        assert!(!inside_bin(&scene, &lying(0.27, along_x)));
        assert!(inside_bin(&scene, &lying(0.25, along_x)));
        let along_y = Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2);
        assert!(inside_bin(&scene, &lying(0.27, along_y)));
    }
}
