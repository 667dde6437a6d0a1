//! Contrastive query denoising (DN-DETR, arXiv 2203.01305; DINO's contrastive denoising, arXiv
//! 2203.03605), the `lite` decoder's training aid for few epochs (config `denoising`).
//!
//! Beside the selected queries, the decoder gets noised copies of the ground truth and must rebuild
//! them. Their targets are known by construction, so their losses need no Hungarian matching,
//! which is what makes early training unstable: every step trains each decoder layer's box,
//! class, rotation and visibility heads on boxes near every object, whether or not a selected query
//! found it.
//!
//! Per image, in `groups` groups of `2 M` slots (`M`: objects in the batch's fullest image):
//!
//! ```text
//! slot g*2M + k      positive copy of object k: box corners moved by u * lambda * (w/2, h/2),
//!                    u ~ U[0, 1) with a random sign per coordinate; target = object k
//! slot g*2M + M + k  negative copy of object k: the same with u ~ U[1, 2); target = no object
//! ```
//! (boxes as corners, clamped to the image, back to centre and size; slots with `k >= n` of an image
//! with `n < M` objects are padding: no target, no loss, never attended to). A share
//! `label_noise / 2` of the labels is redrawn uniformly from the real classes. A slot's query
//! starts from the label's embedding as content and its noised box as reference box (logit space),
//! and refines it layer by layer like a selected query.
//!
//! The decoder's self-attention keeps the parts apart (DINO's mask): selected queries see no
//! denoising slot, a slot sees the selected queries and its own group only, and padding slots are
//! seen by no query. So the selected queries' outputs are the same with or without denoising
//! (to rounding), and inference, which has none, is the model that was trained.
//!
//! Deviation from DINO, written down: directions are not noised into the queries. DINO's boxes
//! carry no angle; ARS-DETR's rotated boxes do, because its selected queries' reference boxes do
//! too. Here the selected queries' references have no direction, so one given to the denoising
//! queries would be a hint that inference never has; the rotation head is trained on the
//! denoising slots all the same (it reads the pixels in their rebuilt boxes).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::DenoisingConfig;
use crate::loss::criterion::ImageTargets;

/// The denoising queries of one batch (or one replica's part of a batch), built on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct DenoisingPlan {
    /// Groups of `2 * per_group` slots per image.
    pub groups: usize,
    /// `M`: the fullest image's object count (positives and negatives per group).
    pub per_group: usize,
    /// Images.
    pub batch: usize,
    /// `[batch * slots]` the class each slot's query starts from (noised; padding: the no-object
    /// index).
    pub labels: Vec<i64>,
    /// `[batch * slots * 4]` each slot's noised box (cx, cy, w, h) in [0, 1] of the unpadded image.
    pub boxes: Vec<f32>,
    /// Per image, the `(slot, target)` pairs of the positive slots, sorted by slot.
    pub matches: Vec<Vec<(usize, usize)>>,
    /// `[batch * slots]` true for padding slots (no target, no loss, not attended to).
    pub padding: Vec<bool>,
}

/// First random stream of the denoising noise (image `i` of a batch draws from stream
/// `NOISE_STREAM + i`), apart from the dropout masks drawn from the same seed.
const NOISE_STREAM: u64 = 0xd0_15e << 32;

/// The groups that fit `budget` queries per image for `max_objects` objects in the fullest image:
/// `budget / (2 max_objects)`, at least one (DINO's dynamic group count).
pub fn groups_for(budget: usize, max_objects: usize) -> usize {
    (budget / (2 * max_objects.max(1))).max(1)
}

impl DenoisingPlan {
    /// Slots per image (`groups * 2 * per_group`).
    pub fn slots(&self) -> usize {
        self.groups * 2 * self.per_group
    }

