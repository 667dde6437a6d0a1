//! The scene's geometry: every part (object parts, the bin's cuboids, the table) as a primitive in
//! world frame, in one parry [`Bvh`] over their bounding boxes, walked best-first for a ray's first
//! [`Hit`] ([`SceneGeometry::cast`]) or any hit ([`SceneGeometry::occluded`]).

use std::cell::Cell;

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Mat3, Pose, Vector};
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::Ray;
use parry3d::shape::SharedShape;

use super::camera::MAX_DEPTH_M;
use super::ray_shapes::LocalShape;
use crate::scene::Scene;
use crate::shapes::{self, PartKind};

/// Instance id of pixels that see the bin (floor or walls).
pub const BIN_ID: u16 = u16::MAX - 1;
/// Instance id of pixels that see the table under the bin or nothing.
pub const BACKGROUND_ID: u16 = u16::MAX;

/// Half size of the table plane around the bin, metres.
const TABLE_HALF_SIZE: f32 = 20.0;
/// Thickness of the table slab, metres.
const TABLE_THICKNESS: f32 = 0.05;

/// What a primitive belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    /// Part of object `index` (its index in [`Scene::objects`]), drawn with the `part` material.
    Object {
        /// Index in [`Scene::objects`].
        index: u16,
        /// Which of the object's materials.
        part: PartKind,
    },
    /// The bin's floor or a wall.
    Bin,
    /// The table the bin stands on.
    Table,
}

impl Surface {
    /// The instance id written for this surface.
    pub fn instance_id(self) -> u16 {
        match self {
            Surface::Object { index, .. } => index,
            Surface::Bin => BIN_ID,
            Surface::Table => BACKGROUND_ID,
        }
    }
}

/// One leaf of the acceleration structure.
pub(super) struct Primitive {
    pub(super) surface: Surface,
    world_from_part: RigidMatrix,
    pub(super) part_from_world: RigidMatrix,
    shape: LocalShape,
}

/// A rigid transform `x -> rotation x + translation` with its rotation as a matrix: applying it
/// takes 9 multiplications per vector, against about 15 by the unit quaternion of a [`Pose`]
/// (the two agree to rounding, about 1e-7 relative).
#[derive(Clone, Copy, Debug)]
pub(super) struct RigidMatrix {
    rotation: Mat3,
    translation: Vector,
}

impl RigidMatrix {
    fn from_pose(pose: &Pose) -> RigidMatrix {
        RigidMatrix {
            rotation: Mat3::from_quat(pose.rotation),
            translation: pose.translation,
        }
    }

    pub(super) fn transform_point(&self, p: Vector) -> Vector {
        self.rotation * p + self.translation
    }

    fn transform_vector(&self, v: Vector) -> Vector {
        self.rotation * v
    }
}

impl Primitive {
    /// First entry of the world ray `origin + t dir` with `0 < t < max_t`: `(t, outward normal,
    /// world frame)`.
    pub(super) fn cast_world(
        &self,
        origin: Vector,
        dir: Vector,
        max_t: f32,
    ) -> Option<(f32, Vector)> {
        self.cast_from_part_origin(self.part_from_world.transform_point(origin), dir, max_t)
    }

    /// [`Primitive::cast_world`] for a ray whose origin is given in the part frame (as
    /// `part_from_world` maps it) and whose direction is in the world frame: rays from one point
    /// (the camera's) transform their origin once per primitive.
    pub(super) fn cast_from_part_origin(
        &self,
        local_origin: Vector,
        dir: Vector,
        max_t: f32,
    ) -> Option<(f32, Vector)> {
        let local_dir = self.part_from_world.transform_vector(dir);
        let (t, normal) = self.shape.cast(local_origin, local_dir, max_t)?;
        Some((t, self.world_from_part.transform_vector(normal)))
    }
}

/// A ray's first hit.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter of the hit (the ray's direction need not be unit; for camera rays from the
    /// camera centre along [`pixel_direction_camera`](super::pixel_direction_camera) it is the
    /// depth in metres).
    pub t: f32,
    /// Unit outward surface normal, world frame.
    pub normal_world: Vector,
    /// What was hit.
    pub surface: Surface,
}

/// The scene's parts in world frame with a parry [`Bvh`] over their bounding boxes.
pub struct SceneGeometry {
    pub(super) primitives: Vec<Primitive>,
    pub(super) aabbs: Vec<Aabb>,
    bvh: Bvh,
    /// Primitive index range of each object, in [`Scene::objects`] order.
    pub(super) object_ranges: Vec<std::ops::Range<usize>>,
}

