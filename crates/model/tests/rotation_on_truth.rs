//! The rotation head run again on other boxes (`DetrPose::rotation_on_boxes`, the `--rotation-on-truth`
//! term of crates/model/src/loss/rotation_on_truth.rs): on the last layer's own predicted boxes it must
//! repeat the last layer's rotation, and the term with "ground truth" boxes equal to the matched
//! queries' predicted boxes must be the weight times the criterion's own rotation term.

use burn::prelude::*;
use burn::tensor::Distribution;
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::loss::criterion::{Criterion, CriterionConfig, ImageTargets};
use detr_pose_model::loss::matcher::MatcherConfig;
use detr_pose_model::loss::rotation_on_truth::rotation_on_truth_loss;

fn floats<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone()
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .expect("f32")
}

#[test]
fn on_its_own_boxes_the_head_repeats_the_last_layer_and_the_term_is_the_weighted_rotation_loss() {
    let device = Device::flex();
    device.seed(3);
    let config = DetrPoseConfig::lite();
    let model = config.init(&device);
    let (h, w) = (160, 224);
    let images = Tensor::<4>::random([2, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
    let mask =
        Tensor::<3, Bool>::from_data(TensorData::new(vec![false; 2 * h * w], [2, h, w]), &device);
    let output = model.forward(images, mask);
    let inputs = output
        .rotation_inputs
        .as_ref()
        .expect("lite has the rotation head on pixels");
    let again = model
        .rotation_on_boxes(inputs, &output.boxes)
        .expect("lite has the rotation head on pixels");
    let (first, second) = (
        floats(output.rotation.as_ref().expect("rotation")),
        floats(&again),
    );
    assert_eq!(first.len(), second.len());
    let diff = first
        .iter()
        .zip(&second)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-6, "the head on the same boxes differs by {diff}");

    // Two images, two and one objects: bottles (directed) and a can (flip).
    let target = |boxes: Vec<f32>, rotation: Vec<f32>, labels: Vec<usize>| ImageTargets {
        flip: labels.iter().map(|&l| l == 2).collect(),
        visibility: vec![1.0; labels.len()],
        labels,
        boxes,
        rotation,
        rotation_defined: Vec::new(),
    };
    let targets = vec![
        target(
            vec![0.3, 0.4, 0.2, 0.3, 0.7, 0.6, 0.3, 0.2],
            vec![0.6, 0.8, -1.0, 0.0],
            vec![1, 2],
        ),
        target(vec![0.5, 0.5, 0.4, 0.2], vec![0.0, 1.0], vec![1]),
    ];
    let weight = 0.5;
    let criterion = Criterion::new(
        CriterionConfig {
            num_classes: config.num_classes,
            w_rot_truth: weight,
            ..CriterionConfig::default()
        },
        MatcherConfig::default(),
    );
    let losses = criterion.forward(&output, &targets).expect("losses");
    // "Ground truth" boxes = the matched queries' own predicted boxes.
    let predicted = floats(&output.boxes);
    let queries = output.boxes.dims()[1];
    let mut on_own_boxes = targets.clone();
    for (b, pairs) in losses.matches.iter().enumerate() {
        for &(q, j) in pairs {
            let at = (b * queries + q) * 4;
            on_own_boxes[b].boxes[j * 4..j * 4 + 4].copy_from_slice(&predicted[at..at + 4]);
        }
    }
    let term = rotation_on_truth_loss(&model, &criterion, &output, &on_own_boxes, &losses)
        .expect("on with weight 0.5");
    let rotation = losses.final_layer.rotation.as_ref().expect("rotation term");
    let want = weight * criterion.config.w_rot * floats(rotation)[0];
    let got = floats(&term)[0];
    assert!(want > 0.0, "a random model has a rotation loss");
    assert!(
        (got - want).abs() <= 1e-5 * want.max(1.0),
        "term {got}, want {want}"
    );

    // On the real boxes it reads other pixels, and a weight of 0 turns it off.
    let real = rotation_on_truth_loss(&model, &criterion, &output, &targets, &losses).expect("on");
    assert!(
        (floats(&real)[0] - got).abs() > 1e-6,
        "other boxes, other samples"
    );
    let off = Criterion::new(
        CriterionConfig {
            num_classes: config.num_classes,
            ..CriterionConfig::default()
        },
        MatcherConfig::default(),
    );
    assert!(rotation_on_truth_loss(&model, &off, &output, &targets, &losses).is_none());
}