    /// The plan for `targets` with `groups` groups of `2 * per_group` slots (`per_group` at least the
    /// largest image's object count; a part of a batch passes the whole batch's so that every part
    /// has the same layout), noise from `seed`: image `b` draws from its own stream, numbered by its
    /// place `first_image + b` in the whole batch, so that a batch cut into parts gets the noise
    /// of the whole. `None` when `per_group` or `groups` is 0 (a batch without objects has nothing
    /// to rebuild).
    ///
    /// # Panics
    /// When an image has more than `per_group` objects.
    pub fn new(
        config: &DenoisingConfig,
        num_classes: usize,
        targets: &[ImageTargets],
        groups: usize,
        per_group: usize,
        seed: u64,
        first_image: usize,
    ) -> Option<Self> {
        if groups == 0 || per_group == 0 {
            return None;
        }
        let slots = groups * 2 * per_group;
        let batch = targets.len();
        let mut plan = Self {
            groups,
            per_group,
            batch,
            labels: vec![num_classes as i64; batch * slots],
            boxes: [0.5, 0.5, 0.1, 0.1].repeat(batch * slots),
            matches: vec![Vec::new(); batch],
            padding: vec![true; batch * slots],
        };
        for (b, image) in targets.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(NOISE_STREAM + (first_image + b) as u64);
            let n = image.len();
            assert!(
                n <= per_group,
                "image {b} has {n} objects, more than the {per_group} per group"
            );
            for g in 0..groups {
                for negative in [false, true] {
                    for k in 0..n {
                        let slot = g * 2 * per_group + usize::from(negative) * per_group + k;
                        let flat = b * slots + slot;
                        let truth: [f32; 4] =
                            image.boxes[4 * k..4 * k + 4].try_into().expect("4 values");
                        plan.boxes[4 * flat..4 * flat + 4].copy_from_slice(&noised_box(
                            truth,
                            config.box_noise,
                            negative,
                            &mut rng,
                        ));
                        plan.labels[flat] = noised_label(
                            image.labels[k],
                            config.label_noise,
                            num_classes,
                            &mut rng,
                        ) as i64;
                        plan.padding[flat] = false;
                        if !negative {
                            plan.matches[b].push((slot, k));
                        }
                    }
                }
            }
            plan.matches[b].sort_unstable();
        }
        Some(plan)
    }

    /// The decoder self-attention mask for `selected` selected queries followed by the slots:
    /// `[batch, selected + slots, selected + slots]` row-major, true = the row's query may not
    /// attend to the column's (see the module doc).
    pub fn attention_mask(&self, selected: usize) -> Vec<bool> {
        let slots = self.slots();
        let side = selected + slots;
        let group_of = |slot: usize| slot / (2 * self.per_group);
        let mut mask = vec![false; self.batch * side * side];
        for b in 0..self.batch {
            let image = &mut mask[b * side * side..(b + 1) * side * side];
            for row in 0..side {
                for slot in 0..slots {
                    let blocked = self.padding[b * slots + slot]
                        || row < selected
                        || group_of(row - selected) != group_of(slot);
                    image[row * side + selected + slot] = blocked;
                }
            }
        }
        mask
    }
}

/// One noised copy of the box (cx, cy, w, h): its corners each moved by `u * lambda * (w/2 | h/2)`
/// with a random sign, `u` in [0, 1) for a positive and [1, 2) for a negative, clamped to [0, 1].
fn noised_box(truth: [f32; 4], lambda: f32, negative: bool, rng: &mut ChaCha8Rng) -> [f32; 4] {
    let [cx, cy, w, h] = truth;
    let corners = [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0];
    let half = [w / 2.0, h / 2.0, w / 2.0, h / 2.0];
    let mut moved = [0.0f32; 4];
    for i in 0..4 {
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let u = rng.random::<f32>() + if negative { 1.0 } else { 0.0 };
        moved[i] = (corners[i] + sign * u * half[i] * lambda).clamp(0.0, 1.0);
    }
    let [x0, y0, x1, y1] = moved;
    // A negative may cross its own corners; the box is the span between them either way.
    let (x0, x1) = (x0.min(x1), x0.max(x1));
    let (y0, y1) = (y0.min(y1), y0.max(y1));
    [(x0 + x1) / 2.0, (y0 + y1) / 2.0, x1 - x0, y1 - y0]
}

