//! Heading as axis + polarity (`lite`; config `polarity_head`): which end of the predicted long axis
//! is the object's head (a bottle's neck), read from the pixels at the two ends.
//!
//! A rotation head that regresses a 360-degree heading as one vector must, for an object whose two
//! ends look alike at its resolution, average two opposite answers, and a bottle turned end for end
//! costs the most its loss can charge. 3-D detectors split the two questions: SECOND's direction
//! classifier and OHDet's head/tail classification pair a 180-degree-periodic axis with a separate
//! decision of its sign. Here the rotation head ([`crate::nn::roi_rotation`]) learns the axis only
//! (its loss takes the better of `+r` and `-r` for every class, `crate::loss::criterion`), and this
//! head decides the sign:
//!
//! ```text
//! u = a / |a|                                        the predicted axis (detached), unit
//! t = min(w / 2 |u_x|, h / 2 |u_y|)                  half the box's extent along u, pixels
//! P_s = { c + s u t alpha + s u_perp t beta }         alpha in ALONG, beta in ACROSS, s = +1 / -1
//! g(P, h) = L3(relu(L2(relu(L_end(sample(map_8, P)) + L_query(h)))))
//! polarity = g(P_+, h) - g(P_-, h)                    > 0: the head is at the +u end
//! ```
//!
//! `u_perp` is `u` turned a right angle with the end's sign (`s u_perp` turns with `s u`), so each
//! end's lattice is laid out the same way seen from the centre looking out. Then the set of points of
//! the `+u` end for the axis `-a` is the `-u` end's for `a`, point for point, and the logit is exactly
//! antisymmetric: `polarity(-a) = -polarity(a)`. The network's output direction is the axis with the
//! sign the logit chose, `a * sign(polarity)`, so every later stage (matcher, post-processing,
//! evaluation, mirrors) sees one heading as before; `sigmoid(|polarity|)` is the confidence of that
//! sign (meaningful for classes with a direction).

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::nn::heads::{MlpHead, MlpHeadConfig};
use crate::nn::query_selection::zero_last_layer;
use crate::nn::roi_rotation::{RoiMap, SamplePlan, detached_host};

/// Where each end's samples lie along the axis, as fractions of the half-extent `t` from the centre:
/// the outer half of the object, where a bottle's neck and base differ.
pub const ALONG: [f32; 3] = [0.55, 0.75, 0.95];

/// Where they lie across it, as fractions of `t` (a bottle is about a third as wide as long).
pub const ACROSS: [f32; 3] = [-0.15, 0.0, 0.15];

/// Samples per end.
pub const POINTS_PER_END: usize = ALONG.len() * ACROSS.len();

/// Sizes of a [`PolarityHead`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolarityConfig {
    /// Channels of the sampled map (EfficientNet-Lite0's stride-8 map: 40).
    pub channels: usize,
    /// Width of the decoder output it also reads.
    pub d_model: usize,
    /// Hidden width of the end scorer.
    pub d_hidden: usize,
}

impl PolarityConfig {
    /// Builds the head with burn's default Linear init but for the end scorer's last layer, which
    /// starts at zero: a fresh head's logit is 0, so the network first reports the rotation head's
    /// own direction (what a checkpoint trained without this head learnt) and the head learns
    /// where to turn it (the same start as query selection's box refinement).
    pub fn init(&self, device: &Device) -> PolarityHead {
        let mut mlp = MlpHeadConfig::two_layers(self.d_hidden, 1).init(device);
        zero_last_layer(&mut mlp);
        PolarityHead {
            end_proj: LinearConfig::new(POINTS_PER_END * self.channels, self.d_hidden).init(device),
            query_proj: LinearConfig::new(self.d_model, self.d_hidden).init(device),
            mlp,
        }
    }
}

/// Scores the two ends of each query's predicted axis; their difference is the polarity logit.
#[derive(Module, Debug)]
pub struct PolarityHead {
    /// `POINTS_PER_END * channels -> d_hidden` on one end's flattened samples.
    pub end_proj: Linear,
    /// `d_model -> d_hidden` on the decoder output.
    pub query_proj: Linear,
    /// `d_hidden -> d_hidden -> 1`, ReLU between: one end's score.
    pub mlp: MlpHead,
}

