//! Generation benchmark: images/s at 640x480 with 50 objects, and the share of time per stage.
//!
//! `cargo run --release -p detr-pose-synth --example bench -- [IMAGES] [THREADS]` (defaults 20
//! and 2). Runs the real job (files written to a temporary folder) with every image holding 50
//! objects, then prints wall-clock images/s and the stage shares (physics = sampling and the
//! rapier drop; render = BVH and ray casting; visibility = alone silhouettes and annotations;
//! encode = PNG/JSON encoding and writing), measured per image and summed over threads.

use std::time::Instant;

use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::sample::SceneConfig;

fn main() {
    let mut args = std::env::args().skip(1);
    let images: u64 = args
        .next()
        .map_or(20, |a| a.parse().expect("IMAGES is a number"));
    let threads: usize = args
        .next()
        .map_or(2, |a| a.parse().expect("THREADS is a number"));
    let config = GenerateConfig {
        scene: SceneConfig {
            object_counts: vec![50],
            ..SceneConfig::default()
        },
        seed: 1,
        images,
        ..GenerateConfig::default()
    };
    let dir = tempfile::tempdir().expect("temporary folder");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let start = Instant::now();
    let report = pool
        .install(|| generate(&config, &dir.path().join("bench"), |_, _| {}))
        .expect("generation succeeds");
    let wall = start.elapsed().as_secs_f64();
    let s = report.seconds;
    let total = s.total();
    println!(
        "detr-pose-synth generate benchmark: {images} images, 640x480, 50 objects, {threads} threads"
    );
    println!("wall {wall:.2} s -> {:.2} images/s", images as f64 / wall);
    println!("per image (one thread): {:.3} s", total / images as f64);
    for (name, v) in [
        ("physics", s.physics),
        ("render", s.render),
        ("visibility", s.visibility),
        ("encode", s.encode),
    ] {
        println!(
            "  {name:<10} {:>6.3} s/image  {:>5.1} %",
            v / images as f64,
            100.0 * v / total
        );
    }
    println!("annotations: {}", report.annotations);
}
