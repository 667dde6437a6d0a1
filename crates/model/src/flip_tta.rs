//! Test-time augmentation by mirrors (`--tta flip`, `--tta flip4`): the network sees the image and
//! its mirror images in one batch, each mirror's predictions are mapped back into the image's frame,
//! grouped with the plain view's queries, and each group is averaged into one prediction.
//!
//! Views: `flip` = the image and its left-right mirror; `flip4` adds the top-bottom mirror and both
//! (the image turned 180 degrees), the symmetries of a bin seen from above. Mapping a view's
//! predictions back (boxes normalised by the unpadded input, image axes x right, y down):
//!
//! ```text
//! left-right: cx -> 1 - cx, (dx, dy) -> (-dx, dy)      top-bottom: cy -> 1 - cy, (dx, dy) -> (dx, -dy)
//! ```
//!
//! logits, w, h and visibility unchanged. Grouping: for each other view, the Hungarian assignment
//! between the `Q` plain queries `i` and its `Q` mapped-back queries `j` on
//!
//! ```text
//! cost(i, j) = (1 - IoU(box_i, box_j)) + 1/2 sum_k |p_ik - p_jk|     p = softmax over classes + no object
//! ```
//!
//! both terms in [0, 1] (the second is the total-variation distance of the class distributions). A
//! pair with cost at most [`MAX_PAIR_COST`] is one object (or one empty slot) seen twice: the view's
//! query joins the plain query's group. A group becomes the mean of its members: class probabilities
//! (stored back as logits `ln p`, so a softmax returns the mean), box (cx, cy, w, h), raw long-axis
//! vector and visibility. For a class with flip symmetry (by the mean's label) every vector pointing
//! against the group's longest one is turned round first. Vectors are averaged raw, not normalised:
//! views that disagree give a shorter vector, as the rotation head does for a direction it is unsure
//! of. A plain query that found no partner in any view is not one object seen several times: the
//! highest-scored of it and the queries it was assigned is kept unchanged. Each merged prediction
//! takes the plain query's index.
//!
//! With `flip` every step treats the two views alike, so the merged predictions for a mirrored image
//! are the mirror of those for the image (up to the order of the queries; tested). With `flip4` the
//! plain view anchors the groups. Measured on the `lite` validation set (README, "Test-time
//! mirrors"): the angle of the objects found at IoU 0.5 improves from 24.1 to 21.7 degrees with
//! `flip` and to 18.6 with `flip4`, COCO AP from 0.192 to 0.202 and 0.209, at 0.33 and 0.83 s per
//! image against 0.15 on 2 CPU cores (`predict`; the views go through as one batch).

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::error::DatasetError;
use detr_pose_dataset::image::NormalizedImage;

use crate::assignment::linear_sum_assignment;
use crate::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use crate::detr::DetrPose;
use crate::input::batch_tensors;
use crate::postprocess::RawPredictions;

/// Largest pairing cost of two predictions that are merged (the range is [0, 2]). At 1 a pair is
/// merged when its boxes' IoU is at least its classes' total-variation distance: boxes that do not
/// overlap must have the same class distribution, and two predictions 0.9 sure of different classes
/// (a distance of 0.8 to 1, by where the rest of their mass lies) need an IoU about as high.
pub const MAX_PAIR_COST: f64 = 1.0;

/// Which test-time augmentation inference runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TestTimeAugmentation {
    /// The image alone (DETR's inference).
    #[default]
    None,
    /// The image and its left-right mirror: twice the network's work.
    Flip,
    /// The image, its left-right and top-bottom mirrors and both (turned 180 degrees): four times.
    Flip4,
}

/// One view of the image: which mirrors it applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Mirror {
    /// Left to right (x -> width - x).
    pub left_right: bool,
    /// Top to bottom (y -> height - y).
    pub top_bottom: bool,
}

impl TestTimeAugmentation {
    /// The views the network sees, the plain image first.
    pub fn views(self) -> Vec<Mirror> {
        let view = |left_right, top_bottom| Mirror {
            left_right,
            top_bottom,
        };
        match self {
            Self::None => vec![view(false, false)],
            Self::Flip => vec![view(false, false), view(true, false)],
            Self::Flip4 => vec![
                view(false, false),
                view(true, false),
                view(false, true),
                view(true, true),
            ],
        }
    }
}

