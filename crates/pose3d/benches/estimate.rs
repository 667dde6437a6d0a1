//! `cargo bench -p detr-pose-pose3d`: time per object of the stage-2 estimator on analytic scenes
//! (10 scenes of 12 objects, 640x480, exact and noisy depth), for each robust method; prints figures.

use std::time::Instant;

use detr_pose_pose3d::synthetic::{SyntheticScene, add_sensor_noise};
use detr_pose_pose3d::{Pose3dConfig, RobustFit, estimate_pose_sized};

fn main() {
    let scenes: Vec<_> = (0..10u64)
        .map(|seed| {
            let scene = SyntheticScene::random(seed, 12);
            let render = scene.render();
            let noisy = add_sensor_noise(&render.depth, seed + 100, 3.0, 0.1);
            (scene, render, noisy)
        })
        .collect();
    let methods = [
        ("ransac", Pose3dConfig::default().robust),
        (
            "trimmed",
            RobustFit::Trimmed {
                iterations: 5,
                k_sigma: 2.5,
                min_threshold: 1.0,
            },
        ),
        ("none", RobustFit::None),
    ];
    println!("stage-2 estimate, CPU, one thread, {} scenes", scenes.len());
    for (name, robust) in methods {
        let config = Pose3dConfig {
            robust,
            ..Pose3dConfig::default()
        };
        for noisy in [false, true] {
            let mut objects = 0usize;
            let repeats = 20;
            let start = Instant::now();
            for _ in 0..repeats {
                for (scene, render, noisy_depth) in &scenes {
                    let depth = if noisy { noisy_depth } else { &render.depth };
                    for truth in render.truth.iter().flatten() {
                        std::hint::black_box(estimate_pose_sized(
                            &truth.detection,
                            Some(truth.half_thickness_m),
                            depth,
                            &scene.camera,
                            &config,
                        ));
                        objects += 1;
                    }
                }
            }
            let us = start.elapsed().as_secs_f64() * 1e6 / objects as f64;
            let label = if noisy { "noisy" } else { "exact" };
            println!("{name:>8} {label}: {us:.1} us per object ({objects} estimates)");
        }
    }
}
