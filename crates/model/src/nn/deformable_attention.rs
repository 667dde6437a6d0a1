//! Multi-scale deformable attention (Deformable DETR, Zhu et al., ICLR 2021, eq. 3), the decoder's
//! cross-attention when the config's `deformable_points` is set (`lite`; issue 18's localisation
//! lever, docs/training.md "Deformable cross-attention").
//!
//! DETR's cross-attention lets every query weigh all 540 stride-16 tokens; what it learns first is
//! where to look, which is what makes DETR slow to converge and its boxes loose. Here each head of
//! a query reads `P` points on each of `L` maps (the encoder's stride-16 memory and the backbone's
//! stride-8 map), placed around the query's reference box by offsets the query predicts:
//!
//! ```text
//! V_l        = value_proj(x_l)                                   per level, [h_l * w_l, heads, d_h]
//! p_hlk      = (c_x, c_y) + offset_hlk(q) / P * (w, h) / 2        in [0, 1] of the unpadded image
//! A_h        = softmax over (l, k) of attention_weights(q)        L * P weights per head
//! out        = output_proj( concat_h sum_{l,k} A_hlk V_l(p_hlk) )
//! ```
//!
//! `V_l(p)` is bilinear with zeros outside the map, at cell `p * extent - 0.5` (the convention of
//! `grid_sample` with `align_corners=False`, as the paper's PyTorch core samples, and of
//! [`crate::nn::roi_rotation`]'s lattices). Unlike those lattices the positions are not detached:
//! the offsets learn from the bilinear weights' gradient, as in the paper; the reference box is
//! (the decoder's refined boxes are detached before they become the next layer's reference).
//! Checked against PyTorch's `grid_sample`: crates/model/tests/deformable_attention.rs
//! (scripts/make_deformable_fixture.py).
//!
//! Initialisation is the paper's: offsets from a zero weight and a bias that points head `h`'s
//! `k`-th point along direction `2 pi h / heads` at `k + 1` steps (points from an eighth of the box
//! to its half-side when `P` is 4), attention weights uniform (zero weight and bias), Xavier-uniform
//! value and output projections with zero bias. A layer added to a checkpoint trained with DETR's
//! attention takes that attention's value and output projections instead
//! ([`crate::io::import::apply_source`]): the sum over sampled values is the same form as global
//! attention's sum over every value, so the layer starts out reading what the trained one read,
//! from fewer places.

use burn::module::Param;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::softmax;

use crate::nn::host_sampling_enabled;

/// Sizes of a [`DeformableAttention`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeformableAttentionConfig {
    /// Width of the queries and of the value rows.
    pub d_model: usize,
    /// Heads; `d_model` must be divisible by it.
    pub heads: usize,
    /// Maps sampled (levels).
    pub levels: usize,
    /// Points per head and level (the paper: 4).
    pub points: usize,
}

/// The attention's parameters (the paper's `MSDeformAttn`).
#[derive(Module, Debug)]
pub struct DeformableAttention {
    /// `d_model -> heads * levels * points * 2`: each point's offset, in quarters of the
    /// reference box's side per unit over `points` (see the module formula).
    pub sampling_offsets: Linear,
    /// `d_model -> heads * levels * points`: the points' logits, a softmax per head.
    pub attention_weights: Linear,
    /// `d_model -> d_model`, applied to every level's rows.
    pub value_proj: Linear,
    /// `d_model -> d_model`, on the heads' concatenated samples.
    pub output_proj: Linear,
    /// Heads.
    pub heads: usize,
    /// Levels.
    pub levels: usize,
    /// Points per head and level.
    pub points: usize,
}

