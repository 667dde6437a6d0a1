//! Scene sampling: every random choice of a scene from (seed, image index).
//!
//! [`sample_scene`] draws the bin, the objects (class, dimensions, materials), the lights and the
//! camera, then drops the objects into the bin with [`crate::physics::settle`]. Each concern draws
//! from its own ChaCha8 stream ([`scene_rng`]), so image i depends only on (seed, i) and, say, a
//! re-dropped object never shifts the camera. Streams below 100 belong to sampling and physics;
//! the renderer uses 100 and above.
//!
//! Ranges (metres): bottles 0.15-0.32 tall with body radius 0.025-0.045; cans radius 0.026-0.045,
//! height 0.06-0.17; boxes sides 0.03-0.20 (longest on z). The bin's inner floor is 0.60-0.80 by
//! 0.44-0.60 with walls 0.15-0.25 high: 50 mixed objects settle in two or three layers inside it.

use parry3d::math::{Mat3, Pose, Rotation, Vector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::SynthError;
use crate::look::{BackgroundLook, BinLook, CameraLook, LightLook, Look};
use crate::physics::{self, DropConfig, DropReport};
use crate::scene::{
    Bin, Camera, Intrinsics, Label, Light, Material, ObjectClass, ObjectShape, PlacedObject, Scene,
    TableImage,
};
use crate::shapes::{can_end_thickness, half_length};

/// Most objects one scene may hold (the bin is sized for 50; 200 still settles, in deep piles).
pub const MAX_OBJECTS: usize = 200;

/// Stream of the bin, the object classes, dimensions and materials.
pub const STREAM_LAYOUT: u64 = 0;
/// Stream of the lights and the camera.
pub const STREAM_VIEW: u64 = 1;
/// Stream of the physics drop (release poses, re-drops).
pub const STREAM_DROP: u64 = 2;
/// Stream of the background image on the table (which, where, how turned), with background images.
pub const STREAM_BACKGROUND: u64 = 3;

/// Camera tilt from vertical, radians: uniform in [0, `MAX_TILT`] (25 degrees).
pub const MAX_TILT: f32 = 25.0 * std::f32::consts::PI / 180.0;

/// What scenes to sample: image size, classes and object counts.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneConfig {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Classes to draw objects from (`--classes`, or the objects spec's).
    pub classes: Vec<ObjectClass>,
    /// Relative share of each class (the objects spec's `weight`); empty = every class alike.
    pub weights: Vec<f32>,
    /// Object counts; image i holds `object_counts[i % len]` objects before the drop (`--objects`).
    pub object_counts: Vec<usize>,
    /// The ranges of the lights, the camera and the bin (`--look`; default: the sampler's own).
    pub look: Look,
}

impl Default for SceneConfig {
    /// The paper's setting: 640x480, bottles and cans, 5, 10, 20, 30 or 50 objects in equal shares.
    fn default() -> Self {
        SceneConfig {
            width: 640,
            height: 480,
            classes: vec![ObjectClass::Bottle, ObjectClass::Can],
            weights: Vec::new(),
            object_counts: vec![5, 10, 20, 30, 50],
            look: Look::default(),
        }
    }
}

impl SceneConfig {
    /// Checks the configuration: a non-zero image size (at most 16384 a side), at least one class,
    /// at least one object count, each in 1..=[`MAX_OBJECTS`].
    pub fn validate(&self) -> Result<(), SynthError> {
        let invalid =
            |what: &'static str, problem: String| Err(SynthError::InvalidConfig { what, problem });
        for (what, size) in [("image width", self.width), ("image height", self.height)] {
            if size == 0 || size > 16384 {
                return invalid(what, format!("{size} pixels; expected 1 to 16384"));
            }
        }
        if self.classes.is_empty() {
            return invalid("classes", "no class given".into());
        }
        if self.object_counts.is_empty() {
            return invalid("object counts", "no object count given".into());
        }
        if let Err(problem) = self.look.validate() {
            return invalid("look", problem);
        }
        if !self.weights.is_empty()
            && (self.weights.len() != self.classes.len()
                || self.weights.iter().any(|w| !(w.is_finite() && *w > 0.0)))
        {
            return invalid(
                "class weights",
                format!(
                    "{:?}: one positive weight per class ({} classes)",
                    self.weights,
                    self.classes.len()
                ),
            );
        }
        if let Some(&bad) = self
            .object_counts
            .iter()
            .find(|&&n| n == 0 || n > MAX_OBJECTS)
        {
            return invalid(
                "object counts",
                format!("{bad} objects; each count must be 1 to {MAX_OBJECTS}"),
            );
        }
        Ok(())
    }

