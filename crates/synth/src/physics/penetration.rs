//! Penetration depths between convex parts on the true (rendered) geometry: of two shapes (the
//! smallest overlap of their projections), of every pair of placed objects and of each object with
//! the bin ([`penetrations`]), and the deepest of a scene ([`max_penetration_m`]).

use parry3d::bounding_volume::{Aabb, BoundingVolume};
use parry3d::math::{Pose, Vector};
use parry3d::query::{contact, distance};
use parry3d::shape::{SharedShape, SupportMap};

use crate::scene::{Bin, Scene};
use crate::shapes::{ShapePart, bin_parts, bounding_radius, parts};

/// Overlap of the projections of two convex shapes on the unit direction `dir`, metres (negative:
/// a gap along it, so a separating axis).
fn projected_overlap(a: &(Pose, &dyn SupportMap), b: &(Pose, &dyn SupportMap), dir: Vector) -> f32 {
    let a_max = a.1.support_point(&a.0, dir).dot(dir);
    let a_min = a.1.support_point(&a.0, -dir).dot(dir);
    let b_max = b.1.support_point(&b.0, dir).dot(dir);
    let b_min = b.1.support_point(&b.0, -dir).dot(dir);
    (a_max - b_min).min(b_max - a_min)
}

/// The support map of a convex part.
fn support_map(shape: &SharedShape) -> &dyn SupportMap {
    shape
        .as_support_map()
        .expect("object and bin parts are convex support-map shapes")
}

/// Directions tried first by [`penetration`]: a Fibonacci sphere of this many points.
const DEPTH_DIRECTIONS: usize = 128;

