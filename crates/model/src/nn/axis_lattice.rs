//! The heading corrected on a lattice laid along the predicted axis (`lite`; config
//! `axis_lattice`; issue 18's lever 5, "a second lattice along the predicted axis").
//!
//! The rotation head on pixels ([`crate::nn::roi_rotation`]) samples the stride-8 map on a lattice
//! aligned with the image inside the query's box. For a long object lying across the box's
//! diagonal, most of that lattice is background or neighbours (in a dense bin, other bottles'
//! necks), and where the object's own neck falls on it depends on the angle, so the head has to
//! learn what a neck looks like at every angle apart. This head samples a second lattice laid along
//! the first head's direction, on the object's own strip (the rotated RoIAlign of oriented
//! detectors such as RoI Transformer): in that frame "the neck is at the far end" is one pattern at
//! every angle. It returns a correction in that frame, added to the first head's vector:
//!
//! ```text
//! u = r1 / |r1| (detached), u_perp = (-u_y, u_x)
//! t = min(w / 2 |u_x|, h / 2 |u_y|)                   half the box's extent along u, pixels
//! P = { c + t (alpha u + beta u_perp) }                alpha in ALONG (tail to head), beta in ACROSS
//! (d_a, d_b) = L3(relu(L2(relu(L_lat(sample(map_8, P)) + L_query(h)))))
//! r = r1 + d_a u + d_b u_perp
//! ```
//!
//! The positions (box and `u`) are detached, as the first head's box is; gradients reach the
//! sampled map, the decoder output and, through the sum, the first head. The last layer starts at
//! zero, so a head added to a trained checkpoint first reports that checkpoint's headings and
//! learns where to turn them: a neck read at the tail end of `u` is `d_a` near `-2 |r1|`.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::nn::heads::{MlpHead, MlpHeadConfig};
use crate::nn::polarity::axis_frame;
use crate::nn::query_selection::zero_last_layer;
use crate::nn::roi_rotation::{RoiMap, SamplePlan, detached_host};

/// Where the lattice's rows lie along the axis, as fractions of the half-extent `t` from the
/// centre, from the tail (`-u`) end to the head (`+u`) end: nine evenly spaced bins over the chord.
pub const ALONG: [f32; 9] = [
    -8.0 / 9.0,
    -6.0 / 9.0,
    -4.0 / 9.0,
    -2.0 / 9.0,
    0.0,
    2.0 / 9.0,
    4.0 / 9.0,
    6.0 / 9.0,
    8.0 / 9.0,
];

/// Where its columns lie across the axis, as fractions of `t` (a bottle is about a third as wide as
/// long, so these stay on it).
pub const ACROSS: [f32; 3] = [-0.2, 0.0, 0.2];

/// Lattice points per query.
pub const POINTS: usize = ALONG.len() * ACROSS.len();

/// Sizes of an [`AxisLatticeHead`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AxisLatticeConfig {
    /// Channels of the sampled map (EfficientNet-Lite0's stride-8 map: 40).
    pub channels: usize,
    /// Width of the decoder output it also reads.
    pub d_model: usize,
    /// Hidden width of the MLP.
    pub d_hidden: usize,
}

impl AxisLatticeConfig {
    /// Builds the head with burn's default Linear init but for the last layer, which starts at
    /// zero (a fresh head is a no-op; see the module doc).
    pub fn init(&self, device: &Device) -> AxisLatticeHead {
        let mut mlp = MlpHeadConfig::two_layers(self.d_hidden, 2).init(device);
        zero_last_layer(&mut mlp);
        AxisLatticeHead {
            lattice_proj: LinearConfig::new(POINTS * self.channels, self.d_hidden).init(device),
            query_proj: LinearConfig::new(self.d_model, self.d_hidden).init(device),
            mlp,
        }
    }
}

/// Corrects each query's heading from samples on a lattice along it.
#[derive(Module, Debug)]
pub struct AxisLatticeHead {
    /// `POINTS * channels -> d_hidden` on the flattened samples ((along, across) row-major,
    /// channels last).
    pub lattice_proj: Linear,
    /// `d_model -> d_hidden` on the decoder output.
    pub query_proj: Linear,
    /// `d_hidden -> d_hidden -> 2`, ReLU between: the correction along and across the axis.
    pub mlp: MlpHead,
}

