//! AdamW with its per-parameter update fused into one pass over the parameter's memory on the Flex
//! (CPU) backend; burn's AdamW on every other device.
//!
//! burn's AdamW (burn-optim `adamw.rs`) writes each parameter's update as about fourteen tensor
//! ops (two moments, their bias corrections, the square root, the quotient, the decay, the step),
//! each a pass over the parameter's size and several a fresh buffer. On a CPU those passes are
//! memory-bound: the `r50` step's 41M parameters spent 0.14-0.19 s a step there (docs/benchmarks.md,
//! "AdamW in one pass"), a tenth of the step. Here the same update runs as one loop over
//! `(p, g, m, v)`, element by element, in parallel over chunks:
//!
//! - `m = m * b1 + g * (1 - b1)`, `v = v * b2 + (g * g) * (1 - b2)` (the first step: `m = g * (1 - b1)`,
//!   `v = (g * g) * (1 - b2)`);
//! - `delta = (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`;
//! - `p = p * (1 - lr * wd) - delta * lr`,
//!
//! in f32 with the same operations in the same order as burn's ops, so the results are identical
//! to the bit to burn's AdamW (`fused_and_composite_updates_are_identical` in tests/adamw.rs) and
//! do not depend on the thread count. The state is burn's [`AdamWState`], so a checkpoint's
//! optimizer file is the same either way and a run resumes across the change.
//!
//! On LibTorch (cargo feature `tch`) the step is LibTorch's own fused kernel, `at::_fused_adamw_`
//! (vendor/burn-tch, `fused_adamw::step`), the one `torch.optim.AdamW(fused=True)` runs: one pass
//! per parameter instead of burn's fifteen LibTorch calls. It computes the bias corrections in f64
//! (burn in f32, where `1 - 0.999^t` at small `t` is off by up to about 3e-5 relative) and divides
//! by `sqrt(1 - beta2^t)` after the square root, so it agrees with burn's AdamW within a few 1e-5
//! of the step's size, not to the bit (`libtorch_fused_step_matches_burns_adamw` in tests/adamw.rs).
//!
//! Differences from burn's AdamW: no AMSGrad and no cautious weight decay (DETR uses neither);
//! the fused paths need f32 tensors on Flex or LibTorch, anything else takes burn's ops.

use burn::optim::{AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, Optimizer};
use burn::prelude::*;
use burn::tensor::DType;
use rayon::prelude::*;

/// Elements per parallel chunk of the fused loop; shorter tensors run on the calling thread.
const CHUNK: usize = 16 * 1024;

/// AdamW as DETR sets it up (decoupled weight decay, no AMSGrad), fused on Flex.
#[derive(Clone)]
pub struct FusedAdamW {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
    /// burn's AdamW with the same settings: the update on devices the fused loop does not serve.
    composite: AdamW,
}

impl FusedAdamW {
    /// AdamW with betas 0.9 / 0.999 (PyTorch's and burn's), this `epsilon` and decoupled
    /// `weight_decay`.
    pub fn new(epsilon: f32, weight_decay: f32) -> Self {
        let config = AdamWConfig::new()
            .with_epsilon(epsilon)
            .with_weight_decay(weight_decay);
        Self {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon,
            weight_decay,
            composite: config.build(),
        }
    }

    /// The fused loop serves f32 tensors on Flex (host memory, read and rebuilt without copies).
    fn fuses<const D: usize>(
        &self,
        tensor: &Tensor<D>,
        grad: &Tensor<D>,
        state: &Option<AdamWState<D>>,
    ) -> bool {
        let host = Device::flex();
        all_f32_on(tensor, grad, state, |device| *device == host)
    }
}

/// Whether the parameter, its gradient and its moments (if any, and no AMSGrad's) are f32 tensors
/// on devices `accepted` takes: the condition of both fused paths, each with its devices.
fn all_f32_on<const D: usize>(
    tensor: &Tensor<D>,
    grad: &Tensor<D>,
    state: &Option<AdamWState<D>>,
    accepted: impl Fn(&Device) -> bool,
) -> bool {
    let f32_on = |t: &Tensor<D>| accepted(&t.device()) && t.dtype() == DType::F32;
    f32_on(tensor)
        && f32_on(grad)
        && state.as_ref().is_none_or(|s| {
            s.momentum.max_moment_2.is_none()
                && f32_on(&s.momentum.moment_1)
                && f32_on(&s.momentum.moment_2)
        })
}

/// Whether LibTorch's fused kernel serves this step: f32 tensors on a LibTorch device, no AMSGrad
/// state, and a burn-tch build with the kernel.
#[cfg(feature = "tch")]
#[allow(deprecated)] // burn 0.22 deprecates LibTorch, still the practical NVIDIA path (issue 8)
fn on_libtorch<const D: usize>(
    tensor: &Tensor<D>,
    grad: &Tensor<D>,
    state: &Option<AdamWState<D>>,
) -> bool {
    use burn::backend::DispatchDevice;
    burn::backend::libtorch::fused_adamw::AVAILABLE
        && all_f32_on(tensor, grad, state, |device| {
            matches!(device.as_dispatch(), DispatchDevice::LibTorch(_))
        })
}

