//! Ray-cast renderer (parry3d): RGB with shading and shadows, depth and instance ids from the same rays.
//!
//! The scene's parts (object parts from [`crate::shapes::parts`], the bin's cuboids and a table
//! under the bin) go into one parry [`Bvh`], which [`SceneGeometry::cast`] and
//! [`SceneGeometry::occluded`] walk best-first. [`render`] takes exact 2-D bins instead (module
//! `bins`): its camera rays look up the primitives of their screen tile, nearest first, and its
//! shadow rays those of their cell in a light buffer per light; the hits are the BVH's (up to
//! exact ties). Parts are intersected in closed form where the part is a cuboid, cylinder, cone,
//! ball or convex polyhedron (the bottle shoulder), which is several times faster than parry's
//! generic GJK ray cast for support-map shapes; any other shape falls back to parry's own
//! `RayCast`.
//!
//! Per pixel the ray through the pixel centre gives the instance id and the depth; the colour is
//! ambient + for each light (hard shadow by a shadow ray) Lambert diffuse + Blinn-Phong specular,
//! in linear RGB, with the bin's checker texture and the labels' stripes. Pixels at an edge (a
//! neighbour with another id, a depth step or a colour step) are supersampled 2x2 and averaged in
//! linear RGB (adaptive anti-aliasing); then gamma to sRGB and optional seeded Gaussian sensor
//! noise.
//!
//! Conventions: OpenCV camera frame (x right, y down, z forward) and OpenCV pixel coordinates: a
//! camera point projects to `u = fx x / z + cx`, `v = fy y / z + cy`, and pixel (i, j) is centred
//! on `(u, v) = (i, j)`, so the intrinsics are the OpenCV/BOP `K` as they stand. (COCO boxes count
//! whole pixels: a box `[x, y, w, h]` spans pixel columns x..x+w-1, i.e. `u` from x - 0.5 to
//! x + w - 0.5.) Depth is z in the camera frame (distance along the optical axis), metres.

use std::cell::Cell;

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Mat3, Pose, Vector};
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::Ray;
use parry3d::shape::SharedShape;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::scene::{Camera, Intrinsics, Material, ObjectClass, Scene};
use crate::shapes::{self, PartKind};

mod bins;

use bins::{CameraBins, LightBuffer};

/// Instance id of pixels that see the bin (floor or walls).
pub const BIN_ID: u16 = u16::MAX - 1;
/// Instance id of pixels that see the table under the bin or nothing.
pub const BACKGROUND_ID: u16 = u16::MAX;

/// Offset along the normal for shadow-ray origins, metres (keeps a surface from shadowing itself).
const SHADOW_BIAS: f32 = 1e-4;
/// Half size of the table plane around the bin, metres.
const TABLE_HALF_SIZE: f32 = 20.0;
/// Thickness of the table slab, metres.
const TABLE_THICKNESS: f32 = 0.05;
/// Farthest distance a camera ray looks, in units of its (z = 1) direction, i.e. metres of depth.
const MAX_DEPTH_M: f32 = 100.0;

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

/// A part's shape in closed form, in the part frame.
enum LocalShape {
    /// Axis-aligned box of these half extents.
    Cuboid(Vector),
    /// Cylinder along the part's y axis.
    Cylinder { half_height: f32, radius: f32 },
    /// Cone along y, base (radius) at -half_height, apex at +half_height.
    Cone { half_height: f32, radius: f32 },
    /// Ball about the origin.
    Ball(f32),
    /// Convex polyhedron as the intersection of half-spaces `normal . x <= offset`.
    Planes(Vec<(Vector, f32)>),
    /// Anything else: parry's own ray cast.
    Other(SharedShape),
}

impl LocalShape {
    fn from_shared(shape: &SharedShape) -> LocalShape {
        if let Some(c) = shape.as_cuboid() {
            LocalShape::Cuboid(c.half_extents)
        } else if let Some(c) = shape.as_cylinder() {
            LocalShape::Cylinder {
                half_height: c.half_height,
                radius: c.radius,
            }
        } else if let Some(c) = shape.as_cone() {
            LocalShape::Cone {
                half_height: c.half_height,
                radius: c.radius,
            }
        } else if let Some(b) = shape.as_ball() {
            LocalShape::Ball(b.radius)
        } else if let Some(p) = shape.as_convex_polyhedron() {
            let points = p.points();
            let vertices = p.vertices_adj_to_face();
            let planes = p
                .faces()
                .iter()
                .map(|face| {
                    let vertex = vertices[face.first_vertex_or_edge as usize] as usize;
                    (face.normal, face.normal.dot(points[vertex]))
                })
                .collect();
            LocalShape::Planes(planes)
        } else {
            LocalShape::Other(shape.clone())
        }
    }

    /// First entry of the ray `origin + t dir` (part frame) with `0 < t < max_t`: `(t, outward
    /// normal, part frame)`. Rays starting inside report nothing (closed shapes seen from outside).
    fn cast(&self, origin: Vector, dir: Vector, max_t: f32) -> Option<(f32, Vector)> {
        match self {
            LocalShape::Cuboid(half) => cast_cuboid(*half, origin, dir, max_t),
            LocalShape::Cylinder {
                half_height,
                radius,
            } => cast_cylinder(*half_height, *radius, origin, dir, max_t),
            LocalShape::Cone {
                half_height,
                radius,
            } => cast_cone(*half_height, *radius, origin, dir, max_t),
            LocalShape::Ball(radius) => cast_ball(*radius, origin, dir, max_t),
            LocalShape::Planes(planes) => cast_planes(planes, origin, dir, max_t),
            LocalShape::Other(shape) => {
                let ray = Ray::new(origin, dir);
                let hit = shape.cast_local_ray_and_get_normal(&ray, max_t, false)?;
                (hit.time_of_impact > 0.0).then_some((hit.time_of_impact, hit.normal))
            }
        }
    }
}

