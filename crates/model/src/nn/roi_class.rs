//! The class head's second opinion from the object's pixels (`lite`; config `class_on_pixels`).
//!
//! DETR's class head is a Linear on the decoder output alone. On the `lite` model that output names
//! the wrong class for 8 to 9 % of the test objects whose box the last layer has placed (an end-on or
//! half-hidden bottle called a can: docs/training.md, "Where the objects are lost"): a query
//! holds what cross-attention pooled from stride-16 tokens, and the shape that tells a bottle's neck
//! from a can's rim is finer than that. This head reads the same `grid x grid` lattice of the
//! stride-8 map inside the predicted box as the rotation head on pixels
//! ([`crate::nn::roi_rotation`]; the samples are taken once and shared) and adds a correction to
//! the class logits of every decoder layer:
//!
//! ```text
//! logits = class_embed(hidden) + L2( relu( L_roi(flatten(sample(map_8, box))) + L_query(hidden) ) )
//! ```
//! `L2` starts at zero, so a checkpoint given this head predicts exactly as before until training
//! moves it (a fine-tune starts from the file's model, not from a perturbed one). The box is
//! detached as the rotation head's is. Query selection's proposal scores are left to the encoder's
//! own head: they choose the queries before any box is refined.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::nn::query_selection::zero_linear;

/// Sizes of a [`RoiClassHead`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RoiClassConfig {
    /// Width of one lattice point's samples times the points: `grid^2 * channels` (the rotation
    /// head's sampled vector).
    pub d_sampled: usize,
    /// Width of the decoder output it also reads.
    pub d_model: usize,
    /// Hidden width.
    pub d_hidden: usize,
    /// Class logits: the model's classes plus no object.
    pub d_output: usize,
}

impl RoiClassConfig {
    /// Builds the head with burn's default Linear init and a zero output layer.
    pub fn init(&self, device: &Device) -> RoiClassHead {
        let mut out = LinearConfig::new(self.d_hidden, self.d_output).init(device);
        zero_linear(&mut out);
        RoiClassHead {
            roi_proj: LinearConfig::new(self.d_sampled, self.d_hidden).init(device),
            query_proj: LinearConfig::new(self.d_model, self.d_hidden).init(device),
            out,
        }
    }
}

/// The class-logit correction from sampled stride-8 features plus the decoder output.
#[derive(Module, Debug)]
pub struct RoiClassHead {
    /// `grid^2 * channels -> d_hidden` on the flattened samples (row-major lattice, channels last).
    pub roi_proj: Linear,
    /// `d_model -> d_hidden` on the decoder output.
    pub query_proj: Linear,
    /// `d_hidden -> num_classes + 1`, zero when the head is new.
    pub out: Linear,
}

impl RoiClassHead {
    /// The correction `[batch, queries, num_classes + 1]` to add to the class logits, from the
    /// samples `[batch, queries, grid^2 * channels]` of the queries' boxes
    /// ([`crate::nn::roi_rotation::RoiRotationHead::sample`]) and the decoder output `hidden`
    /// `[batch, queries, d_model]`.
    pub fn forward(&self, sampled: Tensor<3>, hidden: Tensor<3>) -> Tensor<3> {
        let x = relu(self.roi_proj.forward(sampled) + self.query_proj.forward(hidden));
        self.out.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::tensor::Distribution;

    fn config() -> RoiClassConfig {
        RoiClassConfig {
            d_sampled: 18,
            d_model: 4,
            d_hidden: 8,
            d_output: 3,
        }
    }

    #[test]
    fn a_new_head_changes_no_logit_and_still_learns() {
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 5);
        let head = config().init(&device);
        let sampled =
            Tensor::<3>::random([2, 5, 18], Distribution::Default, &device).require_grad();
        let hidden = Tensor::<3>::random([2, 5, 4], Distribution::Default, &device).require_grad();
        let out = head.forward(sampled.clone(), hidden.clone());
        assert_eq!(out.dims(), [2, 5, 3]);
        let magnitude = out.clone().abs().sum().into_scalar::<f32>();
        assert_eq!(
            magnitude, 0.0,
            "a zero output layer: the logits are the file's"
        );
        // The output layer gets a gradient at once (its input is not zero), so the head can move
        // off zero; the layers below it wait for it to, as in any zero-initialised residual.
        let grads = out.sum().backward();
        let out_grad = head
            .out
            .weight
            .grad(&grads)
            .map(|g| g.abs().sum().into_scalar::<f32>())
            .unwrap_or(0.0);
        assert!(out_grad > 0.0, "the output layer learns");
    }

    #[test]
    fn the_correction_reads_the_samples_and_the_query() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 6);
        let mut head = config().init(&device);
        head.out.weight = Param::from_tensor(Tensor::ones([8, 3], &device));
        let sampled = Tensor::<3>::random([1, 2, 18], Distribution::Default, &device);
        let hidden = Tensor::<3>::random([1, 2, 4], Distribution::Default, &device);
        let base = head.forward(sampled.clone(), hidden.clone());
        let other_pixels = head.forward(sampled.clone() * 3.0 + 1.0, hidden.clone());
        let other_query = head.forward(sampled, hidden * 3.0 + 1.0);
        let moved =
            |a: &Tensor<3>, b: &Tensor<3>| (a.clone() - b.clone()).abs().sum().into_scalar::<f32>();
        assert!(moved(&base, &other_pixels) > 1e-3, "pixels move the logits");
        assert!(moved(&base, &other_query) > 1e-3, "the query moves them");
    }
}
