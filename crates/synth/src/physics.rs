//! The physics drop in rapier3d: objects fall into the bin and settle.
//!
//! The bin (floor and four walls, [`crate::shapes::bin_parts`], made thick outwards and downwards so
//! nothing tunnels through) is one fixed body; every object is a dynamic body with one compound
//! collider of its convex parts ([`crate::shapes::parts`]), cylinders replaced by circumscribed
//! 16-sided prisms (a smooth cylinder rolls and rocks for ever in rapier; see `collision_shape`).
//! Objects are released one by one, in random orientations, at the lowest of a few random spots
//! whose bounding box clears the walls and everything already in the bin, so even the 50th falls
//! only a short way; a release that would start high above the walls waits while bodies below are
//! still moving. The world is stepped with a fixed time step until every body is at rest. An object
//! that falls out, comes to rest outside the bin's inner footprint (on a wall's rim, say), or is
//! pressed into a neighbour or the bin deeper than [`DropConfig::max_penetration_m`] on the true
//! geometry (a pile's weight does that to soft contacts now and then), is taken out and dropped
//! again from a new pose, at most [`DropConfig::max_drops`] times; after that it is left out of
//! the scene and listed in the [`DropReport`]. So every object of a settled scene is inside the bin
//! and no deeper than that limit in anything.
//!
//! Determinism: rapier runs single-threaded (no `parallel` feature), with a fixed `dt`, and bodies
//! are inserted in a fixed order, so the same inputs and random stream give bit-identical poses.
//! `length_unit` is set to 0.1 m, the size of our objects, which scales rapier's allowed contact
//! error (0.5 mm), prediction distance (2 mm) and sleep thresholds to them.
//!
//! [`max_penetration_m`] and [`inside_bin`] check the result on the true (rendered) geometry.

use std::collections::VecDeque;

use parry3d::bounding_volume::{Aabb, BoundingVolume};
use parry3d::math::{Pose, Rotation, Vector};
use parry3d::query::{contact, distance};
use parry3d::shape::{SharedShape, SupportMap};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::{
    ColliderBuilder, IntegrationParameters, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle,
};

use crate::error::SynthError;
use crate::scene::{Bin, ObjectClass, PlacedObject, Scene};
use crate::shapes::{ShapePart, bin_parts, bounding_radius, parts, z_frustum};

/// Tolerance of [`inside_bin`]: how far (metres) an object may reach past a wall's inner face or
/// below the floor's top and still count as inside (contacts resolve to within a fraction of it).
pub const INSIDE_TOLERANCE_M: f32 = 0.002;

/// Settings of the drop simulation. Defaults are documented per field.
#[derive(Clone, Debug, PartialEq)]
pub struct DropConfig {
    /// Time step, seconds. Default 1/60 s, rapier's own; CCD keeps fast bodies out of thin walls.
    pub dt: f32,
    /// Step cap for the whole drop. Default 1800 (30 s simulated): 50 objects typically need 4-10 s;
    /// at the cap, objects still queued, outside the bin or pressed in too deep are left out, the
    /// rest keep their poses.
    pub max_steps: usize,
    /// A body is at rest below this speed, m/s. Default 0.01.
    pub rest_linear_mps: f32,
    /// A body is at rest below this angular speed, rad/s. Default 0.1.
    pub rest_angular_rps: f32,
    /// The scene has settled once every body has been at rest this many steps in a row. Default 10.
    pub rest_steps: usize,
    /// Releases are tried every this many steps. Default 2.
    pub release_interval_steps: usize,
    /// How often one object may be dropped (the first drop included) before it is left out.
    /// Default 4.
    pub max_drops: u32,
    /// Objects' friction coefficient. Default 0.5 (plastic, cardboard, painted metal on each other).
    pub friction: f32,
    /// Bin friction coefficient. Default 0.6.
    pub bin_friction: f32,
    /// Restitution of objects and bin. Default 0.1: hollow objects barely bounce.
    pub restitution: f32,
    /// Angular damping, 1/s. Default 0.8: stands in for the rolling resistance rapier does not model,
    /// so cylinders lying on the floor stop rolling within seconds.
    pub angular_damping: f32,
    /// Linear damping, 1/s. Default 0.1 (air drag, roughly).
    pub linear_damping: f32,
    /// Solver iterations per step. Default 8, twice rapier's: with fewer, deep piles press into each
    /// other more (more re-drops); more cost time for little gain.
    pub solver_iterations: usize,
    /// Natural frequency of contacts, Hz, objects with each other and with the bin alike. Default
    /// 60, twice rapier's 30: softer contacts let the pile's weight press objects millimetres into
    /// each other. Rapier's default doubles it for contacts with fixed bodies, but 120 Hz at a
    /// 60 Hz step with 8 iterations keeps a standing bottle rocking on its base for ever.
    pub contact_hz: f32,
    /// Deepest penetration (metres) a settled object may have into a neighbour or the bin, on the
    /// true geometry; a deeper one is dropped again like an object outside the bin. Default 0.003.
    pub max_penetration_m: f32,
    /// Damping ratio of contacts. Default 10, rapier's (overdamped: piles come to rest sooner).
    pub contact_damping_ratio: f32,
}

