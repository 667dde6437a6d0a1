//! Stage 2 on analytic bin scenes (cylinders and cuboids on a floor, exact ray-cast depth) with
//! ground-truth boxes and directions: the stage-2 error alone, exact and with sensor-like noise.
//! The thresholds sit above the figures measured with the default config (docs/testing.md, "Stage 2").

use detr_pose_pose3d::metrics::{EvalMetrics, EvalRecord, object_errors};
use detr_pose_pose3d::synthetic::{SyntheticScene, add_sensor_noise};
use detr_pose_pose3d::{Pose3dConfig, PoseStatus, estimate_pose_sized};

/// Evaluates every object with visibility >= 0.7 in `scenes` random scenes of 12 objects.
fn evaluate(scenes: u64, noise: Option<(f64, f64)>, config: &Pose3dConfig) -> Vec<EvalRecord> {
    let mut records = Vec::new();
    for seed in 0..scenes {
        let scene = SyntheticScene::random(seed, 12);
        let render = scene.render();
        let depth = match noise {
            Some((sigma, holes)) => add_sensor_noise(&render.depth, seed + 100, sigma, holes),
            None => render.depth.clone(),
        };
        for truth in render.truth.iter().flatten() {
            if truth.visibility < 0.7 {
                continue;
            }
            let pose = estimate_pose_sized(
                &truth.detection,
                Some(truth.half_thickness_m),
                &depth,
                &scene.camera,
                config,
            );
            let prior = config.class(truth.detection.category_id);
            records.push(EvalRecord {
                category_id: truth.detection.category_id as u32,
                visibility: Some(truth.visibility),
                axis_px: None,
                status: pose.status,
                errors: pose.fit.map(|fit| object_errors(&fit, &truth.pose, prior)),
                ms: 0.0,
            });
        }
    }
    records
}

/// The default config, but category 1 (a bottle in the dataset) without a narrower tip: the analytic
/// scenes' category-1 objects are plain cylinders.
fn cylinder_config() -> Pose3dConfig {
    let mut config = Pose3dConfig::default();
    for prior in &mut config.classes {
        prior.tip_half_width_m = None;
    }
    config
}

fn report(label: &str, metrics: &EvalMetrics) {
    let axis = metrics.axis_error_deg.expect("some successes");
    let normal = metrics.normal_error_deg.expect("some successes");
    let translation = metrics.translation_error_mm.expect("some successes");
    println!(
        "{label}: n {} failed {} | axis deg median {:.2} mean {:.2} p90 {:.2} | normal deg median {:.2} p90 {:.2} | t mm median {:.2} mean {:.2} p90 {:.2}",
        metrics.n,
        metrics.n_failed,
        axis.median,
        axis.mean,
        axis.p90,
        normal.median,
        normal.p90,
        translation.median,
        translation.mean,
        translation.p90
    );
}

#[test]
fn exact_depth_with_true_sizes() {
    let config = cylinder_config();
    let records = evaluate(10, None, &config);
    let metrics = EvalMetrics::of(&records, |_| true);
    report("exact", &metrics);
    assert!(metrics.n >= 30, "only {} visible objects", metrics.n);
    assert!(
        metrics.n_failed * 20 <= metrics.n,
        "{} of {} failed",
        metrics.n_failed,
        metrics.n
    );
    // Measured (10 scenes, 53 objects): axis 0.15 deg, normal 1.37 deg, translation 2.02 mm.
    assert!(metrics.axis_error_deg.expect("successes").median < 0.5);
    assert!(metrics.normal_error_deg.expect("successes").median < 3.0);
    assert!(metrics.translation_error_mm.expect("successes").median < 4.0);
}

#[test]
fn noisy_depth_with_holes_degrades_gracefully() {
    let config = cylinder_config();
    let exact = EvalMetrics::of(&evaluate(10, None, &config), |_| true);
    let records = evaluate(10, Some((3.0, 0.1)), &config);
    let noisy = EvalMetrics::of(&records, |_| true);
    report("noisy", &noisy);
    assert!(
        noisy.n_failed * 10 <= noisy.n,
        "{} of {} failed",
        noisy.n_failed,
        noisy.n
    );
    // Measured (sigma 3 mm at 1 m, 10% holes): axis 1.10 deg, normal 2.41 deg, translation 2.05 mm.
    let axis = noisy.axis_error_deg.expect("successes").median;
    assert!(axis < 3.0, "axis median {axis}");
    assert!(noisy.normal_error_deg.expect("successes").median < 5.0);
    assert!(noisy.translation_error_mm.expect("successes").median < 4.5);
    // Noise costs accuracy: the noisy normal is worse than the exact one.
    assert!(
        noisy.normal_error_deg.expect("successes").median
            > exact.normal_error_deg.expect("successes").median
    );
    assert!(
        records
            .iter()
            .all(|r| r.status == PoseStatus::Ok || r.errors.is_none())
    );
}