/// The frame of the axis `axis` (any length; a zero or non-finite one counts as pointing right)
/// through the box `(cx, cy, w, h)` in [0, 1] of an unpadded input `valid_px` (width, height) in
/// pixels: the box centre in pixels, the unit axis `u`, and `t`, half the box's extent along `u`
/// (where the line through the centre along `u` leaves the box), in pixels.
pub fn axis_frame(bx: &[f32], axis: [f32; 2], valid_px: (f32, f32)) -> ([f32; 2], [f32; 2], f32) {
    let (valid_w, valid_h) = valid_px;
    let centre = [bx[0] * valid_w, bx[1] * valid_h];
    let half = [0.5 * bx[2] * valid_w, 0.5 * bx[3] * valid_h];
    let length = axis[0].hypot(axis[1]);
    let u = if length > 0.0 && length.is_finite() {
        [axis[0] / length, axis[1] / length]
    } else {
        [1.0, 0.0]
    };
    let reach = |half: f32, component: f32| {
        if component.abs() > 1e-6 {
            half / component.abs()
        } else {
            f32::INFINITY
        }
    };
    (centre, u, reach(half[0], u[0]).min(reach(half[1], u[1])))
}

/// The points, in pixels of image `b`'s unpadded input, of both ends of the axis `axis` through
/// the box `bx` ([`axis_frame`]'s arguments): the `+axis` end's [`POINTS_PER_END`] points, then the
/// `-axis` end's, each end's in (along, across) row-major order.
pub fn end_points(bx: &[f32], axis: [f32; 2], valid_px: (f32, f32)) -> Vec<[f32; 2]> {
    let (centre, u, t) = axis_frame(bx, axis, valid_px);
    let mut points = Vec::with_capacity(2 * POINTS_PER_END);
    for s in [1.0f32, -1.0] {
        let d = [s * u[0], s * u[1]];
        let perp = [-d[1], d[0]];
        for alpha in ALONG {
            for beta in ACROSS {
                points.push([
                    centre[0] + t * (alpha * d[0] + beta * perp[0]),
                    centre[1] + t * (alpha * d[1] + beta * perp[1]),
                ]);
            }
        }
    }
    points
}

impl PolarityHead {
    /// Polarity logits `[batch, queries, 1]` for boxes `[batch, queries, 4]` (cx, cy, w, h in [0, 1])
    /// and axes `[batch, queries, 2]` (both detached here: they only place the samples) and the
    /// decoder output `hidden` `[batch, queries, d_model]`; > 0 means the head is at the `+axis` end.
    pub fn forward(
        &self,
        map: &RoiMap,
        boxes: &Tensor<3>,
        axis: &Tensor<3>,
        hidden: Tensor<3>,
    ) -> Tensor<3> {
        let [batch, queries, _] = boxes.dims();
        let (boxes_host, axis_host) = (detached_host(boxes), detached_host(axis));
        let points = 2 * POINTS_PER_END;
        let plan = SamplePlan::per_query(map, queries, points, |b, i| {
            let a = [axis_host[2 * i], axis_host[2 * i + 1]];
            end_points(&boxes_host[4 * i..4 * i + 4], a, map.valid_px[b])
        });
        let channels = map.rows.dims()[1];
        // [batch, queries, 2 ends, POINTS_PER_END * channels]
        let ends = plan.gather(map, batch, queries, points).reshape([
            batch,
            queries,
            2,
            POINTS_PER_END * channels,
        ]);
        let query = self.query_proj.forward(hidden).unsqueeze_dim::<4>(2); // [batch, queries, 1, h]
        let score = self.mlp.forward(relu(self.end_proj.forward(ends) + query)); // [batch, queries, 2, 1]
        let plus = score.clone().slice([0..batch, 0..queries, 0..1, 0..1]);
        let minus = score.slice([0..batch, 0..queries, 1..2, 0..1]);
        (plus - minus).reshape([batch, queries, 1])
    }
}