/// The lattice along `axis` through the box `bx` ([`axis_frame`]'s arguments), in pixels of the
/// unpadded input: [`POINTS`] points in (along, across) row-major order, tail end first; and the
/// frame `[u_x, u_y, u_perp_x, u_perp_y]`.
pub fn lattice_points(
    bx: &[f32],
    axis: [f32; 2],
    valid_px: (f32, f32),
) -> (Vec<[f32; 2]>, [f32; 4]) {
    let (centre, u, t) = axis_frame(bx, axis, valid_px);
    let perp = [-u[1], u[0]];
    let mut points = Vec::with_capacity(POINTS);
    for alpha in ALONG {
        for beta in ACROSS {
            points.push([
                centre[0] + t * (alpha * u[0] + beta * perp[0]),
                centre[1] + t * (alpha * u[1] + beta * perp[1]),
            ]);
        }
    }
    (points, [u[0], u[1], perp[0], perp[1]])
}

impl AxisLatticeHead {
    /// The samples of `map` on each query's lattice, `[batch, queries, POINTS * channels]`, and
    /// each query's frame `[batch, queries, 4]` (`u`, then `u_perp`), for boxes `[batch, queries,
    /// 4]` (cx, cy, w, h in [0, 1]) and raw rotation vectors `[batch, queries, 2]`, both detached.
    pub fn sample(
        &self,
        map: &RoiMap,
        boxes: &Tensor<3>,
        rotation: &Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        let [batch, queries, _] = boxes.dims();
        let (boxes_host, axis_host) = (detached_host(boxes), detached_host(rotation));
        let mut frames = Vec::with_capacity(batch * queries * 4);
        let plan = SamplePlan::per_query(map, queries, POINTS, |b, i| {
            let axis = [axis_host[2 * i], axis_host[2 * i + 1]];
            let (points, frame) =
                lattice_points(&boxes_host[4 * i..4 * i + 4], axis, map.valid_px[b]);
            frames.extend(frame);
            points
        });
        let frames = Tensor::<3>::from_data(
            TensorData::new(frames, [batch, queries, 4]),
            &map.rows.device(),
        );
        (plan.gather(map, batch, queries, POINTS), frames)
    }