    /// Objects requested for image `index`: the counts cycle, so each has an equal share.
    pub fn object_count(&self, index: u64) -> usize {
        self.object_counts[(index % self.object_counts.len() as u64) as usize]
    }
}

/// The random stream `stream` of image `index` under `seed`. Streams are independent ChaCha8
/// streams of one key made from (seed, index), so they never overlap and each depends only on its
/// three arguments.
pub fn scene_rng(seed: u64, index: u64, stream: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&index.to_le_bytes());
    // A constant tag in the rest of the key keeps these keys apart from plain `seed_from_u64` ones.
    key[16..24].copy_from_slice(b"detrpose");
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(stream);
    rng
}

/// Samples scene `index` of the dataset `seed` and settles it; see [`sample_scene_with_report`].
pub fn sample_scene(config: &SceneConfig, seed: u64, index: u64) -> Result<Scene, SynthError> {
    sample_scene_with_report(config, seed, index).map(|(scene, _)| scene)
}

/// Samples scene `index` of the dataset `seed`: bin, objects, lights and camera, then drops the
/// objects into the bin. The report says how many objects were re-dropped and how many could not be
/// brought to rest inside the bin and were left out (so `scene.objects.len()` may be below the
/// requested count, rarely).
pub fn sample_scene_with_report(
    config: &SceneConfig,
    seed: u64,
    index: u64,
) -> Result<(Scene, DropReport), SynthError> {
    config.validate()?;
    let mut layout = scene_rng(seed, index, STREAM_LAYOUT);
    let bin = sample_bin_with(&mut layout, &config.look.bin);
    let count = config.object_count(index);
    let mut objects: Vec<PlacedObject> = (0..count)
        .map(|_| {
            let class =
                config.classes[pick_class(&config.weights, config.classes.len(), &mut layout)];
            sample_object(class, &mut layout)
        })
        .collect();

    let mut view = scene_rng(seed, index, STREAM_VIEW);
    let (lights, ambient) = sample_lights_with(&bin, &mut view, &config.look.lights);
    let camera = sample_camera_with(
        config.width,
        config.height,
        &bin,
        &mut view,
        &config.look.camera,
    );

    let mut drop = scene_rng(seed, index, STREAM_DROP);
    let report = physics::settle(&bin, &mut objects, &mut drop, &DropConfig::default())?;
    let background = sample_background(
        &config.look.background,
        &mut scene_rng(seed, index, STREAM_BACKGROUND),
    );
    let scene = Scene {
        bin,
        objects,
        lights,
        ambient,
        camera,
        background,
    };
    Ok((scene, report))
}

/// One of the look's background images laid on the table: which (uniformly), its size, where its
/// centre lies (within 0.5 m of the bin's) and how it is turned; `None` without background images.
fn sample_background(look: &BackgroundLook, rng: &mut ChaCha8Rng) -> Option<TableImage> {
    if look.loaded.is_empty() {
        return None;
    }
    let image = look.loaded[rng.random_range(0..look.loaded.len())].clone();
    Some(TableImage {
        image,
        size_m: uniform(rng, look.size_m[0], look.size_m[1]),
        centre_m: [uniform(rng, -0.5, 0.5), uniform(rng, -0.5, 0.5)],
        angle: uniform(rng, 0.0, std::f32::consts::TAU),
    })
}

