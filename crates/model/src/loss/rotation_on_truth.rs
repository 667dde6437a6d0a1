//! The rotation head on each matched object's ground-truth box (lever 5 of issue 18; `train
//! --rotation-on-truth W`, off by default).
//!
//! The rotation head on pixels ([`crate::nn::roi_rotation`]) samples the stride-8 map inside each
//! query's predicted box, so a poorly placed box puts part of its lattice on a neighbour or on
//! the bin: the shipped model reverses 9 % of the bottles it finds at IoU >= 0.8 and 32 % of those
//! at IoU 0.5-0.6 (docs/training.md, "What limits it"). Two-stage detectors train their heads on
//! the ground-truth boxes beside the proposals (Faster / Mask R-CNN add them to the sampled
//! proposals), so the head sees where an object's ends really are from the first step. Here, in
//! training only, the head runs a second time for every matched query of the last decoder layer,
//! on its object's ground-truth box and with the query's own decoder output, and the rotation
//! loss of those predictions (the criterion's own term: the same Huber loss, flip symmetry,
//! undefined directions and divisor N) is added to the step's total with weight `W * w_rot`.
//! Inference is unchanged: it still reads the predicted box.
//!
//! ```text
//! total += W * w_rot * L_rot( head(map, box_gt(sigma(q)), hidden_q) ,  r_sigma(q) )
//! ```

use burn::prelude::*;

use crate::loss::criterion::{Criterion, CriterionOutput, ImageTargets};
use crate::nn::detr::{DetrPose, DetrPoseOutput};

/// The weighted term for `output`'s last layer and the matches `losses` made for it, `[1]` in the
/// autodiff graph; `None` when the weight is 0, without the rotation head on pixels, or when the
/// output carries no rotation inputs. The matches are the criterion's own, so they need no check.
pub fn rotation_on_truth_loss(
    model: &DetrPose,
    criterion: &Criterion,
    output: &DetrPoseOutput,
    targets: &[ImageTargets],
    losses: &CriterionOutput,
) -> Option<Tensor<1>> {
    let weight = criterion.config.w_rot_truth;
    let inputs = output.rotation_inputs.as_ref().filter(|_| weight != 0.0)?;
    let dims = output.boxes.dims();
    let boxes = Tensor::<3>::from_data(
        TensorData::new(truth_boxes(&dims, targets, &losses.matches), dims),
        &output.boxes.device(),
    );
    let rotation = model.rotation_on_boxes(inputs, &boxes)?;
    // With the polarity head the rotation head learns the axis only.
    let term = criterion.rotation_loss_for_matches(
        &rotation,
        output.polarity.is_some(),
        targets,
        &losses.matches,
        losses.num_boxes,
    );
    Some(term * (weight * criterion.config.w_rot))
}

/// `[batch, queries, 4]` boxes, row-major: each matched query's object's ground-truth box, the
/// whole image (0.5, 0.5, 1, 1) for the others (read by no loss).
fn truth_boxes(
    dims: &[usize; 3],
    targets: &[ImageTargets],
    matches: &[Vec<(usize, usize)>],
) -> Vec<f32> {
    let [batch, queries, _] = *dims;
    let mut boxes: Vec<f32> = [0.5, 0.5, 1.0, 1.0].repeat(batch * queries);
    for (b, (pairs, t)) in matches.iter().zip(targets).enumerate() {
        for &(q, j) in pairs {
            let at = (b * queries + q) * 4;
            boxes[at..at + 4].copy_from_slice(&t.boxes[j * 4..j * 4 + 4]);
        }
    }
    boxes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matched_queries_get_their_objects_box_and_the_rest_the_whole_image() {
        let targets = vec![
            ImageTargets {
                boxes: vec![0.1, 0.2, 0.3, 0.4, 0.6, 0.7, 0.2, 0.1],
                ..ImageTargets::default()
            },
            ImageTargets::default(),
        ];
        let matches = vec![vec![(0, 1), (2, 0)], vec![]];
        let boxes = truth_boxes(&[2, 3, 4], &targets, &matches);
        let whole = [0.5, 0.5, 1.0, 1.0];
        assert_eq!(&boxes[0..4], &[0.6, 0.7, 0.2, 0.1]);
        assert_eq!(&boxes[4..8], &whole);
        assert_eq!(&boxes[8..12], &[0.1, 0.2, 0.3, 0.4]);
        assert!(boxes[12..].chunks(4).all(|b| b == whole));
    }
}
