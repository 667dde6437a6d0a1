//! The optimiser as DETR sets it up (facebookresearch/detr `main.py`): AdamW with two parameter groups —
//! the backbone at `lr_backbone`, the rest at `lr` —, conv1 and layer1 of the backbone frozen, every frozen
//! batch norm fixed, the gradient clipped to a global norm of 0.1 and the learning rate dropped by 10x
//! after `lr_drop` epochs (StepLR).
//!
//! Differences from DETR: burn's own clipping clips each tensor on its own, so the global-norm clipping
//! of `torch.nn.utils.clip_grad_norm_` (one norm over all gradients) is written here ([`clip_global_norm`]).
//! AdamW's epsilon defaults to burn's 1e-5, not PyTorch's 1e-8 (which DETR keeps): every shipped
//! checkpoint was trained with it; `train --adam-epsilon 1e-8` is DETR's ([`OptimizerSettings::adam_epsilon`]).
//! The update itself is [`crate::adamw::FusedAdamW`]: burn's AdamW to the bit, in one pass on a CPU.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use detr_pose_model::nn::detr::DetrPose;

use crate::adamw::FusedAdamW;
use serde::{Deserialize, Serialize};

/// Optimiser and schedule settings; `Default` is DETR's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimizerSettings {
    /// Learning rate of the transformer and heads (DETR 1e-4).
    pub lr: f64,
    /// Learning rate of the backbone, layer2..layer4 (DETR 1e-5; 0 freezes the whole backbone).
    pub lr_backbone: f64,
    /// AdamW decoupled weight decay (DETR 1e-4).
    pub weight_decay: f32,
    /// AdamW's epsilon, added to the root of the second moment: burn's default 1e-5, with which
    /// every run before this field trained (their config files lack it and read 1e-5); DETR's
    /// (PyTorch's) is 1e-8. With the gradient clipped to a global norm of 0.1, a parameter's
    /// gradient is often below 1e-5, where the larger epsilon shortens its steps.
    #[serde(default = "burn_adam_epsilon")]
    pub adam_epsilon: f32,
    /// Global gradient-norm bound (DETR 0.1; 0 = no clipping).
    pub clip_max_norm: f32,
    /// Epochs between learning-rate drops (DETR 200).
    pub lr_drop: usize,
    /// Factor of each drop (StepLR's gamma, 0.1).
    pub gamma: f64,
    /// The only parts trained (`train --train-only`); empty = every part DETR trains. Every other
    /// part is frozen: no gradient, and its dropout off, so the trained parts learn on the features
    /// inference computes (a phase of its own for a new head on a trained network).
    pub train_only: Vec<ModelPart>,
}

/// A part of the model that `train --train-only` can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelPart {
    /// The backbone (its stem and first blocks stay frozen as always).
    Backbone,
    /// The input projections, the query content and selection, the encoder and decoder, and the
    /// denoising label embedding: everything between the backbone and the heads.
    Transformer,
    /// The class head of the decoder output (with the class head on pixels, when the config has it).
    Class,
    /// The box head of the decoder output.
    Box,
    /// The rotation head (the MLP, or the head on the object's pixels).
    Rotation,
    /// The polarity head (config `polarity_head`).
    Polarity,
    /// The visibility head.
    Visibility,
}

impl ModelPart {
    /// Every part, in the model's order.
    pub const ALL: [ModelPart; 7] = [
        ModelPart::Backbone,
        ModelPart::Transformer,
        ModelPart::Class,
        ModelPart::Box,
        ModelPart::Rotation,
        ModelPart::Polarity,
        ModelPart::Visibility,
    ];

    /// The name `--train-only` takes.
    pub fn name(self) -> &'static str {
        match self {
            ModelPart::Backbone => "backbone",
            ModelPart::Transformer => "transformer",
            ModelPart::Class => "class",
            ModelPart::Box => "box",
            ModelPart::Rotation => "rotation",
            ModelPart::Polarity => "polarity",
            ModelPart::Visibility => "visibility",
        }
    }
}

