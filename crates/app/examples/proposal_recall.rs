//! Where a query-selection model loses the objects it does not find: the recall that each stage
//! of the network could reach at most, on a dataset, by object visibility.
//!
//! ```sh
//! cargo run --release -p detr-pose-app --example proposal_recall -- CKPT DATA_DIR [IMAGES]
//! ```
//!
//! For every image, class-agnostic, at IoU 0.5 with the object's annotated box:
//! - **any token**: objects that some encoder token's proposal box covers (each of the `h x w`
//!   tokens proposes one box; a token may cover several objects; with stride-8 proposals,
//!   `train --fine-queries`, the map's cells count as tokens too);
//! - **tokens, one each**: the most objects the tokens can cover when each token serves one object
//!   (a maximum bipartite matching), which is what one-to-one decoding from these proposals
//!   could reach at most;
//! - **kept, one each**: the same over the proposals query selection keeps (the decoder's
//!   starting boxes);
//! - **final, one each**: the same over the last decoder layer's boxes, whatever their scores
//!   (the most a score threshold and duplicate rule could keep);
//! - **final, one each, its class**: the same where a box serves only an object of the class its
//!   query names (the most class-aware matching, as recall is counted, could find).
//!
//! The gap from one line to the next is what that stage loses: proposals that sit on no object,
//! selection that drops the token of an object, or a decoder that moves its query off it.

use std::path::PathBuf;

use burn::prelude::*;
use detr_pose_app::Weights;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::coco::load_dataset;
use detr_pose_dataset::image::{load_rgb, prepare_rgb};
use detr_pose_model::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use detr_pose_model::input::batch_tensors;

const IOU: f32 = 0.5;
const BUCKETS: [(f64, f64, &str); 3] = [
    (0.0, 0.3, "0-0.3"),
    (0.3, 0.7, "0.3-0.7"),
    (0.7, 1.01, "0.7-1"),
];
const STAGES: [&str; 5] = [
    "any token",
    "tokens, one each",
    "kept, one each",
    "final, one each",
    "final, one each, its class",
];

/// A tensor's values on the host, as f32.
fn host(tensor: &Tensor<3>) -> Vec<f32> {
    tensor
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("a float tensor converts to f32")
}

/// `[n, 4]` (cx, cy, w, h) boxes normalised by the image, as pixel (x0, y0, x1, y1).
fn pixel_boxes(tensor: &Tensor<3>, width: f32, height: f32) -> Vec<[f32; 4]> {
    host(tensor)
        .chunks_exact(4)
        .map(|b| {
            let [x0, y0, x1, y1] = cxcywh_to_xyxy([b[0], b[1], b[2], b[3]]);
            [x0 * width, y0 * height, x1 * width, y1 * height]
        })
        .collect()
}

/// The most probable class of each query (the no-object column excluded), from `[1, n, c + 1]`.
fn labels(logits: &Tensor<3>) -> Vec<u64> {
    let [_, _, columns] = logits.dims();
    host(logits)
        .chunks_exact(columns)
        .map(|row| {
            let (best, _) =
                row[..columns - 1]
                    .iter()
                    .enumerate()
                    .fold(
                        (0, f32::NEG_INFINITY),
                        |b, (i, &v)| if v > b.1 { (i, v) } else { b },
                    );
            best as u64
        })
        .collect()
}