/// `axis * sign(polarity)` (the sign detached; a zero logit keeps the axis as it is): the heading
/// the network reports, `[batch, queries, 2]` from `[batch, queries, 2]` and `[batch, queries, 1]`.
pub fn signed_axis(axis: Tensor<3>, polarity: &Tensor<3>) -> Tensor<3> {
    let logit = polarity.clone().detach();
    let sign = logit.ones_like().mask_fill(logit.lower_elem(0.0), -1.0);
    axis * sign
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn map(device: &Device, batch: usize) -> RoiMap {
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; batch * 64 * 96], [batch, 64, 96]),
            device,
        );
        let features = Tensor::<4>::random([batch, 3, 8, 12], Distribution::Default, device);
        RoiMap::new(features, &mask, 8)
    }

    /// A head as trained weights would have it: the zero-initialised last layer drawn at random.
    fn head(device: &Device) -> PolarityHead {
        let mut head = PolarityConfig {
            channels: 3,
            d_model: 4,
            d_hidden: 8,
        }
        .init(device);
        head.mlp.layers[1] = LinearConfig::new(8, 1).init(device);
        head
    }

    #[test]
    fn a_fresh_head_keeps_the_axis_as_it_points() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 2);
        let fresh = PolarityConfig {
            channels: 3,
            d_model: 4,
            d_hidden: 8,
        }
        .init(&device);
        let map = map(&device, 1);
        let boxes = Tensor::<3>::random([1, 6, 4], Distribution::Uniform(0.2, 0.6), &device);
        let axis = Tensor::<3>::random([1, 6, 2], Distribution::Uniform(-1.0, 1.0), &device);
        let hidden = Tensor::<3>::random([1, 6, 4], Distribution::Default, &device);
        let logit = fresh.forward(&map, &boxes, &axis, hidden);
        let values: Vec<f32> = logit.to_data().try_to_vec().expect("f32");
        assert!(values.iter().all(|&l| l == 0.0), "{values:?}");
        let kept: Vec<f32> = signed_axis(axis.clone(), &logit)
            .into_data()
            .try_to_vec()
            .expect("f32");
        assert_eq!(kept, axis.into_data().try_to_vec::<f32>().expect("f32"));
    }

    #[test]
    fn end_points_lie_on_the_axis_inside_the_box_and_swap_with_its_sign() {
        // A 40 x 20 px box centred at (48, 32) of a 96 x 64 image, axis along +x: t = 20 px.
        let bx = [0.5, 0.5, 40.0 / 96.0, 20.0 / 64.0];
        let points = end_points(&bx, [3.0, 0.0], (96.0, 64.0));
        assert_eq!(points.len(), 2 * POINTS_PER_END);
        let close =
            |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4;
        // First point of the + end: along 0.55, across -0.15 (perp of +x is +y turned: (0, 1)).
        assert!(
            close(points[0], [48.0 + 20.0 * 0.55, 32.0 - 20.0 * 0.15]),
            "{:?}",
            points[0]
        );
        // The - end mirrors it through the centre.
        assert!(close(
            points[POINTS_PER_END],
            [48.0 - 20.0 * 0.55, 32.0 + 20.0 * 0.15]
        ));
        for p in &points {
            assert!(
                (28.0..=68.0).contains(&p[0]) && (22.0..=42.0).contains(&p[1]),
                "{p:?}"
            );
        }
        // The opposite axis gives the same points with the two ends swapped.
        let flipped = end_points(&bx, [-1.0, 0.0], (96.0, 64.0));
        for k in 0..POINTS_PER_END {
            assert!(close(flipped[k], points[POINTS_PER_END + k]));
            assert!(close(flipped[POINTS_PER_END + k], points[k]));
        }
        // A diagonal axis in a square box reaches the corner: t = half the side times sqrt 2.
        let square = [0.5, 0.5, 32.0 / 96.0, 32.0 / 64.0];
        let diagonal = end_points(&square, [1.0, 1.0], (96.0, 64.0));
        let far = diagonal[ALONG.len() * ACROSS.len() - 2]; // along 0.95, across 0
        let reach = 16.0 * 2f32.sqrt() * 0.95 / 2f32.sqrt();
        assert!(close(far, [48.0 + reach, 32.0 + reach]), "{far:?}");
        // No direction: treated as pointing right, never NaN.
        assert!(end_points(&bx, [0.0, 0.0], (96.0, 64.0)) == points);
        assert!(end_points(&bx, [f32::NAN, 1.0], (96.0, 64.0)) == points);
    }

    #[test]
    fn the_logit_is_antisymmetric_in_the_axis() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 7);
        let map = map(&device, 2);
        let head = head(&device);
        let boxes = Tensor::<3>::random([2, 5, 4], Distribution::Uniform(0.2, 0.6), &device);
        let axis = Tensor::<3>::random([2, 5, 2], Distribution::Uniform(-1.0, 1.0), &device);
        let hidden = Tensor::<3>::random([2, 5, 4], Distribution::Default, &device);
        let forward: Vec<f32> = head
            .forward(&map, &boxes, &axis, hidden.clone())
            .into_data()
            .try_into_vec()
            .expect("f32");
        let backward: Vec<f32> = head
            .forward(&map, &boxes, &axis.neg(), hidden)
            .into_data()
            .try_into_vec()
            .expect("f32");
        assert_eq!(forward.len(), 10);
        assert!(
            forward.iter().any(|v| v.abs() > 1e-4),
            "a random head scores the ends apart"
        );
        for (f, b) in forward.iter().zip(&backward) {
            assert!((f + b).abs() < 1e-5, "{forward:?} vs {backward:?}");
        }
    }

    #[test]
    fn gradients_reach_the_map_and_the_query_but_not_the_box_or_axis() {
        // Seeded: the query's gradient is the difference of the two ends' ReLU paths, exactly 0
        // where both ends switch the same units on, as an unseeded draw of 4 queries did once.
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 3);
        let head = head(&device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 64 * 96], [1, 64, 96]),
            &device,
        );
        let features = Tensor::<4>::random([1, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let map = RoiMap::new(features.clone(), &mask, 8);
        let boxes = Tensor::<3>::random([1, 16, 4], Distribution::Uniform(0.2, 0.6), &device)
            .require_grad();
        let axis = Tensor::<3>::random([1, 16, 2], Distribution::Default, &device).require_grad();
        let hidden = Tensor::<3>::random([1, 16, 4], Distribution::Default, &device).require_grad();
        let logit = head.forward(&map, &boxes, &axis, hidden.clone());
        assert_eq!(logit.dims(), [1, 16, 1]);
        let grads = logit.sum().backward();
        let norm4 = features
            .grad(&grads)
            .map(|g| g.abs().sum().into_scalar::<f32>());
        assert!(norm4.unwrap_or(0.0) > 0.0);
        // The query term cancels in the difference only if the ends score alike: with a random
        // head it reaches the decoder output.
        let norm3 = hidden
            .grad(&grads)
            .map(|g| g.abs().sum().into_scalar::<f32>());
        assert!(norm3.unwrap_or(0.0) > 0.0);
        assert!(boxes.grad(&grads).is_none() && axis.grad(&grads).is_none());
    }

    #[test]
    fn the_reported_heading_takes_the_logits_sign() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let axis = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 2.0, -3.0, 0.5, 0.0, 1.0], [1, 3, 2]),
            &device,
        );
        let logit =
            Tensor::<3>::from_data(TensorData::new(vec![0.3f32, -2.0, 0.0], [1, 3, 1]), &device);
        let got: Vec<f32> = signed_axis(axis, &logit)
            .into_data()
            .try_into_vec()
            .expect("f32");
        assert_eq!(got, vec![1.0, 2.0, 3.0, -0.5, 0.0, 1.0]);
    }
}
