//! The rotation head that reads the object's own pixels (`lite`; config `rotation_roi_grid`).
//!
//! The paper's rotation head is an MLP on the decoder output. A decoder query only holds what its
//! cross-attention pooled from the whole map, a weighted mean that carries little of the object's
//! shape, and on a CPU budget the `lite` model never learnt directions from it (its rotation loss
//! stayed at the value of predicting no direction). This head adds what RoIAlign (Mask R-CNN) gives
//! a two-stage detector: the backbone's stride-8 map sampled bilinearly at a `grid x grid` lattice
//! of bin centres inside the query's predicted box, so which cells of the box the object fills, and
//! where its neck is, are read directly.
//!
//! ```text
//! r = L3( relu( L2( relu( L_roi(flatten(sample(map_8, box))) + L_query(hidden) ) ) ) )
//! ```
//! The box is detached (no gradient flows into the sampling positions, as RoIAlign in Faster
//! R-CNN's heads); gradients reach the sampled map, hence the backbone, and the decoder output.
//!
//! Sampling (align-corners false, as torchvision's `roi_align` with one sample per bin): the bin
//! centre at pixel `(x, y)` of the unpadded image reads the map at `(x / stride - 0.5, y / stride -
//! 0.5)` in cells, clamped to the map (border values repeat). The plan, four rows of the flattened
//! map and four weights per point, is built on the host from the detached boxes.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::relu;

use crate::input::unpadded_sizes;
use crate::nn::detr::nearest_source;
use crate::nn::heads::{MlpHead, MlpHeadConfig};
use crate::nn::host_sampling_enabled;

/// Sizes of a [`RoiRotationHead`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RoiRotationConfig {
    /// Channels of the sampled map (EfficientNet-Lite0's stride-8 map: 40).
    pub channels: usize,
    /// Width of the decoder output it also reads.
    pub d_model: usize,
    /// Sampling lattice side (7: RoIAlign's usual size).
    pub grid: usize,
    /// Hidden width of the MLP.
    pub d_hidden: usize,
}

impl RoiRotationConfig {
    /// Builds the head with burn's default Linear init.
    pub fn init(&self, device: &Device) -> RoiRotationHead {
        RoiRotationHead {
            roi_proj: LinearConfig::new(self.grid * self.grid * self.channels, self.d_hidden)
                .init(device),
            query_proj: LinearConfig::new(self.d_model, self.d_hidden).init(device),
            mlp: MlpHeadConfig::two_layers(self.d_hidden, 2).init(device),
            grid: self.grid,
        }
    }
}

/// The rotation head on sampled stride-8 features plus the decoder output.
#[derive(Module, Debug)]
pub struct RoiRotationHead {
    /// `grid^2 * channels -> d_hidden` on the flattened samples (row-major lattice, channels last).
    pub roi_proj: Linear,
    /// `d_model -> d_hidden` on the decoder output.
    pub query_proj: Linear,
    /// `d_hidden -> d_hidden -> 2`, ReLU between.
    pub mlp: MlpHead,
    /// Lattice side.
    pub grid: usize,
}

/// The map a [`RoiRotationHead`] samples, flattened once per forward pass and shared by every
/// decoder layer.
#[derive(Clone, Debug)]
pub struct RoiMap {
    /// `[batch * h * w, channels]`, row `b * h * w + y * w + x`.
    pub rows: Tensor<2>,
    /// Map height and width in cells.
    pub h: usize,
    /// See `h`.
    pub w: usize,
    /// Map stride in input pixels (8).
    pub stride: f32,
    /// Each image's unpadded (width, height) in input pixels.
    pub valid_px: Vec<(f32, f32)>,
    /// Which cells are padding, `[batch * h * w]` row-major (the input mask brought to the map as
    /// [`crate::nn::detr::downsample_mask`] brings it to the tokens).
    pub padded: Vec<bool>,
}

