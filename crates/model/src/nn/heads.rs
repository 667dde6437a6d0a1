//! The per-query prediction heads of DETR-POSE-2D: DETR's MLP (facebookresearch/detr `models/detr.py`,
//! `MLP`: Linear layers with ReLU between them) used for the box (4, sigmoid outside), the rotation
//! vector (2, no activation) and the visibility (1, sigmoid outside); the class head is a plain Linear.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Sizes of an [`MlpHead`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MlpHeadConfig {
    /// Input width (the transformer's d_model).
    pub d_input: usize,
    /// Hidden width (DETR: d_model).
    pub d_hidden: usize,
    /// Output width: 4 for boxes, 2 for the rotation vector, 1 for visibility.
    pub d_output: usize,
    /// Linear layers (3 in DETR and the paper).
    pub num_layers: usize,
}

impl MlpHeadConfig {
    /// Three layers `d_input -> d_input -> d_input -> d_output`, as DETR's `bbox_embed`.
    pub fn three_layers(d_input: usize, d_output: usize) -> Self {
        Self {
            d_input,
            d_hidden: d_input,
            d_output,
            num_layers: 3,
        }
    }

    /// Two layers `d_input -> d_input -> d_output` (the heads on pixels' scorers).
    pub fn two_layers(d_input: usize, d_output: usize) -> Self {
        Self {
            d_input,
            d_hidden: d_input,
            d_output,
            num_layers: 2,
        }
    }

    /// Builds the head with burn's default Linear init.
    pub fn init(&self, device: &Device) -> MlpHead {
        let layers = (0..self.num_layers)
            .map(|i| {
                let d_in = if i == 0 { self.d_input } else { self.d_hidden };
                let d_out = if i + 1 == self.num_layers {
                    self.d_output
                } else {
                    self.d_hidden
                };
                LinearConfig::new(d_in, d_out).init(device)
            })
            .collect();
        MlpHead { layers }
    }
}

/// A stack of Linear layers with ReLU between them (none after the last).
#[derive(Module, Debug)]
pub struct MlpHead {
    /// The layers, input first (checkpoint names `layers.0`, `layers.1`, ...).
    pub layers: Vec<Linear>,
}

impl MlpHead {
    /// `[.., d_input]` -> `[.., d_output]` (e.g. `[batch, queries, d_input]`).
    pub fn forward<const D: usize>(&self, mut x: Tensor<D>) -> Tensor<D> {
        let last = self.layers.len().saturating_sub(1);
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;

    #[test]
    fn relu_between_layers_not_after() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let mut head = MlpHeadConfig {
            d_input: 1,
            d_hidden: 1,
            d_output: 1,
            num_layers: 2,
        }
        .init(&device);
        // y = 1 * relu(-1 * x + 0) - 3: for x = -2 -> 2 - 3 = -1 (negative: no ReLU after the last).
        let set = |w: f32, b: f32, layer: &mut Linear| {
            layer.weight = Param::from_tensor(Tensor::from_floats([[w]], &device));
            layer.bias = Some(Param::from_tensor(Tensor::from_floats([b], &device)));
        };
        set(-1.0, 0.0, &mut head.layers[0]);
        set(1.0, -3.0, &mut head.layers[1]);
        let x = Tensor::<3>::from_floats([[[-2.0], [5.0]]], &device);
        let y: Vec<f32> = head.forward(x).into_data().try_to_vec().expect("f32");
        assert_eq!(y, vec![-1.0, -3.0]);
    }
}