impl SceneGeometry {
    /// Builds the geometry of `scene`: every object part, the bin's floor and walls, the table.
    pub fn new(scene: &Scene) -> SceneGeometry {
        let mut primitives = Vec::new();
        let mut aabbs = Vec::new();
        let mut object_ranges = Vec::with_capacity(scene.objects.len());
        let push = |primitives: &mut Vec<Primitive>,
                    aabbs: &mut Vec<Aabb>,
                    surface: Surface,
                    pose: Pose,
                    shape: &SharedShape| {
            aabbs.push(shape.compute_aabb(&pose));
            primitives.push(Primitive {
                surface,
                world_from_part: RigidMatrix::from_pose(&pose),
                part_from_world: RigidMatrix::from_pose(&pose.inverse()),
                shape: LocalShape::from_shared(shape),
            });
        };
        for (index, object) in scene.objects.iter().enumerate() {
            let start = aabbs.len();
            for part in shapes::render_parts(&object.shape) {
                push(
                    &mut primitives,
                    &mut aabbs,
                    Surface::Object {
                        index: index as u16,
                        part: part.kind,
                    },
                    object.world_from_object * part.object_from_part,
                    &part.shape,
                );
            }
            object_ranges.push(start..aabbs.len());
        }
        for (pose, shape) in shapes::bin_parts(&scene.bin) {
            push(&mut primitives, &mut aabbs, Surface::Bin, pose, &shape);
        }
        let table_top = -scene.bin.wall_thickness;
        push(
            &mut primitives,
            &mut aabbs,
            Surface::Table,
            Pose::from_translation(Vector::new(0.0, 0.0, table_top - 0.5 * TABLE_THICKNESS)),
            &SharedShape::cuboid(TABLE_HALF_SIZE, TABLE_HALF_SIZE, 0.5 * TABLE_THICKNESS),
        );
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs);
        SceneGeometry {
            primitives,
            aabbs,
            bvh,
            object_ranges,
        }
    }

    /// First hit of `origin + t dir` (world frame) with `0 < t < max_t`.
    pub fn cast(&self, origin: Vector, dir: Vector, max_t: f32) -> Option<Hit> {
        let ray = Ray::new(origin, dir);
        let best: Cell<Option<(f32, Vector, u32)>> = Cell::new(None);
        self.bvh.cast_ray(&ray, max_t, |leaf, best_t| {
            let (t, normal) = self.primitives[leaf as usize].cast_world(origin, dir, best_t)?;
            best.set(Some((t, normal, leaf)));
            Some(t)
        })?;
        let (t, normal, leaf) = best.get()?;
        Some(Hit {
            t,
            normal_world: normal,
            surface: self.primitives[leaf as usize].surface,
        })
    }

    /// Whether anything lies on `origin + t dir` for `0 < t < max_t` (any hit: the walk stops at
    /// the first one found).
    pub fn occluded(&self, origin: Vector, dir: Vector, max_t: f32) -> bool {
        let ray = Ray::new(origin, dir);
        // Reporting a hit at a cost of ~0 prunes every node still queued, ending the walk.
        self.bvh
            .cast_ray(&ray, max_t, |leaf, best_t| {
                self.primitives[leaf as usize]
                    .cast_world(origin, dir, best_t)
                    .map(|_| f32::MIN_POSITIVE)
            })
            .is_some()
    }

    /// First hit of the ray with object `index` alone (every other part ignored).
    pub fn cast_object(&self, index: usize, origin: Vector, dir: Vector) -> Option<(f32, Vector)> {
        let mut best: Option<(f32, Vector)> = None;
        for p in self.object_ranges[index].clone() {
            let max_t = best.map_or(MAX_DEPTH_M, |(t, _)| t);
            if aabb_ray_entry(&self.aabbs[p], origin, dir, max_t).is_none() {
                continue;
            }
            if let Some(hit) = self.primitives[p].cast_world(origin, dir, max_t) {
                best = Some(hit);
            }
        }
        best
    }

    /// Object `index` as seen from world point `origin`, for [`ObjectFromPoint::hit_by`].
    pub(super) fn object_from(&self, index: usize, origin: Vector) -> ObjectFromPoint {
        let parts = self.object_ranges[index].clone();
        ObjectFromPoint {
            origin_in_part: parts
                .clone()
                .map(|p| self.primitives[p].part_from_world.transform_point(origin))
                .collect(),
            parts,
            origin,
        }
    }

    /// World-frame bounding box of object `index`.
    pub fn object_aabb(&self, index: usize) -> Aabb {
        let range = self.object_ranges[index].clone();
        let mut aabb = self.aabbs[range.start];
        for p in range {
            aabb = aabb_union(&aabb, &self.aabbs[p]);
        }
        aabb
    }

    /// Number of objects.
    pub fn num_objects(&self) -> usize {
        self.object_ranges.len()
    }
}