impl Default for OptimizerSettings {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            lr_backbone: 1e-5,
            weight_decay: 1e-4,
            adam_epsilon: burn_adam_epsilon(),
            clip_max_norm: 0.1,
            lr_drop: 200,
            gamma: 0.1,
            train_only: Vec::new(),
        }
    }
}

impl OptimizerSettings {
    /// StepLR: the base rates multiplied by `gamma^(epoch / lr_drop)`; returns (lr, lr_backbone).
    pub fn rates_at(&self, epoch: usize) -> (f64, f64) {
        let drops = epoch / self.lr_drop.max(1);
        let factor = self.gamma.powi(drops as i32);
        (self.lr * factor, self.lr_backbone * factor)
    }

    /// AdamW with DETR's betas (PyTorch's defaults), this epsilon and weight decay.
    pub fn optimizer(&self) -> ModuleOptimizer {
        ModuleOptimizer::from(FusedAdamW::new(self.adam_epsilon, self.weight_decay))
    }
}

/// burn's `AdamWConfig` default epsilon, the one every run before `adam_epsilon` used.
fn burn_adam_epsilon() -> f32 {
    1e-5
}

/// Marks the parameters DETR never trains as not requiring gradients: the backbone's stem and first
/// stage (ResNet: conv1 and layer1, as `train_backbone` keeps only layer2..layer4; EfficientNet-Lite:
/// the stem and the blocks up to stride 4), and with `lr_backbone == 0` the whole backbone.
/// Frozen batch norms are already fixed by the model.
pub fn freeze_untrained(model: DetrPose, lr_backbone: f64) -> DetrPose {
    let mut model = model;
    if lr_backbone <= 0.0 {
        model.backbone = model.backbone.no_grad();
        return model;
    }
    model.backbone = model.backbone.freeze_early_layers();
    model
}

/// With `parts` non-empty, freezes every part of the model it does not name ([`Module::freeze`]: no
/// gradient and no dropout); the named parts keep what [`freeze_untrained`] left them. Refuses a
/// part the model does not have (a polarity head the config lacks, say), naming it.
pub fn train_only(model: DetrPose, parts: &[ModelPart]) -> Result<DetrPose, String> {
    if parts.is_empty() {
        return Ok(model);
    }
    let has = |part: ModelPart| match part {
        ModelPart::Rotation => model.rotation_head.is_some() || model.rotation_roi.is_some(),
        ModelPart::Polarity => model.polarity_head.is_some(),
        ModelPart::Visibility => model.visibility_head.is_some(),
        _ => true,
    };
    if let Some(missing) = parts.iter().find(|part| !has(**part)) {
        return Err(format!(
            "the model has no {} head to train (the config lacks it)",
            missing.name()
        ));
    }
    let frozen = |part: ModelPart| !parts.contains(&part);
    let mut m = model;
    if frozen(ModelPart::Backbone) {
        m.backbone = m.backbone.freeze();
    }
    if frozen(ModelPart::Transformer) {
        m.input_proj = m.input_proj.freeze();
        m.input_proj_stride16 = m.input_proj_stride16.map(Module::freeze);
        m.query_embed = m.query_embed.freeze();
        m.query_selection = m.query_selection.map(Module::freeze);
        m.transformer = m.transformer.freeze();
        m.denoising_labels = m.denoising_labels.map(Module::freeze);
        m.deformable_fine = m.deformable_fine.map(Module::freeze);
    }
    if frozen(ModelPart::Class) {
        m.class_embed = m.class_embed.freeze();
        m.class_roi = m.class_roi.map(Module::freeze);
    }
    if frozen(ModelPart::Box) {
        m.bbox_embed = m.bbox_embed.freeze();
    }
    if frozen(ModelPart::Rotation) {
        m.rotation_head = m.rotation_head.map(Module::freeze);
        m.rotation_roi = m.rotation_roi.map(Module::freeze);
        m.axis_lattice = m.axis_lattice.map(Module::freeze);
    }
    if frozen(ModelPart::Polarity) {
        m.polarity_head = m.polarity_head.map(Module::freeze);
    }
    if frozen(ModelPart::Visibility) {
        m.visibility_head = m.visibility_head.map(Module::freeze);
    }
    Ok(m)
}

