//! The dropout of `detr_pose_model::nn::dropout` and the attention of `transformer::attend` against
//! burn's own layers, mask for mask, when the masks come from the device's generator. That generator is
//! one per process, so these tests run in a binary of their own, one at a time.

use std::sync::Mutex;

use burn::nn::DropoutConfig;
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use detr_pose_model::nn::dropout::{dropout, with_mask_seed};
use detr_pose_model::nn::transformer::attend;

/// Held by each test: nothing else may draw from the device generator meanwhile.
static DEVICE_RNG: Mutex<()> = Mutex::new(());

fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn dropout_without_a_seed_draws_the_masks_burn_draws() {
    let _rng = DEVICE_RNG.lock().unwrap();
    let device = Device::flex().autodiff();
    let layer = DropoutConfig::new(0.5).init();
    let ones = || Tensor::<2>::ones([64, 128], &device);
    device.seed(5);
    let burns = floats(layer.forward(ones()));
    device.seed(5);
    assert_eq!(floats(dropout(&layer, ones())), burns);
    // A seeded scope leaves no generator behind: the device's masks again afterwards.
    let seeded = with_mask_seed(1, || floats(dropout(&layer, ones())));
    assert_ne!(seeded, burns);
    device.seed(5);
    assert_eq!(floats(dropout(&layer, ones())), burns);
}

/// Equal within 1e-5 (outputs of order 1), element for element.
fn assert_close(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    let gap = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(gap < 1e-5, "apart by {gap}");
}

#[test]
fn attend_is_burns_multi_head_attention_draw_for_draw() {
    let _rng = DEVICE_RNG.lock().unwrap();
    let autodiff = Device::flex().autodiff();
    autodiff.seed(9);
    let trained = MultiHeadAttentionConfig::new(16, 4)
        .with_dropout(0.1)
        .with_min_float(-1.0e9)
        .init(&autodiff);
    let inference = trained.valid();
    let data = |dims: [usize; 3]| {
        Tensor::<3>::random(dims, Distribution::Normal(0.0, 1.0), &autodiff).into_data()
    };
    let (query, memory) = (data([2, 5, 16]), data([2, 7, 16]));
    let padding = TensorData::from([[false; 7], [false, false, false, false, false, true, true]]);
    let run = |mha: &MultiHeadAttention, device: &Device, ours: bool| -> Vec<f32> {
        let q = Tensor::<3>::from_data(query.clone(), device);
        let m = Tensor::<3>::from_data(memory.clone(), device);
        let p = Tensor::<2, Bool>::from_data(padding.clone(), device);
        device.seed(11);
        let out = if ours {
            attend(mha, q, m.clone(), m, Some(p), None)
        } else {
            mha.forward(MhaInput::new(q, m.clone(), m).mask_pad(p))
                .context
        };
        floats(out)
    };
    // Inference, and training with the device's dropout masks: the same masks, the same outputs
    // at float rounding (attend scales the queries, burn the scores).
    let plain = Device::flex();
    let inferred = run(&inference, &plain, true);
    assert_close(&inferred, &run(&inference, &plain, false));
    let ours = run(&trained, &autodiff, true);
    assert_close(&ours, &run(&trained, &autodiff, false));
    assert_ne!(ours, inferred, "no dropout while training");
    // Padded keys are ignored: changing them changes nothing.
    let mut changed = memory.clone().try_into_vec::<f32>().unwrap();
    changed[(7 + 6) * 16] += 10.0; // image 1, key 6 (padded)
    let m = Tensor::<3>::from_data(TensorData::new(changed, [2, 7, 16]), &plain);
    let q = Tensor::<3>::from_data(query.clone(), &plain);
    let p = Tensor::<2, Bool>::from_data(padding.clone(), &plain);
    assert_eq!(
        floats(attend(&inference, q, m.clone(), m, Some(p), None)),
        inferred
    );
}
