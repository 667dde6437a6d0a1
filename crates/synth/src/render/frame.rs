//! The render entry point: [`render`] casts the ray through every pixel centre for the instance id,
//! the depth and the colour, supersamples edge pixels 2x2 (adaptive anti-aliasing), converts to
//! sRGB and adds seeded Gaussian sensor noise ([`RenderOptions`], [`Render`]).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::bins::CameraBins;
use super::camera::{CameraRays, MAX_DEPTH_M};
use super::geometry::{BACKGROUND_ID, SceneGeometry};
use super::shading::{Shader, linear_to_srgb, round_to_u8};
use crate::scene::Scene;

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
    /// Exposure: every linear-light value times this (1 = as lit; 2 = one stop brighter), before
    /// the sRGB curve, so a brighter exposure saturates highlights as a sensor does.
    pub exposure_gain: f32,
    /// Optical blur: a Gaussian of this standard deviation, pixels, over the linear image (0 = none),
    /// before the sensor noise, which stays per pixel.
    pub blur_sigma_px: f32,
}

impl Default for RenderOptions {
    /// Anti-aliased, sensor noise of 1 % of the range.
    fn default() -> Self {
        RenderOptions {
            antialias: true,
            rgb_noise_sigma: 0.01,
            noise_seed: 0,
            exposure_gain: 1.0,
            blur_sigma_px: 0.0,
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
    /// Instance id of the pixel-centre ray's hit: object index, [`BIN_ID`](super::BIN_ID) or
    /// [`BACKGROUND_ID`].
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
    // With camera effects the anti-aliased pixels go back into the linear image, which the
    // effects then change; without, they are written to sRGB directly, as they always were.
    let effects = options.exposure_gain != 1.0 || options.blur_sigma_px > 0.0;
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
            if effects {
                linear[i] = sum;
            } else {
                srgb[i] = sum.map(linear_to_srgb);
            }
        }
    }
    if effects {
        let gain = options.exposure_gain;
        for c in &mut linear {
            *c = c.map(|v| v * gain);
        }
        if options.blur_sigma_px > 0.0 {
            gaussian_blur(&mut linear, width, height, options.blur_sigma_px);
        }
        srgb = linear.iter().map(|c| c.map(linear_to_srgb)).collect();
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

/// Blurs a row-major `[height, width]` RGB image in place with a normalised Gaussian of `sigma`
/// pixels (radius 3 sigma), separable, edges clamped (the border pixel repeats).
pub fn gaussian_blur(image: &mut [[f32; 3]], width: usize, height: usize, sigma: f32) {
    let radius = (3.0 * sigma).ceil() as isize;
    let weights: Vec<f32> = (-radius..=radius)
        .map(|d| (-(d * d) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f32 = weights.iter().sum();
    let weights: Vec<f32> = weights.iter().map(|w| w / total).collect();
    let pass = |src: &[[f32; 3]], dst: &mut [[f32; 3]], along_rows: bool| {
        for y in 0..height {
            for x in 0..width {
                let mut sum = [0.0f32; 3];
                for (k, w) in weights.iter().enumerate() {
                    let d = k as isize - radius;
                    let (sx, sy) = if along_rows {
                        ((x as isize + d).clamp(0, width as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + d).clamp(0, height as isize - 1) as usize)
                    };
                    let c = src[sy * width + sx];
                    for (s, v) in sum.iter_mut().zip(c) {
                        *s += w * v;
                    }
                }
                dst[y * width + x] = sum;
            }
        }
    };
    let mut scratch = vec![[0.0f32; 3]; image.len()];
    pass(image, &mut scratch, true);
    pass(&scratch, image, false);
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

#[cfg(test)]
mod tests {
    use parry3d::math::{Pose, Rotation, Vector};

    use super::*;
    use crate::render::BIN_ID;
    use crate::render::test_scenes::*;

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
            ..RenderOptions::default()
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
    fn exposure_scales_linear_light_and_blur_spreads_a_point_as_a_gaussian() {
        let mut scene = empty_scene(64, 48, 60.0, 1.0);
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.1, 0.2),
            Pose::from_parts(Vector::new(0.0, 0.0, 0.05), Rotation::IDENTITY),
        ));
        let geometry = SceneGeometry::new(&scene);
        let plain = RenderOptions {
            rgb_noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let base = render(&scene, &geometry, &plain);
        // A gain of 1 and no blur take the old path: the same bytes.
        let unity = RenderOptions {
            exposure_gain: 1.0,
            blur_sigma_px: 0.0,
            ..plain.clone()
        };
        assert_eq!(render(&scene, &geometry, &unity).rgb, base.rgb);
        // Half the light: every unsaturated pixel's linear value halves (within the u8 steps).
        let dark = render(
            &scene,
            &geometry,
            &RenderOptions {
                exposure_gain: 0.5,
                ..plain.clone()
            },
        );
        let to_linear = crate::render::srgb_to_linear;
        let mut compared = 0;
        for (&a, &b) in base.rgb.iter().zip(&dark.rgb) {
            if (20..250).contains(&a) {
                let ratio = to_linear(b) / to_linear(a);
                assert!((ratio - 0.5).abs() < 0.06, "{a} -> {b}: ratio {ratio}");
                compared += 1;
            }
        }
        assert!(compared > 1000, "{compared}");
        assert_eq!(dark.instance, base.instance);
        assert_eq!(dark.depth_m, base.depth_m);
        // Blur: a point keeps its energy and spreads as a Gaussian (its 1-pixel neighbour at
        // exp(-1 / (2 sigma^2)) of the peak, separably); the border pixel repeats.
        let (w, h) = (15, 11);
        let mut image = vec![[0.0f32; 3]; w * h];
        image[5 * w + 7] = [1.0, 2.0, 0.0];
        gaussian_blur(&mut image, w, h, 1.0);
        let total: f32 = image.iter().map(|c| c[0]).sum();
        assert!((total - 1.0).abs() < 1e-5, "{total}");
        let (peak, next) = (image[5 * w + 7][0], image[5 * w + 8][0]);
        assert!(
            (next / peak - (-0.5f32).exp()).abs() < 1e-4,
            "{next} / {peak}"
        );
        assert!((image[5 * w + 7][1] - 2.0 * peak).abs() < 1e-6);
        let mut flat = vec![[0.3f32; 3]; w * h];
        gaussian_blur(&mut flat, w, h, 2.0);
        assert!(flat.iter().all(|c| (c[0] - 0.3).abs() < 1e-6));
        // And in a render: edges soften (less total variation along rows), ids stay.
        let blurred = render(
            &scene,
            &geometry,
            &RenderOptions {
                blur_sigma_px: 1.5,
                ..plain
            },
        );
        let variation = |rgb: &[u8]| -> u64 {
            rgb.chunks(3 * 64)
                .flat_map(|row| row.windows(4).map(|p| u64::from(p[0].abs_diff(p[3]))))
                .sum()
        };
        assert!(variation(&blurred.rgb) < variation(&base.rgb) * 3 / 4);
        assert_eq!(blurred.instance, base.instance);
    }
}
