//! The parameters a file is loaded into, by name and shape, without their values.
//!
//! burn initialises a parameter lazily, on its first read; `ModuleSnapshot::collect` reads every
//! one (`val()`), so listing a fresh model's parameters with it draws all of their random initial
//! values, which a load then overwrites. [`targets`] lists the same names and shapes from each
//! parameter's lazy shape, drawing nothing: a load in which every parameter comes from the file
//! draws none of the values it overwrites (about a quarter of `predict`'s time on one image went
//! to them; the few a layer draws while it is built, to derive another value, remain).

use burn::module::{Module, ModuleVisitor, Param, Parameter};
use burn::prelude::*;
use burn::tensor::kind::Basic;

/// One parameter: its burn path (`transformer.encoder.layers.0.linear1.weight`, enum variants left
/// out, as `collect(None, None, true)` names it) and its shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Target {
    /// The parameter's path.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
}

/// Every parameter of `module`, in the order `collect` visits them.
pub fn targets<M: Module>(module: &M) -> Vec<Target> {
    let mut lister = Lister::default();
    module.visit(&mut lister);
    lister.targets
}

#[derive(Default)]
struct Lister {
    path: Vec<String>,
    /// Whether each entered module pushed a name (enum variants do not).
    pushed: Vec<bool>,
    targets: Vec<Target>,
}

impl Lister {
    fn push<const D: usize, K: Basic + 'static>(&mut self, param: &Param<Tensor<D, K>>)
    where
        Tensor<D, K>: Parameter,
    {
        self.targets.push(Target {
            name: self.path.join("."),
            shape: param.lazy_shape().as_slice().to_vec(),
        });
    }
}

impl ModuleVisitor for Lister {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        let named = !container_type.starts_with("Enum:");
        if named {
            self.path.push(name.to_string());
        }
        self.pushed.push(named);
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        if self.pushed.pop() == Some(true) {
            self.path.pop();
        }
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.push(param);
    }

    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<D, Int>>) {
        self.push(param);
    }

    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<D, Bool>>) {
        self.push(param);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DetrPoseConfig;
    use burn::store::ModuleSnapshot;

    /// The names and shapes `collect` gives, in its order, for layouts with an enum (the backbone)
    /// and optional heads; and listing draws nothing from the device generator.
    #[test]
    fn targets_are_collects_names_and_shapes_without_a_draw() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 3);
        let draw = |device: &Device| crate::test_rng::next_draws(device, 8);
        for config in [DetrPoseConfig::tiny(), DetrPoseConfig::tiny_lite()] {
            // The generator after building the model (some layers draw eagerly), with and
            // without the listing in between.
            device.seed(3);
            let _ = config.init(&device);
            let unlisted = draw(&device);
            device.seed(3);
            let model = config.init(&device);
            let listed = targets(&model);
            assert_eq!(draw(&device), unlisted, "listing drew random numbers");
            let collected: Vec<Target> = model
                .collect(None, None, true)
                .into_iter()
                .map(|t| Target {
                    name: t.name.clone(),
                    shape: t.shape.as_slice().to_vec(),
                })
                .collect();
            assert!(collected.len() > 50);
            assert_eq!(listed, collected);
        }
    }
}