/// The image seen through `mirror` (each is its own inverse).
pub fn mirror_image(image: &NormalizedImage, mirror: Mirror) -> NormalizedImage {
    let (h, w) = (image.height, image.width);
    let mut pixels = image.pixels.clone();
    if mirror.left_right {
        for row in pixels.chunks_exact_mut(w.max(1)) {
            row.reverse();
        }
    }
    if mirror.top_bottom {
        for plane in pixels.chunks_exact_mut((h * w).max(1)) {
            for y in 0..h / 2 {
                let (top, bottom) = plane.split_at_mut((h - 1 - y) * w);
                top[y * w..(y + 1) * w].swap_with_slice(&mut bottom[..w]);
            }
        }
    }
    NormalizedImage {
        pixels,
        height: h,
        width: w,
    }
}

/// Predictions made on the image seen through `mirror`, expressed in the frame of the image itself.
pub fn mirror_back(raw: &RawPredictions, mirror: Mirror) -> RawPredictions {
    let mut out = raw.clone();
    for b in out.boxes.chunks_exact_mut(4) {
        if mirror.left_right {
            b[0] = 1.0 - b[0];
        }
        if mirror.top_bottom {
            b[1] = 1.0 - b[1];
        }
    }
    if let Some(rotation) = out.rotation.as_mut() {
        for v in rotation.chunks_exact_mut(2) {
            if mirror.left_right {
                v[0] = -v[0];
            }
            if mirror.top_bottom {
                v[1] = -v[1];
            }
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

/// The pairing cost of query `i` of `a` and query `j` of `b` (module doc), given their class
/// probabilities.
fn pair_cost(
    a: &RawPredictions,
    i: usize,
    pa: &[f64],
    b: &RawPredictions,
    j: usize,
    pb: &[f64],
) -> f64 {
    let xyxy = |raw: &RawPredictions, q: usize| {
        let x = &raw.boxes[4 * q..4 * q + 4];
        cxcywh_to_xyxy([x[0], x[1], x[2], x[3]])
    };
    let overlap = f64::from(iou_xyxy(xyxy(a, i), xyxy(b, j)));
    let tv = 0.5 * pa.iter().zip(pb).map(|(x, y)| (x - y).abs()).sum::<f64>();
    (1.0 - overlap) + tv
}

/// Merges the predictions of several views of one image, each already mapped back (see
/// [`mirror_back`]), `views[0]` the plain image's, as the module describes. `flip_symmetric(class)`
/// says whether a class's direction has no sign (cans, boxes). All must have the same shape.
pub fn merge_views(
    views: &[RawPredictions],
    flip_symmetric: &dyn Fn(usize) -> bool,
) -> RawPredictions {
    let plain = &views[0];
    let (q, classes) = (plain.queries, plain.classes_with_no_object);
    assert!(
        views
            .iter()
            .all(|v| v.queries == q && v.classes_with_no_object == classes),
        "the views have the same shape"
    );
    let probs: Vec<Vec<Vec<f64>>> = views
        .iter()
        .map(|v| probabilities(&v.logits, classes))
        .collect();
    // groups[i]: (view, query) members of plain query i's group; assigned[i]: every view's query
    // the assignment gave it, paired or not.
    let mut groups: Vec<Vec<(usize, usize)>> = (0..q).map(|i| vec![(0, i)]).collect();
    let mut assigned = groups.clone();
    for (v, view) in views.iter().enumerate().skip(1) {
        let mut cost = vec![0f32; q * q];
        for i in 0..q {
            for j in 0..q {
                let c = pair_cost(plain, i, &probs[0][i], view, j, &probs[v][j]) as f32;
                // A non-finite output (NaN logits, say in half precision) is never one object.
                cost[i * q + j] = if c.is_finite() { c } else { 2.0 };
            }
        }
        for (i, j) in linear_sum_assignment(&cost, q, q).expect("finite square cost matrix") {
            assigned[i].push((v, j));
            if f64::from(cost[i * q + j]) <= MAX_PAIR_COST {
                groups[i].push((v, j));
            }
        }
    }
    let mut out = plain.clone();
    for i in 0..q {
        if groups[i].len() == 1 {
            // Not one object seen several times: keep the highest-scored of its candidates as is.
            let score = |&(v, j): &(usize, usize)| label_and_score(&probs[v][j]).1;
            let best = assigned[i]
                .iter()
                .copied()
                .fold((0, i), |b, c| if score(&c) > score(&b) { c } else { b });
            copy_query(&mut out, i, &views[best.0], best.1);
            continue;
        }
        let n = groups[i].len() as f64;
        let mean: Vec<f64> = (0..classes)
            .map(|k| groups[i].iter().map(|&(v, j)| probs[v][j][k]).sum::<f64>() / n)
            .collect();
        for (k, p) in mean.iter().enumerate() {
            out.logits[i * classes + k] = (p.max(f64::from(f32::MIN_POSITIVE)).ln()) as f32;
        }
        for k in 0..4 {
            let sum: f64 = groups[i]
                .iter()
                .map(|&(v, j)| f64::from(views[v].boxes[4 * j + k]))
                .sum();
            out.boxes[4 * i + k] = (sum / n) as f32;
        }
        if let Some(r) = out.rotation.as_mut() {
            let mut vectors: Vec<[f32; 2]> = groups[i]
                .iter()
                .map(|&(v, j)| {
                    let r = views[v].rotation.as_ref().expect("every view has the head");
                    [r[2 * j], r[2 * j + 1]]
                })
                .collect();
            if flip_symmetric(label_and_score(&mean).0) {
                // Turn each vector to the longest one's side, whichever view that came from.
                let longest = vectors.iter().copied().fold([0.0, 0.0], |a: [f32; 2], b| {
                    if b[0].hypot(b[1]) > a[0].hypot(a[1]) {
                        b
                    } else {
                        a
                    }
                });
                for u in &mut vectors {
                    if u[0] * longest[0] + u[1] * longest[1] < 0.0 {
                        *u = [-u[0], -u[1]];
                    }
                }
            }
            for c in 0..2 {
                r[2 * i + c] = (vectors.iter().map(|u| f64::from(u[c])).sum::<f64>() / n) as f32;
            }
        }
        if let Some(vis) = out.visibility.as_mut() {
            let sum: f64 = groups[i]
                .iter()
                .map(|&(v, j)| {
                    f64::from(
                        views[v]
                            .visibility
                            .as_ref()
                            .expect("every view has the head")[j],
                    )
                })
                .sum();
            vis[i] = (sum / n) as f32;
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
/// [`crate::postprocess::postprocess`]); the views go through the network as one batch and are
/// merged by [`merge_views`].
pub fn forward_image(
    model: &DetrPose,
    image: &NormalizedImage,
    tta: TestTimeAugmentation,
    flip_symmetric: &dyn Fn(usize) -> bool,
    device: &Device,
) -> Result<RawPredictions, DatasetError> {
    let mirrors = tta.views();
    let views: Vec<NormalizedImage> = mirrors.iter().map(|&m| mirror_image(image, m)).collect();
    // Every view has the image's size, so the batch holds no padding.
    let batch = ImageBatch::from_images(&views)?;
    let (images, mask) = batch_tensors(&batch, device);
    let raws = RawPredictions::from_output(&model.forward(images, mask));
    if raws.len() == 1 {
        return Ok(raws.into_iter().next().expect("one view"));
    }
    let back: Vec<RawPredictions> = raws
        .iter()
        .zip(&mirrors)
        .map(|(r, &m)| mirror_back(r, m))
        .collect();
    Ok(merge_views(&back, flip_symmetric))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DetrPoseConfig;

    /// Cans (2) and boxes (3) have no sign, bottles (1) do.
    fn flip(class: usize) -> bool {
        class >= 2
    }

    const LR: Mirror = Mirror {
        left_right: true,
        top_bottom: false,
    };
    const TB: Mirror = Mirror {
        left_right: false,
        top_bottom: true,
    };

    /// A deterministic image with no symmetry, values in [-1, 1).
    fn test_image(height: usize, width: usize) -> NormalizedImage {
        NormalizedImage {
            pixels: (0..3 * height * width)
                .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
                .collect(),
            height,
            width,
        }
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
        let b = mirror_back(&a, LR);
        assert_eq!(b.boxes, vec![0.8, 0.3, 0.1, 0.2]);
        assert_eq!(b.rotation.as_deref(), Some(&[-0.6, -0.8][..]));
        let back = mirror_back(&b, LR);
        assert!((back.boxes[0] - 0.2).abs() < 1e-6 && back.rotation == a.rotation);
        let c = mirror_back(&a, TB);
        assert!((c.boxes[1] - 0.7).abs() < 1e-6 && c.boxes[0] == 0.2);
        assert_eq!(c.rotation.as_deref(), Some(&[0.6, 0.8][..]));
        let image = NormalizedImage {
            pixels: (0..12).map(|v| v as f32).collect(),
            height: 2,
            width: 2,
        };
        assert_eq!(
            mirror_image(&image, LR).pixels,
            vec![1., 0., 3., 2., 5., 4., 7., 6., 9., 8., 11., 10.]
        );
        let tall = NormalizedImage {
            pixels: (0..9).map(|v| v as f32).collect(),
            height: 3,
            width: 1,
        };
        assert_eq!(
            mirror_image(&tall, TB).pixels,
            vec![2., 1., 0., 5., 4., 3., 8., 7., 6.]
        );
        let both = Mirror {
            left_right: true,
            top_bottom: true,
        };
        // Both mirrors: the image turned 180 degrees (the planes read backwards).
        assert_eq!(
            mirror_image(&image, both).pixels,
            vec![3., 2., 1., 0., 7., 6., 5., 4., 11., 10., 9., 8.]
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
        let merged = merge_views(&[plain.clone(), mirrored.clone()], &flip);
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
        let r = merge_views(&[plain.clone(), mirrored.clone()], &flip)
            .rotation
            .unwrap();
        assert!(
            (r[0] - 0.05).abs() < 1e-6 && (r[1] - 0.1).abs() < 1e-6,
            "{r:?}"
        );
    }

    #[test]
    fn groups_of_several_views_average_and_a_lone_query_keeps_its_best_candidate() {
        let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
        let can = ln([0.1, 0.1, 0.7, 0.1]);
        let at = |cx: f32| vec![cx, 0.5, 0.2, 0.2];
        // Query 0: a can seen in all three views, the third's vector the longest and pointing the
        // other way; query 1: empty in the plain view, a confident bottle far away in view 1 and
        // an unsure guess far away in view 2 (a lone query).
        let plain = raw(
            [can.clone(), ln([0.1, 0.1, 0.1, 0.7])].concat(),
            [at(0.2), at(0.8)].concat(),
            vec![0.0, 0.3, 1.0, 1.0],
            vec![0.9, 0.1],
        );
        let view1 = raw(
            [can.clone(), ln([0.02, 0.95, 0.02, 0.01])].concat(),
            [at(0.21), vec![0.5, 0.05, 0.05, 0.05]].concat(),
            vec![0.0, 0.6, 0.7, 0.0],
            vec![0.6, 0.8],
        );
        let view2 = raw(
            [can, ln([0.2, 0.2, 0.2, 0.4])].concat(),
            [at(0.23), vec![0.5, 0.95, 0.05, 0.05]].concat(),
            vec![0.0, -0.9, -1.0, 1.0],
            vec![0.3, 0.2],
        );
        let merged = merge_views(&[plain, view1.clone(), view2], &flip);
        assert!((merged.boxes[0] - (0.2 + 0.21 + 0.23) / 3.0).abs() < 1e-6);
        let r = merged.rotation.as_ref().unwrap();
        // Turned to the side of (0, -0.9): (0, -0.3), (0, -0.6), (0, -0.9) -> (0, -0.6).
        assert!(r[0].abs() < 1e-6 && (r[1] + 0.6).abs() < 1e-6, "{r:?}");
        assert!((merged.visibility.as_ref().unwrap()[0] - 0.6).abs() < 1e-6);
        // Query 1 joined no group: view 1's bottle, the highest score among its candidates, as is.
        assert_eq!(merged.boxes[4..8], view1.boxes[4..8]);
        assert_eq!(r[2..4], [0.7, 0.0]);
        assert_eq!(merged.logits[4..8], view1.logits[4..8]);
    }

    #[test]
    fn merging_works_without_the_pose_heads_and_skips_non_finite_outputs() {
        let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
        let bare = |logits: Vec<f32>, boxes: Vec<f32>| RawPredictions {
            queries: 2,
            classes_with_no_object: 4,
            logits,
            boxes,
            rotation: None,
            visibility: None,
        };
        let plain = bare(
            [ln([0.1, 0.8, 0.05, 0.05]), vec![f32::NAN; 4]].concat(),
            [vec![0.3, 0.3, 0.2, 0.2], vec![0.7, 0.7, 0.1, 0.1]].concat(),
        );
        let other = bare(
            [ln([0.1, 0.6, 0.2, 0.1]), ln([0.1, 0.1, 0.1, 0.7])].concat(),
            [vec![0.32, 0.3, 0.2, 0.2], vec![0.7, 0.7, 0.1, 0.1]].concat(),
        );
        let merged = merge_views(&[plain.clone(), other], &flip);
        assert!(merged.rotation.is_none() && merged.visibility.is_none());
        assert!((merged.boxes[0] - 0.31).abs() < 1e-6);
        let p = probabilities(&merged.logits, 4);
        assert!((p[0][1] - 0.7).abs() < 1e-6, "{:?}", p[0]);
        // The NaN query (no finite probability, so no score) joined no group; the other view's
        // query, its best candidate, takes its place as it is.
        assert_eq!(merged.logits[4..8], ln([0.1, 0.1, 0.1, 0.7])[..]);
    }

    /// `flip4`'s one batch of four gives what four separate runs of the mirrored images, mapped
    /// back and merged, give.
    #[test]
    fn flip4_runs_the_four_mirrors_in_one_batch() {
        let device = Device::flex();
        let model = DetrPoseConfig::tiny().init(&device);
        let image = test_image(40, 56);
        let none = TestTimeAugmentation::None;
        let separate: Vec<RawPredictions> = TestTimeAugmentation::Flip4
            .views()
            .into_iter()
            .map(|m| {
                let raw = forward_image(&model, &mirror_image(&image, m), none, &flip, &device);
                mirror_back(&raw.unwrap(), m)
            })
            .collect();
        let expected = merge_views(&separate, &flip);
        let flip4 = TestTimeAugmentation::Flip4;
        let got = forward_image(&model, &image, flip4, &flip, &device).unwrap();
        let largest = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        assert!(largest(&got.boxes, &expected.boxes) < 1e-3);
        assert!(largest(&got.logits, &expected.logits) < 1e-3);
        let rotation = |r: &RawPredictions| r.rotation.clone().unwrap();
        assert!(largest(&rotation(&got), &rotation(&expected)) < 1e-3);
        // And it is not the plain view's alone.
        assert!(largest(&got.boxes, &separate[0].boxes) > 1e-3);
    }

    /// Each query's values as one row: box, vector, visibility, logits.
    fn rows(raw: &RawPredictions) -> Vec<Vec<f32>> {
        let c = raw.classes_with_no_object;
        (0..raw.queries)
            .map(|i| {
                let mut row = raw.boxes[4 * i..4 * i + 4].to_vec();
                row.extend(&raw.rotation.as_ref().unwrap()[2 * i..2 * i + 2]);
                row.push(raw.visibility.as_ref().unwrap()[i]);
                row.extend(&raw.logits[i * c..(i + 1) * c]);
                row
            })
            .collect()
    }

    /// The largest difference between the queries of `x` and `y` compared as sets: for each query
    /// its nearest in the other, both ways round.
    fn set_gap(x: &RawPredictions, y: &RawPredictions) -> f32 {
        let one_way = |x: &[Vec<f32>], y: &[Vec<f32>]| {
            x.iter()
                .map(|p| {
                    y.iter()
                        .map(|q| {
                            p.iter()
                                .zip(q)
                                .map(|(a, b)| (a - b).abs())
                                .fold(0f32, f32::max)
                        })
                        .fold(f32::INFINITY, f32::min)
                })
                .fold(0f32, f32::max)
        };
        let (x, y) = (rows(x), rows(y));
        one_way(&x, &y).max(one_way(&y, &x))
    }

    /// The merged predictions of a mirrored image are the mirror of those of the image: the merge
    /// treats both views alike. The two views' outputs are made up (well apart, so the sets compare
    /// unambiguously): 10 objects seen in both, in another order and a little off, some cans
    /// pointing the other way, and 6 queries of each view that match nothing. The end-to-end check,
    /// through the network, is `predict`'s test.
    #[test]
    fn merging_two_views_is_mirror_equivariant() {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut uniform = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let (q, shared) = (16, 10);
        let mut random_query = |raw: &mut RawPredictions| {
            raw.boxes.extend([
                0.1 + 0.8 * uniform(),
                0.1 + 0.8 * uniform(),
                0.05 + 0.15 * uniform(),
                0.05 + 0.15 * uniform(),
            ]);
            raw.logits.extend((0..4).map(|_| 4.0 * uniform() - 2.0));
            let r = raw.rotation.as_mut().unwrap();
            r.extend([2.0 * uniform() - 1.0, 2.0 * uniform() - 1.0]);
            raw.visibility.as_mut().unwrap().push(uniform());
        };
        let empty = || raw(Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut on_image = empty();
        for _ in 0..q {
            random_query(&mut on_image);
        }
        on_image.queries = q;
        // The mirror's queries: the shared objects mirrored, nudged and in reverse order (every
        // third can turned round), then its own.
        let mut on_mirror = empty();
        let seen = mirror_back(&on_image, LR);
        for i in (0..shared).rev() {
            let c = 4;
            let nudge = 0.01 * (i as f32 % 3.0 - 1.0);
            on_mirror
                .boxes
                .extend(seen.boxes[4 * i..4 * i + 4].iter().map(|b| b + nudge));
            on_mirror.logits.extend(
                seen.logits[i * c..(i + 1) * c]
                    .iter()
                    .map(|l| l + 0.2 * nudge),
            );
            let v = &seen.rotation.as_ref().unwrap()[2 * i..2 * i + 2];
            let turn = if i % 3 == 0 { -1.0 } else { 1.0 };
            on_mirror
                .rotation
                .as_mut()
                .unwrap()
                .extend([turn * v[0] + nudge, turn * v[1]]);
            on_mirror
                .visibility
                .as_mut()
                .unwrap()
                .push(seen.visibility.as_ref().unwrap()[i] + nudge);
        }
        for _ in shared..q {
            random_query(&mut on_mirror);
        }
        on_mirror.queries = q;
        // `--tta flip` on the image: its outputs with the mirror's mapped back; on the mirrored image
        // the same two outputs the other way round, then mapped back to the image's frame.
        let a = merge_views(&[on_image.clone(), mirror_back(&on_mirror, LR)], &flip);
        let b = mirror_back(
            &merge_views(&[on_mirror.clone(), mirror_back(&on_image, LR)], &flip),
            LR,
        );
        let gap = set_gap(&a, &b);
        assert!(gap < 1e-5, "largest gap {gap}");
        // Without the merge the same check fails, and the merge did merge.
        assert!(set_gap(&on_image, &mirror_back(&on_mirror, LR)) > 1e-2);
        assert!(set_gap(&a, &on_image) > 1e-3);
    }

    /// `--tta flip` runs the image and its mirror as one batch and merges their outputs.
    #[test]
    fn flip_runs_the_image_and_its_mirror_in_one_batch() {
        let device = Device::flex();
        let model = DetrPoseConfig::tiny().init(&device);
        let image = test_image(48, 64);
        let batch = ImageBatch::from_images(&[image.clone(), mirror_image(&image, LR)]).unwrap();
        let (images, mask) = batch_tensors(&batch, &device);
        let outputs = RawPredictions::from_output(&model.forward(images, mask));
        let expected = merge_views(&[outputs[0].clone(), mirror_back(&outputs[1], LR)], &flip);
        let tta = TestTimeAugmentation::Flip;
        let got = forward_image(&model, &image, tta, &flip, &device).unwrap();
        // Query by query: the same batch through the same model.
        for (x, y) in rows(&got).iter().zip(rows(&expected)) {
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() < 1e-5, "{x:?} vs {y:?}");
            }
        }
        assert!(
            set_gap(&got, &outputs[0]) > 1e-3,
            "the mirror's view took part"
        );
    }
}