fn cast_cuboid(half: Vector, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = max_t;
    let mut axis = 0;
    for i in 0..3 {
        if d[i] == 0.0 {
            if o[i].abs() > half[i] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[i];
        let mut t0 = (-half[i] - o[i]) * inv;
        let mut t1 = (half[i] - o[i]) * inv;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > t_near {
            t_near = t0;
            axis = i;
        }
        t_far = t_far.min(t1);
    }
    if t_near <= 0.0 || t_near > t_far || t_near >= max_t {
        return None;
    }
    let mut normal = Vector::ZERO;
    normal[axis] = -d[axis].signum();
    Some((t_near, normal))
}

/// Smallest root above zero of `a t^2 + 2 b t + c = 0` and the larger root, if real.
fn quadratic_roots(a: f32, b: f32, c: f32) -> Option<(f32, f32)> {
    if a.abs() < 1e-12 {
        return None;
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let (r0, r1) = ((-b - s) / a, (-b + s) / a);
    Some(if r0 < r1 { (r0, r1) } else { (r1, r0) })
}

fn cast_cylinder(h: f32, r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let mut best: Option<(f32, Vector)> = None;
    let mut consider = |t: f32, n: Vector| {
        if t > 0.0 && t < max_t && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, n));
        }
    };
    let a = d.x * d.x + d.z * d.z;
    let b = o.x * d.x + o.z * d.z;
    let c = o.x * o.x + o.z * o.z - r * r;
    if let Some((t0, _)) = quadratic_roots(a, b, c) {
        let y = o.y + t0 * d.y;
        if y.abs() <= h {
            let p = o + d * t0;
            consider(t0, Vector::new(p.x, 0.0, p.z) / r);
        }
    }
    if d.y != 0.0 {
        for (cap, sign) in [(h, 1.0f32), (-h, -1.0f32)] {
            let t = (cap - o.y) / d.y;
            let p = o + d * t;
            if p.x * p.x + p.z * p.z <= r * r && d.y * sign < 0.0 {
                consider(t, Vector::new(0.0, sign, 0.0));
            }
        }
    }
    // A ray starting inside would see the far wall first; closed shapes are only seen from outside.
    if c < 0.0 && o.y.abs() < h {
        return None;
    }
    best
}

fn cast_cone(h: f32, r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    // Side: x^2 + z^2 = k^2 (h - y)^2, k = r / (2 h), for y in [-h, h].
    let k = r / (2.0 * h);
    let k2 = k * k;
    let w = h - o.y;
    let a = d.x * d.x + d.z * d.z - k2 * d.y * d.y;
    let b = o.x * d.x + o.z * d.z + k2 * w * d.y;
    let c = o.x * o.x + o.z * o.z - k2 * w * w;
    let mut best: Option<(f32, Vector)> = None;
    if let Some((t0, t1)) = quadratic_roots(a, b, c) {
        for t in [t0, t1] {
            let p = o + d * t;
            if t > 0.0 && t < max_t && p.y.abs() <= h && best.is_none_or(|(bt, _)| t < bt) {
                let normal = Vector::new(p.x, k2 * (h - p.y), p.z).normalize_or_zero();
                if normal.dot(d) < 0.0 {
                    best = Some((t, normal));
                }
            }
        }
    }
    if d.y > 0.0 {
        let t = (-h - o.y) / d.y;
        let p = o + d * t;
        if t > 0.0
            && t < max_t
            && p.x * p.x + p.z * p.z <= r * r
            && best.is_none_or(|(bt, _)| t < bt)
        {
            best = Some((t, Vector::new(0.0, -1.0, 0.0)));
        }
    }
    best
}

fn cast_ball(r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let (t0, _) = quadratic_roots(d.dot(d), o.dot(d), o.dot(o) - r * r)?;
    (t0 > 0.0 && t0 < max_t).then(|| (t0, (o + d * t0) / r))
}

fn cast_planes(
    planes: &[(Vector, f32)],
    o: Vector,
    d: Vector,
    max_t: f32,
) -> Option<(f32, Vector)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = max_t;
    let mut normal = Vector::ZERO;
    for &(n, offset) in planes {
        let denom = n.dot(d);
        let num = offset - n.dot(o);
        if denom == 0.0 {
            if num < 0.0 {
                return None;
            }
            continue;
        }
        let t = num / denom;
        if denom < 0.0 {
            if t > t_near {
                t_near = t;
                normal = n;
            }
        } else {
            t_far = t_far.min(t);
        }
        if t_near > t_far {
            return None;
        }
    }
    (t_near > 0.0 && t_near < max_t).then_some((t_near, normal))
}

/// One leaf of the acceleration structure.
struct Primitive {
    surface: Surface,
    world_from_part: RigidMatrix,
    part_from_world: RigidMatrix,
    shape: LocalShape,
}

/// A rigid transform `x -> rotation x + translation` with its rotation as a matrix: applying it
/// takes 9 multiplications per vector, against about 15 by the unit quaternion of a [`Pose`]
/// (the two agree to rounding, about 1e-7 relative).
#[derive(Clone, Copy, Debug)]
struct RigidMatrix {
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

