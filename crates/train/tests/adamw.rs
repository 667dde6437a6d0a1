//! The fused AdamW (crates/train/src/adamw.rs) against burn's AdamW, to the bit, and against
//! PyTorch's `torch.optim.AdamW` (tests/data/adamw_reference.json, made by
//! scripts/make_adamw_fixture.py); and an optimizer file written by burn's AdamW resumed by the
//! fused one.

use burn::nn::{Linear, LinearConfig};
use burn::optim::{
    AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, GradientsParams, LearningRate,
    ModuleOptimizer, Optimizer,
};
use burn::prelude::*;
use detr_pose_train::adamw::FusedAdamW;
use serde_json::Value;

fn tensor(values: &[f32]) -> Tensor<1> {
    tensor_on(values, &Device::flex())
}

fn tensor_on(values: &[f32], device: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(values.to_vec(), [values.len()]), device)
}

fn values(t: &Tensor<1>) -> Vec<f32> {
    t.to_data().try_into_vec::<f32>().expect("f32")
}

/// Deterministic values in [-scale, scale), from an integer hash.
fn hashed(n: usize, salt: u64, scale: f32) -> Vec<f32> {
    (0..n as u64)
        .map(|i| {
            let h = (i.wrapping_add(salt << 32)).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
            (h as f32 / (1u64 << 23) as f32 - 1.0) * scale
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The steps both comparisons with burn's AdamW take: the fused optimizer and burn's AdamW (this
/// `epsilon` and decoupled `weight_decay`) each step a tensor of `n` hashed values on `device`
/// four times with the same gradients (1e-9 to 1) and learning rates (changing between steps as
/// the schedule changes them); after each step `compare(step, lr, fused, burn, fused momentum,
/// burn's momentum)`, the step counts checked equal first. Afterwards a clone of the starting
/// tensor must hold its values and the steps must have moved more than half the parameters.
fn step_beside_burn(
    device: &Device,
    n: usize,
    epsilon: f32,
    weight_decay: f32,
    mut compare: impl FnMut(
        usize,
        LearningRate,
        &Tensor<1>,
        &Tensor<1>,
        &AdaptiveMomentumState<1>,
        &AdaptiveMomentumState<1>,
    ),
) {
    let fused = FusedAdamW::new(epsilon, weight_decay);
    let burn = AdamWConfig::new()
        .with_epsilon(epsilon)
        .with_weight_decay(weight_decay)
        .build();
    let start = tensor_on(&hashed(n, 1, 1.0), device);
    let (mut p_fused, mut p_burn) = (start.clone(), start.clone());
    let (mut s_fused, mut s_burn): (Option<AdamWState<1>>, Option<AdamWState<1>>) = (None, None);
    for (step, (scale, lr)) in [(1.0f32, 1e-4), (1e-3, 1e-4), (1e-9, 1e-5), (1e-5, 2e-4)]
        .into_iter()
        .enumerate()
    {
        let grad = tensor_on(&hashed(n, 2 + step as u64, scale), device);
        let lr: LearningRate = lr;
        (p_fused, s_fused) = fused.step(lr, p_fused, grad.clone(), s_fused);
        (p_burn, s_burn) = <AdamW as Optimizer>::step(&burn, lr, p_burn, grad, s_burn);
        let (a, b) = (
            &s_fused.as_ref().expect("state").momentum,
            &s_burn.as_ref().expect("state").momentum,
        );
        assert_eq!(a.time, b.time, "n {n}, step {step}");
        compare(step, lr, &p_fused, &p_burn, a, b);
    }
    assert_eq!(
        bits(&values(&start)),
        bits(&hashed(n, 1, 1.0)),
        "n {n}: the clone of the starting parameter changed"
    );
    let moved = values(&p_fused)
        .iter()
        .zip(hashed(n, 1, 1.0))
        .filter(|(a, b)| a != &b)
        .count();
    assert!(moved > n / 2, "the steps moved {moved} of {n} parameters");
}

/// Steps both optimizers on the same tensor with the same gradients (`step_beside_burn`):
/// parameters, moments and step count identical to the bit after every step. 300 001 elements take the parallel chunks
/// (and a ragged last one), 37 the serial loop; gradients from 1e-9 to 1, lr and the decay
/// changing between steps as the schedule changes them.
#[test]
fn fused_and_composite_updates_are_identical() {
    for (n, epsilon) in [(37, 1e-5), (300_001, 1e-5), (300_001, 1e-8)] {
        step_beside_burn(
            &Device::flex(),
            n,
            epsilon,
            1e-4,
            |step, _, p_fused, p_burn, a, b| {
                assert_eq!(
                    bits(&values(p_fused)),
                    bits(&values(p_burn)),
                    "n {n}, step {step}: parameters"
                );
                assert_eq!(
                    bits(&values(&a.moment_1)),
                    bits(&values(&b.moment_1)),
                    "n {n}, step {step}: first moment"
                );
                assert_eq!(
                    bits(&values(&a.moment_2)),
                    bits(&values(&b.moment_2)),
                    "n {n}, step {step}: second moment"
                );
            },
        );
    }
}

/// Three steps against PyTorch's AdamW (float64) with DETR's epsilon and with burn's, on
/// gradients of 1e-7 to 1e-3: each epsilon's parameters within 1e-5 of the total update's size
/// plus the f32 rounding of three steps (a unit in the last place of the parameter each), and the
/// two epsilons' updates apart by far more than that (the test would catch an epsilon put where
/// PyTorch does not put it).
#[test]
fn updates_match_pytorch_adamw() {
    let doc: Value = serde_json::from_str(include_str!("data/adamw_reference.json")).expect("JSON");
    let floats = |v: &Value| -> Vec<f64> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect()
    };
    let start = floats(&doc["start"]);
    let grads: Vec<Vec<f64>> = doc["grads"]
        .as_array()
        .expect("grads")
        .iter()
        .map(floats)
        .collect();
    let lr = doc["lr"].as_f64().expect("lr");
    let weight_decay = doc["weight_decay"].as_f64().expect("weight decay") as f32;
    let as_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let mut updates = Vec::new();
    for case in doc["cases"].as_array().expect("cases") {
        let epsilon = case["epsilon"].as_f64().expect("epsilon") as f32;
        let adam = FusedAdamW::new(epsilon, weight_decay);
        let mut p = tensor(&as_f32(&start));
        let mut state = None;
        for g in &grads {
            (p, state) = adam.step(lr, p, tensor(&as_f32(g)), state);
        }
        let want = floats(&case["param"]);
        let got = values(&p);
        let update: Vec<f64> = want.iter().zip(&start).map(|(w, s)| w - s).collect();
        let size = update.iter().fold(0.0f64, |m, u| m.max(u.abs()));
        let mut worst = 0.0f64;
        for (&g, &w) in got.iter().zip(&want) {
            let error = (f64::from(g) - w).abs();
            let bound = 1e-5 * size + 3.0 * f64::from(f32::EPSILON) * w.abs();
            assert!(
                error <= bound,
                "epsilon {epsilon:e}: {g} against PyTorch's {w} (updates up to {size:e})"
            );
            worst = worst.max(error);
        }
        println!("epsilon {epsilon:e}: largest update {size:.3e}, largest error {worst:.3e}");
        // Each moment within a few f32 roundings of the sum of its terms' sizes (the first
        // moment's terms have both signs and may cancel).
        let momentum = state.expect("state").momentum;
        let sizes = |power: i32| -> Vec<f64> {
            (0..start.len())
                .map(|i| grads.iter().map(|g| g[i].abs().powi(power)).sum())
                .collect()
        };
        for (name, got, want, size) in [
            (
                "first moment",
                values(&momentum.moment_1),
                floats(&case["moment_1"]),
                sizes(1),
            ),
            (
                "second moment",
                values(&momentum.moment_2),
                floats(&case["moment_2"]),
                sizes(2),
            ),
        ] {
            for ((g, w), size) in got.iter().zip(&want).zip(size) {
                assert!(
                    (f64::from(*g) - w).abs() <= 4.0 * f64::from(f32::EPSILON) * size,
                    "epsilon {epsilon:e}: {name} {g} against PyTorch's {w}"
                );
            }
        }
        updates.push(update);
    }
    let apart = updates[0]
        .iter()
        .zip(&updates[1])
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        apart > 1e-4,
        "the two epsilons' updates differ by only {apart:e}"
    );
}

/// An optimizer file written by burn's AdamW (every run before the fused one) resumes under the
/// fused AdamW: the next step is the one burn's AdamW would have taken, to the bit.
#[test]
fn a_run_saved_by_burns_adamw_resumes_under_the_fused_one() {
    let device = Device::flex().autodiff();
    let config = LinearConfig::new(64, 48);
    let start = config.init(&device);
    let input = Tensor::<2>::from_data(TensorData::new(hashed(5 * 64, 9, 1.0), [5, 64]), &device);
    let grads_of = |model: &Linear| {
        let loss = model.forward(input.clone()).powi_scalar(2).mean();
        GradientsParams::from_grads(loss.backward(), model)
    };
    let burn = || -> ModuleOptimizer { AdamWConfig::new().with_weight_decay(1e-4).init() };
    let mut saved = burn();
    let model = saved.step(1e-3, start.clone(), grads_of(&start));
    let mut burn_goes_on = burn().load_record(saved.to_record());
    let mut fused_goes_on =
        ModuleOptimizer::from(FusedAdamW::new(1e-5, 1e-4)).load_record(saved.to_record());
    let by_burn = burn_goes_on.step(1e-3, model.clone(), grads_of(&model));
    let by_fused = fused_goes_on.step(1e-3, model.clone(), grads_of(&model));
    let weights = |m: &Linear| {
        m.weight
            .val()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32")
    };
    assert_eq!(bits(&weights(&by_fused)), bits(&weights(&by_burn)));
    assert_ne!(
        bits(&weights(&by_fused)),
        bits(&weights(&model)),
        "the step moved nothing"
    );
}

/// On LibTorch (`--features tch`, scripts/test_tch.sh) the step is LibTorch's fused kernel: four
/// steps against burn's AdamW on the same device, with the gradients, rates and both epsilons of
/// the Flex test and a weight decay of 0.1 (its share of a step, 1e-5, far above the tolerance).
/// The two do not agree to the bit: PyTorch's kernel takes the bias corrections in f64, burn in f32,
/// where `1 - 0.999^t` at small `t` is off by up to about 3e-5 relative. So each parameter must
/// agree within 5e-5 of the learning rate (the step's size) plus 4 units in the last place, each
/// moment within 1e-5 relative plus a millionth of its largest value (the sum `beta m + (1 - beta)
/// g` cancels to values far below its terms, where the two roundings differ); and (as on Flex) a
/// clone of the starting parameter keeps its values: the kernel writes in place only what the
/// optimizer alone holds.
#[cfg(feature = "tch")]
#[test]
#[allow(deprecated)] // burn 0.22 deprecates LibTorch, still the practical NVIDIA path (issue 8)
fn libtorch_fused_step_matches_burns_adamw() {
    let ulp = |x: f32| f32::from_bits(x.abs().to_bits() + 1) - x.abs();
    // A runtime check, not a `const` assertion: a build without LibTorch's headers should still
    // compile the file's other tests and fail only this one, saying why.
    if !burn::backend::libtorch::fused_adamw::AVAILABLE {
        panic!("burn-tch built without the kernel");
    }
    for (n, epsilon) in [(37, 1e-5), (300_001, 1e-5), (300_001, 1e-8)] {
        let mut differing = 0;
        step_beside_burn(
            &Device::libtorch(),
            n,
            epsilon,
            0.1,
            |step, lr, p_fused, p_burn, a, b| {
                for (i, (x, y)) in values(p_fused).iter().zip(values(p_burn)).enumerate() {
                    differing += usize::from(x.to_bits() != y.to_bits());
                    assert!(
                        (x - y).abs() <= 4.0 * ulp(y) + 5e-5 * lr as f32,
                        "n {n}, step {step}, parameter {i}: {x} against burn's {y}"
                    );
                }
                for (name, fused_m, burn_m) in [
                    ("first", &a.moment_1, &b.moment_1),
                    ("second", &a.moment_2, &b.moment_2),
                ] {
                    let burn_m = values(burn_m);
                    let largest = burn_m.iter().fold(0f32, |a, y| a.max(y.abs()));
                    for (i, (x, y)) in values(fused_m).iter().zip(burn_m).enumerate() {
                        assert!(
                            (x - y).abs() <= 1e-5 * y.abs() + 1e-6 * largest,
                            "n {n}, step {step}, {name} moment {i}: {x} against burn's {y}"
                        );
                    }
                }
            },
        );
        // LibTorch's kernel ran, not burn's ops (which would agree to the bit).
        assert!(differing > 0, "n {n}: every parameter equal to the bit");
    }
}