/// For each object, whether it is covered by some box (IoU >= 0.5), and whether a maximum
/// matching of boxes to objects (each box one object) covers it; `eligible(box, object)` may
/// forbid a pair.
fn coverage(
    boxes: &[[f32; 4]],
    objects: &[[f32; 4]],
    eligible: impl Fn(usize, usize) -> bool,
) -> (Vec<bool>, Vec<bool>) {
    let edges: Vec<Vec<usize>> = objects
        .iter()
        .enumerate()
        .map(|(i, o)| {
            (0..boxes.len())
                .filter(|&b| eligible(b, i) && iou_xyxy(boxes[b], *o) >= IOU)
                .collect()
        })
        .collect();
    let any = edges.iter().map(|e| !e.is_empty()).collect();
    // Kuhn's augmenting paths: box -> object it serves.
    let mut owner: Vec<Option<usize>> = vec![None; boxes.len()];
    fn augment(
        object: usize,
        edges: &[Vec<usize>],
        owner: &mut [Option<usize>],
        seen: &mut [bool],
    ) -> bool {
        for &b in &edges[object] {
            if seen[b] {
                continue;
            }
            seen[b] = true;
            if owner[b].is_none_or(|other| augment(other, edges, owner, seen)) {
                owner[b] = Some(object);
                return true;
            }
        }
        false
    }
    for object in 0..objects.len() {
        let mut seen = vec![false; boxes.len()];
        augment(object, &edges, &mut owner, &mut seen);
    }
    let mut matched = vec![false; objects.len()];
    for object in owner.into_iter().flatten() {
        matched[object] = true;
    }
    (any, matched)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let usage = "usage: proposal_recall CKPT DATA_DIR [IMAGES]";
    let weights = PathBuf::from(args.next().expect(usage));
    let data = PathBuf::from(args.next().expect(usage));
    let limit: usize = args.next().map_or(usize::MAX, |n| n.parse().expect(usage));
    let device = Device::flex();
    let (model, config, _) = Weights::File(weights.clone())
        .load_for_inference(&device)
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        config.query_selection,
        "{}: the model has no query selection",
        weights.display()
    );
    let dataset = load_dataset(&data).unwrap_or_else(|e| panic!("{e}"));
    let resize = config.resize();
    // [stage][bucket] = (found, objects)
    let mut counts = [[(0usize, 0usize); BUCKETS.len()]; STAGES.len()];
    // [stage] -> class name -> (found, objects)
    let mut by_class: Vec<std::collections::BTreeMap<String, (usize, usize)>> =
        vec![Default::default(); STAGES.len()];
    let class_name = |id: u64| {
        dataset
            .categories()
            .iter()
            .find(|c| c.id == id)
            .map_or(id.to_string(), |c| c.name.clone())
    };
    let mut tokens = 0;
    for info in dataset.images().iter().take(limit) {
        let rgb = load_rgb(&dataset.image_path(info)).unwrap_or_else(|e| panic!("{e}"));
        let input = prepare_rgb(&rgb, Some(&resize)).unwrap_or_else(|e| panic!("{e}"));
        let batch = ImageBatch::from_images(&[input]).expect("one image");
        let (pixels, mask) = batch_tensors(&batch, &device);
        let (output, _) = model.forward_training(pixels, mask, None, true);
        let (w, h) = (rgb.width() as f32, rgb.height() as f32);
        let dense = pixel_boxes(&output.encoder_dense.expect("dense proposals").boxes, w, h);
        let kept = pixel_boxes(&output.encoder.expect("kept proposals").boxes, w, h);
        let last = pixel_boxes(&output.boxes, w, h);
        let last_labels = labels(&output.logits);
        tokens = dense.len();
        let annotations = dataset.annotations_of(info.id);
        let objects: Vec<[f32; 4]> = annotations
            .iter()
            .map(|a| {
                let [x, y, bw, bh] = a.bbox.map(|v| v as f32);
                [x, y, x + bw, y + bh]
            })
            .collect();
        let anything = |_: usize, _: usize| true;
        let (any, dense_one) = coverage(&dense, &objects, anything);
        let (_, kept_one) = coverage(&kept, &objects, anything);
        let (_, last_one) = coverage(&last, &objects, anything);
        let (_, last_class) = coverage(&last, &objects, |b, o| {
            last_labels[b] == annotations[o].category_id
        });
        for (i, a) in annotations.iter().enumerate() {
            let bucket = BUCKETS
                .iter()
                .position(|&(lo, hi, _)| a.visibility >= lo && a.visibility < hi)
                .unwrap_or(BUCKETS.len() - 1);
            for (stage, hit) in [
                any[i],
                dense_one[i],
                kept_one[i],
                last_one[i],
                last_class[i],
            ]
            .into_iter()
            .enumerate()
            {
                counts[stage][bucket].0 += usize::from(hit);
                counts[stage][bucket].1 += 1;
                let cell = by_class[stage]
                    .entry(class_name(a.category_id))
                    .or_default();
                cell.0 += usize::from(hit);
                cell.1 += 1;
            }
        }
    }
    println!(
        "{}: {} images of {}, {tokens} tokens, {} queries (as many proposals kept)",
        weights.display(),
        dataset.images().len().min(limit),
        data.display(),
        config.queries
    );
    print!("| stage (IoU >= {IOU}, class-agnostic) | all |");
    for (_, _, label) in BUCKETS {
        print!(" visibility {label} |");
    }
    println!();
    println!("|---|---|---|---|---|");
    for (stage, name) in STAGES.iter().enumerate() {
        let (found, objects) = counts[stage]
            .iter()
            .fold((0, 0), |(f, o), &(a, b)| (f + a, o + b));
        print!("| {name} | {:.3} |", found as f64 / objects.max(1) as f64);
        for &(f, o) in &counts[stage] {
            print!(" {:.3} ({o}) |", f as f64 / o.max(1) as f64);
        }
        println!();
    }
    println!();
    println!("| stage | by class |");
    println!("|---|---|");
    for (stage, name) in STAGES.iter().enumerate() {
        let cells: Vec<String> = by_class[stage]
            .iter()
            .map(|(class, &(f, o))| format!("{class} {:.3} ({o})", f as f64 / o.max(1) as f64))
            .collect();
        println!("| {name} | {} |", cells.join(", "));
    }
}