/// The index of the next object's class among `count`: uniform without weights (one
/// `random_range` draw, as every dataset made before weights existed), else in proportion to them.
fn pick_class(weights: &[f32], count: usize, rng: &mut ChaCha8Rng) -> usize {
    if weights.is_empty() {
        return rng.random_range(0..count);
    }
    let total: f32 = weights.iter().sum();
    let mut u = rng.random::<f32>() * total;
    for (i, w) in weights.iter().enumerate() {
        if u < *w {
            return i;
        }
        u -= w;
    }
    count - 1
}

/// A uniform draw in `[low, high)`.
fn uniform(rng: &mut ChaCha8Rng, low: f32, high: f32) -> f32 {
    low + (high - low) * rng.random::<f32>()
}

/// HSV (hue in turns, saturation and value in [0, 1]) to linear RGB.
fn hsv(hue: f32, saturation: f32, value: f32) -> [f32; 3] {
    let h = hue.rem_euclid(1.0) * 6.0;
    let sector = h.floor();
    let f = h - sector;
    let p = value * (1.0 - saturation);
    let q = value * (1.0 - saturation * f);
    let t = value * (1.0 - saturation * (1.0 - f));
    match sector as u32 {
        0 => [value, t, p],
        1 => [q, value, p],
        2 => [p, value, t],
        3 => [p, q, value],
        4 => [t, p, value],
        _ => [value, p, q],
    }
}

/// A random colour: any hue, saturation and value within the given ranges.
fn colour(rng: &mut ChaCha8Rng, saturation: (f32, f32), value: (f32, f32)) -> [f32; 3] {
    let hue = rng.random::<f32>();
    let s = uniform(rng, saturation.0, saturation.1);
    let v = uniform(rng, value.0, value.1);
    hsv(hue, s, v)
}

/// The bin: inner size, wall height and thickness, colour and (60 % of bins) a checker floor.
pub fn sample_bin(rng: &mut ChaCha8Rng) -> Bin {
    sample_bin_with(rng, &BinLook::default())
}

/// [`sample_bin`] with the colour, gloss and floor ranges of `look`.
pub fn sample_bin_with(rng: &mut ChaCha8Rng, look: &BinLook) -> Bin {
    let half_x = uniform(rng, 0.30, 0.40);
    let half_y = uniform(rng, 0.22, 0.30);
    let wall_height = uniform(rng, 0.15, 0.25);
    let wall_thickness = uniform(rng, 0.01, 0.02);
    let material = Material {
        albedo: colour(
            rng,
            (look.saturation[0], look.saturation[1]),
            (look.value[0], look.value[1]),
        ),
        specular: uniform(rng, look.specular[0], look.specular[1]),
        shininess: uniform(rng, 5.0, 40.0),
        label: None,
    };
    let texture_cell = if rng.random_bool(look.checker_share) {
        uniform(rng, look.checker_cell_m[0], look.checker_cell_m[1])
    } else {
        0.0
    };
    Bin {
        half_x,
        half_y,
        wall_height,
        wall_thickness,
        material,
        texture_cell,
    }
}

/// Dimensions of one object of `class` (metres, ranges in the module doc).
pub fn sample_shape(class: ObjectClass, rng: &mut ChaCha8Rng) -> ObjectShape {
    match class {
        ObjectClass::Bottle => {
            let total = uniform(rng, 0.15, 0.32);
            let body_radius = uniform(rng, 0.025, 0.045);
            let cap_height = uniform(rng, 0.012, 0.022);
            let neck_height = total * uniform(rng, 0.06, 0.14);
            let shoulder_height = total * uniform(rng, 0.08, 0.18);
            // At least 53 % of the height is body: 0.022 / 0.15 + 0.14 + 0.18 < 0.47.
            let body_height = total - cap_height - neck_height - shoulder_height;
            let neck_radius = uniform(rng, 0.010, 0.014);
            let cap_radius = neck_radius + uniform(rng, 0.001, 0.003);
            ObjectShape::Bottle {
                body_radius,
                body_height,
                shoulder_height,
                neck_radius,
                neck_height,
                cap_radius,
                cap_height,
            }
        }
        ObjectClass::Can => ObjectShape::Can {
            radius: uniform(rng, 0.026, 0.045),
            height: uniform(rng, 0.06, 0.17),
        },
        // A mesh has the one size its spec gives.
        ObjectClass::Mesh(class) => ObjectShape::Mesh(class),
        ObjectClass::Box => {
            // Longest side first, the others no longer than it, all within 0.03-0.20.
            let long = uniform(rng, 0.06, 0.20);
            let middle = uniform(rng, 0.03, long);
            let short = uniform(rng, 0.03, middle);
            let (x, y) = if rng.random_bool(0.5) {
                (short, middle)
            } else {
                (middle, short)
            };
            ObjectShape::Box {
                half_extents: Vector::new(0.5 * x, 0.5 * y, 0.5 * long),
            }
        }
    }
}