impl Default for DropConfig {
    fn default() -> Self {
        DropConfig {
            dt: 1.0 / 60.0,
            max_steps: 1800,
            rest_linear_mps: 0.01,
            rest_angular_rps: 0.1,
            rest_steps: 10,
            release_interval_steps: 2,
            max_drops: 4,
            friction: 0.5,
            bin_friction: 0.6,
            restitution: 0.1,
            angular_damping: 0.8,
            linear_damping: 0.1,
            solver_iterations: 8,
            contact_hz: 60.0,
            contact_damping_ratio: 10.0,
            max_penetration_m: 0.003,
        }
    }
}

impl DropConfig {
    /// Checks that every setting is usable (positive step, caps and coefficients in range).
    pub fn validate(&self) -> Result<(), SynthError> {
        let invalid = |problem: String| {
            Err(SynthError::InvalidConfig {
                what: "drop config",
                problem,
            })
        };
        if !(self.dt > 0.0 && self.dt <= 0.1) {
            return invalid(format!("dt {} s; expected (0, 0.1]", self.dt));
        }
        if self.max_steps == 0
            || self.release_interval_steps == 0
            || self.max_drops == 0
            || self.solver_iterations == 0
        {
            return invalid(
                "max_steps, release_interval_steps, max_drops and solver_iterations must be > 0"
                    .into(),
            );
        }
        if !(self.contact_hz.is_finite() && self.contact_hz > 0.0) {
            return invalid(format!("contact_hz {}; expected > 0", self.contact_hz));
        }
        if !(self.contact_damping_ratio.is_finite() && self.contact_damping_ratio > 0.0) {
            return invalid(format!(
                "contact_damping_ratio {}; expected > 0",
                self.contact_damping_ratio
            ));
        }
        let coefficients = [
            self.rest_linear_mps,
            self.rest_angular_rps,
            self.friction,
            self.bin_friction,
            self.restitution,
            self.angular_damping,
            self.linear_damping,
            self.max_penetration_m,
        ];
        if coefficients.iter().any(|c| !(c.is_finite() && *c >= 0.0)) || self.restitution > 1.0 {
            return invalid("thresholds, friction, damping must be >= 0, restitution <= 1".into());
        }
        Ok(())
    }
}

/// What happened during one drop.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DropReport {
    /// Simulation steps run.
    pub steps: usize,
    /// Re-drops: objects taken out (fallen out, at rest outside the footprint, or pressed in too
    /// deep) and released again.
    pub redrops: usize,
    /// Indices (into the input list) of objects left out after [`DropConfig::max_drops`] drops or
    /// at the step cap; the output list keeps the others in their input order.
    pub left_out: Vec<usize>,
    /// Whether every remaining body was at rest when the simulation stopped (false: the step cap;
    /// the scene is still valid, every object inside and none pressed in too deep). Seen in about
    /// 1 of 30 five-object scenes: a bottle standing on its base keeps rocking a few degrees in
    /// rapier whatever the damping, restitution, friction or contact stiffness.
    pub settled: bool,
}

/// Density of a class, kg/m^3: averaged over the whole hull (bottles and cans part-filled).
fn density(class: ObjectClass) -> f32 {
    match class {
        ObjectClass::Bottle => 300.0,
        ObjectClass::Can => 500.0,
        ObjectClass::Box => 200.0,
    }
}

