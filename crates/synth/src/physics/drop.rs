//! The drop: objects released one by one over the bin into a rapier world, stepped until every
//! body is at rest; misplaced objects are dropped again or left out ([`settle`]).

use std::collections::VecDeque;

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Pose, Rotation, Vector};
use parry3d::shape::SharedShape;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::{
    ColliderBuilder, IntegrationParameters, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle,
};

use super::colliders::{collision_bin_parts, collision_shape};
use super::config::{DropConfig, DropReport, density};
use super::containment::inside_footprint;
use super::penetration::penetrations_of_parts;
use crate::error::SynthError;
use crate::scene::{Bin, PlacedObject};
use crate::shapes::{ShapePart, bin_parts, bounding_radius, parts};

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
    use crate::physics::containment::support_extent;
    use crate::physics::test_scenes::*;
    use crate::physics::{inside_bin, max_penetration_m};
    use crate::sample::{SceneConfig, sample_scene_with_report, scene_rng};
    use crate::scene::{ObjectClass, ObjectShape};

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