/// A printed label band between object heights `z_min` and `z_max`, 0-8 stripes (a quarter plain).
fn sample_label(rng: &mut ChaCha8Rng, z_min: f32, z_max: f32) -> Label {
    let stripes = if rng.random_bool(0.25) {
        0
    } else {
        rng.random_range(1..=8)
    };
    Label {
        albedo: colour(rng, (0.0, 1.0), (0.3, 1.0)),
        z_min,
        z_max,
        stripes,
    }
}

/// One object of `class`: dimensions and materials. Its pose is the identity until
/// [`crate::physics::settle`] drops it.
pub fn sample_object(class: ObjectClass, rng: &mut ChaCha8Rng) -> PlacedObject {
    let shape = sample_shape(class, rng);
    let half = half_length(&shape);
    let (material, accent) = match shape {
        ObjectShape::Bottle { body_height, .. } => {
            // Plastic or glass: glossy; 80 % carry a label on the body.
            let base = -half;
            let label = rng.random_bool(0.8).then(|| {
                let z_min = base + body_height * uniform(rng, 0.15, 0.35);
                let z_max = base + body_height * uniform(rng, 0.65, 0.92);
                sample_label(rng, z_min, z_max)
            });
            let body = Material {
                albedo: colour(rng, (0.1, 0.9), (0.2, 0.95)),
                specular: uniform(rng, 0.2, 0.6),
                shininess: uniform(rng, 20.0, 120.0),
                label,
            };
            let cap = Material {
                albedo: colour(rng, (0.3, 1.0), (0.2, 1.0)),
                specular: uniform(rng, 0.1, 0.4),
                shininess: uniform(rng, 10.0, 60.0),
                label: None,
            };
            (body, cap)
        }
        ObjectShape::Can { height, .. } => {
            // Printed metal wall; 90 % carry a label band over most of it; aluminium ends.
            let end = can_end_thickness(height);
            let label = rng.random_bool(0.9).then(|| {
                let z_min = -half + end + height * uniform(rng, 0.02, 0.12);
                let z_max = half - end - height * uniform(rng, 0.02, 0.12);
                sample_label(rng, z_min, z_max)
            });
            let wall = Material {
                albedo: colour(rng, (0.2, 1.0), (0.3, 1.0)),
                specular: uniform(rng, 0.3, 0.8),
                shininess: uniform(rng, 30.0, 200.0),
                label,
            };
            let grey = uniform(rng, 0.55, 0.85);
            let ends = Material {
                albedo: [
                    grey * uniform(rng, 0.95, 1.0),
                    grey * uniform(rng, 0.95, 1.0),
                    grey,
                ],
                specular: uniform(rng, 0.5, 0.9),
                shininess: uniform(rng, 50.0, 200.0),
                label: None,
            };
            (wall, ends)
        }
        ObjectShape::Mesh(class) => {
            // The spec's colour and specular ranges, one material for the whole mesh.
            let c = &class.colour;
            let hue = uniform(rng, c.hue[0], c.hue[1]);
            let saturation = uniform(rng, c.saturation[0], c.saturation[1]);
            let value = uniform(rng, c.value[0], c.value[1]);
            let mut surface = Material {
                albedo: hsv(hue, saturation, value),
                specular: uniform(rng, class.specular[0], class.specular[1]),
                shininess: uniform(rng, 10.0, 80.0),
                label: None,
            };
            if let Some(label) = &class.label
                && rng.random_bool(label.share)
            {
                let length = 2.0 * half;
                surface.label = Some(sample_label(
                    rng,
                    -half + label.z[0] * length,
                    -half + label.z[1] * length,
                ));
            }
            (surface.clone(), surface)
        }
        ObjectShape::Box { .. } => {
            // Cardboard or printed carton: mostly matte; no accent parts.
            let faces = Material {
                albedo: colour(rng, (0.1, 0.9), (0.25, 0.95)),
                specular: uniform(rng, 0.0, 0.2),
                shininess: uniform(rng, 5.0, 30.0),
                label: None,
            };
            (faces.clone(), faces)
        }
    };
    PlacedObject {
        class,
        shape,
        world_from_object: Pose::IDENTITY,
        material,
        accent,
    }
}

