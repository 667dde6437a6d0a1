//! Test-time augmentation by a horizontal mirror (`--tta flip`): the network sees the image and its
//! mirror in one batch of two, the mirror's predictions are mapped back into the image's frame, paired
//! with the plain ones query by query, and each pair is averaged into one prediction.
//!
//! Mapping back (boxes normalised by the unpadded input, image axes x right, y down):
//!
//! ```text
//! cx -> 1 - cx        (dx, dy) -> (-dx, dy)        logits, cy, w, h, visibility unchanged
//! ```
//!
//! Pairing: the Hungarian assignment between the `Q` plain queries `i` and the `Q` mapped-back
//! mirror queries `j` on
//!
//! ```text
//! cost(i, j) = (1 - IoU(box_i, box_j)) + 1/2 sum_k |p_ik - p_jk|     p = softmax over classes + no object
//! ```
//!
//! both terms in [0, 1] (the second is the total-variation distance of the class distributions). A
//! pair with cost at most [`MAX_PAIR_COST`] is one object (or one empty slot) seen twice and becomes
//! the mean of the two: class probabilities (stored back as logits `ln p`, so a softmax returns the
//! mean), box (cx, cy, w, h), raw long-axis vector and visibility. For a class with flip symmetry (by
//! the mean's label) a vector pointing against the other is turned round before the mean, to the side
//! of the longer one. Vectors are averaged raw, not normalised: two views that disagree give a shorter
//! vector, as the rotation head does for a direction it is unsure of. A pair above the cost is not one
//! object: the higher-scored prediction of the two is kept unchanged. The merged prediction takes the
//! plain query's index.
//!
//! Every step treats the two views alike, so the merged predictions for a mirrored image are the
//! mirror of those for the image (up to the order of the queries; tested). Measured on the `lite`
//! validation set (README, "Test-time mirror"): the angle of the objects found at IoU 0.5 improves
//! from 24.1 to 21.7 degrees and COCO AP from 0.192 to 0.202, for 1.6-1.8x the inference time on 2
//! CPU cores (the two views go through as one batch).

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::error::DatasetError;
use detr_pose_dataset::image::NormalizedImage;

use crate::assignment::linear_sum_assignment;
use crate::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use crate::detr::DetrPose;
use crate::input::batch_tensors;
use crate::postprocess::RawPredictions;

/// Largest pairing cost of two predictions that are merged (the range is [0, 2]): at 1, a pair
/// whose boxes do not overlap at all must have identical class distributions, and two confident
/// predictions of different classes are never merged.
pub const MAX_PAIR_COST: f64 = 1.0;

/// Which test-time augmentation inference runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TestTimeAugmentation {
    /// The image alone (DETR's inference).
    #[default]
    None,
    /// The image and its horizontal mirror, merged ([`merge_mirrored`]): twice the network's work.
    Flip,
}

/// The image mirrored left to right (each row of each channel plane reversed).
pub fn mirror_image(image: &NormalizedImage) -> NormalizedImage {
    let mut pixels = image.pixels.clone();
    for row in pixels.chunks_exact_mut(image.width.max(1)) {
        row.reverse();
    }
    NormalizedImage {
        pixels,
        height: image.height,
        width: image.width,
    }
}

/// Predictions made on a mirrored image, expressed in the frame of the image itself.
pub fn mirror_back(raw: &RawPredictions) -> RawPredictions {
    let mut out = raw.clone();
    for b in out.boxes.chunks_exact_mut(4) {
        b[0] = 1.0 - b[0];
    }
    if let Some(rotation) = out.rotation.as_mut() {
        for v in rotation.chunks_exact_mut(2) {
            v[0] = -v[0];
        }
    }
    out
}

/// Softmax of each `[classes]` row of row-major `logits`, in f64.
fn probabilities(logits: &[f32], classes: usize) -> Vec<Vec<f64>> {
    logits
        .chunks_exact(classes)
        .map(|row| {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            let exps: Vec<f64> = row.iter().map(|&v| (v as f64 - max).exp()).collect();
            let total: f64 = exps.iter().sum();
            exps.iter().map(|e| e / total).collect()
        })
        .collect()
}

/// The label (first largest non-no-object probability) and its probability.
fn label_and_score(p: &[f64]) -> (usize, f64) {
    p[..p.len() - 1]
        .iter()
        .enumerate()
        .fold((0, f64::NEG_INFINITY), |best, (k, &v)| {
            if v > best.1 { (k, v) } else { best }
        })
}

