//! Analytic test scenes: cylinders and cuboids on a floor, ray-cast exactly into a z-depth map, with their
//! true poses, boxes and 2-D directions. They check the estimator independently of the dataset generator
//! (tests, and figures for docs/testing.md), and let tests place objects exactly where a case needs them.
//!
//! Frames and units: OpenCV camera frame (x right, y down, z forward); poses object -> camera in metres,
//! depth in millimetres; object frames as docs/design.md's (origin at the bounding-box centre, z the long axis).

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::Camera;
use crate::depth::DepthImage;
use crate::estimate::{Detection, RigidPose};

/// Shape of a synthetic object, metres, in its own frame (centred, z the long axis).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SyntheticShape {
    /// Closed cylinder along z.
    Cylinder {
        /// Radius, metres.
        radius_m: f64,
        /// Length along z, metres.
        length_m: f64,
    },
    /// Cuboid with half sizes along x, y, z (z the largest).
    Cuboid {
        /// Half sizes, metres.
        half_extents_m: [f64; 3],
    },
}

impl SyntheticShape {
    /// Half-thickness along the normal of the side a camera above it sees: the radius, or a cuboid's
    /// half-size along x ([`SyntheticScene::random`] lays cuboids with x closest to the floor normal).
    pub fn half_thickness_m(&self) -> f64 {
        match *self {
            SyntheticShape::Cylinder { radius_m, .. } => radius_m,
            SyntheticShape::Cuboid { half_extents_m } => half_extents_m[0],
        }
    }

    /// Ray parameter of the first hit of `origin + s * direction` (object frame, metres), s > 0.
    fn intersect(&self, origin: &Vector3<f64>, direction: &Vector3<f64>) -> Option<f64> {
        match *self {
            SyntheticShape::Cylinder { radius_m, length_m } => {
                intersect_cylinder(origin, direction, radius_m, 0.5 * length_m)
            }
            SyntheticShape::Cuboid { half_extents_m } => {
                intersect_cuboid(origin, direction, &Vector3::from(half_extents_m))
            }
        }
    }
}

fn intersect_cylinder(o: &Vector3<f64>, d: &Vector3<f64>, r: f64, half: f64) -> Option<f64> {
    let mut best: Option<f64> = None;
    let mut keep = |s: f64| {
        if s > 1e-9 && best.is_none_or(|b| s < b) {
            best = Some(s);
        }
    };
    // Side: (ox + s dx)^2 + (oy + s dy)^2 = r^2 with |z| <= half.
    let a = d.x * d.x + d.y * d.y;
    if a > 1e-15 {
        let b = 2.0 * (o.x * d.x + o.y * d.y);
        let c = o.x * o.x + o.y * o.y - r * r;
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            for s in [
                (-b - disc.sqrt()) / (2.0 * a),
                (-b + disc.sqrt()) / (2.0 * a),
            ] {
                if (o.z + s * d.z).abs() <= half {
                    keep(s);
                }
            }
        }
    }
    // End discs.
    if d.z.abs() > 1e-15 {
        for z in [-half, half] {
            let s = (z - o.z) / d.z;
            let p = o + d * s;
            if p.x * p.x + p.y * p.y <= r * r {
                keep(s);
            }
        }
    }
    best
}

fn intersect_cuboid(o: &Vector3<f64>, d: &Vector3<f64>, half: &Vector3<f64>) -> Option<f64> {
    let (mut near, mut far) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        if d[k].abs() < 1e-15 {
            if o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let s1 = (-half[k] - o[k]) / d[k];
        let s2 = (half[k] - o[k]) / d[k];
        near = near.max(s1.min(s2));
        far = far.min(s1.max(s2));
    }
    (near <= far && near > 1e-9).then_some(near)
}

/// One object of a synthetic scene.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticObject {
    /// COCO category id it stands for.
    pub category_id: u32,
    /// Its shape.
    pub shape: SyntheticShape,
    /// Object -> camera rotation.
    pub rotation: Matrix3<f64>,
    /// Object origin in the camera frame, metres.
    pub translation_m: Vector3<f64>,
}