/// The maps one forward samples, their rows concatenated level after level.
#[derive(Clone, Debug)]
pub struct Levels {
    /// `[batch, tokens, d_model]`: each level's cells row-major, level after level.
    pub rows: Tensor<3>,
    /// Each level's `(h, w)` in cells; `tokens` is the sum of `h * w`.
    pub shapes: Vec<(usize, usize)>,
    /// Per image, then level: the unpadded image's extent `(w, h)` in the level's cells (what a
    /// location of 1 means), `batch * levels` entries.
    pub extent: Vec<[f32; 2]>,
    /// `[batch, tokens]`, true = a padding cell (its value is zero); `None`: none is.
    pub padding: Option<Tensor<2, Bool>>,
}

impl Levels {
    /// The levels' total cell count.
    pub fn tokens(&self) -> usize {
        self.shapes.iter().map(|(h, w)| h * w).sum()
    }
}

impl DeformableAttentionConfig {
    /// The attention with the paper's initialisation (module doc).
    pub fn init(&self, device: &Device) -> DeformableAttention {
        assert!(
            self.heads > 0 && self.d_model.is_multiple_of(self.heads),
            "d_model {} is not divisible by {} heads",
            self.d_model,
            self.heads
        );
        assert!(
            self.levels > 0 && self.points > 0,
            "levels and points must be positive"
        );
        let (h, l, p) = (self.heads, self.levels, self.points);
        let zeros = |out: usize| {
            LinearConfig::new(self.d_model, out)
                .with_initializer(Initializer::Zeros)
                .init(device)
        };
        let mut sampling_offsets = zeros(h * l * p * 2);
        sampling_offsets.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(offset_bias(h, l, p), [h * l * p * 2]),
            device,
        )));
        let xavier = || {
            let mut linear = LinearConfig::new(self.d_model, self.d_model)
                .with_initializer(Initializer::XavierUniform { gain: 1.0 })
                .init(device);
            linear.bias = linear
                .bias
                .map(|b| Param::from_tensor(b.val().zeros_like()));
            linear
        };
        DeformableAttention {
            sampling_offsets,
            attention_weights: zeros(h * l * p),
            value_proj: xavier(),
            output_proj: xavier(),
            heads: h,
            levels: l,
            points: p,
        }
    }
}

/// The sampling offsets' initial bias, `[heads, levels, points, 2]` row-major: head `h`'s
/// direction `(cos, sin)(2 pi h / heads)` scaled so its larger component is 1, times `k + 1` for
/// point `k`, the same on every level.
pub fn offset_bias(heads: usize, levels: usize, points: usize) -> Vec<f32> {
    let mut bias = Vec::with_capacity(heads * levels * points * 2);
    for h in 0..heads {
        let theta = h as f64 * 2.0 * std::f64::consts::PI / heads as f64;
        let (x, y) = (theta.cos(), theta.sin());
        let scale = x.abs().max(y.abs());
        for _ in 0..levels {
            for k in 0..points {
                let step = (k + 1) as f64;
                bias.extend([(x / scale * step) as f32, (y / scale * step) as f32]);
            }
        }
    }
    bias
}

impl DeformableAttention {
    /// Each query's attention over `levels` around its reference box.
    ///
    /// # Shapes
    /// - `query`: `[batch, queries, d_model]` (the decoder's target plus its query position).
    /// - `reference`: `[batch, queries, 4]`, boxes `(cx, cy, w, h)` in [0, 1] of each unpadded
    ///   image (detached by the caller).
    /// - returns `[batch, queries, d_model]`.
    pub fn forward(&self, query: Tensor<3>, reference: Tensor<3>, levels: &Levels) -> Tensor<3> {
        let [batch, queries, d_model] = query.dims();
        let (h, l, p) = (self.heads, self.levels, self.points);
        assert_eq!(
            levels.shapes.len(),
            l,
            "the attention was built for {l} levels"
        );
        let tokens = levels.tokens();
        let mut value = self.value_proj.forward(levels.rows.clone());
        if let Some(padding) = &levels.padding {
            let mask = padding
                .clone()
                .reshape([batch, tokens, 1])
                .expand([batch, tokens, d_model]);
            value = value.mask_fill(mask, 0.0);
        }
        let value = value.reshape([batch, tokens, h, d_model / h]);
        let offsets = self
            .sampling_offsets
            .forward(query.clone())
            .reshape([batch, queries, h, l, p, 2]);
        let weights = softmax(
            self.attention_weights
                .forward(query)
                .reshape([batch, queries, h, l * p]),
            3,
        )
        .reshape([batch, queries, h, l, p]);
        let centre = reference
            .clone()
            .narrow(2, 0, 2)
            .reshape([batch, queries, 1, 1, 1, 2]);
        let half_side = reference
            .narrow(2, 2, 2)
            .reshape([batch, queries, 1, 1, 1, 2])
            .mul_scalar(0.5);
        let locations = centre + offsets.div_scalar(p as f32) * half_side;
        let sampled = sample(value, &levels.shapes, &levels.extent, locations, weights);
        self.output_proj.forward(sampled)
    }
}

