//! What the simulation collides: the bin with floor and walls grown thick outwards and downwards,
//! and each object as one compound of its convex parts with cylinders replaced by prisms.

use parry3d::math::Pose;
use parry3d::shape::SharedShape;

use crate::scene::Bin;
use crate::shapes::{bin_parts, parts, z_frustum};

/// Thickness of the bin's floor and walls in the simulation, metres: thick enough that no falling
/// part can tunnel through in one step.
const COLLISION_BIN_THICKNESS_M: f32 = 0.1;

/// The bin as the simulation sees it: the inner faces of [`bin_parts`] (floor top at z = 0, walls'
/// inner faces on the footprint), but floor and walls [`COLLISION_BIN_THICKNESS_M`] thick, grown
/// downwards and outwards where no object at rest inside the bin can touch them.
pub(super) fn collision_bin_parts(bin: &Bin) -> Vec<(Pose, SharedShape)> {
    let thick = Bin {
        wall_thickness: bin.wall_thickness.max(COLLISION_BIN_THICKNESS_M),
        ..bin.clone()
    };
    bin_parts(&thick)
}

/// Sides of the prisms that stand in for cylinders in the simulation.
const PRISM_SIDES: usize = 16;

/// The compound collider of an object: its parts, with every cylinder replaced by the prism of
/// [`PRISM_SIDES`] sides circumscribed about it. A smooth cylinder lying on the floor rolls for
/// ever (rapier models no rolling resistance) and rocks on its polygonal contact manifold; the
/// prism comes to rest on a face, where the true cylinder just touches what the face touches. The
/// prism's edges reach out `r (1 / cos(pi / 16) - 1)`, 2 % of the radius, so the rendered cylinders
/// never interpenetrate but may float up to a millimetre off a neighbour.
pub(super) fn collision_shape(shape: &crate::scene::ObjectShape) -> SharedShape {
    // Circumradius of the prism whose faces touch the cylinder.
    let corner = |radius: f32| radius / (std::f32::consts::PI / PRISM_SIDES as f32).cos();
    // A can's end discs are only paint: one prism of its full height has no thin slabs for a
    // falling corner to slip between.
    if let crate::scene::ObjectShape::Can { radius, height } = *shape {
        let prism = z_frustum(corner(radius), corner(radius), 0.5 * height, PRISM_SIDES);
        return SharedShape::compound(vec![(Pose::IDENTITY, prism)]);
    }
    let shapes = parts(shape)
        .into_iter()
        .map(|part| match part.shape.as_cylinder() {
            // The cylinder part's pose turns its y onto object z; the prism is built along z.
            Some(c) => (
                Pose::from_translation(part.object_from_part.translation),
                z_frustum(
                    corner(c.radius),
                    corner(c.radius),
                    c.half_height,
                    PRISM_SIDES,
                ),
            ),
            // Every other part (a bottle's shoulder, a box, a mesh class's convex parts) as it is.
            None => (part.object_from_part, part.shape),
        })
        .collect();
    SharedShape::compound(shapes)
}