impl SyntheticObject {
    /// Its pose in the annotation format.
    pub fn pose(&self) -> RigidPose {
        RigidPose::new(&self.rotation, &self.translation_m)
    }
}

/// A floor plane and objects seen by a camera.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticScene {
    /// The camera (depth_scale is used only by [`SyntheticScene::render_raw`]).
    pub camera: Camera,
    /// Floor: a point on it and its unit normal, camera frame, metres; `None` for empty background.
    pub floor: Option<(Vector3<f64>, Vector3<f64>)>,
    /// The objects.
    pub objects: Vec<SyntheticObject>,
}

/// A rendered synthetic scene: depth, which object each pixel shows, and per-object ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticRender {
    /// z-depth, millimetres (0 where the ray meets nothing).
    pub depth: DepthImage,
    /// Per object: the box, direction and pose a perfect stage 1 would give (`None` when it is not seen).
    pub truth: Vec<Option<SyntheticTruth>>,
}

/// Ground truth of one rendered object.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticTruth {
    /// A detection with the visible-or-not full silhouette box (clipped to the image) and the unit
    /// projected long axis.
    pub detection: Detection,
    /// The object's true half-thickness, metres (for [`crate::estimate_pose_sized`]).
    pub half_thickness_m: f64,
    /// Visible pixels / pixels of the object rendered alone.
    pub visibility: f64,
    /// Object -> camera pose, metres.
    pub pose: RigidPose,
}