/// One or two shadow-casting point lights 0.8-1.8 m above the floor, anywhere over the bin (up to
/// 1.3 times its half sizes out), with a near-white tint; and a dim ambient term. Colours are
/// linear RGB multipliers of the shading: the first light 0.7-1.1, the second 0.3-0.6, ambient
/// 0.05-0.2.
pub fn sample_lights(bin: &Bin, rng: &mut ChaCha8Rng) -> (Vec<Light>, [f32; 3]) {
    sample_lights_with(bin, rng, &LightLook::default())
}

/// [`sample_lights`] with the ranges of `look`.
pub fn sample_lights_with(
    bin: &Bin,
    rng: &mut ChaCha8Rng,
    look: &LightLook,
) -> (Vec<Light>, [f32; 3]) {
    // One or two at even odds is one Bernoulli draw, as every dataset made before the look file.
    let count = match look.count {
        [1, 2] => {
            if rng.random_bool(0.5) {
                1
            } else {
                2
            }
        }
        [low, high] => rng.random_range(low..=high),
    };
    let spread = look.spread;
    let lights = (0..count)
        .map(|i| {
            let position_world = Vector::new(
                uniform(rng, -spread, spread) * bin.half_x,
                uniform(rng, -spread, spread) * bin.half_y,
                uniform(rng, look.height_m[0], look.height_m[1]),
            );
            let intensity = if i == 0 {
                uniform(rng, look.first_intensity[0], look.first_intensity[1])
            } else {
                uniform(rng, look.other_intensity[0], look.other_intensity[1])
            };
            let tint = [
                uniform(rng, look.tint_min, 1.0),
                uniform(rng, look.tint_min, 1.0),
                uniform(rng, look.tint_min, 1.0),
            ];
            let peak = tint[0].max(tint[1]).max(tint[2]);
            Light {
                position_world,
                color: tint.map(|c| intensity * c / peak),
            }
        })
        .collect();
    let level = uniform(rng, look.ambient[0], look.ambient[1]);
    let ambient = [
        level * uniform(rng, 0.9, 1.0),
        level * uniform(rng, 0.9, 1.0),
        level * uniform(rng, 0.9, 1.0),
    ];
    (lights, ambient)
}

/// The camera: 0.9-1.6 m from a point near the floor centre, tilted 0-25 degrees from vertical
/// towards a random azimuth, rolled about its optical axis at random; principal point at the image
/// centre, square pixels, focal length such that the floor's projection spans 80-95 % of the
/// image in its limiting direction.
pub fn sample_camera(width: u32, height: u32, bin: &Bin, rng: &mut ChaCha8Rng) -> Camera {
    sample_camera_with(width, height, bin, rng, &CameraLook::default())
}