impl RoiMap {
    /// `map` `[batch, C, h, w]` and the input padding mask `[batch, H, W]` (true = padding, bottom
    /// and right).
    pub fn new(map: Tensor<4>, padding_mask: &Tensor<3, Bool>, stride: usize) -> Self {
        let [batch, channels, h, w] = map.dims();
        let [_, height, width] = padding_mask.dims();
        let padded: Vec<bool> = padding_mask
            .clone()
            .into_data()
            .try_into_vec()
            .expect("a bool mask reads as bool");
        let valid_px = unpadded_sizes(&padded, height, width)
            .into_iter()
            .map(|(w, h)| (w as f32, h as f32))
            .collect();
        let rows = map
            .swap_dims(1, 2)
            .swap_dims(2, 3)
            .reshape([batch * h * w, channels]);
        // `downsample_mask`'s rule, on the host copy already read.
        let padded_cells = (0..batch * h * w)
            .map(|flat| {
                let (b, y, x) = (flat / (h * w), flat / w % h, flat % w);
                let (sy, sx) = (nearest_source(y, height, h), nearest_source(x, width, w));
                padded[(b * height + sy) * width + sx]
            })
            .collect();
        Self {
            rows,
            h,
            w,
            stride: stride as f32,
            valid_px,
            padded: padded_cells,
        }
    }
}

/// Where to sample: four row indices into [`RoiMap::rows`] and four bilinear weights per lattice
/// point, points ordered (image, query, lattice row, lattice column), corners (top-left, top-right,
/// bottom-left, bottom-right).
#[derive(Clone, Debug, PartialEq)]
pub struct SamplePlan {
    /// `batch * queries * grid^2 * 4` row indices.
    pub index: Vec<i64>,
    /// The matching weights (each point's four sum to 1).
    pub weight: Vec<f32>,
}

/// The sampling plan for boxes `(cx, cy, w, h)` in [0, 1] of each unpadded image, `[batch, queries,
/// 4]` row-major, on `map`.
pub fn sample_plan(boxes: &[f32], queries: usize, grid: usize, map: &RoiMap) -> SamplePlan {
    let batch = map.valid_px.len();
    assert_eq!(
        boxes.len(),
        batch * queries * 4,
        "boxes must be [batch, queries, 4]"
    );
    SamplePlan::per_query(map, queries, grid * grid, |b, i| {
        let (valid_w, valid_h) = map.valid_px[b];
        let bx = &boxes[4 * i..4 * i + 4];
        let (x0, y0) = (bx[0] - 0.5 * bx[2], bx[1] - 0.5 * bx[3]);
        (0..grid).flat_map(move |gy| {
            let y_px = (y0 + (gy as f32 + 0.5) / grid as f32 * bx[3]) * valid_h;
            (0..grid).map(move |gx| {
                [
                    (x0 + (gx as f32 + 0.5) / grid as f32 * bx[2]) * valid_w,
                    y_px,
                ]
            })
        })
    })
}

impl SamplePlan {
    /// The plan of `per_query` points for each of `queries` queries of every image of `map`, in
    /// (image, query) order: `points(b, i)` gives the points, in pixels of image `b`'s unpadded
    /// input, of query `i` (`b * queries + q`, the row of its box and its axis in the heads' host
    /// copies).
    pub fn per_query<P: IntoIterator<Item = [f32; 2]>>(
        map: &RoiMap,
        queries: usize,
        per_query: usize,
        mut points: impl FnMut(usize, usize) -> P,
    ) -> Self {
        let taps = map.valid_px.len() * queries * per_query * 4;
        let mut plan = SamplePlan {
            index: Vec::with_capacity(taps),
            weight: Vec::with_capacity(taps),
        };
        for b in 0..map.valid_px.len() {
            for q in 0..queries {
                for [x, y] in points(b, b * queries + q) {
                    plan.push_point(map, b, x, y);
                }
            }
        }
        plan
    }