/// The gradients of one step split into DETR's two parameter groups.
pub struct GroupedGradients {
    /// Backbone parameters (trained at `lr_backbone`).
    pub backbone: GradientsParams,
    /// Everything else (trained at `lr`).
    pub rest: GradientsParams,
}

impl GroupedGradients {
    /// Splits the raw gradients of `loss.backward()`.
    pub fn split(grads: burn::tensor::Gradients, model: &DetrPose) -> Self {
        let mut grads = grads;
        let backbone = GradientsParams::from_module(&mut grads, &model.backbone);
        let rest = GradientsParams::from_grads(grads, model);
        Self { backbone, rest }
    }
}

impl GroupedGradients {
    /// The sum of two steps' (or two replicas') gradients, parameter by parameter (`model`: any copy
    /// of the model with the same parameter ids).
    pub fn add(mut self, mut other: GroupedGradients, model: &DetrPose) -> GroupedGradients {
        let mut visitor = SumVisitor {
            into: [&mut self.backbone, &mut self.rest],
            from: [&mut other.backbone, &mut other.rest],
        };
        model.visit(&mut visitor);
        self
    }
}

/// Visits every float parameter: moves its gradient from `from` into `into`, adding it to the one there.
struct SumVisitor<'a> {
    into: [&'a mut GradientsParams; 2],
    from: [&'a mut GradientsParams; 2],
}

impl ModuleVisitor for SumVisitor<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        for (into, from) in self.into.iter_mut().zip(self.from.iter_mut()) {
            let Some(grad) = from.remove::<D>(param.id) else {
                continue;
            };
            let sum = match into.remove::<D>(param.id) {
                Some(mine) => mine + grad,
                None => grad,
            };
            into.register(param.id, sum);
        }
    }
}

/// Visits every float parameter: sums the squared gradient norms (first pass) or scales the gradients
/// (second pass).
struct NormVisitor<'a> {
    groups: [&'a mut GradientsParams; 2],
    sum_squares: f64,
    scale: Option<f32>,
}

impl ModuleVisitor for NormVisitor<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        for group in self.groups.iter_mut() {
            let Some(grad) = group.remove::<D>(param.id) else {
                continue;
            };
            match self.scale {
                None => {
                    let sum: f32 = grad.clone().powi_scalar(2).sum().into_scalar();
                    self.sum_squares += f64::from(sum);
                    group.register(param.id, grad);
                }
                Some(scale) => group.register(param.id, grad * scale),
            }
        }
    }
}

/// Clips the gradients of both groups to a global L2 norm of at most `max_norm`, as
/// `clip_grad_norm_(model.parameters(), max_norm)`: scale = max_norm / (norm + 1e-6) when norm exceeds
/// it. Returns the norm before clipping.
pub fn clip_global_norm(model: &DetrPose, grads: &mut GroupedGradients, max_norm: f32) -> f32 {
    let mut visitor = NormVisitor {
        groups: [&mut grads.backbone, &mut grads.rest],
        sum_squares: 0.0,
        scale: None,
    };
    model.visit(&mut visitor);
    let norm = visitor.sum_squares.sqrt() as f32;
    if max_norm > 0.0 && norm > max_norm {
        visitor.scale = Some(max_norm / (norm + 1e-6));
        model.visit(&mut visitor);
    }
    norm
}

/// One optimiser step over both groups.
pub fn step(
    optimizer: &mut ModuleOptimizer,
    model: DetrPose,
    grads: GroupedGradients,
    lr: f64,
    lr_backbone: f64,
) -> DetrPose {
    let model = if grads.backbone.is_empty() {
        model
    } else {
        optimizer.step(lr_backbone, model, grads.backbone)
    };
    optimizer.step(lr, model, grads.rest)
}