/// The label, or with probability `ratio / 2` a class drawn uniformly from the real ones
/// (`1..num_classes`: index 0 is unused, as category ids start at 1).
fn noised_label(label: usize, ratio: f32, num_classes: usize, rng: &mut ChaCha8Rng) -> usize {
    if num_classes > 1 && rng.random::<f32>() < ratio * 0.5 {
        rng.random_range(1..num_classes)
    } else {
        label
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(boxes: &[[f32; 4]], labels: &[usize]) -> ImageTargets {
        let n = boxes.len();
        ImageTargets {
            labels: labels.to_vec(),
            boxes: boxes.concat(),
            rotation: [1.0, 0.0].repeat(n),
            visibility: vec![1.0; n],
            flip: vec![false; n],
            rotation_defined: Vec::new(),
        }
    }

    fn corners(b: &[f32]) -> [f32; 4] {
        [
            b[0] - b[2] / 2.0,
            b[1] - b[3] / 2.0,
            b[0] + b[2] / 2.0,
            b[1] + b[3] / 2.0,
        ]
    }

    #[test]
    fn positives_stay_within_lambda_and_negatives_beyond_it() {
        let truth = [0.5, 0.5, 0.2, 0.1];
        let targets = [image(&[truth], &[1])];
        let config = DenoisingConfig {
            queries: 200,
            label_noise: 0.0,
            box_noise: 0.4,
        };
        let plan = DenoisingPlan::new(&config, 4, &targets, 100, 1, 7, 0).expect("a plan");
        assert_eq!(plan.slots(), 200);
        let want = corners(&truth);
        let half = [0.1, 0.05, 0.1, 0.05];
        for slot in 0..plan.slots() {
            let got = corners(&plan.boxes[4 * slot..4 * slot + 4]);
            let negative = slot % 2 == 1;
            // The largest corner move, in units of lambda * half side.
            let largest = (0..4)
                .map(|i| (got[i] - want[i]).abs() / (0.4 * half[i]))
                .fold(0.0f32, f32::max);
            if negative {
                assert!(
                    (1.0 - 1e-4..2.0 + 1e-4).contains(&largest),
                    "negative slot {slot} moved {largest}"
                );
            } else {
                assert!(largest < 1.0 + 1e-4, "positive slot {slot} moved {largest}");
            }
        }
        // With label noise off every slot keeps the label; positives are matched, negatives not.
        assert!(plan.labels.iter().all(|&l| l == 1));
        let positives: Vec<(usize, usize)> = (0..100).map(|g| (2 * g, 0)).collect();
        assert_eq!(plan.matches, vec![positives]);
    }

    #[test]
    fn smaller_images_get_padding_that_nobody_attends_to() {
        let a = image(&[[0.2, 0.2, 0.1, 0.1], [0.6, 0.6, 0.2, 0.2]], &[1, 2]);
        let b = image(&[[0.4, 0.4, 0.1, 0.3]], &[2]);
        let config = DenoisingConfig::with_queries(8);
        let groups = groups_for(config.queries, 2);
        assert_eq!(groups, 2);
        let plan = DenoisingPlan::new(&config, 4, &[a, b], groups, 2, 3, 0).expect("a plan");
        let slots = plan.slots();
        assert_eq!(slots, 8);
        // Image b: slot 1 of each half of each group is padding.
        let padded: Vec<usize> = (0..slots).filter(|&s| plan.padding[slots + s]).collect();
        assert_eq!(padded, vec![1, 3, 5, 7]);
        assert!(plan.padding[..slots].iter().all(|&p| !p));
        assert_eq!(plan.matches[0], vec![(0, 0), (1, 1), (4, 0), (5, 1)]);
        assert_eq!(plan.matches[1], vec![(0, 0), (4, 0)]);
        assert!(padded.iter().all(|&s| plan.labels[slots + s] == 4));

        let selected = 3;
        let side = selected + slots;
        let mask = plan.attention_mask(selected);
        let blocked = |b: usize, row: usize, col: usize| mask[b * side * side + row * side + col];
        for b in 0..2 {
            for row in 0..side {
                // Everyone sees the selected queries.
                assert!((0..selected).all(|col| !blocked(b, row, col)));
                for slot in 0..slots {
                    let col = selected + slot;
                    let same_group = row >= selected && (row - selected) / 4 == slot / 4;
                    let pad = plan.padding[b * slots + slot];
                    assert_eq!(
                        blocked(b, row, col),
                        !same_group || pad,
                        "image {b} row {row} slot {slot}"
                    );
                }
            }
        }
    }

    #[test]
    fn label_noise_redraws_about_half_the_ratio_from_real_classes() {
        let boxes = vec![[0.5, 0.5, 0.1, 0.1]; 50];
        let targets = [image(&boxes, &[1; 50])];
        let config = DenoisingConfig {
            queries: 2000,
            label_noise: 0.5,
            box_noise: 0.4,
        };
        let plan = DenoisingPlan::new(&config, 4, &targets, 20, 50, 11, 0).expect("a plan");
        let changed = plan.labels.iter().filter(|&&l| l != 1).count() as f32;
        // 2000 labels, 1/4 redrawn, 2/3 of those to another class: 333 expected.
        let share = changed / plan.labels.len() as f32;
        assert!((0.12..0.22).contains(&share), "{share}");
        assert!(plan.labels.iter().all(|&l| (1..4).contains(&l)));
        // The same seed gives the same plan; another seed another one.
        let again = DenoisingPlan::new(&config, 4, &targets, 20, 50, 11, 0).expect("a plan");
        assert_eq!(plan, again);
        let other = DenoisingPlan::new(&config, 4, &targets, 20, 50, 12, 0).expect("a plan");
        assert_ne!(plan.boxes, other.boxes);
    }

    #[test]
    fn no_objects_no_plan() {
        let config = DenoisingConfig::with_queries(100);
        assert!(DenoisingPlan::new(&config, 4, &[image(&[], &[])], 1, 0, 1, 0).is_none());
        assert_eq!(groups_for(100, 0), 50);
        assert_eq!(groups_for(100, 50), 1);
        assert_eq!(groups_for(100, 80), 1);
    }
}