/// The core of eq. 3: every head's points read bilinearly from its share of the value rows
/// (zeros outside a map) and summed with their weights.
///
/// # Shapes
/// - `value`: `[batch, tokens, heads, head_dim]`, the levels' rows as [`Levels::rows`].
/// - `shapes`: each level's `(h, w)`; `extent`: as [`Levels::extent`].
/// - `locations`: `[batch, queries, heads, levels, points, 2]`, `(x, y)` in [0, 1] of each image's
///   extent.
/// - `weights`: `[batch, queries, heads, levels, points]`.
/// - returns `[batch, queries, heads * head_dim]`.
pub fn sample(
    value: Tensor<4>,
    shapes: &[(usize, usize)],
    extent: &[[f32; 2]],
    locations: Tensor<6>,
    weights: Tensor<5>,
) -> Tensor<3> {
    let [batch, tokens, _, _] = value.dims();
    let [_, _, _, levels, _, _] = locations.dims();
    assert_eq!(shapes.len(), levels, "one shape per level");
    assert_eq!(
        extent.len(),
        batch * levels,
        "one extent per image and level"
    );
    assert_eq!(
        shapes.iter().map(|(h, w)| h * w).sum::<usize>(),
        tokens,
        "the levels' cells are the value's rows"
    );
    let device = value.device();
    let f32s = value.dtype() == DType::F32 && locations.dtype() == DType::F32;
    if !device.is_autodiff() && device == Device::flex() && f32s && host_sampling_enabled() {
        return sample_on_host(value, shapes, extent, locations, weights);
    }
    sample_as_tensors(value, shapes, extent, locations, weights)
}