/// Merges the predictions on an image (`plain`) with those on its mirror mapped back
/// (`mirrored`, see [`mirror_back`]) as the module describes. `flip_symmetric(class)` says whether a
/// class's direction has no sign (cans, boxes). Both must have the same shape.
pub fn merge_mirrored(
    plain: &RawPredictions,
    mirrored: &RawPredictions,
    flip_symmetric: &dyn Fn(usize) -> bool,
) -> RawPredictions {
    let (q, classes) = (plain.queries, plain.classes_with_no_object);
    assert!(
        mirrored.queries == q && mirrored.classes_with_no_object == classes,
        "the two views have the same shape"
    );
    let (pa, pb) = (
        probabilities(&plain.logits, classes),
        probabilities(&mirrored.logits, classes),
    );
    let xyxy = |raw: &RawPredictions, i: usize| {
        let b = &raw.boxes[4 * i..4 * i + 4];
        cxcywh_to_xyxy([b[0], b[1], b[2], b[3]])
    };
    let mut cost = vec![0f32; q * q];
    for i in 0..q {
        for j in 0..q {
            let overlap = iou_xyxy(xyxy(plain, i), xyxy(mirrored, j)) as f64;
            let tv: f64 = 0.5
                * pa[i]
                    .iter()
                    .zip(&pb[j])
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f64>();
            cost[i * q + j] = ((1.0 - overlap) + tv) as f32;
        }
    }
    let pairs = linear_sum_assignment(&cost, q, q).expect("finite square cost matrix");
    let mut out = plain.clone();
    for (i, j) in pairs {
        if cost[i * q + j] as f64 > MAX_PAIR_COST {
            // Not one object: keep the higher-scored view as it is.
            if label_and_score(&pb[j]).1 > label_and_score(&pa[i]).1 {
                copy_query(&mut out, i, mirrored, j);
            }
            continue;
        }
        let mean: Vec<f64> = pa[i]
            .iter()
            .zip(&pb[j])
            .map(|(a, b)| (a + b) / 2.0)
            .collect();
        for (k, p) in mean.iter().enumerate() {
            out.logits[i * classes + k] = (p.max(f64::from(f32::MIN_POSITIVE)).ln()) as f32;
        }
        for k in 0..4 {
            out.boxes[4 * i + k] = (plain.boxes[4 * i + k] + mirrored.boxes[4 * j + k]) / 2.0;
        }
        if let (Some(r), Some(ra), Some(rb)) = (
            out.rotation.as_mut(),
            plain.rotation.as_ref(),
            mirrored.rotation.as_ref(),
        ) {
            let (mut u, mut v) = ([ra[2 * i], ra[2 * i + 1]], [rb[2 * j], rb[2 * j + 1]]);
            if flip_symmetric(label_and_score(&mean).0) && u[0] * v[0] + u[1] * v[1] < 0.0 {
                // Turn the shorter one round, so the result does not depend on which view is which.
                if u[0].hypot(u[1]) >= v[0].hypot(v[1]) {
                    v = [-v[0], -v[1]];
                } else {
                    u = [-u[0], -u[1]];
                }
            }
            r[2 * i] = (u[0] + v[0]) / 2.0;
            r[2 * i + 1] = (u[1] + v[1]) / 2.0;
        }
        if let (Some(vis), Some(va), Some(vb)) = (
            out.visibility.as_mut(),
            plain.visibility.as_ref(),
            mirrored.visibility.as_ref(),
        ) {
            vis[i] = (va[i] + vb[j]) / 2.0;
        }
    }
    out
}

/// Overwrites query `i` of `out` with query `j` of `from`.
fn copy_query(out: &mut RawPredictions, i: usize, from: &RawPredictions, j: usize) {
    let c = out.classes_with_no_object;
    out.logits[i * c..(i + 1) * c].copy_from_slice(&from.logits[j * c..(j + 1) * c]);
    out.boxes[4 * i..4 * i + 4].copy_from_slice(&from.boxes[4 * j..4 * j + 4]);
    if let (Some(r), Some(f)) = (out.rotation.as_mut(), from.rotation.as_ref()) {
        r[2 * i..2 * i + 2].copy_from_slice(&f[2 * j..2 * j + 2]);
    }
    if let (Some(v), Some(f)) = (out.visibility.as_mut(), from.visibility.as_ref()) {
        v[i] = f[j];
    }
}