#[cfg(feature = "tch")]
impl FusedAdamW {
    /// One step through `at::_fused_adamw_` (see the module's docs); the state stays burn's.
    #[allow(deprecated)] // burn 0.22 deprecates LibTorch, still the practical NVIDIA path (issue 8)
    fn step_on_libtorch<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamWState<D>>,
    ) -> (Tensor<D>, Option<AdamWState<D>>) {
        use burn::backend::LibTorch;
        use burn::backend::libtorch::fused_adamw;
        let primitive = |t: Tensor<D>| {
            t.try_into_primitive::<LibTorch>()
                .expect("on_libtorch checked the device")
        };
        let (time, moments) = match state {
            Some(s) => (
                s.momentum.time + 1,
                Some((
                    primitive(s.momentum.moment_1),
                    primitive(s.momentum.moment_2),
                )),
            ),
            None => (1, None),
        };
        let grad = primitive(grad);
        let (p, m, v) = fused_adamw::step(
            primitive(tensor),
            &grad,
            moments,
            time,
            lr,
            (f64::from(self.beta_1), f64::from(self.beta_2)),
            f64::from(self.weight_decay),
            f64::from(self.epsilon),
        );
        let tensor = |t| Tensor::<D>::from_primitive::<LibTorch>(t);
        let momentum = AdaptiveMomentumState::new(time, tensor(m), tensor(v));
        (tensor(p), Some(AdamWState::new(momentum)))
    }
}

/// The scalars of one step, converted to f32 where burn's ops convert them.
#[derive(Clone, Copy)]
struct StepScalars {
    beta_1: f32,
    beta_2: f32,
    factor_1: f32,
    factor_2: f32,
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    decay: f32,
    lr: f32,
}

impl StepScalars {
    /// Burn's AdamW computes the bias corrections in f32 and `1 - lr * wd` in f64.
    fn new(adam: &FusedAdamW, lr: LearningRate, time: usize) -> Self {
        let t = time as i32;
        Self {
            beta_1: adam.beta_1,
            beta_2: adam.beta_2,
            factor_1: 1.0 - adam.beta_1,
            factor_2: 1.0 - adam.beta_2,
            correction_1: 1f32 - adam.beta_1.powi(t),
            correction_2: 1f32 - adam.beta_2.powi(t),
            epsilon: adam.epsilon,
            decay: (1.0 - lr * adam.weight_decay as f64) as f32,
            lr: lr as f32,
        }
    }

    /// One element's update; `first`: no moments yet (they start from the gradient alone).
    #[inline(always)]
    fn update(&self, p: &mut f32, g: f32, m: &mut f32, v: &mut f32, first: bool) {
        if first {
            *m = g * self.factor_1;
            *v = (g * g) * self.factor_2;
        } else {
            *m = *m * self.beta_1 + g * self.factor_1;
            *v = *v * self.beta_2 + (g * g) * self.factor_2;
        }
        let delta = (*m / self.correction_1) / ((*v / self.correction_2).sqrt() + self.epsilon);
        *p = *p * self.decay - delta * self.lr;
    }
}

/// Runs `update` over the four slices, in parallel chunks for long ones.
fn update_all(s: StepScalars, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], first: bool) {
    let serial = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            s.update(p, g, m, v, first);
        }
    };
    if p.len() < 4 * CHUNK || rayon::current_num_threads() < 2 {
        serial(p, g, m, v);
        return;
    }
    p.par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK))
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .for_each(|(((p, g), m), v)| serial(p, g, m, v));
}

/// A tensor's values (without a copy when the tensor holds its buffer alone).
fn host_values<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor's data is f32")
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        #[cfg(feature = "tch")]
        if on_libtorch(&tensor, &grad, &state) {
            return self.step_on_libtorch(lr, tensor, grad, state);
        }
        if !self.fuses(&tensor, &grad, &state) {
            return self.composite.step(lr, tensor, grad, state);
        }
        let device = tensor.device();
        let shape = tensor.shape();
        let n = shape.num_elements();
        let mut p = host_values(tensor);
        let g = host_values(grad);
        let (time, mut m, mut v, first) = match state {
            Some(s) => (
                s.momentum.time + 1,
                host_values(s.momentum.moment_1),
                host_values(s.momentum.moment_2),
                false,
            ),
            None => (1, vec![0.0; n], vec![0.0; n], true),
        };
        update_all(
            StepScalars::new(self, lr, time),
            &mut p,
            &g,
            &mut m,
            &mut v,
            first,
        );
        let rebuilt = |values: Vec<f32>| {
            Tensor::<D>::from_data(TensorData::new(values, shape.clone()), &device)
        };
        let momentum = AdaptiveMomentumState::new(time, rebuilt(m), rebuilt(v));
        (rebuilt(p), Some(AdamWState::new(momentum)))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <AdamW as Optimizer>::to_device(state, device)
    }
}