impl SyntheticScene {
    /// A camera 0.8 m above a floor, tilted by up to 10 degrees, looking at `count` objects lying on the
    /// floor (cylinders and cuboids alternating with category ids 1, 2, 3 in turn), each with a random yaw,
    /// its long axis raised by up to 25 degrees as if leaning on something, possibly touching others.
    /// Cuboids lie with their x axis closest to the floor normal.
    pub fn random(seed: u64, count: usize) -> SyntheticScene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let camera = Camera {
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
            depth_scale: 0.1,
        };
        // World: floor z = 0, z up. Camera looks down (-z) from 0.8 m, tilted about a random horizontal axis.
        let tilt_axis = Unit::new_normalize(Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            0.0,
        ));
        let tilt =
            Rotation3::from_axis_angle(&tilt_axis, rng.random_range(0.0..10f64.to_radians()));
        // Looking straight down: camera x = world x, camera y = world -y, camera z = world -z.
        let down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let world_from_camera_rotation = tilt.matrix() * down;
        let camera_position = Vector3::new(0.0, 0.0, 0.8);
        let camera_from_world =
            |p: Vector3<f64>| world_from_camera_rotation.transpose() * (p - camera_position);
        let camera_from_world_rotation = world_from_camera_rotation.transpose();
        let floor_normal = camera_from_world_rotation * Vector3::z();
        let floor = Some((camera_from_world(Vector3::zeros()), floor_normal));
        let mut objects = Vec::with_capacity(count);
        for index in 0..count {
            let kind = index % 3;
            let shape = match kind {
                0 => SyntheticShape::Cylinder {
                    radius_m: rng.random_range(0.03..0.04),
                    length_m: rng.random_range(0.18..0.26),
                },
                1 => SyntheticShape::Cylinder {
                    radius_m: rng.random_range(0.03..0.036),
                    length_m: rng.random_range(0.10..0.13),
                },
                _ => SyntheticShape::Cuboid {
                    half_extents_m: [
                        rng.random_range(0.025..0.035),
                        rng.random_range(0.04..0.05),
                        rng.random_range(0.07..0.1),
                    ],
                },
            };
            let yaw = rng.random_range(0.0..std::f64::consts::TAU);
            let raise = rng.random_range(0.0..25f64.to_radians());
            let roll = if kind == 2 {
                0.0
            } else {
                rng.random_range(0.0..std::f64::consts::TAU)
            };
            // Object z horizontal along yaw, raised by `raise`; object x up (roll about z for cylinders).
            let axis = Vector3::new(
                yaw.cos() * raise.cos(),
                yaw.sin() * raise.cos(),
                raise.sin(),
            );
            let side = Vector3::z().cross(&axis).normalize();
            let up = axis.cross(&side);
            let base = Matrix3::from_columns(&[up, up.cross(&axis) * -1.0, axis]);
            let world_from_object =
                base * Rotation3::from_axis_angle(&Vector3::z_axis(), roll).matrix();
            let thickness = shape.half_thickness_m();
            let length = match shape {
                SyntheticShape::Cylinder { length_m, .. } => 0.5 * length_m,
                SyntheticShape::Cuboid { half_extents_m } => half_extents_m[2],
            };
            let centre_world = Vector3::new(
                rng.random_range(-0.2..0.2),
                rng.random_range(-0.14..0.14),
                thickness * raise.cos() + length * raise.sin(),
            );
            objects.push(SyntheticObject {
                category_id: kind as u32 + 1,
                shape,
                rotation: camera_from_world_rotation * world_from_object,
                translation_m: camera_from_world(centre_world),
            });
        }
        SyntheticScene {
            camera,
            floor,
            objects,
        }
    }

    /// Nearest hit of the ray through continuous pixel `(u, v)`: ray parameter (z = 1 scaling, so it is
    /// the z-depth in metres) and the object index (`None` for the floor); `only` restricts to one object
    /// and no floor.
    fn cast(&self, u: f64, v: f64, only: Option<usize>) -> Option<(f64, Option<usize>)> {
        let ray = self.camera.ray(u, v);
        let mut best: Option<(f64, Option<usize>)> = None;
        if let (None, Some((point, normal))) = (only, self.floor) {
            let along = normal.dot(&ray);
            if along.abs() > 1e-12 && normal.dot(&point) / along > 0.0 {
                best = Some((normal.dot(&point) / along, None));
            }
        }
        for (index, object) in self.objects.iter().enumerate() {
            if only.is_some_and(|o| o != index) {
                continue;
            }
            let origin = object.rotation.transpose() * (-object.translation_m);
            let direction = object.rotation.transpose() * ray;
            if let Some(s) = object.shape.intersect(&origin, &direction)
                && best.is_none_or(|(b, _)| s < b)
            {
                best = Some((s, Some(index)));
            }
        }
        best
    }

    /// Renders the z-depth (millimetres, exact) and each object's ground truth.
    pub fn render(&self) -> SyntheticRender {
        let (width, height) = (self.camera.width, self.camera.height);
        let mut depth_mm = vec![0.0f32; width as usize * height as usize];
        let mut visible = vec![0usize; self.objects.len()];
        for j in 0..height {
            for i in 0..width {
                let (u, v) = (f64::from(i), f64::from(j));
                if let Some((s, hit)) = self.cast(u, v, None) {
                    depth_mm[(j * width + i) as usize] = (s * 1000.0) as f32;
                    if let Some(index) = hit {
                        visible[index] += 1;
                    }
                }
            }
        }
        let truth = (0..self.objects.len())
            .map(|index| self.truth_of(index, visible[index]))
            .collect();
        SyntheticRender {
            depth: DepthImage::from_mm(width, height, depth_mm)
                .expect("buffer has width * height values"),
            truth,
        }
    }

    /// Raw sensor units (mm / depth_scale, rounded, 0 for no hit), as the dataset's PNG stores them.
    pub fn render_raw(&self, render: &SyntheticRender) -> Vec<u16> {
        let mut raw = Vec::with_capacity(self.camera.width as usize * self.camera.height as usize);
        for j in 0..i64::from(self.camera.height) {
            for i in 0..i64::from(self.camera.width) {
                let mm = render.depth.depth_mm(i, j).map_or(0.0, f64::from);
                raw.push((mm / self.camera.depth_scale).round().clamp(0.0, 65535.0) as u16);
            }
        }
        raw
    }

    /// Pixel range that can show the object: its bounding sphere's projection, a few pixels wider.
    fn screen_bounds(&self, object: &SyntheticObject) -> Option<(f64, f64, f64, f64)> {
        let bounding_radius = match object.shape {
            SyntheticShape::Cylinder { radius_m, length_m } => radius_m.hypot(0.5 * length_m),
            SyntheticShape::Cuboid { half_extents_m } => Vector3::from(half_extents_m).norm(),
        };
        let z = object.translation_m.z - bounding_radius;
        if z <= 1e-3 {
            return None;
        }
        let centre = self.camera.project(&object.translation_m)?;
        let reach = bounding_radius * self.camera.fx.max(self.camera.fy) / z + 3.0;
        Some((
            (centre.x - reach).floor(),
            (centre.y - reach).floor(),
            (centre.x + reach).ceil(),
            (centre.y + reach).ceil(),
        ))
    }

    fn truth_of(&self, index: usize, visible: usize) -> Option<SyntheticTruth> {
        let object = &self.objects[index];
        // Silhouette of the object alone, over the image plus a margin (for visibility), box clipped.
        let (min_u, min_v, max_u, max_v) = self.screen_bounds(object)?;
        let (mut min_u, mut min_v, mut max_u, mut max_v) = (min_u, min_v, max_u, max_v);
        let (i0, j0, i1, j1) = (min_u, min_v, max_u, max_v);
        (min_u, min_v, max_u, max_v) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        let mut alone = 0usize;
        let (width, height) = (i64::from(self.camera.width), i64::from(self.camera.height));
        for j in j0 as i64..=j1 as i64 {
            for i in i0 as i64..=i1 as i64 {
                let (u, v) = (i as f64, j as f64);
                if self.cast(u, v, Some(index)).is_none() {
                    continue;
                }
                alone += 1;
                if i >= 0 && j >= 0 && i < width && j < height {
                    min_u = min_u.min(i as f64);
                    min_v = min_v.min(j as f64);
                    max_u = max_u.max(i as f64 + 1.0);
                    max_v = max_v.max(j as f64 + 1.0);
                }
            }
        }
        if visible == 0 || alone == 0 {
            return None;
        }
        let centre = self.camera.project(&object.translation_m)?;
        let tip = self
            .camera
            .project(&(object.translation_m + object.rotation.column(2) * 0.01))?;
        let direction = (tip - centre).normalize();
        Some(SyntheticTruth {
            detection: Detection {
                image_id: 0,
                category_id: u64::from(object.category_id),
                bbox: [min_u, min_v, max_u - min_u, max_v - min_v],
                score: 1.0,
                rotation: Some([direction.x, direction.y]),
                visibility: Some(visible as f64 / alone as f64),
                polarity: None,
                probs: None,
                query: None,
            },
            half_thickness_m: object.shape.half_thickness_m(),
            visibility: visible as f64 / alone as f64,
            pose: object.pose(),
        })
    }
}

/// Sensor-like corruption of an exact depth map, deterministic in `seed`: Gaussian noise whose standard
/// deviation grows with the square of the depth (`sigma_mm_at_1m * (z / 1 m)^2`, as for stereo and
/// structured light), and holes: each pixel dropped with probability `hole_fraction`.
pub fn add_sensor_noise(
    depth: &DepthImage,
    seed: u64,
    sigma_mm_at_1m: f64,
    hole_fraction: f64,
) -> DepthImage {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = rand_distr::Normal::new(0.0, 1.0).expect("unit normal distribution");
    let (width, height) = (depth.width(), depth.height());
    let mut out = Vec::with_capacity(width as usize * height as usize);
    for j in 0..i64::from(height) {
        for i in 0..i64::from(width) {
            let z = depth.depth_mm(i, j).map_or(0.0, f64::from);
            let noisy = if z <= 0.0 || rng.random::<f64>() < hole_fraction {
                0.0
            } else {
                let sigma = sigma_mm_at_1m * (z / 1000.0).powi(2);
                (z + sigma * rng.sample::<f64, _>(normal)).max(0.0)
            };
            out.push(noisy as f32);
        }
    }
    DepthImage::from_mm(width, height, out).expect("same size as the input")
}