/// Drop state of one object.
enum Slot {
    /// Waiting in the release queue.
    Queued,
    /// In the world.
    Body(RigidBodyHandle),
    /// Given up on.
    LeftOut,
}

/// A uniformly random rotation (Shoemake's method).
fn random_rotation(rng: &mut ChaCha8Rng) -> Rotation {
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (s2, c2) = (std::f32::consts::TAU * u2).sin_cos();
    let (s3, c3) = (std::f32::consts::TAU * u3).sin_cos();
    Rotation::from_xyzw(a * s2, a * c2, b * s3, b * c3).normalize()
}

/// Extent of an object's parts along world direction `dir` (unit): the largest `dir . p` over its
/// points p, metres.
fn support_extent(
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
fn inside_footprint(bin: &Bin, parts: &[ShapePart], world_from_object: &Pose) -> bool {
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
fn penetrations_of_parts(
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

/// Thickness of the bin's floor and walls in the simulation, metres: thick enough that no falling
/// part can tunnel through in one step.
const COLLISION_BIN_THICKNESS_M: f32 = 0.1;

/// The bin as the simulation sees it: the inner faces of [`bin_parts`] (floor top at z = 0, walls'
/// inner faces on the footprint), but floor and walls [`COLLISION_BIN_THICKNESS_M`] thick, grown
/// downwards and outwards where no object at rest inside the bin can touch them.
fn collision_bin_parts(bin: &Bin) -> Vec<(Pose, SharedShape)> {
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
fn collision_shape(shape: &crate::scene::ObjectShape) -> SharedShape {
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
            None => (part.object_from_part, part.shape),
        })
        .collect();
    SharedShape::compound(shapes)
}

/// Candidate release spots tried per release: the lowest free one is taken.
const RELEASE_CANDIDATES: usize = 6;
/// Clearance between bounding spheres at release, metres.
const RELEASE_CLEARANCE_M: f32 = 0.005;
/// A release spot higher than this above the wall tops waits until the bodies below have come to
/// rest (or for [`RELEASE_WAIT_STEPS`]), so nothing falls far enough to tunnel, metres.
const RELEASE_MAX_RISE_M: f32 = 0.15;
/// Longest wait for a high release spot, steps.
const RELEASE_WAIT_STEPS: usize = 60;
/// A body released less than this many steps ago counts as moving (it starts at rest), steps.
const JUST_RELEASED_STEPS: usize = 10;
/// A body faster than this counts as moving for the release wait, m/s.
const MOVING_MPS: f32 = 0.05;
/// Once everything is released, a pile not yet at rest is checked for misplaced objects this
/// often, steps (2 s).
const RECHECK_STEPS: usize = 120;
/// A body whose centre sinks below this height fell past the walls, metres.
const FELL_OUT_Z_M: f32 = -0.05;

/// The drop in progress: the world and where each object stands.
struct Dropping<'a> {
    bin: &'a Bin,
    objects: &'a [PlacedObject],
    config: &'a DropConfig,
    world: PhysicsWorld,
    /// Per object: the true parts (for checks) and the compound collider (for the simulation).
    parts: Vec<Vec<ShapePart>>,
    radii: Vec<f32>,
    /// The bin's true parts, world frame.
    bin_parts: Vec<(Pose, SharedShape)>,
    colliders: Vec<SharedShape>,
    slots: Vec<Slot>,
    /// Per object: drops so far, and the step of the latest release.
    drops: Vec<u32>,
    released_at: Vec<usize>,
    queue: VecDeque<usize>,
    last_release: usize,
    report: DropReport,
}

impl<'a> Dropping<'a> {
    fn new(bin: &'a Bin, objects: &'a [PlacedObject], config: &'a DropConfig) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters = IntegrationParameters {
            dt: config.dt,
            length_unit: 0.1,
            num_solver_iterations: config.solver_iterations,
            ..IntegrationParameters::default()
        };
        let contacts = &mut world.integration_parameters;
        contacts.contact_softness.natural_frequency = config.contact_hz;
        contacts.static_contact_softness.natural_frequency = config.contact_hz;
        contacts.contact_softness.damping_ratio = config.contact_damping_ratio;
        contacts.static_contact_softness.damping_ratio = config.contact_damping_ratio;
        let bin_body = world.insert_body(RigidBodyBuilder::fixed());
        for (pose, shape) in collision_bin_parts(bin) {
            let collider = ColliderBuilder::new(shape)
                .position(pose)
                .friction(config.bin_friction)
                .restitution(config.restitution);
            world.insert_collider(collider, Some(bin_body));
        }
        Dropping {
            bin,
            objects,
            config,
            world,
            parts: objects.iter().map(|o| parts(&o.shape)).collect(),
            radii: objects.iter().map(|o| bounding_radius(&o.shape)).collect(),
            bin_parts: bin_parts(bin),
            colliders: objects.iter().map(|o| collision_shape(&o.shape)).collect(),
            slots: objects.iter().map(|_| Slot::Queued).collect(),
            drops: vec![0; objects.len()],
            released_at: vec![0; objects.len()],
            queue: (0..objects.len()).collect(),
            last_release: 0,
            report: DropReport::default(),
        }
    }

    /// The world pose of object `i` if it is in the world.
    fn pose(&self, i: usize) -> Option<Pose> {
        match self.slots[i] {
            Slot::Body(handle) => Some(*self.world.bodies[handle].position()),
            _ => None,
        }
    }

    /// Whether body `i` is at rest by the config's thresholds (or asleep).
    fn at_rest(&self, handle: RigidBodyHandle) -> bool {
        let body = &self.world.bodies[handle];
        body.is_sleeping()
            || (body.linvel().length() < self.config.rest_linear_mps
                && body.angvel().length() < self.config.rest_angular_rps)
    }

    /// Whether any body is still falling or tumbling (or was released a moment ago).
    fn anything_moving(&self) -> bool {
        self.slots.iter().enumerate().any(|(i, slot)| match slot {
            Slot::Body(handle) => {
                let body = &self.world.bodies[*handle];
                self.report.steps < self.released_at[i] + JUST_RELEASED_STEPS
                    || (!body.is_sleeping() && body.linvel().length() > MOVING_MPS)
            }
            _ => false,
        })
    }

    /// Takes object `i` out of the world and queues it again, or gives up on it after
    /// [`DropConfig::max_drops`] drops.
    fn take_out(&mut self, i: usize) {
        if let Slot::Body(handle) = self.slots[i] {
            self.world.remove_body(handle);
        }
        if self.drops[i] < self.config.max_drops {
            self.slots[i] = Slot::Queued;
            self.queue.push_back(i);
            self.report.redrops += 1;
        } else {
            self.slots[i] = Slot::LeftOut;
        }
    }

    /// World AABBs of the bodies in the world.
    fn body_aabbs(&self) -> Vec<Aabb> {
        (0..self.slots.len())
            .filter_map(|j| {
                self.pose(j)
                    .map(|pose| self.colliders[j].compute_aabb(&pose))
            })
            .collect()
    }

    /// Releases queued objects, in queue order, each at the lowest of a few random spots over the
    /// bin: a random orientation and a position whose AABB lies over the footprint, raised until
    /// that AABB clears the walls and every body's AABB. Stops at the first object whose best spot
    /// is high above the walls while bodies below are still moving, so it waits for the pile to
    /// settle rather than fall far.
    fn release(&mut self, rng: &mut ChaCha8Rng) {
        let mut aabbs = self.body_aabbs();
        while let Some(&i) = self.queue.front() {
            let mut best: Option<(Pose, Aabb)> = None;
            for _ in 0..RELEASE_CANDIDATES {
                let rotation = random_rotation(rng);
                let local = self.colliders[i].compute_aabb(&Pose::from_rotation(rotation));
                // Centre range that keeps the AABB over the footprint (the centre if too wide).
                let range = |half: f32, low: f32, high: f32| {
                    let (from, to) = (-half - low, half - high);
                    if from < to { (from, to) } else { (0.0, 0.0) }
                };
                let (x0, x1) = range(self.bin.half_x, local.mins.x, local.maxs.x);
                let (y0, y1) = range(self.bin.half_y, local.mins.y, local.maxs.y);
                let x = x0 + (x1 - x0) * rng.random::<f32>();
                let y = y0 + (y1 - y0) * rng.random::<f32>();
                let mut z = self.bin.wall_height - local.mins.z + RELEASE_CLEARANCE_M;
                let c = RELEASE_CLEARANCE_M;
                for other in &aabbs {
                    let overlaps = x + local.mins.x < other.maxs.x + c
                        && x + local.maxs.x > other.mins.x - c
                        && y + local.mins.y < other.maxs.y + c
                        && y + local.maxs.y > other.mins.y - c;
                    if overlaps {
                        z = z.max(other.maxs.z - local.mins.z + c);
                    }
                }
                let pose = Pose::from_parts(Vector::new(x, y, z), rotation);
                if best.as_ref().is_none_or(|(b, _)| z < b.translation.z) {
                    best = Some((pose, local));
                }
            }
            let (pose, local) = best.expect("at least one candidate spot");
            let drop_height = pose.translation.z + local.mins.z - self.bin.wall_height;
            let high = drop_height > RELEASE_MAX_RISE_M;
            let waited = self.report.steps >= self.last_release + RELEASE_WAIT_STEPS;
            if high && !waited && self.anything_moving() {
                return;
            }
            self.queue.pop_front();
            self.drops[i] += 1;
            self.released_at[i] = self.report.steps;
            self.last_release = self.report.steps;
            let body = RigidBodyBuilder::dynamic()
                .pose(pose)
                .linear_damping(self.config.linear_damping)
                .angular_damping(self.config.angular_damping)
                .ccd_enabled(true);
            let collider = ColliderBuilder::new(self.colliders[i].clone())
                .density(density(self.objects[i].class))
                .friction(self.config.friction)
                .restitution(self.config.restitution);
            let (handle, _) = self.world.insert(body, collider);
            self.slots[i] = Slot::Body(handle);
            aabbs.push(self.colliders[i].compute_aabb(&pose));
        }
    }

    /// Objects in the world that must be dropped again, in index order: those outside the
    /// footprint, those pressed into the bin deeper than [`DropConfig::max_penetration_m`], and of
    /// each pair pressed into each other that deeply, the upper one (its removal disturbs the pile
    /// least).
    fn misplaced(&self) -> Vec<usize> {
        let in_world: Vec<(usize, Pose)> = (0..self.slots.len())
            .filter_map(|i| self.pose(i).map(|pose| (i, pose)))
            .collect();
        let mut misplaced: Vec<usize> = in_world
            .iter()
            .filter(|(i, pose)| !inside_footprint(self.bin, &self.parts[*i], pose))
            .map(|(i, _)| *i)
            .collect();
        let placed: Vec<_> = in_world
            .iter()
            .map(|(i, pose)| (self.parts[*i].as_slice(), self.radii[*i], *pose))
            .collect();
        for p in penetrations_of_parts(&self.bin_parts, &placed, self.config.max_penetration_m) {
            let upper = match p.second {
                None => p.first,
                Some(second) => {
                    let z = |k: usize| in_world[k].1.translation.z;
                    if z(second) > z(p.first) {
                        second
                    } else {
                        p.first
                    }
                }
            };
            misplaced.push(in_world[upper].0);
        }
        misplaced.sort_unstable();
        misplaced.dedup();
        misplaced
    }

    /// Runs the drop to rest or to the step cap.
    fn run(&mut self, rng: &mut ChaCha8Rng) {
        let mut rest_run = 0usize;
        while self.report.steps < self.config.max_steps {
            if self
                .report
                .steps
                .is_multiple_of(self.config.release_interval_steps)
            {
                self.release(rng);
            }
            self.world.step();
            self.report.steps += 1;

            // Bodies below the floor fell past the walls: take them out at once.
            for i in 0..self.slots.len() {
                if self.pose(i).is_some_and(|p| p.translation.z < FELL_OUT_Z_M) {
                    self.take_out(i);
                }
            }

            let all_at_rest = self.slots.iter().all(|slot| match slot {
                Slot::Body(handle) => self.at_rest(*handle),
                _ => true,
            });
            rest_run = if all_at_rest && self.queue.is_empty() {
                rest_run + 1
            } else {
                0
            };
            let at_rest = rest_run >= self.config.rest_steps;
            // A pile that keeps twitching is checked every few seconds too: two bodies wedged
            // into each other can keep each other moving.
            let since_release = self.report.steps - self.last_release;
            let overdue = self.queue.is_empty()
                && since_release > 0
                && since_release.is_multiple_of(RECHECK_STEPS);
            if !(at_rest || overdue) {
                continue;
            }
            // Objects lying outside the footprint (on a rim, leaning out), or pressed into a
            // neighbour or the bin beyond the tolerance, go round again.
            let misplaced = self.misplaced();
            if at_rest && misplaced.is_empty() {
                self.report.settled = true;
                return;
            }
            for i in misplaced {
                self.take_out(i);
            }
            rest_run = 0;
        }
    }
}