/// [`sample`] at inference on Flex: one loop over the queries' points on the host, in parallel
/// over (image, query), instead of [`sample_as_tensors`]'s forty-odd tensor ops over the grid of
/// points and its gather of four value rows per point. The same arithmetic per tap (cell
/// `location * extent - 0.5`, bilinear weights `(1 - f)` or `f`, zero outside the map, times the
/// point's weight); each output sums its taps in the composite's order (level, point, tap), so the
/// two agree to rounding (tested below). No gradient: training keeps the tensor form.
///
/// # Shapes
/// As [`sample`].
pub fn sample_on_host(
    value: Tensor<4>,
    shapes: &[(usize, usize)],
    extent: &[[f32; 2]],
    locations: Tensor<6>,
    weights: Tensor<5>,
) -> Tensor<3> {
    use rayon::prelude::*;
    let [batch, tokens, heads, head_dim] = value.dims();
    let [_, queries, _, levels, points, _] = locations.dims();
    let device = value.device();
    let host = |t: TensorData| t.try_into_vec::<f32>().expect("f32 values on Flex");
    let value = host(value.into_data());
    let locations = host(locations.into_data());
    let weights = host(weights.into_data());
    let starts = level_starts(shapes);
    let d_model = heads * head_dim;
    let mut out = vec![0f32; batch * queries * d_model];
    out.par_chunks_mut(d_model)
        .enumerate()
        .for_each(|(row, out)| {
            let b = row / queries;
            for h in 0..heads {
                let out = &mut out[h * head_dim..(h + 1) * head_dim];
                for (l, &(height, width)) in shapes.iter().enumerate() {
                    let [ex, ey] = extent[b * levels + l];
                    for k in 0..points {
                        let point = ((row * heads + h) * levels + l) * points + k;
                        let weight = weights[point];
                        let x = locations[2 * point] * ex - 0.5;
                        let y = locations[2 * point + 1] * ey - 0.5;
                        let (x0, y0) = (x.floor(), y.floor());
                        let (fx, fy) = (x - x0, y - y0);
                        for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
                            let (xc, yc) = (x0 + dx, y0 + dy);
                            if xc < 0.0 || xc >= width as f32 || yc < 0.0 || yc >= height as f32 {
                                continue;
                            }
                            let wx = if dx == 0.0 { 1.0 - fx } else { fx };
                            let wy = if dy == 0.0 { 1.0 - fy } else { fy };
                            let tap = wx * wy * weight;
                            let cell = yc as usize * width + xc as usize;
                            let at = ((b * tokens + starts[l] + cell) * heads + h) * head_dim;
                            for (o, v) in out.iter_mut().zip(&value[at..at + head_dim]) {
                                *o += v * tap;
                            }
                        }
                    }
                }
            }
        });
    Tensor::from_data(TensorData::new(out, [batch, queries, d_model]), &device)
}

/// Each level's first row in the levels' concatenated rows.
fn level_starts(shapes: &[(usize, usize)]) -> Vec<usize> {
    shapes
        .iter()
        .scan(0, |start, (h, w)| {
            let here = *start;
            *start += h * w;
            Some(here)
        })
        .collect()
}

