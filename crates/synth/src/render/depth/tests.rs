use parry3d::math::{Pose, Rotation, Vector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::render::test_scenes::*;
use crate::render::{BIN_ID, RenderOptions, SceneGeometry, render};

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
        .filter(|&i| r.instance[i] == BIN_ID && noisy[i] > 0.0 && (r.depth_m[i] - 1.0).abs() < 1e-4)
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
