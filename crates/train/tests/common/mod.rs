//! A small hand-drawn COCO+pose dataset for the training tests: bars of known direction on a plain
//! background, written in the layout of docs/design.md.

// Each test binary compiles this module; not every one uses every helper.
#![allow(dead_code)]

use std::path::Path;

use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::loss::criterion::CriterionConfig;
use detr_pose_model::loss::matcher::Preset;
use detr_pose_train::data::TargetFilter;
use detr_pose_train::optim::OptimizerSettings;
use detr_pose_train::trainer::TrainConfig;
use serde_json::json;

/// Writes `count` images of `width` x `height`, each with one or two bars, into `dir`.
pub fn write_bar_dataset(dir: &Path, count: usize, width: u32, height: u32, seed: u64) {
    std::fs::create_dir_all(dir.join("images")).expect("dataset folder is writable");
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as f32) / (1u64 << 31) as f32
    };
    for i in 0..count {
        let mut image = image::RgbImage::from_pixel(width, height, image::Rgb([90, 90, 100]));
        let bars = 1 + (i % 2);
        for b in 0..bars {
            let angle = next() * std::f32::consts::TAU;
            let (dx, dy) = (angle.cos(), angle.sin());
            let half_len = 0.22 * width as f32;
            let cx = width as f32 * (0.3 + 0.4 * (b as f32) + 0.05 * next());
            let cy = height as f32 * (0.35 + 0.3 * next());
            let category = 1 + ((i + b) % 2) as u64;
            let color = if category == 1 {
                [230, 60, 40]
            } else {
                [40, 200, 230]
            };
            let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
            let mut area = 0u32;
            for y in 0..height {
                for x in 0..width {
                    let (px, py) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                    let along = px * dx + py * dy;
                    let across = -px * dy + py * dx;
                    // The bottle's neck end (+direction) is thinner, so its direction is visible.
                    let half_width = if along > 0.5 * half_len { 2.0 } else { 4.0 };
                    if along.abs() <= half_len && across.abs() <= half_width {
                        image.put_pixel(x, y, image::Rgb(color));
                        area += 1;
                        x0 = x0.min(x as f32);
                        y0 = y0.min(y as f32);
                        x1 = x1.max(x as f32 + 1.0);
                        y1 = y1.max(y as f32 + 1.0);
                    }
                }
            }
            annotations.push(json!({
                "id": annotations.len() + 1,
                "image_id": i,
                "category_id": category,
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "area": area,
                "iscrowd": 0,
                "rotation": [dx, dy],
                "axis_px": 2.0 * half_len,
                "visibility": 1.0,
            }));
        }
        let name = format!("{i:06}.png");
        image
            .save(dir.join("images").join(&name))
            .expect("dataset folder is writable");
        images.push(json!({
            "id": i,
            "file_name": name,
            "width": width,
            "height": height,
        }));
    }
    let file = json!({
        "images": images,
        "annotations": annotations,
        "categories": [
            {"id": 1, "name": "bottle", "symmetry": "none"},
            {"id": 2, "name": "can", "symmetry": "flip"},
            {"id": 3, "name": "box", "symmetry": "flip"},
        ],
    });
    std::fs::write(
        dir.join("annotations.json"),
        serde_json::to_string(&file).expect("JSON"),
    )
    .expect("dataset folder is writable");
}

/// A very small `tiny` variant and recipe for quick CPU tests.
pub fn small_config(epochs: usize) -> TrainConfig {
    let mut model = DetrPoseConfig::tiny();
    model.image_short_side = 48;
    model.image_long_side = 64;
    model.queries = 8;
    TrainConfig {
        criterion: CriterionConfig {
            num_classes: model.num_classes,
            ..CriterionConfig::default()
        },
        model,
        matcher: Preset::S5.config(),
        optimizer: OptimizerSettings::default(),
        targets: TargetFilter::default(),
        augment: None,
        epochs,
        batch_size: 2,
        seed: 11,
        workers: 2,
        replicas: 1,
    }
}

/// Whether two of our checkpoints hold the same tensors, bit for bit (the metadata map may serialise in
/// any order, so the files are compared tensor by tensor).
pub fn same_weights(a: &Path, b: &Path) -> bool {
    let (a, b) = (
        std::fs::read(a).expect("checkpoint readable"),
        std::fs::read(b).expect("checkpoint readable"),
    );
    let a = safetensors::SafeTensors::deserialize(&a).expect("safetensors");
    let b = safetensors::SafeTensors::deserialize(&b).expect("safetensors");
    let mut names = a.names();
    names.sort();
    let mut names_b = b.names();
    names_b.sort();
    names == names_b
        && names.iter().all(|n| {
            let (x, y) = (a.tensor(n).expect("tensor"), b.tensor(n).expect("tensor"));
            x.shape() == y.shape() && x.data() == y.data()
        })
}

/// The names of the tensors whose values differ between two checkpoints with the same tensors.
pub fn differing_tensors(a: &Path, b: &Path) -> Vec<String> {
    let (a, b) = (
        std::fs::read(a).expect("checkpoint readable"),
        std::fs::read(b).expect("checkpoint readable"),
    );
    let a = safetensors::SafeTensors::deserialize(&a).expect("safetensors");
    let b = safetensors::SafeTensors::deserialize(&b).expect("safetensors");
    let mut names: Vec<String> = a
        .names()
        .into_iter()
        .filter(|n| {
            let x = a.tensor(n).expect("tensor");
            let y = b.tensor(n).expect("the same tensors in both");
            x.data() != y.data()
        })
        .map(|n| n.to_string())
        .collect();
    names.sort();
    names
}