    fn transform_point(&self, p: Vector) -> Vector {
        self.rotation * p + self.translation
    }

    fn transform_vector(&self, v: Vector) -> Vector {
        self.rotation * v
    }
}

impl Primitive {
    /// First entry of the world ray `origin + t dir` with `0 < t < max_t`: `(t, outward normal,
    /// world frame)`.
    fn cast_world(&self, origin: Vector, dir: Vector, max_t: f32) -> Option<(f32, Vector)> {
        self.cast_from_part_origin(self.part_from_world.transform_point(origin), dir, max_t)
    }

    /// [`Primitive::cast_world`] for a ray whose origin is given in the part frame (as
    /// `part_from_world` maps it) and whose direction is in the world frame: rays from one point
    /// (the camera's) transform their origin once per primitive.
    fn cast_from_part_origin(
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
    /// camera centre along [`pixel_direction_camera`] it is the depth in metres).
    pub t: f32,
    /// Unit outward surface normal, world frame.
    pub normal_world: Vector,
    /// What was hit.
    pub surface: Surface,
}

/// The scene's parts in world frame with a parry [`Bvh`] over their bounding boxes.
pub struct SceneGeometry {
    primitives: Vec<Primitive>,
    aabbs: Vec<Aabb>,
    bvh: Bvh,
    /// Primitive index range of each object, in [`Scene::objects`] order.
    object_ranges: Vec<std::ops::Range<usize>>,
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
            for part in shapes::parts(&object.shape) {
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
    fn object_from(&self, index: usize, origin: Vector) -> ObjectFromPoint {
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
struct ObjectFromPoint {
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
    fn hit_by(&self, geometry: &SceneGeometry, dir: Vector) -> bool {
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
struct CameraRays {
    origin: Vector,
    world_from_camera: Pose,
}

impl CameraRays {
    fn new(camera: &Camera) -> CameraRays {
        CameraRays {
            origin: camera.world_from_camera.translation,
            world_from_camera: camera.world_from_camera,
        }
    }

    fn dir(&self, intrinsics: &Intrinsics, u: f32, v: f32) -> Vector {
        self.world_from_camera
            .transform_vector(pixel_direction_camera(intrinsics, u, v))
    }
}

/// Rendering options.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Supersample edge pixels 2x2 (adaptive anti-aliasing).
    pub antialias: bool,
    /// Standard deviation of the Gaussian sensor noise added to each sRGB channel, in [0, 1] units
    /// (0 = none).
    pub rgb_noise_sigma: f32,
    /// Seed of the sensor noise.
    pub noise_seed: u64,
}

impl Default for RenderOptions {
    /// Anti-aliased, sensor noise of 1 % of the range.
    fn default() -> Self {
        RenderOptions {
            antialias: true,
            rgb_noise_sigma: 0.01,
            noise_seed: 0,
        }
    }
}

/// The rendered image, row-major `[height, width]` buffers.
#[derive(Clone, Debug, PartialEq)]
pub struct Render {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// sRGB, `[height, width, 3]`.
    pub rgb: Vec<u8>,
    /// Depth (camera-frame z) of the pixel-centre ray's hit, metres; 0 where the ray hit nothing.
    pub depth_m: Vec<f32>,
    /// Instance id of the pixel-centre ray's hit: object index, [`BIN_ID`] or [`BACKGROUND_ID`].
    pub instance: Vec<u16>,
    /// |cos| of the angle between the pixel-centre ray and the surface normal (1 = facing the
    /// camera, 0 = grazing), for depth-noise models.
    pub cos_incidence: Vec<f32>,
}

/// Renders `scene` (RGB, depth, instance ids) with `geometry` built from it.
pub fn render(scene: &Scene, geometry: &SceneGeometry, options: &RenderOptions) -> Render {
    let intrinsics = &scene.camera.intrinsics;
    let (width, height) = (intrinsics.width as usize, intrinsics.height as usize);
    let rays = CameraRays::new(&scene.camera);
    let bins = CameraBins::new(&scene.camera, geometry);
    let shader = Shader::new(scene, geometry);
    let n = width * height;
    let mut linear = vec![[0.0f32; 3]; n];
    let mut depth_m = vec![0.0f32; n];
    let mut instance = vec![BACKGROUND_ID; n];
    let mut cos_incidence = vec![0.0f32; n];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let (u, v) = (x as f32, y as f32);
            let dir = rays.dir(intrinsics, u, v);
            if let Some(hit) = bins.cast(geometry, u, v, dir, MAX_DEPTH_M) {
                depth_m[i] = hit.t;
                instance[i] = hit.surface.instance_id();
                cos_incidence[i] = hit.normal_world.dot(dir).abs() / dir.length();
                linear[i] = shader.shade(rays.origin, dir, &hit);
            } else {
                linear[i] = shader.sky();
            }
        }
    }
    let mut srgb: Vec<[f32; 3]> = linear.iter().map(|c| c.map(linear_to_srgb)).collect();
    if options.antialias {
        let edges = edge_pixels(width, height, &instance, &depth_m, &srgb);
        for (i, _) in edges.iter().enumerate().filter(|(_, e)| **e) {
            let (x, y) = ((i % width) as f32, (i / width) as f32);
            let mut sum = [0.0f32; 3];
            for (dx, dy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let (u, v) = (x + dx, y + dy);
                let dir = rays.dir(intrinsics, u, v);
                let c = match bins.cast(geometry, u, v, dir, MAX_DEPTH_M) {
                    Some(hit) => shader.shade(rays.origin, dir, &hit),
                    None => shader.sky(),
                };
                for (total, value) in sum.iter_mut().zip(c) {
                    *total += 0.25 * value;
                }
            }
            srgb[i] = sum.map(linear_to_srgb);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(options.noise_seed);
    let mut rgb = Vec::with_capacity(3 * n);
    for c in &srgb {
        for &value in c {
            let noisy = if options.rgb_noise_sigma > 0.0 {
                value + options.rgb_noise_sigma * standard_normal(&mut rng)
            } else {
                value
            };
            rgb.push(round_to_u8(noisy.clamp(0.0, 1.0) * 255.0));
        }
    }
    Render {
        width: intrinsics.width,
        height: intrinsics.height,
        rgb,
        depth_m,
        instance,
        cos_incidence,
    }
}

/// Pixels whose 4-neighbourhood changes id, depth (> 2 %) or colour strongly (> 0.2 in sRGB
/// luminance: label stripes, hard shadow edges; weaker texture steps are left aliased, which halves
/// the supersampling work).
fn edge_pixels(
    width: usize,
    height: usize,
    instance: &[u16],
    depth_m: &[f32],
    srgb: &[[f32; 3]],
) -> Vec<bool> {
    let luminance = |c: &[f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
    let differs = |a: usize, b: usize| {
        instance[a] != instance[b]
            || (depth_m[a] - depth_m[b]).abs() > 0.02 * depth_m[a].max(depth_m[b])
            || (luminance(&srgb[a]) - luminance(&srgb[b])).abs() > 0.2
    };
    let mut edges = vec![false; width * height];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            if x + 1 < width && differs(i, i + 1) {
                edges[i] = true;
                edges[i + 1] = true;
            }
            if y + 1 < height && differs(i, i + width) {
                edges[i] = true;
                edges[i + width] = true;
            }
        }
    }
    edges
}

/// A standard normal sample (Box-Muller), from exactly two uniform draws.
pub fn standard_normal(rng: &mut impl Rng) -> f32 {
    let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
    let u2: f32 = rng.random::<f32>();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// `x.round() as u8` (half away from zero) for `x` in [0, 255] or NaN, without a call to libm's
/// `roundf` (baseline x86-64 has no rounding instruction): truncation, plus one where the dropped
/// fraction, which `x - trunc(x)` gives exactly, is at least a half.
fn round_to_u8(x: f32) -> u8 {
    let whole = x as u8;
    whole + u8::from(x - f32::from(whole) >= 0.5)
}

/// `x.floor() as i64` (saturating, NaN to 0) without a call to libm's `floorf`: truncation
/// towards zero, minus one where that rounded a negative fraction up.
fn floor_to_i64(x: f32) -> i64 {
    let whole = x as i64;
    if (whole as f32) > x {
        whole.saturating_sub(1)
    } else {
        whole
    }
}

/// Linear [0, 1] -> sRGB [0, 1] (IEC 61966-2-1).
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// The table's look: a neutral grey with a coarse checker.
fn table_material() -> Material {
    Material {
        albedo: [0.32, 0.30, 0.28],
        specular: 0.05,
        shininess: 8.0,
        label: None,
    }
}

/// Shading of hits: materials, textures, lights with shadow rays.
struct Shader<'a> {
    scene: &'a Scene,
    geometry: &'a SceneGeometry,
    /// One light buffer per light of the scene, in [`Scene::lights`] order.
    light_buffers: Vec<LightBuffer>,
    object_from_world: Vec<Pose>,
    table: Material,
}

impl<'a> Shader<'a> {
    fn new(scene: &'a Scene, geometry: &'a SceneGeometry) -> Shader<'a> {
        Shader {
            scene,
            geometry,
            light_buffers: scene
                .lights
                .iter()
                .map(|light| LightBuffer::new(light.position_world, geometry))
                .collect(),
            object_from_world: scene
                .objects
                .iter()
                .map(|o| o.world_from_object.inverse())
                .collect(),
            table: table_material(),
        }
    }

    /// Colour where a ray leaves the scene: black.
    fn sky(&self) -> [f32; 3] {
        [0.0; 3]
    }

    /// Albedo at world point `p` of `surface`, textures applied.
    fn albedo(&self, surface: Surface, p: Vector) -> ([f32; 3], &Material) {
        match surface {
            Surface::Object { index, part } => {
                let object = &self.scene.objects[index as usize];
                let material = match part {
                    PartKind::Main => &object.material,
                    PartKind::Accent => &object.accent,
                };
                let mut albedo = material.albedo;
                if let (Some(label), PartKind::Main, ObjectClass::Bottle | ObjectClass::Can) =
                    (&material.label, part, object.class)
                {
                    let q = self.object_from_world[index as usize].transform_point(p);
                    if q.z >= label.z_min && q.z <= label.z_max {
                        albedo = label.albedo;
                        if label.stripes > 0 {
                            let turn = q.y.atan2(q.x) / std::f32::consts::TAU + 0.5;
                            let stripe = floor_to_i64(turn * 2.0 * label.stripes as f32);
                            if stripe % 2 == 1 {
                                // Alternate stripes mix the label with the main colour.
                                albedo = std::array::from_fn(|k| {
                                    0.5 * (label.albedo[k] + material.albedo[k])
                                });
                            }
                        }
                    }
                }
                (albedo, material)
            }
            Surface::Bin => {
                let bin = &self.scene.bin;
                let mut albedo = bin.material.albedo;
                if bin.texture_cell > 0.0 {
                    let cell = |v: f32| floor_to_i64(v / bin.texture_cell);
                    // The floor top is z = 0: nudge so it sits inside one layer of cells.
                    if (cell(p.x) + cell(p.y) + cell(p.z - 1e-4)).rem_euclid(2) == 1 {
                        albedo = albedo.map(|a| 0.7 * a);
                    }
                }
                (albedo, &bin.material)
            }
            Surface::Table => {
                let cell = |v: f32| floor_to_i64(v / 0.25);
                let mut albedo = self.table.albedo;
                if (cell(p.x) + cell(p.y)).rem_euclid(2) == 1 {
                    albedo = albedo.map(|a| 0.85 * a);
                }
                (albedo, &self.table)
            }
        }
    }

    /// Linear RGB seen along `origin + t dir` at `hit`.
    fn shade(&self, origin: Vector, dir: Vector, hit: &Hit) -> [f32; 3] {
        let p = origin + dir * hit.t;
        let mut n = hit.normal_world;
        if n.dot(dir) > 0.0 {
            n = -n;
        }
        let view = -dir.normalize();
        let (albedo, material) = self.albedo(hit.surface, p);
        let ambient = self.scene.ambient;
        let mut c = [
            ambient[0] * albedo[0],
            ambient[1] * albedo[1],
            ambient[2] * albedo[2],
        ];
        let shadow_origin = p + n * SHADOW_BIAS;
        for (light, buffer) in self.scene.lights.iter().zip(&self.light_buffers) {
            let to_light = light.position_world - shadow_origin;
            let distance = to_light.length();
            let l = to_light / distance;
            let n_dot_l = n.dot(l);
            if n_dot_l <= 0.0 {
                continue;
            }
            // Unit parameter = the light: anything hit before 1 casts the shadow.
            if buffer.occluded(self.geometry, shadow_origin) {
                continue;
            }
            let half = (l + view).normalize_or_zero();
            let specular = material.specular * n.dot(half).max(0.0).powf(material.shininess);
            for (k, channel) in c.iter_mut().enumerate() {
                *channel += light.color[k] * (albedo[k] * n_dot_l + specular);
            }
        }
        c
    }
}

/// An object rendered alone (no other object, no bin, no image border): its silhouette on a crop
/// of the extended image plane, pixel-centre rays with the scene's intrinsics.
#[derive(Clone, Debug, PartialEq)]
pub struct AloneMask {
    /// Image x of the crop's first column (may be negative or beyond the image).
    pub x0: i32,
    /// Image y of the crop's first row.
    pub y0: i32,
    /// Crop width, pixels.
    pub width: u32,
    /// Crop height, pixels.
    pub height: u32,
    /// Row-major `[height, width]` silhouette.
    pub mask: Vec<bool>,
}

impl AloneMask {
    /// Silhouette pixel count on the whole extended canvas.
    pub fn count(&self) -> u64 {
        self.mask.iter().filter(|&&m| m).count() as u64
    }

    /// Whether image pixel `(x, y)` is in the silhouette.
    pub fn contains(&self, x: i32, y: i32) -> bool {
        let (cx, cy) = (x - self.x0, y - self.y0);
        cx >= 0
            && cy >= 0
            && (cx as u32) < self.width
            && (cy as u32) < self.height
            && self.mask[cy as usize * self.width as usize + cx as usize]
    }

    /// Silhouette pixels inside the `width x height` image.
    pub fn count_in_image(&self, width: u32, height: u32) -> u64 {
        self.pixels()
            .filter(|&(x, y)| x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height)
            .count() as u64
    }

    /// Tight box `[x, y, w, h]` (image pixels, unclipped) of the whole silhouette.
    pub fn bbox(&self) -> Option<[i32; 4]> {
        bbox_of(self.pixels())
    }

    /// Tight box `[x, y, w, h]` of the silhouette's part inside the `width x height` image.
    pub fn bbox_in_image(&self, width: u32, height: u32) -> Option<[i32; 4]> {
        bbox_of(
            self.pixels()
                .filter(|&(x, y)| x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height),
        )
    }

    /// Image coordinates of the silhouette's pixels.
    pub fn pixels(&self) -> impl Iterator<Item = (i32, i32)> + '_ {
        self.mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m)
            .map(|(i, _)| {
                let w = self.width as usize;
                (self.x0 + (i % w) as i32, self.y0 + (i / w) as i32)
            })
    }
}

/// Tight `[x, y, w, h]` of a set of pixels.
pub fn bbox_of(pixels: impl Iterator<Item = (i32, i32)>) -> Option<[i32; 4]> {
    let mut b: Option<[i32; 4]> = None;
    for (x, y) in pixels {
        b = Some(match b {
            None => [x, y, x, y],
            Some([x0, y0, x1, y1]) => [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
        });
    }
    b.map(|[x0, y0, x1, y1]| [x0, y0, x1 - x0 + 1, y1 - y0 + 1])
}

/// Renders object `index` alone. The crop is the projection of the object's bounding box, limited
/// to the extended canvas `[-width, 2 width) x [-height, 2 height)` (three image sizes each way:
/// an object resting in the bin in front of the camera always fits; one reaching behind the camera
/// is cut there).
pub fn render_alone(scene: &Scene, geometry: &SceneGeometry, index: usize) -> AloneMask {
    let intrinsics = &scene.camera.intrinsics;
    let (w, h) = (intrinsics.width as i32, intrinsics.height as i32);
    let camera_from_world = scene.camera.world_from_camera.inverse();
    let aabb = geometry.object_aabb(index);
    let mut rect = [i32::MAX, i32::MAX, i32::MIN, i32::MIN];
    let mut behind = false;
    for corner in aabb.vertices() {
        let p = camera_from_world.transform_point(corner);
        if p.z <= 1e-3 {
            behind = true;
            break;
        }
        let [u, v] = project_camera_point(intrinsics, p);
        rect = [
            rect[0].min(u.floor() as i32),
            rect[1].min(v.floor() as i32),
            rect[2].max(u.ceil() as i32 + 1),
            rect[3].max(v.ceil() as i32 + 1),
        ];
    }
    if behind {
        rect = [-w, -h, 2 * w, 2 * h];
    }
    let x0 = rect[0].clamp(-w, 2 * w);
    let y0 = rect[1].clamp(-h, 2 * h);
    let x1 = rect[2].clamp(-w, 2 * w).max(x0);
    let y1 = rect[3].clamp(-h, 2 * h).max(y0);
    let (cw, ch) = ((x1 - x0) as u32, (y1 - y0) as u32);
    let rays = CameraRays::new(&scene.camera);
    let object = geometry.object_from(index, rays.origin);
    let mut mask = vec![false; (cw * ch) as usize];
    for j in 0..ch {
        for i in 0..cw {
            let u = (x0 + i as i32) as f32;
            let v = (y0 + j as i32) as f32;
            let dir = rays.dir(intrinsics, u, v);
            mask[(j * cw + i) as usize] = object.hit_by(geometry, dir);
        }
    }
    AloneMask {
        x0,
        y0,
        width: cw,
        height: ch,
        mask,
    }
}

/// Sensor-like depth: the render's depth with axial noise and holes, metres (0 = hole).
///
/// - Axial noise: Gaussian with sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2, the Kinect model of
///   Nguyen, Izadi and Lovell (3DIMPVT 2012), about 1.9 mm at 1 m;
/// - holes at grazing angles: surfaces seen at more than 80 degrees from their normal;
/// - holes at depth discontinuities: a pixel whose 4-neighbour is over 2 cm farther or nearer is
///   dropped with probability 1/2 (the edge "shadow" of structured-light and stereo sensors);
/// - random dropouts: 0.2 % of the pixels.
///
/// Every pixel draws the same number of random values, so the output depends only on the render
/// and the generator's state.
pub fn noisy_depth(render: &Render, rng: &mut impl Rng) -> Vec<f32> {
    let (width, height) = (render.width as usize, render.height as usize);
    let depth = &render.depth_m;
    let mut out = vec![0.0f32; depth.len()];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let noise = standard_normal(rng);
            let edge_draw: f32 = rng.random();
            let dropout_draw: f32 = rng.random();
            let z = depth[i];
            if z <= 0.0 {
                continue;
            }
            let mut step = false;
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx >= 0 && ny >= 0 && (nx as usize) < width && (ny as usize) < height {
                    let neighbour = depth[ny as usize * width + nx as usize];
                    step |= (neighbour - z).abs() > 0.02;
                }
            }
            let grazing = render.cos_incidence[i] < 0.17;
            if grazing || (step && edge_draw < 0.5) || dropout_draw < 0.002 {
                continue;
            }
            let sigma = 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
            out[i] = z + sigma * noise;
        }
    }
    out
}