/// Drops `objects` into `bin` and writes their settled poses (`world_from_object`), removing those
/// that could not be brought to rest inside the bin (see the module doc and [`DropReport`]). Input
/// poses are ignored; release poses come from `rng`.
pub fn settle(
    bin: &Bin,
    objects: &mut Vec<PlacedObject>,
    rng: &mut ChaCha8Rng,
    config: &DropConfig,
) -> Result<DropReport, SynthError> {
    config.validate()?;
    let (poses, mut report) = {
        let mut drop = Dropping::new(bin, objects, config);
        drop.run(rng);
        let mut poses: Vec<Option<Pose>> = (0..objects.len()).map(|i| drop.pose(i)).collect();
        if !drop.report.settled {
            // At the step cap nothing moves any more: what is misplaced now is left out.
            for i in drop.misplaced() {
                poses[i] = None;
            }
        }
        (poses, drop.report)
    };
    // At the step cap, whatever is still queued, or outside, or too deep in another, is left out.
    let mut kept = Vec::with_capacity(objects.len());
    for (i, (object, pose)) in objects.drain(..).zip(poses).enumerate() {
        match pose {
            Some(pose) if inside_footprint(bin, &parts(&object.shape), &pose) => {
                kept.push(PlacedObject {
                    world_from_object: pose,
                    ..object
                })
            }
            _ => report.left_out.push(i),
        }
    }
    *objects = kept;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::{SceneConfig, sample_scene_with_report, scene_rng};
    use crate::scene::{Material, ObjectShape};

    fn plain() -> Material {
        Material {
            albedo: [0.5; 3],
            specular: 0.0,
            shininess: 1.0,
            label: None,
        }
    }

    fn bin() -> Bin {
        Bin {
            half_x: 0.3,
            half_y: 0.2,
            wall_height: 0.15,
            wall_thickness: 0.01,
            material: plain(),
            texture_cell: 0.0,
        }
    }

    fn can_at(pose: Pose) -> PlacedObject {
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

    fn scene_with(objects: Vec<PlacedObject>) -> Scene {
        let camera = crate::sample::sample_camera(64, 48, &bin(), &mut scene_rng(0, 0, 1));
        Scene {
            bin: bin(),
            objects,
            lights: vec![],
            ambient: [0.1; 3],
            camera,
        }
    }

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

    #[test]
    fn random_rotations_are_unit_and_spread() {
        let mut rng = scene_rng(1, 2, 3);
        let mut mean_axis = Vector::ZERO;
        for _ in 0..2000 {
            let r = random_rotation(&mut rng);
            assert!((r.length() - 1.0).abs() < 1e-5);
            mean_axis += r * Vector::Z;
        }
        // Uniform rotations send z anywhere on the sphere: the mean direction is near zero.
        assert!((mean_axis / 2000.0).length() < 0.06, "{mean_axis:?}");
    }

    #[test]
    fn drop_config_validation() {
        assert!(DropConfig::default().validate().is_ok());
        let bad = DropConfig {
            dt: 0.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = DropConfig {
            restitution: 1.5,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }

    /// Penetration tolerance of settled scenes, metres. 5 objects lie side by side: the physics
    /// alone keeps them apart (measured: under 0.1 mm), far inside the drop's own 3 mm limit. In
    /// piles of 50 the drop re-drops whatever the pile's weight pressed in deeper than 3 mm, so
    /// the limit itself holds (before that clean-up, 40 scenes measured: median 2 mm, 8 above
    /// 3 mm, at most 9 mm).
    const SPARSE_TOLERANCE_M: f32 = 0.001;
    const PILE_TOLERANCE_M: f32 = 0.003;

    fn check_settled(
        counts: usize,
        classes: Vec<ObjectClass>,
        seeds: std::ops::Range<u64>,
        tolerance_m: f32,
    ) {
        let config = SceneConfig {
            classes,
            object_counts: vec![counts],
            ..Default::default()
        };
        for seed in seeds {
            let (scene, report) = sample_scene_with_report(&config, seed, 0).expect("scene");
            assert!(report.settled, "seed {seed}: {report:?}");
            // Rarely an object is left out; never more than a few percent.
            assert!(
                scene.objects.len() + report.left_out.len() == counts
                    && report.left_out.len() <= counts / 20,
                "seed {seed}: {report:?}"
            );
            for object in &scene.objects {
                assert!(inside_bin(&scene, object), "seed {seed}: {object:?}");
            }
            let depth = max_penetration_m(&scene);
            assert!(depth <= tolerance_m, "seed {seed}: {depth} m");
        }
    }

    #[test]
    fn five_objects_settle_inside_without_interpenetration() {
        check_settled(5, ObjectClass::ALL.to_vec(), 0..4, SPARSE_TOLERANCE_M);
    }

    #[test]
    fn fifty_objects_settle_inside_without_interpenetration() {
        check_settled(
            50,
            vec![ObjectClass::Bottle, ObjectClass::Can],
            0..3,
            PILE_TOLERANCE_M,
        );
        check_settled(50, vec![ObjectClass::Box], 7..8, PILE_TOLERANCE_M);
    }

    #[test]
    fn drop_is_deterministic() {
        let config = SceneConfig {
            object_counts: vec![20],
            ..Default::default()
        };
        let a = sample_scene_with_report(&config, 5, 0).expect("scene");
        let b = sample_scene_with_report(&config, 5, 0).expect("scene");
        assert_eq!(a, b);
    }

    #[test]
    fn a_lone_box_comes_to_rest_on_the_floor() {
        let mut objects = vec![PlacedObject {
            class: ObjectClass::Box,
            shape: ObjectShape::Box {
                half_extents: Vector::new(0.02, 0.03, 0.09),
            },
            world_from_object: Pose::IDENTITY,
            material: plain(),
            accent: plain(),
        }];
        let mut rng = scene_rng(1, 1, 2);
        let report = settle(&bin(), &mut objects, &mut rng, &DropConfig::default()).expect("drop");
        assert!(report.settled && report.redrops == 0, "{report:?}");
        assert_eq!(objects.len(), 1);
        let scene = scene_with(objects);
        let object = &scene.objects[0];
        assert!(inside_bin(&scene, object));
        // Lying on one of its faces: its lowest point is on the floor (to contact tolerance) and its
        // centre at one of its three half sizes above it.
        let lowest = -support_extent(&object.world_from_object, &parts(&object.shape), -Vector::Z);
        assert!(lowest.abs() < 0.001, "{lowest}");
        let z = object.world_from_object.translation.z;
        assert!(
            [0.02, 0.03, 0.09].iter().any(|h| (z - h).abs() < 0.001),
            "centre at {z}"
        );
    }

    #[test]
    fn an_object_that_cannot_fit_is_dropped_again_then_left_out() {
        // A 16 cm wide box over a 10 cm bin lands on the rim or falls out, every time.
        let narrow = Bin {
            half_x: 0.05,
            half_y: 0.05,
            ..bin()
        };
        let mut objects = vec![PlacedObject {
            class: ObjectClass::Box,
            shape: ObjectShape::Box {
                half_extents: Vector::new(0.08, 0.08, 0.09),
            },
            world_from_object: Pose::IDENTITY,
            material: plain(),
            accent: plain(),
        }];
        let config = DropConfig::default();
        let mut rng = scene_rng(2, 0, 2);
        let report = settle(&narrow, &mut objects, &mut rng, &config).expect("drop");
        assert!(objects.is_empty());
        assert_eq!(report.left_out, vec![0]);
        assert_eq!(report.redrops, config.max_drops as usize - 1);
    }
}