/// [`sample_camera`] with the ranges of `look`.
pub fn sample_camera_with(
    width: u32,
    height: u32,
    bin: &Bin,
    rng: &mut ChaCha8Rng,
    look: &CameraLook,
) -> Camera {
    let degrees = |d: f32| d * std::f32::consts::PI / 180.0;
    let tilt = uniform(rng, degrees(look.tilt_deg[0]), degrees(look.tilt_deg[1]));
    let azimuth = uniform(rng, 0.0, std::f32::consts::TAU);
    let roll = uniform(rng, 0.0, std::f32::consts::TAU);
    let distance = uniform(rng, look.distance_m[0], look.distance_m[1]);
    let jitter = look.target_jitter;
    let target = Vector::new(
        uniform(rng, -jitter, jitter) * bin.half_x,
        uniform(rng, -jitter, jitter) * bin.half_y,
        0.0,
    );
    let fill = uniform(rng, look.fill[0], look.fill[1]);

    let (sin_tilt, cos_tilt) = tilt.sin_cos();
    let (sin_az, cos_az) = azimuth.sin_cos();
    let eye = target + distance * Vector::new(sin_tilt * cos_az, sin_tilt * sin_az, cos_tilt);
    // OpenCV axes in the world frame: z forward (eye -> target); x0 horizontal, normal to the tilt
    // plane (so always normal to z); y0 = z x x0 completes a right-handed frame; then roll.
    let forward = (target - eye).normalize();
    let x0 = Vector::new(-sin_az, cos_az, 0.0);
    let y0 = forward.cross(x0);
    let (sin_roll, cos_roll) = roll.sin_cos();
    let x_axis = cos_roll * x0 + sin_roll * y0;
    let y_axis = forward.cross(x_axis);
    let rotation = Rotation::from_mat3(&Mat3::from_cols(x_axis, y_axis, forward)).normalize();
    let world_from_camera = Pose::from_parts(eye, rotation);

    // The largest focal length at which all four floor corners still project inside the image.
    let (half_w, half_h) = (0.5 * width as f32, 0.5 * height as f32);
    let mut focal_limit = f32::INFINITY;
    for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        let corner_world = Vector::new(sx * bin.half_x, sy * bin.half_y, 0.0);
        let p = world_from_camera.inverse_transform_point(corner_world);
        let (x, y) = ((p.x / p.z).abs(), (p.y / p.z).abs());
        if x > 0.0 {
            focal_limit = focal_limit.min(half_w / x);
        }
        if y > 0.0 {
            focal_limit = focal_limit.min(half_h / y);
        }
    }
    let focal = fill * focal_limit;
    Camera {
        intrinsics: Intrinsics {
            fx: focal,
            fy: focal,
            cx: half_w,
            cy: half_h,
            width,
            height,
        },
        world_from_camera,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn project(camera: &Camera, point_world: Vector) -> (f32, f32, f32) {
        let p = camera
            .world_from_camera
            .inverse_transform_point(point_world);
        let k = &camera.intrinsics;
        (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy, p.z)
    }

    #[test]
    fn validate_rejects_bad_configs_naming_the_setting() {
        assert!(SceneConfig::default().validate().is_ok());
        let cases: Vec<(SceneConfig, &str)> = vec![
            (
                SceneConfig {
                    width: 0,
                    ..Default::default()
                },
                "image width",
            ),
            (
                SceneConfig {
                    height: 0,
                    ..Default::default()
                },
                "image height",
            ),
            (
                SceneConfig {
                    classes: vec![],
                    ..Default::default()
                },
                "classes",
            ),
            (
                SceneConfig {
                    object_counts: vec![],
                    ..Default::default()
                },
                "object counts",
            ),
            (
                SceneConfig {
                    object_counts: vec![5, 0],
                    ..Default::default()
                },
                "object counts",
            ),
            (
                SceneConfig {
                    object_counts: vec![201],
                    ..Default::default()
                },
                "object counts",
            ),
        ];
        for (config, flag) in cases {
            match config.validate() {
                Err(SynthError::InvalidConfig { what, .. }) => assert_eq!(what, flag),
                other => panic!("{config:?}: expected an error on {flag}, got {other:?}"),
            }
        }
        // sample_scene validates too.
        let bad = SceneConfig {
            object_counts: vec![0],
            ..Default::default()
        };
        assert!(sample_scene(&bad, 1, 0).is_err());
    }

    #[test]
    fn streams_are_deterministic_and_independent() {
        let draw = |mut rng: ChaCha8Rng| (0..4).map(|_| rng.random::<u64>()).collect::<Vec<_>>();
        assert_eq!(draw(scene_rng(7, 3, 0)), draw(scene_rng(7, 3, 0)));
        assert_ne!(draw(scene_rng(7, 3, 0)), draw(scene_rng(7, 3, 1)));
        assert_ne!(draw(scene_rng(7, 3, 0)), draw(scene_rng(7, 4, 0)));
        assert_ne!(draw(scene_rng(7, 3, 0)), draw(scene_rng(8, 3, 0)));
        // (seed, index) is not symmetric.
        assert_ne!(draw(scene_rng(3, 7, 0)), draw(scene_rng(7, 3, 0)));
    }

    #[test]
    fn object_counts_cycle() {
        let config = SceneConfig {
            object_counts: vec![5, 10, 20],
            ..Default::default()
        };
        let counts: Vec<_> = (0..7).map(|i| config.object_count(i)).collect();
        assert_eq!(counts, vec![5, 10, 20, 5, 10, 20, 5]);
    }

    #[test]
    fn shapes_stay_within_their_ranges() {
        let mut rng = scene_rng(11, 0, STREAM_LAYOUT);
        for _ in 0..300 {
            match sample_shape(ObjectClass::Bottle, &mut rng) {
                shape @ ObjectShape::Bottle {
                    body_radius,
                    body_height,
                    neck_radius,
                    cap_radius,
                    ..
                } => {
                    let total = 2.0 * half_length(&shape);
                    assert!((0.15..=0.32).contains(&total), "{shape:?}");
                    assert!((0.025..=0.045).contains(&body_radius));
                    assert!(body_height > 0.5 * total);
                    assert!(neck_radius < cap_radius && cap_radius < body_radius);
                }
                other => panic!("not a bottle: {other:?}"),
            }
            match sample_shape(ObjectClass::Can, &mut rng) {
                ObjectShape::Can { radius, height } => {
                    assert!((0.026..=0.045).contains(&radius));
                    assert!((0.06..=0.17).contains(&height));
                }
                other => panic!("not a can: {other:?}"),
            }
            match sample_shape(ObjectClass::Box, &mut rng) {
                ObjectShape::Box { half_extents: h } => {
                    for side in [h.x, h.y, h.z] {
                        assert!((0.015..=0.10).contains(&side), "{h:?}");
                    }
                    assert!(h.z >= h.x && h.z >= h.y, "{h:?}");
                }
                other => panic!("not a box: {other:?}"),
            }
        }
    }

    #[test]
    fn bins_stay_within_their_ranges() {
        let mut textured = 0;
        for index in 0..200 {
            let bin = sample_bin(&mut scene_rng(13, index, STREAM_LAYOUT));
            assert!((0.30..=0.40).contains(&bin.half_x), "{bin:?}");
            assert!((0.22..=0.30).contains(&bin.half_y), "{bin:?}");
            assert!((0.15..=0.25).contains(&bin.wall_height), "{bin:?}");
            assert!((0.01..=0.02).contains(&bin.wall_thickness), "{bin:?}");
            assert!(bin.material.albedo.iter().all(|c| (0.0..=1.0).contains(c)));
            if bin.texture_cell > 0.0 {
                assert!((0.02..=0.08).contains(&bin.texture_cell));
                textured += 1;
            }
        }
        // About 60 % of bins have a checker floor.
        assert!((90..=150).contains(&textured), "{textured} of 200");
    }

    #[test]
    fn camera_tilt_is_within_25_degrees_and_sees_the_bin() {
        let mut tilts = Vec::new();
        for index in 0..200 {
            let mut layout = scene_rng(5, index, STREAM_LAYOUT);
            let bin = sample_bin(&mut layout);
            let mut view = scene_rng(5, index, STREAM_VIEW);
            let camera = sample_camera(640, 480, &bin, &mut view);
            let forward = camera.world_from_camera.transform_vector(Vector::Z);
            let tilt = (-forward.z).clamp(-1.0, 1.0).acos();
            assert!(tilt <= MAX_TILT + 1e-4, "tilt {} deg", tilt.to_degrees());
            tilts.push(tilt);
            // Right-handed OpenCV frame: x right, y down, z forward.
            let r = camera.world_from_camera.rotation;
            let cross = (r * Vector::X).cross(r * Vector::Y);
            assert!((cross - forward).length() < 1e-4);
            // The floor centre projects inside the image, every floor corner too, and at least
            // one corner lies near the border (the floor fills most of the image).
            let (u, v, depth) = project(&camera, Vector::ZERO);
            assert!(depth > 0.5);
            assert!((0.0..640.0).contains(&u) && (0.0..480.0).contains(&v));
            let mut spread = 0.0f32;
            for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                let corner = Vector::new(sx * bin.half_x, sy * bin.half_y, 0.0);
                let (u, v, _) = project(&camera, corner);
                assert!((0.0..=640.0).contains(&u) && (0.0..=480.0).contains(&v));
                spread = spread.max(((u - 320.0) / 320.0).abs().max(((v - 240.0) / 240.0).abs()));
            }
            assert!((0.79..=0.951).contains(&spread), "spread {spread}");
        }
        // The tilt really varies over its range.
        let max = tilts.iter().cloned().fold(0.0, f32::max);
        let min = tilts.iter().cloned().fold(1.0, f32::min);
        assert!(max > 0.9 * MAX_TILT && min < 0.1 * MAX_TILT);
    }

    #[test]
    fn lights_hang_above_the_bin() {
        for index in 0..50 {
            let mut layout = scene_rng(9, index, STREAM_LAYOUT);
            let bin = sample_bin(&mut layout);
            let (lights, ambient) = sample_lights(&bin, &mut scene_rng(9, index, STREAM_VIEW));
            assert!((1..=2).contains(&lights.len()));
            for light in &lights {
                assert!(light.position_world.z > bin.wall_height + 0.5);
                assert!(light.color.iter().all(|&c| c > 0.2 && c <= 1.1));
            }
            assert!(ambient.iter().all(|&a| (0.04..=0.2).contains(&a)));
        }
    }

    #[test]
    fn hsv_primaries() {
        let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(hsv(0.0, 1.0, 1.0), [1.0, 0.0, 0.0]));
        assert!(close(hsv(1.0 / 3.0, 1.0, 1.0), [0.0, 1.0, 0.0]));
        assert!(close(hsv(2.0 / 3.0, 1.0, 0.5), [0.0, 0.0, 0.5]));
        assert!(close(hsv(0.3, 0.0, 0.7), [0.7, 0.7, 0.7]));
    }

    #[test]
    fn same_seed_and_index_give_the_same_scene_and_others_differ() {
        let config = SceneConfig {
            object_counts: vec![5, 10],
            ..Default::default()
        };
        let a = sample_scene(&config, 42, 0).expect("scene");
        let b = sample_scene(&config, 42, 0).expect("scene");
        assert_eq!(a, b);
        let c = sample_scene(&config, 42, 2).expect("scene");
        assert_ne!(a, c);
        let d = sample_scene(&config, 43, 0).expect("scene");
        assert_ne!(a, d);
        // Index 1 asks for 10 objects; none are lost in an uncrowded bin.
        assert_eq!(
            sample_scene(&config, 42, 1).expect("scene").objects.len(),
            10
        );
    }

    #[test]
    fn only_requested_classes_appear() {
        for classes in [
            vec![ObjectClass::Box],
            vec![ObjectClass::Bottle],
            vec![ObjectClass::Can, ObjectClass::Box],
        ] {
            let config = SceneConfig {
                classes: classes.clone(),
                object_counts: vec![12],
                ..Default::default()
            };
            let mut seen = std::collections::HashSet::new();
            for index in 0..3 {
                let scene = sample_scene(&config, 3, index).expect("scene");
                for object in &scene.objects {
                    assert!(classes.contains(&object.class), "{:?}", object.class);
                    let shape_matches = matches!(
                        (object.class, &object.shape),
                        (ObjectClass::Bottle, ObjectShape::Bottle { .. })
                            | (ObjectClass::Can, ObjectShape::Can { .. })
                            | (ObjectClass::Box, ObjectShape::Box { .. })
                    );
                    assert!(shape_matches);
                    seen.insert(object.class);
                }
            }
            // With 36 draws every requested class shows up.
            assert_eq!(seen.len(), classes.len());
        }
    }
}