    /// Appends the four bilinear taps of the point at pixel `(x_px, y_px)` of image `b`'s unpadded
    /// input: cell `(x_px / stride - 0.5, y_px / stride - 0.5)`, clamped to the map.
    pub fn push_point(&mut self, map: &RoiMap, b: usize, x_px: f32, y_px: f32) {
        // A coordinate in cells, clamped, as (lower cell, upper cell, fraction towards the upper).
        let split = |cells: f32, size: usize| {
            let c = cells.clamp(0.0, (size - 1) as f32);
            let lo = c.floor();
            let hi = (lo as usize + 1).min(size - 1);
            (lo as usize, hi, c - lo)
        };
        let (r0, r1, fy) = split(y_px / map.stride - 0.5, map.h);
        let (c0, c1, fx) = split(x_px / map.stride - 0.5, map.w);
        let row = |r: usize, c: usize| ((b * map.h + r) * map.w + c) as i64;
        self.index
            .extend([row(r0, c0), row(r0, c1), row(r1, c0), row(r1, c1)]);
        self.weight.extend([
            (1.0 - fx) * (1.0 - fy),
            fx * (1.0 - fy),
            (1.0 - fx) * fy,
            fx * fy,
        ]);
    }

    /// The samples of `map` at the plan's points, `[batch, queries, points * channels]` (points in
    /// plan order, channels last) for a plan of `points` points per query.
    pub fn gather(self, map: &RoiMap, batch: usize, queries: usize, points: usize) -> Tensor<3> {
        let device = map.rows.device();
        let m = self.index.len();
        assert_eq!(m, batch * queries * points * 4, "four taps per point");
        if !device.is_autodiff()
            && device == Device::flex()
            && map.rows.dtype() == DType::F32
            && host_sampling_enabled()
        {
            return self.gather_on_host(map, batch, queries, points);
        }
        let index = Tensor::<1, Int>::from_data(TensorData::new(self.index, [m]), &device);
        let weight = Tensor::<2>::from_data(TensorData::new(self.weight, [m, 1]), &device);
        let channels = map.rows.dims()[1];
        (map.rows.clone().select(0, index) * weight)
            .reshape([batch * queries * points, 4, channels])
            .sum_dim(1)
            .reshape([batch, queries, points * channels])
    }

    /// [`SamplePlan::gather`] at inference on Flex: each point's four taps summed on the host, in
    /// parallel over points, into the output rows, instead of gathering four rows per point into
    /// a tensor four times the output's size, weighting and summing it. The same products summed
    /// in the same tap order (tested against the tensor form below). No gradient: training keeps
    /// the tensor form.
    pub fn gather_on_host(
        self,
        map: &RoiMap,
        batch: usize,
        queries: usize,
        points: usize,
    ) -> Tensor<3> {
        use rayon::prelude::*;
        let channels = map.rows.dims()[1];
        let rows: Vec<f32> = map
            .rows
            .clone()
            .into_data()
            .try_into_vec()
            .expect("f32 rows on Flex");
        let mut out = vec![0f32; batch * queries * points * channels];
        out.par_chunks_mut(channels)
            .zip(self.index.par_chunks(4).zip(self.weight.par_chunks(4)))
            .for_each(|(out, (index, weight))| {
                for (&row, &w) in index.iter().zip(weight) {
                    let row = row as usize * channels;
                    for (o, v) in out.iter_mut().zip(&rows[row..row + channels]) {
                        *o += v * w;
                    }
                }
            });
        Tensor::from_data(
            TensorData::new(out, [batch, queries, points * channels]),
            &map.rows.device(),
        )
    }
}

/// A tensor's values copied to the host as f32, out of the autodiff graph (sampling positions).
pub fn detached_host(t: &Tensor<3>) -> Vec<f32> {
    t.clone()
        .detach()
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .expect("data converted to f32 reads as f32")
}