/// Penetration depth of two convex shapes, metres (0 when apart or touching): the shortest
/// translation that separates them, which for convex shapes is the smallest overlap of their
/// projections over all directions. GJK's distance decides whether they overlap at all; then the
/// smallest overlap is searched from EPA's normal, the centre line and a sphere of directions, and
/// refined locally. Each direction's overlap bounds the depth from above, so the result is never
/// less than the true depth (and within a few micrometres of it). EPA alone is not enough: on a
/// cylinder's curved support function it can report a centimetre for shapes that barely touch.
///
/// Once some direction shows an overlap of at most `enough_m`, that bound is returned at once:
/// callers asking "deeper than `enough_m`?" need no more.
fn penetration(
    pose_a: &Pose,
    a: &SharedShape,
    pose_b: &Pose,
    b: &SharedShape,
    enough_m: f32,
) -> f32 {
    let apart = distance(pose_a, a.as_ref(), pose_b, b.as_ref())
        .expect("convex-convex distance is supported")
        .distance
        > 0.0;
    if apart {
        return 0.0;
    }
    let (sa, sb) = ((*pose_a, support_map(a)), (*pose_b, support_map(b)));
    let overlap = |dir: Vector| projected_overlap(&sa, &sb, dir);

    let mut candidates = Vec::with_capacity(DEPTH_DIRECTIONS + 2);
    if let Ok(Some(c)) = contact(pose_a, a.as_ref(), pose_b, b.as_ref(), 0.0) {
        candidates.push(c.normal1);
    }
    candidates.push(pose_b.translation - pose_a.translation);
    let golden = std::f32::consts::PI * (3.0 - 5.0f32.sqrt());
    for k in 0..DEPTH_DIRECTIONS {
        let z = 1.0 - 2.0 * (k as f32 + 0.5) / DEPTH_DIRECTIONS as f32;
        let r = (1.0 - z * z).sqrt();
        let (s, c) = (golden * k as f32).sin_cos();
        candidates.push(Vector::new(r * c, r * s, z));
    }
    let mut best_dir = Vector::Z;
    let mut best = f32::INFINITY;
    for dir in candidates {
        if let Some(dir) = dir.try_normalize() {
            let o = overlap(dir);
            if o < best {
                best = o;
                best_dir = dir;
            }
            if best <= enough_m {
                return best.max(0.0);
            }
        }
    }
    // Local refinement: tilt the best direction towards its tangents, halving the angle when no
    // tilt improves.
    let mut step = 0.1f32;
    while step > 1e-4 {
        let (t1, t2) = best_dir.any_orthonormal_pair();
        let mut improved = false;
        for tangent in [t1, -t1, t2, -t2] {
            let dir = (best_dir + step * tangent).normalize();
            let o = overlap(dir);
            if o < best {
                best = o;
                best_dir = dir;
                improved = true;
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    best.max(0.0)
}

/// One penetration between placed objects, or between an object and the bin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Penetration {
    /// Index of the first object.
    pub first: usize,
    /// Index of the second object, `None` for the bin.
    pub second: Option<usize>,
    /// Depth, metres (> 0).
    pub depth_m: f32,
}

/// Every penetration deeper than `min_depth_m` (metres) among objects of the given shapes at the
/// given world poses (`world_from_object`) in `bin`, by the true (rendered) parts: object pairs
/// whose bounding spheres meet, and each object against the floor and walls.
pub fn penetrations(
    bin: &Bin,
    objects: &[(&crate::scene::ObjectShape, Pose)],
    min_depth_m: f32,
) -> Vec<Penetration> {
    let all_parts: Vec<Vec<ShapePart>> = objects.iter().map(|(shape, _)| parts(shape)).collect();
    let placed: Vec<(&[ShapePart], f32, Pose)> = objects
        .iter()
        .zip(&all_parts)
        .map(|((shape, pose), parts)| (parts.as_slice(), bounding_radius(shape), *pose))
        .collect();
    penetrations_of_parts(&bin_parts(bin), &placed, min_depth_m)
}

/// [`penetrations`] of objects given as (parts, bounding radius, `world_from_object`), against the
/// bin's parts (world frame).
pub(super) fn penetrations_of_parts(
    bin: &[(Pose, SharedShape)],
    objects: &[(&[ShapePart], f32, Pose)],
    min_depth_m: f32,
) -> Vec<Penetration> {
    // Per object: its parts in the world frame with their AABBs.
    let world: Vec<Vec<(Pose, &SharedShape, Aabb)>> = objects
        .iter()
        .map(|(parts, _, world_from_object)| {
            parts
                .iter()
                .map(|p| {
                    let pose = *world_from_object * p.object_from_part;
                    (pose, &p.shape, p.shape.compute_aabb(&pose))
                })
                .collect()
        })
        .collect();
    let bin: Vec<(Pose, &SharedShape, Aabb)> = bin
        .iter()
        .map(|(pose, shape)| (*pose, shape, shape.compute_aabb(pose)))
        .collect();
    let deepest = |a: &[(Pose, &SharedShape, Aabb)], b: &[(Pose, &SharedShape, Aabb)]| {
        let mut depth = 0.0f32;
        for (pose_a, shape_a, aabb_a) in a {
            for (pose_b, shape_b, aabb_b) in b {
                if aabb_a.intersects(aabb_b) {
                    depth = depth.max(penetration(pose_a, shape_a, pose_b, shape_b, min_depth_m));
                }
            }
        }
        depth
    };
    let mut found = Vec::new();
    for (i, (_, radius_i, pose_i)) in objects.iter().enumerate() {
        let depth_m = deepest(&world[i], &bin);
        if depth_m > min_depth_m {
            found.push(Penetration {
                first: i,
                second: None,
                depth_m,
            });
        }
        for (j, (_, radius_j, pose_j)) in objects.iter().enumerate().skip(i + 1) {
            if (pose_i.translation - pose_j.translation).length() < radius_i + radius_j {
                let depth_m = deepest(&world[i], &world[j]);
                if depth_m > min_depth_m {
                    found.push(Penetration {
                        first: i,
                        second: Some(j),
                        depth_m,
                    });
                }
            }
        }
    }
    found
}

/// Deepest penetration (metres, >= 0) between any two objects of `scene`, or between an object and
/// the bin, on the true (rendered) parts; see [`penetrations`].
pub fn max_penetration_m(scene: &Scene) -> f32 {
    let objects: Vec<_> = scene
        .objects
        .iter()
        .map(|o| (&o.shape, o.world_from_object))
        .collect();
    penetrations(&scene.bin, &objects, 0.0)
        .iter()
        .map(|p| p.depth_m)
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use parry3d::math::Rotation;

    use super::*;
    use crate::physics::test_scenes::*;

    #[test]
    fn max_penetration_measures_known_overlaps() {
        let upright = |x: f32, z: f32| can_at(Pose::from_translation(Vector::new(x, 0.0, z)));
        // Two cans side by side, 4 mm overlap of their walls; both standing exactly on the floor.
        let scene = scene_with(vec![upright(0.0, 0.05), upright(0.056, 0.05)]);
        assert!((max_penetration_m(&scene) - 0.004).abs() < 2e-4);
        // Apart, and sunk 3 mm into the floor.
        let scene = scene_with(vec![upright(-0.1, 0.047), upright(0.1, 0.05)]);
        assert!((max_penetration_m(&scene) - 0.003).abs() < 2e-4);
        // Apart and resting: zero.
        let scene = scene_with(vec![upright(-0.1, 0.05), upright(0.1, 0.05)]);
        assert!(max_penetration_m(&scene) < 1e-5);
    }

    #[test]
    fn penetrations_name_the_pair_and_the_bin() {
        let upright = |x: f32, z: f32| can_at(Pose::from_translation(Vector::new(x, 0.0, z)));
        // Object 1 overlaps object 2 by 2 mm and sinks 4 mm into the floor; object 0 is free.
        let scene = scene_with(vec![
            upright(-0.2, 0.05),
            upright(0.0, 0.046),
            upright(0.058, 0.05),
        ]);
        let objects: Vec<_> = scene
            .objects
            .iter()
            .map(|o| (&o.shape, o.world_from_object))
            .collect();
        let found = penetrations(&scene.bin, &objects, 0.001);
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].first, found[0].second), (1, None));
        assert!((found[0].depth_m - 0.004).abs() < 2e-4);
        assert_eq!((found[1].first, found[1].second), (1, Some(2)));
        assert!((found[1].depth_m - 0.002).abs() < 2e-4);
        // Above the threshold only the floor contact remains.
        assert_eq!(penetrations(&scene.bin, &objects, 0.003).len(), 1);
    }

    #[test]
    fn penetration_depth_is_exact_for_tilted_boxes() {
        // A cube tilted 45 degrees about z, its edge pushed 5 mm into an upright cube's face: the
        // depth is along x. EPA alone can be off here; the direction search must find 5 mm.
        let cube = SharedShape::cuboid(0.05, 0.05, 0.05);
        let reach = 0.05 * std::f32::consts::SQRT_2;
        let a = Pose::IDENTITY;
        let b = Pose::from_parts(
            Vector::new(0.05 + reach - 0.005, 0.0, 0.0),
            Rotation::from_rotation_z(std::f32::consts::FRAC_PI_4),
        );
        assert!((penetration(&a, &cube, &b, &cube, 0.0) - 0.005).abs() < 1e-4);
        let apart = Pose::from_translation(Vector::new(0.2, 0.0, 0.0));
        assert_eq!(penetration(&a, &cube, &apart, &cube, 0.0), 0.0);
        // Asked only whether it exceeds 1 cm: some bound of at most 1 cm comes back.
        assert!(penetration(&a, &cube, &b, &cube, 0.01) <= 0.01);
    }
}
