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
//! plain view anchors the groups. Measured on the `lite` validation set (docs/training.md, "Test-time
//! mirrors"): the angle of the objects found at IoU 0.5 improves from 24.1 to 21.7 degrees with
//! `flip` and to 18.6 with `flip4`, COCO AP from 0.192 to 0.202 and 0.209, at 0.33 and 0.83 s per
//! image against 0.15 on 2 CPU cores (`predict`; the views go through as one batch).

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::error::DatasetError;
use detr_pose_dataset::image::NormalizedImage;

use crate::box_ops::{cxcywh_to_xyxy, iou_xyxy};
use crate::infer::postprocess::RawPredictions;
use crate::input::batch_tensors;
use crate::loss::assignment::linear_sum_assignment;
use crate::nn::detr::DetrPose;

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

impl TestTimeAugmentation {
    /// The name as written in files and flags (`none`, `flip`, `flip4`).
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Flip => "flip",
            Self::Flip4 => "flip4",
        }
    }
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
            if let Some(polarity) = out.polarity.as_mut() {
                // Each view's confidence logit counts for the merged heading when its own heading
                // agrees with it, against it when opposed.
                let merged = [r[2 * i], r[2 * i + 1]];
                let sum: f64 = groups[i]
                    .iter()
                    .map(|&(v, j)| {
                        let p = views[v].polarity.as_ref().expect("every view has the head");
                        let rot = views[v].rotation.as_ref().expect("every view has the head");
                        let agree = rot[2 * j] * merged[0] + rot[2 * j + 1] * merged[1];
                        f64::from(if agree < 0.0 { -p[j] } else { p[j] })
                    })
                    .sum();
                polarity[i] = (sum / n) as f32;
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
    if let (Some(p), Some(f)) = (out.polarity.as_mut(), from.polarity.as_ref()) {
        p[i] = f[j];
    }
}

/// The merged predictions of one image under `tta` (every view in one batch); see
/// [`forward_images`].
pub fn forward_image(
    model: &DetrPose,
    image: &NormalizedImage,
    tta: TestTimeAugmentation,
    flip_symmetric: &dyn Fn(usize) -> bool,
    device: &Device,
) -> Result<RawPredictions, DatasetError> {
    let mut raws = forward_images(
        model,
        std::slice::from_ref(image),
        tta,
        flip_symmetric,
        device,
    )?;
    Ok(raws.pop().expect("one image in, one prediction out"))
}

/// The merged predictions of each of `images` under `tta`: every view of every image goes through
/// the network as one batch (image-major, the plain view first), then each image's views are mapped
/// back and merged. Images of different sizes are padded to the largest (DETR's padded batch); the
/// padding changes the backbone's features near an image's bottom and right edges, so a caller that
/// needs each image's predictions exactly as alone batches images of one size.
pub fn forward_images(
    model: &DetrPose,
    images: &[NormalizedImage],
    tta: TestTimeAugmentation,
    flip_symmetric: &dyn Fn(usize) -> bool,
    device: &Device,
) -> Result<Vec<RawPredictions>, DatasetError> {
    let mirrors = tta.views();
    let views: Vec<NormalizedImage> = images
        .iter()
        .flat_map(|image| mirrors.iter().map(move |&m| mirror_image(image, m)))
        .collect();
    let batch = ImageBatch::from_images(&views)?;
    let (pixels, mask) = batch_tensors(&batch, device);
    let raws = RawPredictions::from_output(&model.predict(pixels, mask));
    if mirrors.len() == 1 {
        return Ok(raws);
    }
    Ok(raws
        .chunks_exact(mirrors.len())
        .map(|image_views| {
            let back: Vec<RawPredictions> = image_views
                .iter()
                .zip(&mirrors)
                .map(|(r, &m)| mirror_back(r, m))
                .collect();
            merge_views(&back, flip_symmetric)
        })
        .collect())
}

#[cfg(test)]
mod tests;