/// How many scalars of `module`'s float parameters are trained (require a gradient; on an autodiff
/// device, after [`freeze_untrained`]) and how many there are: what `bench_step` prints beside
/// scripts/bench_train_step.py's count, so that both sides of the benchmark train the same backbone.
pub fn trained_scalars<M: Module>(module: &M) -> (usize, usize) {
    #[derive(Default)]
    struct Count {
        trained: usize,
        all: usize,
    }
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let tensor = param.val();
            let scalars = tensor.shape().num_elements();
            self.all += scalars;
            if tensor.is_require_grad() {
                self.trained += scalars;
            }
        }
    }
    let mut count = Count::default();
    module.visit(&mut count);
    (count.trained, count.all)
}

/// The ids of every float parameter in visiting order (saved with a checkpoint so a resumed run can give
/// the reloaded parameters the ids the optimiser state is keyed by).
pub fn parameter_ids(model: &DetrPose) -> Vec<u64> {
    struct Ids(Vec<u64>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id.val());
        }
    }
    let mut ids = Ids(Vec::new());
    model.visit(&mut ids);
    ids.0
}

/// Gives the float parameters of `model` the ids `ids` (in visiting order), keeping values and
/// `require_grad`. Returns None when the counts differ (another architecture).
pub fn assign_parameter_ids(model: DetrPose, ids: &[u64]) -> Option<DetrPose> {
    struct Assign<'a> {
        ids: &'a [u64],
        next: usize,
    }
    impl ModuleMapper for Assign<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let id = self.ids.get(self.next).copied();
            self.next += 1;
            match id {
                Some(id) => {
                    let require_grad = param.is_require_grad();
                    Param::initialized(ParamId::from(id), param.val())
                        .set_require_grad(require_grad)
                }
                None => param,
            }
        }
    }
    if parameter_ids(&model).len() != ids.len() {
        return None;
    }
    let mut mapper = Assign { ids, next: 0 };
    Some(model.map(&mut mapper))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_lr_drops_by_gamma_every_lr_drop_epochs() {
        let settings = OptimizerSettings {
            lr_drop: 3,
            ..Default::default()
        };
        assert_eq!(settings.rates_at(0), (1e-4, 1e-5));
        assert_eq!(settings.rates_at(2), (1e-4, 1e-5));
        let (lr, lr_backbone) = settings.rates_at(3);
        assert!((lr - 1e-5).abs() < 1e-12 && (lr_backbone - 1e-6).abs() < 1e-13);
        let (lr, _) = settings.rates_at(7);
        assert!((lr - 1e-6).abs() < 1e-13);
    }

    /// The backbone scalars DETR's `train_backbone` rule trains (ResNet: every stage but the stem and
    /// the first; EfficientNet-Lite: the blocks past stride 4; no batch norm), as Hugging Face's DETR
    /// counts them with the rule applied by hand
    /// (scripts/bench_train_step.py prints 123648 of 127472 for `tiny`, 2904816 of 2919392 for
    /// `lite`; this side holds the frozen batch norms as parameters too, so its totals are larger).
    #[test]
    fn freeze_untrained_trains_the_backbone_detr_trains() {
        let device = Device::flex().autodiff();
        let cases = [
            (detr_pose_model::config::DetrPoseConfig::tiny(), 123_648),
            (detr_pose_model::config::DetrPoseConfig::lite(), 2_904_816),
        ];
        for (config, expected) in cases {
            let model = freeze_untrained(config.init(&device), 1e-5);
            let (trained, all) = trained_scalars(&model.backbone);
            assert_eq!(trained, expected);
            assert!(all > trained, "the stem and the batch norms stay frozen");
            let frozen = freeze_untrained(config.init(&device), 0.0);
            assert_eq!(
                trained_scalars(&frozen.backbone).0,
                0,
                "lr_backbone 0 trains none"
            );
        }
    }
}