/// One object's parts and a ray origin shared by many rays (the camera centre), transformed into
/// each part's frame once.
pub(super) struct ObjectFromPoint {
    /// The object's primitive indices.
    parts: std::ops::Range<usize>,
    /// The origin, world frame.
    origin: Vector,
    /// The origin in each part's frame, in `parts` order.
    origin_in_part: Vec<Vector>,
}

impl ObjectFromPoint {
    /// Whether the ray from the origin along world `dir` meets the object with `0 < t <
    /// MAX_DEPTH_M`: the same answer as `cast_object(..).is_some()`, from the first part hit.
    pub(super) fn hit_by(&self, geometry: &SceneGeometry, dir: Vector) -> bool {
        self.parts
            .clone()
            .zip(&self.origin_in_part)
            .any(|(p, &local_origin)| {
                aabb_ray_entry(&geometry.aabbs[p], self.origin, dir, MAX_DEPTH_M).is_some()
                    && geometry.primitives[p]
                        .cast_from_part_origin(local_origin, dir, MAX_DEPTH_M)
                        .is_some()
            })
    }
}

fn aabb_union(a: &Aabb, b: &Aabb) -> Aabb {
    Aabb::new(a.mins.min(b.mins), a.maxs.max(b.maxs))
}

/// Entry parameter of a ray into a box (0 if it starts inside), if it enters before `max_t`.
fn aabb_ray_entry(aabb: &Aabb, o: Vector, d: Vector, max_t: f32) -> Option<f32> {
    let mut t_near = 0.0f32;
    let mut t_far = max_t;
    for i in 0..3 {
        let inv = 1.0 / d[i];
        let mut t0 = (aabb.mins[i] - o[i]) * inv;
        let mut t1 = (aabb.maxs[i] - o[i]) * inv;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        // NaN (0 * inf, a ray in the slab's plane) leaves the bounds unchanged.
        if t0 > t_near {
            t_near = t0;
        }
        if t1 < t_far {
            t_far = t1;
        }
        if t_near > t_far {
            return None;
        }
    }
    Some(t_near)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::render::camera::{CameraRays, project_camera_point};
    use crate::render::test_scenes::uniform;
    use crate::scene::ObjectClass;

    /// The alone mask's any-part test from the camera answers as `cast_object(..).is_some()`.
    #[test]
    fn object_hit_from_the_camera_matches_cast_object() {
        let config = crate::sample::SceneConfig {
            classes: ObjectClass::ALL.to_vec(),
            object_counts: vec![20],
            ..crate::sample::SceneConfig::default()
        };
        let scene = crate::sample::sample_scene(&config, 4, 1).expect("scene");
        let geometry = SceneGeometry::new(&scene);
        let rays = CameraRays::new(&scene.camera);
        let k = &scene.camera.intrinsics;
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut hits = 0;
        let camera_from_world = scene.camera.world_from_camera.inverse();
        for index in 0..geometry.num_objects() {
            let object = geometry.object_from(index, rays.origin);
            // Rays within 40 px of the object's box centre.
            let centre = camera_from_world.transform_point(geometry.object_aabb(index).center());
            let [cu, cv] = project_camera_point(k, centre);
            for _ in 0..2000 {
                let u = cu + 40.0 * uniform(&mut rng);
                let v = cv + 40.0 * uniform(&mut rng);
                let dir = rays.dir(k, u, v);
                let expected = geometry.cast_object(index, rays.origin, dir).is_some();
                assert_eq!(
                    object.hit_by(&geometry, dir),
                    expected,
                    "object {index} at ({u}, {v})"
                );
                hits += expected as usize;
            }
        }
        assert!(
            hits > 5000 && hits < 35_000,
            "{hits} hits of 40000: too few of one kind"
        );
    }
}