/// Runs `model` on one prepared image under `tta` and returns its raw predictions (for
/// [`crate::postprocess::postprocess`]); with [`TestTimeAugmentation::Flip`] the image and its
/// mirror go through the network as one batch of two and are merged by [`merge_mirrored`].
pub fn forward_image(
    model: &DetrPose,
    image: &NormalizedImage,
    tta: TestTimeAugmentation,
    flip_symmetric: &dyn Fn(usize) -> bool,
    device: &Device,
) -> Result<RawPredictions, DatasetError> {
    let views = match tta {
        TestTimeAugmentation::None => vec![image.clone()],
        TestTimeAugmentation::Flip => vec![image.clone(), mirror_image(image)],
    };
    // Both views have the image's size, so the batch holds no padding.
    let batch = ImageBatch::from_images(&views)?;
    let (images, mask) = batch_tensors(&batch, device);
    let mut raws = RawPredictions::from_output(&model.forward(images, mask));
    Ok(match tta {
        TestTimeAugmentation::None => raws.remove(0),
        TestTimeAugmentation::Flip => {
            merge_mirrored(&raws[0], &mirror_back(&raws[1]), flip_symmetric)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DetrPoseConfig;

    /// Cans (2) and boxes (3) have no sign, bottles (1) do.
    fn flip(class: usize) -> bool {
        class >= 2
    }

    fn raw(
        logits: Vec<f32>,
        boxes: Vec<f32>,
        rotation: Vec<f32>,
        visibility: Vec<f32>,
    ) -> RawPredictions {
        RawPredictions {
            queries: visibility.len(),
            classes_with_no_object: 4,
            logits,
            boxes,
            rotation: Some(rotation),
            visibility: Some(visibility),
        }
    }

    #[test]
    fn mirror_back_reflects_boxes_and_directions() {
        let a = raw(
            vec![0.0; 4],
            vec![0.2, 0.3, 0.1, 0.2],
            vec![0.6, -0.8],
            vec![0.5],
        );
        let b = mirror_back(&a);
        assert_eq!(b.boxes, vec![0.8, 0.3, 0.1, 0.2]);
        assert_eq!(b.rotation.as_deref(), Some(&[-0.6, -0.8][..]));
        let back = mirror_back(&b);
        assert!((back.boxes[0] - 0.2).abs() < 1e-6 && back.rotation == a.rotation);
        let image = NormalizedImage {
            pixels: (0..12).map(|v| v as f32).collect(),
            height: 2,
            width: 2,
        };
        assert_eq!(
            mirror_image(&image).pixels,
            vec![1., 0., 3., 2., 5., 4., 7., 6., 9., 8., 11., 10.]
        );
    }

    #[test]
    fn pairs_are_averaged_and_strangers_kept() {
        // Query 0: a bottle at the same place in both views (listed second in the mirror's);
        // query 1: a can whose views point opposite ways; query 2: a bottle the mirror calls empty
        // somewhere else (not one object).
        let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
        let plain = raw(
            [
                ln([0.05, 0.9, 0.03, 0.02]),
                ln([0.05, 0.05, 0.8, 0.1]),
                ln([0.1, 0.7, 0.1, 0.1]),
            ]
            .concat(),
            vec![0.3, 0.3, 0.2, 0.2, 0.7, 0.7, 0.2, 0.1, 0.1, 0.9, 0.1, 0.1],
            vec![1.0, 0.0, 0.0, 0.8, 0.5, 0.5],
            vec![0.9, 0.6, 0.4],
        );
        let mirrored = raw(
            [
                ln([0.05, 0.05, 0.7, 0.2]),
                ln([0.05, 0.7, 0.05, 0.2]),
                ln([0.01, 0.01, 0.01, 0.97]),
            ]
            .concat(),
            vec![0.7, 0.7, 0.2, 0.1, 0.32, 0.3, 0.2, 0.2, 0.9, 0.1, 0.1, 0.1],
            vec![0.0, -0.4, 0.8, 0.2, 9.0, 9.0],
            vec![0.8, 0.7, 0.1],
        );
        let merged = merge_mirrored(&plain, &mirrored, &flip);
        let p = probabilities(&merged.logits, 4);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-5;
        assert!(close(p[0][1], 0.8) && close(p[0][3], 0.11), "{:?}", p[0]);
        assert!(close(merged.boxes[0] as f64, 0.31));
        let r = merged.rotation.as_ref().unwrap();
        assert!(close(r[0] as f64, 0.9) && close(r[1] as f64, 0.1), "{r:?}");
        assert!(close(merged.visibility.as_ref().unwrap()[0] as f64, 0.8));
        // The can: (0, 0.8) and (0, -0.4) point apart; the shorter one is turned: (0, 0.6).
        assert!(close(p[1][2], 0.75));
        assert!(close(r[2] as f64, 0.0) && close(r[3] as f64, 0.6), "{r:?}");
        // Query 2 had no counterpart: its own values, the mirror's far box not used.
        assert_eq!(merged.boxes[8..12], plain.boxes[8..12]);
        assert_eq!(r[4..6], [0.5, 0.5]);
        assert_eq!(merged.logits[8..12], plain.logits[8..12]);
    }

    #[test]
    fn a_bottle_whose_views_disagree_gets_a_short_vector() {
        let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
        let plain = raw(
            ln([0.1, 0.8, 0.05, 0.05]),
            vec![0.5, 0.5, 0.2, 0.2],
            vec![0.0, 1.0],
            vec![0.9],
        );
        let mirrored = raw(
            ln([0.1, 0.8, 0.05, 0.05]),
            vec![0.5, 0.5, 0.2, 0.2],
            vec![0.1, -0.8],
            vec![0.9],
        );
        let r = merge_mirrored(&plain, &mirrored, &flip).rotation.unwrap();
        assert!(
            (r[0] - 0.05).abs() < 1e-6 && (r[1] - 0.1).abs() < 1e-6,
            "{r:?}"
        );
    }

    /// The merged predictions of a mirrored image are the mirror of those of the image.
    #[test]
    fn flip_tta_is_mirror_equivariant() {
        let device = Device::flex();
        let model = DetrPoseConfig::tiny().init(&device);
        let (height, width) = (48, 64);
        let image = NormalizedImage {
            pixels: (0..3 * height * width)
                .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
                .collect(),
            height,
            width,
        };
        let tta = TestTimeAugmentation::Flip;
        let a = forward_image(&model, &image, tta, &flip, &device).unwrap();
        let b = mirror_back(
            &forward_image(&model, &mirror_image(&image), tta, &flip, &device).unwrap(),
        );
        // Compare as sets: sort each query's values.
        let rows = |raw: &RawPredictions| {
            let c = raw.classes_with_no_object;
            let mut rows: Vec<Vec<f32>> = (0..raw.queries)
                .map(|i| {
                    let mut row = raw.boxes[4 * i..4 * i + 4].to_vec();
                    row.extend(&raw.rotation.as_ref().unwrap()[2 * i..2 * i + 2]);
                    row.push(raw.visibility.as_ref().unwrap()[i]);
                    row.extend(&raw.logits[i * c..(i + 1) * c]);
                    row
                })
                .collect();
            rows.sort_by(|x, y| {
                x.iter()
                    .zip(y)
                    .map(|(p, q)| p.total_cmp(q))
                    .find(|o| o.is_ne())
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            rows
        };
        let (ra, rb) = (rows(&a), rows(&b));
        // The network alone is not mirror-symmetric: without the merge the same check fails.
        let none = TestTimeAugmentation::None;
        let plain = forward_image(&model, &image, none, &flip, &device).unwrap();
        let plain_mirrored = mirror_back(
            &forward_image(&model, &mirror_image(&image), none, &flip, &device).unwrap(),
        );
        let largest_gap = |x: &[Vec<f32>], y: &[Vec<f32>]| {
            x.iter()
                .zip(y)
                .flat_map(|(p, q)| p.iter().zip(q).map(|(a, b)| (a - b).abs()))
                .fold(0f32, f32::max)
        };
        assert!(largest_gap(&rows(&plain), &rows(&plain_mirrored)) > 1e-2);
        // The two images sit in different batch slots, so f32 sums differ by ~1e-4 (logits ~2);
        // a wrong mirror or pairing differs by tenths.
        for (x, y) in ra.iter().zip(&rb) {
            for (p, q) in x.iter().zip(y) {
                assert!((p - q).abs() < 1e-3, "{x:?} vs {y:?}");
            }
        }
    }
}