impl RoiRotationHead {
    /// The bilinear samples of `map` at the lattice in each box, `[batch, queries, grid^2 *
    /// channels]` (lattice row-major, channels last).
    pub fn sample(&self, map: &RoiMap, boxes: &Tensor<3>) -> Tensor<3> {
        let [batch, queries, _] = boxes.dims();
        sample_plan(&detached_host(boxes), queries, self.grid, map).gather(
            map,
            batch,
            queries,
            self.grid * self.grid,
        )
    }

    /// Raw rotation vectors `[batch, queries, 2]` for boxes `[batch, queries, 4]` (cx, cy, w, h in
    /// [0, 1], detached here) and the decoder output `hidden` `[batch, queries, d_model]`.
    pub fn forward(&self, map: &RoiMap, boxes: &Tensor<3>, hidden: Tensor<3>) -> Tensor<3> {
        self.forward_sampled(self.sample(map, boxes), hidden)
    }

    /// [`RoiRotationHead::forward`] on samples already taken ([`RoiRotationHead::sample`]), so
    /// that the class head on pixels ([`crate::nn::roi_class`]) reads the same ones.
    pub fn forward_sampled(&self, sampled: Tensor<3>, hidden: Tensor<3>) -> Tensor<3> {
        let x = relu(self.roi_proj.forward(sampled) + self.query_proj.forward(hidden));
        self.mlp.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map whose value is an affine function of the cell position: bilinear sampling reproduces
    /// it exactly inside the map, so every sample has a closed form.
    fn affine_map(device: &Device, h: usize, w: usize) -> Tensor<4> {
        let mut values = Vec::with_capacity(2 * h * w);
        for c in 0..2 {
            for y in 0..h {
                for x in 0..w {
                    values.push(if c == 0 {
                        x as f32
                    } else {
                        10.0 * y as f32 + 1.0
                    });
                }
            }
        }
        Tensor::from_data(TensorData::new(values, [1, 2, h, w]), device)
    }

    fn head(grid: usize, device: &Device) -> RoiRotationHead {
        RoiRotationConfig {
            channels: 2,
            d_model: 4,
            grid,
            d_hidden: 8,
        }
        .init(device)
    }

    /// Inference's host gather against the tensor form: two images (the second padded on the
    /// right), boxes that reach past the map, a 3 x 3 lattice on 5 channels.
    #[test]
    fn the_host_gather_samples_what_the_tensor_form_samples() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let (batch, queries, grid) = (2, 6, 3);
        let mask_values: Vec<bool> = (0..2 * 48 * 80)
            .map(|i| i >= 48 * 80 && i % 80 >= 56)
            .collect();
        let mask = Tensor::<3, Bool>::from_data(TensorData::new(mask_values, [2, 48, 80]), &device);
        let features = Tensor::<4>::random(
            [batch, 5, 6, 10],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let map = RoiMap::new(features, &mask, 8);
        let boxes: Vec<f32> = Tensor::<3>::random(
            [batch, queries, 4],
            burn::tensor::Distribution::Uniform(-0.2, 1.2),
            &device,
        )
        .into_data()
        .try_into_vec()
        .expect("f32");
        let plan = sample_plan(&boxes, queries, grid, &map);
        let host = plan
            .clone()
            .gather_on_host(&map, batch, queries, grid * grid);
        // The tensor form, as training runs it: the same plan on the autodiff device.
        let autodiff = RoiMap {
            rows: Tensor::from_data(map.rows.to_data(), &device.autodiff()),
            ..map.clone()
        };
        let tensors = plan.gather(&autodiff, batch, queries, grid * grid).inner();
        assert_eq!(host.dims(), [batch, queries, grid * grid * 5]);
        let diff: f32 = (host - tensors).abs().max().into_scalar();
        assert!(diff < 1e-5, "host gather {diff} off the tensor form");
    }

    #[test]
    fn samples_follow_align_corners_false_inside_the_unpadded_image() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // 64 x 96 input pixels, the right 32 columns padding: 8 x 12 cells at stride 8, 8 x 8 valid.
        let mask_values: Vec<bool> = (0..64 * 96).map(|i| i % 96 >= 64).collect();
        let mask = Tensor::<3, Bool>::from_data(TensorData::new(mask_values, [1, 64, 96]), &device);
        let map = RoiMap::new(affine_map(&device, 8, 12), &mask, 8);
        assert_eq!(map.valid_px, vec![(64.0, 64.0)]);
        // Box centre (0.5, 0.25), size (0.5, 0.25) of the 64 x 64 image: x in [16, 48] px, y in
        // [8, 24] px; 2 x 2 lattice: bin centres x 24, 40 px; y 12, 20 px.
        let boxes = Tensor::<3>::from_data(
            TensorData::new(vec![0.5f32, 0.25, 0.5, 0.25], [1, 1, 4]),
            &device,
        );
        let got: Vec<f32> = head(2, &device)
            .sample(&map, &boxes)
            .into_data()
            .try_into_vec()
            .expect("f32");
        let cell = |px: f32| px / 8.0 - 0.5;
        let mut want = vec![];
        for y in [12.0, 20.0] {
            for x in [24.0, 40.0] {
                want.extend([cell(x), 10.0 * cell(y) + 1.0]);
            }
        }
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "sampled {got:?}, want {want:?}");
        }
    }

    #[test]
    fn points_outside_the_map_repeat_the_border() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 32 * 32], [1, 32, 32]),
            &device,
        );
        let map = RoiMap::new(affine_map(&device, 4, 4), &mask, 8);
        // A box hanging over the top-left corner: its one lattice point is at pixel (-8, -8).
        let plan = sample_plan(&[-0.25, -0.25, 0.0, 0.0], 1, 1, &map);
        assert_eq!(plan.index, vec![0, 1, 4, 5]);
        assert_eq!(plan.weight, vec![1.0, 0.0, 0.0, 0.0]);
        // And over the bottom-right one: every corner is the last cell.
        let plan = sample_plan(&[1.25, 1.25, 0.0, 0.0], 1, 1, &map);
        assert_eq!(plan.index, vec![15; 4]);
        assert_eq!(plan.weight.iter().sum::<f32>(), 1.0);
    }

    #[test]
    fn gradients_reach_the_map_and_the_query_but_not_the_box() {
        let _rng = crate::test_rng::lock();
        use burn::tensor::Distribution;
        let device = Device::flex().autodiff();
        let head = head(3, &device);
        let mask = Tensor::<3, Bool>::from_data(
            TensorData::new(vec![false; 2 * 32 * 48], [2, 32, 48]),
            &device,
        );
        let feature_map =
            Tensor::<4>::random([2, 2, 4, 6], Distribution::Default, &device).require_grad();
        let map = RoiMap::new(feature_map.clone(), &mask, 8);
        let boxes =
            Tensor::<3>::random([2, 5, 4], Distribution::Uniform(0.2, 0.6), &device).require_grad();
        let hidden = Tensor::<3>::random([2, 5, 4], Distribution::Default, &device).require_grad();
        let out = head.forward(&map, &boxes, hidden.clone());
        assert_eq!(out.dims(), [2, 5, 2]);
        let grads = out.sum().backward();
        let norm = |t: Option<Tensor<4>>| t.map(|g| g.abs().sum().into_scalar::<f32>());
        assert!(norm(feature_map.grad(&grads)).unwrap_or(0.0) > 0.0);
        assert!(
            hidden
                .grad(&grads)
                .map(|g| g.abs().sum().into_scalar::<f32>())
                .unwrap_or(0.0)
                > 0.0
        );
        assert!(
            boxes.grad(&grads).is_none(),
            "the sampling positions are detached"
        );
    }
}