    /// The corrected rotation vectors `[batch, queries, 2]` from the first head's `rotation`
    /// `[batch, queries, 2]`, the boxes it was read in `[batch, queries, 4]` and the decoder output
    /// `hidden` `[batch, queries, d_model]`.
    pub fn forward(
        &self,
        map: &RoiMap,
        boxes: &Tensor<3>,
        rotation: Tensor<3>,
        hidden: Tensor<3>,
    ) -> Tensor<3> {
        let [batch, queries, _] = boxes.dims();
        let (sampled, frames) = self.sample(map, boxes, &rotation);
        let delta = self.mlp.forward(relu(
            self.lattice_proj.forward(sampled) + self.query_proj.forward(hidden),
        ));
        let slice = |t: Tensor<3>, at: std::ops::Range<usize>| t.slice([0..batch, 0..queries, at]);
        let along = slice(delta.clone(), 0..1);
        let across = slice(delta, 1..2);
        rotation + slice(frames.clone(), 0..2) * along + slice(frames, 2..4) * across
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn map(device: &Device, values: Tensor<4>) -> RoiMap {
        let [batch, _, h, w] = values.dims();
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; batch * h * 8 * w * 8], [batch, h * 8, w * 8]),
            device,
        );
        RoiMap::new(values, &mask, 8)
    }

    fn config() -> AxisLatticeConfig {
        AxisLatticeConfig {
            channels: 3,
            d_model: 4,
            d_hidden: 8,
        }
    }

    /// A head as trained weights would have it: the zero-initialised last layer drawn at random.
    fn trained(device: &Device) -> AxisLatticeHead {
        let mut head = config().init(device);
        head.mlp.layers[1] = LinearConfig::new(8, 2).init(device);
        head
    }

    #[test]
    fn the_lattice_runs_along_the_axis_from_tail_to_head_inside_the_box() {
        // A 100 x 50 px box centred at (100, 50) of a 200 x 100 image; the axis along +x: t = 50.
        let bx = [0.5, 0.5, 0.5, 0.5];
        let (points, frame) = lattice_points(&bx, [2.0, 0.0], (200.0, 100.0));
        assert_eq!(frame, [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(points.len(), POINTS);
        // Row i (along), column j (across): x = 100 + 50 ALONG[i], y = 50 + 50 ACROSS[j].
        for (k, [x, y]) in points.iter().enumerate() {
            let (i, j) = (k / ACROSS.len(), k % ACROSS.len());
            assert!(
                (x - (100.0 + 50.0 * ALONG[i])).abs() < 1e-4,
                "point {k}: x {x}"
            );
            assert!(
                (y - (50.0 + 50.0 * ACROSS[j])).abs() < 1e-4,
                "point {k}: y {y}"
            );
        }
        // Turned end for end, the same points in the reverse order: the tail is the other end.
        let (reversed, frame) = lattice_points(&bx, [-2.0, 0.0], (200.0, 100.0));
        assert_eq!(frame, [-1.0, 0.0, 0.0, -1.0]);
        for (a, b) in points.iter().zip(reversed.iter().rev()) {
            assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4);
        }
        // A diagonal axis in a square box: t is half the diagonal, the middle column on the
        // diagonal through the centre, its last point 8/9 of the way to the corner.
        let (points, _) = lattice_points(&[0.5, 0.5, 0.5, 1.0], [1.0, 1.0], (200.0, 100.0));
        for [x, y] in points.iter().skip(1).step_by(ACROSS.len()) {
            assert!(
                ((x - 100.0) - (y - 50.0)).abs() < 1e-3,
                "({x}, {y}) off the diagonal"
            );
        }
        let [x, y] = points[POINTS - 2];
        assert!(
            (x - (100.0 + 50.0 * ALONG[8])).abs() < 1e-3,
            "head end x {x}"
        );
        assert!(
            (y - (50.0 + 50.0 * ALONG[8])).abs() < 1e-3,
            "head end y {y}"
        );
    }

    #[test]
    fn a_fresh_head_returns_the_first_heads_vectors() {
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 3);
        let features = Tensor::<4>::random([2, 3, 8, 12], Distribution::Default, &device);
        let map = map(&device, features);
        let boxes = Tensor::<3>::random([2, 5, 4], Distribution::Uniform(0.2, 0.6), &device);
        let rotation = Tensor::<3>::random([2, 5, 2], Distribution::Default, &device);
        let hidden = Tensor::<3>::random([2, 5, 4], Distribution::Default, &device);
        let out = config()
            .init(&device)
            .forward(&map, &boxes, rotation.clone(), hidden);
        out.into_data().assert_eq(&rotation.into_data(), true);
    }

    #[test]
    fn the_correction_is_read_in_the_axis_frame() {
        // On a constant map the lattice along r1 and the one along -r1 read the same samples, so
        // the correction, expressed in the axis frame, turns with the axis: r(-r1) = -r(r1).
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 4);
        let features = Tensor::<4>::ones([1, 3, 8, 12], &device) * 0.7;
        let map = map(&device, features);
        let head = trained(&device);
        let boxes = Tensor::<3>::from_data(
            TensorData::new(vec![0.5f32, 0.5, 0.4, 0.3], [1, 1, 4]),
            &device,
        );
        let hidden = Tensor::<3>::random([1, 1, 4], Distribution::Default, &device);
        let r1 = Tensor::<3>::from_data(TensorData::new(vec![0.6f32, -0.8], [1, 1, 2]), &device);
        let plus: Vec<f32> = head
            .forward(&map, &boxes, r1.clone(), hidden.clone())
            .into_data()
            .try_into_vec()
            .expect("f32");
        let minus: Vec<f32> = head
            .forward(&map, &boxes, r1.neg(), hidden)
            .into_data()
            .try_into_vec()
            .expect("f32");
        assert!(
            (plus[0] - 0.6).abs() > 1e-4 || (plus[1] + 0.8).abs() > 1e-4,
            "a trained head corrects: {plus:?}"
        );
        for (p, m) in plus.iter().zip(&minus) {
            assert!((p + m).abs() < 1e-5, "r(-r1) = -r(r1): {plus:?} {minus:?}");
        }
    }

    #[test]
    fn gradients_reach_the_map_the_query_and_the_first_head_but_not_the_positions() {
        let device = Device::flex().autodiff();
        let _rng = crate::test_rng::seed(&device, 5);
        let head = trained(&device);
        let features =
            Tensor::<4>::random([2, 3, 4, 6], Distribution::Default, &device).require_grad();
        let map = map(&device, features.clone());
        let boxes =
            Tensor::<3>::random([2, 5, 4], Distribution::Uniform(0.2, 0.6), &device).require_grad();
        let rotation =
            Tensor::<3>::random([2, 5, 2], Distribution::Default, &device).require_grad();
        let hidden = Tensor::<3>::random([2, 5, 4], Distribution::Default, &device).require_grad();
        let out = head.forward(&map, &boxes, rotation.clone(), hidden.clone());
        assert_eq!(out.dims(), [2, 5, 2]);
        let grads = out.sum().backward();
        let norm = |g: Option<Tensor<3>>| g.map_or(0.0, |g| g.abs().sum().into_scalar::<f32>());
        assert!(
            features
                .grad(&grads)
                .is_some_and(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
        );
        assert!(norm(hidden.grad(&grads)) > 0.0);
        assert!(
            norm(rotation.grad(&grads)) > 0.0,
            "the sum passes the first head's gradient"
        );
        assert!(
            boxes.grad(&grads).is_none(),
            "the sampling positions are detached"
        );
    }
}