/// Depth in metres -> PNG values: `round(z * 1000 / depth_scale)` (millimetres / depth_scale);
/// 0 stays 0 and depths beyond the u16 range become 0 (invalid).
pub fn depth_to_u16(depth_m: &[f32], depth_scale: f32) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&z| {
            let v = (z * 1000.0 / depth_scale).round();
            if z > 0.0 && v <= f32::from(u16::MAX) {
                v as u16
            } else {
                0
            }
        })
        .collect()
}

/// Hand-built scenes for the renderer's and the annotator's tests.
#[cfg(test)]
pub(crate) mod test_scenes {
    use parry3d::math::{Pose, Rotation, Vector};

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
}

#[cfg(test)]
mod tests {
    use super::test_scenes::*;
    use super::*;
    use crate::scene::Light;
    use parry3d::math::Rotation;
    use parry3d::shape::{Cone, Cuboid, Cylinder};

    /// Deterministic pseudo-random numbers in [-1, 1] for the ray tests.
    fn uniform(rng: &mut ChaCha8Rng) -> f32 {
        rng.random::<f32>() * 2.0 - 1.0
    }

    /// Closed-form ray casts agree with parry's generic (GJK) ray cast on random rays from outside.
    #[test]
    fn closed_form_ray_casts_match_parry() {
        let shapes: Vec<SharedShape> = vec![
            SharedShape::new(Cuboid::new(Vector::new(0.1, 0.2, 0.3))),
            SharedShape::new(Cylinder::new(0.15, 0.05)),
            SharedShape::new(Cone::new(0.1, 0.08)),
            SharedShape::ball(0.12),
            SharedShape::convex_hull(&[
                Vector::new(0.1, 0.0, -0.1),
                Vector::new(-0.1, 0.05, -0.1),
                Vector::new(0.0, -0.1, -0.1),
                Vector::new(0.03, 0.02, 0.12),
                Vector::new(0.06, -0.04, 0.1),
            ])
            .expect("hull"),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for shape in &shapes {
            let local = LocalShape::from_shared(shape);
            assert!(
                !matches!(local, LocalShape::Other(_)),
                "closed form expected"
            );
            let mut hits = 0;
            for _ in 0..2000 {
                let origin = Vector::new(uniform(&mut rng), uniform(&mut rng), uniform(&mut rng))
                    .normalize()
                    * 0.8;
                let target =
                    Vector::new(uniform(&mut rng), uniform(&mut rng), uniform(&mut rng)) * 0.15;
                let dir = (target - origin) * (0.5 + rng.random::<f32>());
                let ours = local.cast(origin, dir, 10.0);
                let theirs =
                    shape.cast_local_ray_and_get_normal(&Ray::new(origin, dir), 10.0, true);
                // No sample of the ray before `t_end` lies more than 0.1 mm inside the shape.
                let outside_until = |t_end: f32| {
                    (0..4000).all(|k| {
                        let p = origin + dir * (t_end * k as f32 / 4000.0);
                        !shape.contains_local_point(p)
                            || (shape.project_local_point(p, false).point - p).length() < 1e-4
                    })
                };
                match ours {
                    Some((t, n)) => {
                        hits += 1;
                        let p = origin + dir * t;
                        let gap = (shape.project_local_point(p, false).point - p).length();
                        assert!(
                            gap < 1e-5,
                            "{:?}: our hit is {gap} m off the surface",
                            shape.shape_type()
                        );
                        assert!(
                            outside_until(t),
                            "{:?}: an earlier hit was missed",
                            shape.shape_type()
                        );
                        // The normal is unit and points out of the surface (inward steps may leave the shape
                        // through a nearby face, so only the outward step is checked).
                        assert!((n.length() - 1.0).abs() < 1e-4);
                        assert!(!shape.contains_local_point(p + n * 5e-5));
                    }
                    // parry's GJK reports grazing hits up to millimetres off the surface, so its
                    // hit only says where to look: the ray must stay outside well past it.
                    None => {
                        let t_end = theirs.map_or(10.0, |h| h.time_of_impact + 0.05 / dir.length());
                        assert!(
                            outside_until(t_end),
                            "{:?}: missed a hit: o {origin} d {dir}",
                            shape.shape_type()
                        );
                    }
                }
            }
            assert!(
                hits > 200,
                "{:?}: too few hits ({hits}) to test",
                shape.shape_type()
            );
        }
    }

    /// The libm-free rounding helpers agree with `round` and `floor` everywhere they are used,
    /// halves and their neighbours included.
    #[test]
    fn rounding_helpers_match_std() {
        let neighbours = |x: f32| {
            [
                f32::from_bits(x.to_bits().saturating_sub(1)),
                x,
                f32::from_bits(x.to_bits() + 1),
            ]
        };
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut values: Vec<f32> = (0..=510).flat_map(|k| neighbours(0.5 * k as f32)).collect();
        values.extend((0..100_000).map(|_| 255.0 * rng.random::<f32>()));
        for x in values.into_iter().filter(|x| (0.0..=255.0).contains(x)) {
            assert_eq!(round_to_u8(x), x.round() as u8, "round {x}");
        }
        assert_eq!(round_to_u8(f32::NAN), f32::NAN.round() as u8);
        let mut values: Vec<f32> = (-300..=300)
            .flat_map(|k| neighbours(0.5 * k as f32))
            .chain(neighbours(-0.0))
            .chain([
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                1e20,
                -1e20,
                9.2e18,
            ])
            .collect();
        values.extend((0..100_000).map(|_| 1e4 * uniform(&mut rng)));
        for x in values {
            assert_eq!(floor_to_i64(x), x.floor() as i64, "floor {x}");
        }
    }

    #[test]
    fn depth_ids_and_background_of_a_box_seen_from_above() {
        let mut scene = empty_scene(80, 60, 80.0, 1.0);
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.05, 0.15),
            Pose::from_parts(
                Vector::new(0.0, 0.0, 0.05),
                Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let geometry = SceneGeometry::new(&scene);
        let r = render(&scene, &geometry, &RenderOptions::default());
        // Centre pixel: the box's top face at z = 0.1, 0.9 m from the camera.
        let centre = 30 * 80 + 40;
        assert_eq!(r.instance[centre], 0);
        assert!(
            (r.depth_m[centre] - 0.9).abs() < 1e-4,
            "{}",
            r.depth_m[centre]
        );
        assert!((r.cos_incidence[centre] - 1.0).abs() < 1e-4);
        // Top face spans x in [-0.1, 0.1] -> u = 40 +- 80 * 0.1 / 0.9 = 40 +- 8.9.
        assert_eq!(r.instance[centre + 8], 0);
        assert_eq!(r.instance[centre + 10], BIN_ID);
        assert!((r.depth_m[centre + 10] - 1.0).abs() < 1e-4);
        // Corner pixel sees outside the bin (0.31 m half width < 40 px * 1 m / 80 px): the table.
        assert_eq!(r.instance[0], BACKGROUND_ID);
        assert!((r.depth_m[0] - 1.01).abs() < 1e-3);
    }

    #[test]
    fn shadow_ray_darkens_the_floor() {
        let mut lit = empty_scene(40, 30, 40.0, 1.0);
        lit.lights = vec![Light {
            position_world: Vector::new(1.0, 0.0, 1.0),
            color: [1.0, 1.0, 1.0],
        }];
        let mut shadowed = lit.clone();
        // The floor centre sees the light through (0.7, 0, 0.7); the camera sees |x| < 0.15 there.
        shadowed.objects.push(cuboid(
            Vector::new(0.01, 0.1, 0.1),
            Pose::from_parts(
                Vector::new(0.7, 0.0, 0.7),
                Rotation::from_rotation_y(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let options = RenderOptions {
            rgb_noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let a = render(&lit, &SceneGeometry::new(&lit), &options);
        let b = render(&shadowed, &SceneGeometry::new(&shadowed), &options);
        let centre = 3 * (15 * 40 + 20);
        assert!(
            b.instance.iter().all(|&id| id != 0),
            "the plate must be out of view"
        );
        let (lit_red, dark_red) = (a.rgb[centre], b.rgb[centre]);
        assert!(
            dark_red + 60 < lit_red,
            "lit {lit_red} vs shadowed {dark_red}"
        );
        // Ambient only: sRGB of 0.15 * albedo (checker cell 0.5 or 0.35).
        assert!(dark_red > 20);
    }

    #[test]
    fn noise_is_seeded() {
        let mut scene = empty_scene(32, 24, 30.0, 1.0);
        scene.objects.push(can(
            0.03,
            0.1,
            Pose::from_translation(Vector::new(0.0, 0.0, 0.05)),
        ));
        let geometry = SceneGeometry::new(&scene);
        let options = RenderOptions {
            noise_seed: 3,
            rgb_noise_sigma: 0.02,
            ..RenderOptions::default()
        };
        let a = render(&scene, &geometry, &options);
        let b = render(&scene, &geometry, &options);
        assert_eq!(a, b);
        let c = render(
            &scene,
            &geometry,
            &RenderOptions {
                noise_seed: 4,
                ..options
            },
        );
        assert_ne!(a.rgb, c.rgb);
        assert_eq!(a.depth_m, c.depth_m);
    }

    #[test]
    fn antialiasing_blends_edge_pixels_only() {
        let mut scene = empty_scene(64, 48, 60.0, 1.0);
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.1, 0.2),
            Pose::from_parts(
                Vector::new(0.013, 0.0, 0.05),
                Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let geometry = SceneGeometry::new(&scene);
        let plain = RenderOptions {
            antialias: false,
            rgb_noise_sigma: 0.0,
            noise_seed: 0,
        };
        let a = render(&scene, &geometry, &plain);
        let b = render(
            &scene,
            &geometry,
            &RenderOptions {
                antialias: true,
                ..plain
            },
        );
        let changed = a
            .rgb
            .chunks(3)
            .zip(b.rgb.chunks(3))
            .filter(|(p, q)| p != q)
            .count();
        assert!(changed > 20, "edge pixels must be resampled ({changed})");
        assert!(
            changed < 64 * 48 / 3,
            "most pixels are not at an edge ({changed})"
        );
        assert_eq!(a.instance, b.instance);
    }

    #[test]
    fn depth_noise_has_the_model_sigma_and_holes() {
        let mut scene = empty_scene(120, 90, 100.0, 1.0);
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.05, 0.15),
            Pose::from_parts(
                Vector::new(0.0, 0.0, 0.05),
                Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let geometry = SceneGeometry::new(&scene);
        let r = render(&scene, &geometry, &RenderOptions::default());
        let noisy = noisy_depth(&r, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(noisy, noisy_depth(&r, &mut ChaCha8Rng::seed_from_u64(1)));
        // Floor pixels (depth 1 m): sigma = 1.2 + 1.9 * 0.36 = 1.884 mm.
        let residuals: Vec<f32> = (0..r.depth_m.len())
            .filter(|&i| {
                r.instance[i] == BIN_ID && noisy[i] > 0.0 && (r.depth_m[i] - 1.0).abs() < 1e-4
            })
            .map(|i| noisy[i] - r.depth_m[i])
            .collect();
        assert!(residuals.len() > 1000, "{} floor pixels", residuals.len());
        let n = residuals.len() as f32;
        let mean = residuals.iter().sum::<f32>() / n;
        let sd = (residuals
            .iter()
            .map(|e| (e - mean) * (e - mean))
            .sum::<f32>()
            / n)
            .sqrt();
        assert!(mean.abs() < 2e-4, "mean {mean}");
        assert!((sd - 0.001884).abs() < 2e-4, "sd {sd}");
        // Holes: some at the box's depth step, few elsewhere.
        let holes = noisy
            .iter()
            .zip(&r.depth_m)
            .filter(|(n, d)| **n == 0.0 && **d > 0.0)
            .count();
        assert!(holes > 20 && holes < r.depth_m.len() / 10, "{holes} holes");
        let raw = depth_to_u16(&r.depth_m, 0.1);
        assert_eq!(raw[45 * 120 + 60], 9000);
    }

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

    #[test]
    fn alone_mask_ignores_occluders_and_the_border() {
        let mut scene = empty_scene(40, 30, 40.0, 1.0);
        // A box straddling the right border.
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.05, 0.2),
            Pose::from_parts(
                Vector::new(0.5, 0.0, 0.05),
                Rotation::from_rotation_y(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let geometry = SceneGeometry::new(&scene);
        let alone = render_alone(&scene, &geometry, 0);
        let inside = alone.count_in_image(40, 30);
        assert!(inside > 0 && inside < alone.count());
        let [x, _, w, _] = alone.bbox().expect("non-empty");
        assert!(x + w > 40, "the silhouette continues past the border");
        assert!(alone.x0 + alone.width as i32 >= x + w);
    }
}