/// [`sample`] as tensor ops (training, and every device but Flex at inference): each point's four
/// taps as index and weight tensors over the grid of points, one gather of value rows, a weighted
/// sum.
///
/// # Shapes
/// As [`sample`].
pub fn sample_as_tensors(
    value: Tensor<4>,
    shapes: &[(usize, usize)],
    extent: &[[f32; 2]],
    locations: Tensor<6>,
    weights: Tensor<5>,
) -> Tensor<3> {
    let [batch, tokens, heads, head_dim] = value.dims();
    let [_, queries, _, levels, points, _] = locations.dims();
    let device = value.device();
    let grid = [batch, queries, heads, levels, points];
    // Per-level and per-image constants, broadcast over the grid.
    let along_levels = |f: &dyn Fn(usize) -> f32| {
        Tensor::<5>::from_data(
            TensorData::new(
                (0..levels).map(f).collect::<Vec<f32>>(),
                [1, 1, 1, levels, 1],
            ),
            &device,
        )
        .expand(grid)
    };
    let starts = level_starts(shapes);
    let width = along_levels(&|l| shapes[l].1 as f32);
    let height = along_levels(&|l| shapes[l].0 as f32);
    let start = along_levels(&|l| starts[l] as f32);
    let image = Tensor::<5>::from_data(
        TensorData::new(
            (0..batch)
                .map(|b| (b * tokens) as f32)
                .collect::<Vec<f32>>(),
            [batch, 1, 1, 1, 1],
        ),
        &device,
    )
    .expand(grid);
    let head = Tensor::<5>::from_data(
        TensorData::new(
            (0..heads).map(|h| h as f32).collect::<Vec<f32>>(),
            [1, 1, heads, 1, 1],
        ),
        &device,
    )
    .expand(grid);
    let extent = Tensor::<6>::from_data(
        TensorData::new(
            extent.iter().flatten().copied().collect::<Vec<f32>>(),
            [batch, 1, 1, levels, 1, 2],
        ),
        &device,
    );
    // Cells, `align_corners=False`: a location of 0 is the first cell's outer edge.
    let cells = (locations * extent).sub_scalar(0.5);
    let x = cells.clone().narrow(5, 0, 1).reshape(grid);
    let y = cells.narrow(5, 1, 1).reshape(grid);
    let (x0, y0) = (x.clone().floor().detach(), y.clone().floor().detach());
    let (fx, fy) = (x - x0.clone(), y - y0.clone());
    let mut rows = Vec::with_capacity(4);
    let mut taps = Vec::with_capacity(4);
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let xc = x0.clone().add_scalar(dx);
        let yc = y0.clone().add_scalar(dy);
        let inside = xc
            .clone()
            .greater_equal_elem(0.0)
            .bool_and(xc.clone().lower(width.clone()))
            .bool_and(yc.clone().greater_equal_elem(0.0))
            .bool_and(yc.clone().lower(height.clone()))
            .float();
        let wx = if dx == 0.0 {
            fx.ones_like() - fx.clone()
        } else {
            fx.clone()
        };
        let wy = if dy == 0.0 {
            fy.ones_like() - fy.clone()
        } else {
            fy.clone()
        };
        taps.push(wx * wy * inside.clone() * weights.clone());
        // A tap outside the map reads its level's first cell, at weight zero.
        let cell = (yc * width.clone() + xc) * inside;
        rows.push((image.clone() + start.clone() + cell) * heads as f32 + head.clone());
    }
    let n = batch * queries * heads * levels * points * 4;
    let rows = Tensor::stack::<6>(rows, 5).reshape([n]).int();
    let taps = Tensor::stack::<6>(taps, 5).reshape([n, 1]);
    (value
        .reshape([batch * tokens * heads, head_dim])
        .select(0, rows)
        * taps)
        .reshape([batch * queries, heads, levels * points * 4, head_dim])
        .sum_dim(2)
        .reshape([batch, queries, heads * head_dim])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map whose value at cell (y, x) is `10 y + x`, one head, one channel, one level.
    fn ramp(h: usize, w: usize, device: &Device) -> Tensor<4> {
        let v: Vec<f32> = (0..h * w).map(|i| (10 * (i / w) + i % w) as f32).collect();
        Tensor::from_data(TensorData::new(v, [1, h * w, 1, 1]), device)
    }

    fn one_point(x: f32, y: f32, device: &Device) -> Tensor<6> {
        Tensor::from_data(TensorData::new(vec![x, y], [1, 1, 1, 1, 1, 2]), device)
    }

    fn read(t: Tensor<3>) -> f32 {
        t.into_data().try_into_vec::<f32>().expect("f32")[0]
    }

    #[test]
    fn a_cell_centre_reads_the_cell_and_between_cells_interpolates() {
        let device = Device::flex();
        let (h, w) = (3, 4);
        let weight = Tensor::<5>::ones([1, 1, 1, 1, 1], &device);
        let at = |x: f32, y: f32| {
            read(sample(
                ramp(h, w, &device),
                &[(h, w)],
                &[[w as f32, h as f32]],
                one_point(x, y, &device),
                weight.clone(),
            ))
        };
        // Cell (1, 2)'s centre is at ((2 + 0.5) / 4, (1 + 0.5) / 3).
        assert!((at(2.5 / 4.0, 1.5 / 3.0) - 12.0).abs() < 1e-5);
        // Halfway between cells (1, 2) and (1, 3).
        assert!((at(3.0 / 4.0, 1.5 / 3.0) - 12.5).abs() < 1e-5);
        // Past the last column's centre the missing neighbour is zero: a quarter cell beyond
        // cell (1, 3)'s centre keeps three quarters of its 13.
        assert!((at(3.75 / 4.0, 1.5 / 3.0) - 0.75 * 13.0).abs() < 1e-5);
        // Far outside: nothing.
        assert_eq!(at(1.5, 0.5), 0.0);
    }

    /// Inference's host loop against the tensor form on two images with different extents, two
    /// levels, several heads and points, and locations well past every border.
    #[test]
    fn the_host_loop_samples_what_the_tensor_form_samples() {
        use burn::tensor::Distribution;
        let device = Device::flex();
        let (batch, queries, heads, head_dim, points) = (2, 7, 3, 5, 3);
        let shapes = [(4, 6), (2, 3)];
        let tokens = 24 + 6;
        let levels = shapes.len();
        let extent = vec![[6.0, 4.0], [3.0, 2.0], [4.5, 3.0], [2.25, 1.5]];
        let value = Tensor::<4>::random(
            [batch, tokens, heads, head_dim],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let locations = Tensor::<6>::random(
            [batch, queries, heads, levels, points, 2],
            Distribution::Uniform(-0.3, 1.3),
            &device,
        );
        let weights = Tensor::<5>::random(
            [batch, queries, heads, levels, points],
            Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let host = sample_on_host(
            value.clone(),
            &shapes,
            &extent,
            locations.clone(),
            weights.clone(),
        );
        let tensors = sample_as_tensors(value, &shapes, &extent, locations, weights);
        assert_eq!(host.dims(), [batch, queries, heads * head_dim]);
        let scale: f32 = tensors.clone().abs().max().into_scalar();
        let diff: f32 = (host - tensors).abs().max().into_scalar();
        assert!(scale > 0.1, "the points read something ({scale})");
        assert!(diff <= 1e-5 * scale, "host loop {diff} off the tensor form");
    }

    #[test]
    fn the_extent_maps_a_location_to_the_unpadded_part() {
        // The image covers 2 of the map's 4 columns (the rest is padding): x = 1 is the edge of
        // column 1, not of column 3.
        let device = Device::flex();
        let weight = Tensor::<5>::ones([1, 1, 1, 1, 1], &device);
        let got = read(sample(
            ramp(3, 4, &device),
            &[(3, 4)],
            &[[2.0, 3.0]],
            one_point(1.5 / 2.0, 0.5 / 3.0, &device),
            weight,
        ));
        assert!((got - 1.0).abs() < 1e-5, "{got}");
    }

    #[test]
    fn fresh_points_fan_out_around_the_box_and_weigh_alike() {
        let bias = offset_bias(4, 1, 2);
        // Head 0 along +x, head 1 along +y (cos 90 deg rounds to ~0), head 2 along -x.
        assert_eq!(&bias[0..4], &[1.0, 0.0, 2.0, 0.0]);
        assert!(bias[4].abs() < 1e-6 && (bias[5] - 1.0).abs() < 1e-6);
        assert!((bias[8] + 1.0).abs() < 1e-6 && bias[9].abs() < 1e-6);
        // A fresh attention on a constant map returns that constant through its projections:
        // the weights are uniform and every point lies inside the box.
        let device = Device::flex();
        let attention = DeformableAttentionConfig {
            d_model: 8,
            heads: 2,
            levels: 2,
            points: 2,
        }
        .init(&device);
        let shapes = vec![(4, 5), (2, 3)];
        let tokens = 26;
        let rows = Tensor::<3>::ones([1, tokens, 8], &device);
        let levels = Levels {
            rows: rows.clone(),
            shapes,
            extent: vec![[5.0, 4.0], [3.0, 2.0]],
            padding: None,
        };
        let query = Tensor::<3>::random([1, 3, 8], burn::tensor::Distribution::Default, &device);
        let reference = Tensor::<3>::from_data(
            TensorData::new(
                vec![
                    0.5f32, 0.5, 0.3, 0.3, 0.4, 0.5, 0.2, 0.2, 0.5, 0.5, 0.1, 0.1,
                ],
                [1, 3, 4],
            ),
            &device,
        );
        let got = attention.forward(query, reference, &levels);
        let want = attention
            .output_proj
            .forward(attention.value_proj.forward(rows.narrow(1, 0, 3)));
        let diff: f32 = (got - want).abs().max().into_scalar();
        assert!(diff < 1e-5, "a constant map read as {diff} off its value");
    }
}
