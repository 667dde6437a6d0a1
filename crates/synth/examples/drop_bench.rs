//! Benchmark of scene sampling plus the physics drop: wall time per scene for 5 to 50 objects.
//!
//! `cargo run --release -p detr-pose-synth --example drop_bench [-- SCENES_PER_COUNT [CLASSES]]`
//! (CLASSES as for `--classes`, default bottle,can). Runs on one thread; prints one line per
//! object count: median, mean and worst time, steps, re-drops, objects left out, and scenes that
//! hit the step cap before coming to rest.

use std::time::Instant;

use detr_pose_synth::ObjectClass;
use detr_pose_synth::sample::{SceneConfig, sample_scene_with_report};

fn main() {
    let mut args = std::env::args().skip(1);
    let scenes: u64 = args
        .next()
        .map(|s| s.parse().expect("SCENES_PER_COUNT must be a number"))
        .unwrap_or(20);
    let classes: Vec<ObjectClass> = args
        .next()
        .unwrap_or_else(|| "bottle,can".into())
        .split(',')
        .map(|name| ObjectClass::from_name(name).expect("classes: bottle, can, box"))
        .collect();
    println!(
        "sample + settle, {scenes} scenes per count, classes {:?}, one thread",
        classes
    );
    println!(
        "objects  median_ms  mean_ms  max_ms  mean_steps  redrops/scene  left_out/scene  unsettled"
    );
    for count in [5usize, 10, 20, 30, 50] {
        let config = SceneConfig {
            classes: classes.clone(),
            object_counts: vec![count],
            ..Default::default()
        };
        let mut times = Vec::new();
        let (mut steps, mut redrops, mut left_out, mut unsettled) =
            (0usize, 0usize, 0usize, 0usize);
        for seed in 0..scenes {
            let start = Instant::now();
            let (_, report) = sample_scene_with_report(&config, seed, 0).expect("valid config");
            times.push(start.elapsed().as_secs_f64() * 1e3);
            steps += report.steps;
            redrops += report.redrops;
            left_out += report.left_out.len();
            unsettled += usize::from(!report.settled);
        }
        times.sort_by(f64::total_cmp);
        let n = scenes as f64;
        println!(
            "{count:>7}  {:>9.1}  {:>7.1}  {:>6.1}  {:>10.0}  {:>13.2}  {:>14.2}  {unsettled:>9}",
            times[times.len() / 2],
            times.iter().sum::<f64>() / n,
            times[times.len() - 1],
            steps as f64 / n,
            redrops as f64 / n,
            left_out as f64 / n,
        );
    }
}
