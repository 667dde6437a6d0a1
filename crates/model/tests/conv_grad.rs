//! A 2-D convolution on the Flex backend against PyTorch, output and gradients. Two are the
//! project's patches of burn's CPU backend (vendor/README.md): the weight gradient
//! (vendor/burn-flex/src/ops/conv_weight_grad.rs), the depthwise input gradient
//! (vendor/burn-flex/src/ops/conv_input_grad.rs) and the forward of strided depthwise and narrow
//! convolutions (`conv_plane_accumulate_strided` in vendor/burn-flex/src/ops/conv.rs); the other
//! input gradients and the bias gradient are burn's own. The depthwise input gradient is also
//! checked against its definition in f64 on the layouts EfficientNet uses (TensorFlow's "same"
//! padding, one-sided at stride 2) and a few more. The cases (tests/data/conv_grad_reference.json, made by
//! scripts/make_conv_grad_fixture.py) cover a narrow stem, depthwise layers at stride 1 and 2,
//! channel multipliers, groups, dilation, 1x1 projections and padding on one side only. The
//! depthwise forward pads by bounds, asymmetric padding included, where the other paths pad a copy
//! of the input: the last test holds the two to the bit. The comparison with PyTorch also runs on
//! LibTorch (scripts/test_tch.sh).

use burn::prelude::*;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use serde_json::Value;

mod common;

use common::{floats, relative_error, values};

fn dims<const D: usize>(v: &Value) -> [usize; D] {
    let d: Vec<usize> = v
        .as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_u64().expect("int") as usize)
        .collect();
    d.try_into().expect("rank")
}

fn usize_of(v: &Value) -> usize {
    v.as_u64().expect("int") as usize
}

/// On `$DETR_POSE_TEST_DEVICE` (flex unless scripts/test_tch.sh sets tch, whose convolution
/// gradients are the vendored burn-tch's aten::convolution_backward).
#[test]
fn convolution_gradients_match_pytorch() {
    let doc: Value = serde_json::from_str(include_str!("data/conv_grad_reference.json"))
        .expect("fixture is JSON");
    let device = common::test_device().autodiff();
    let cases = doc["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 14);
    for case in cases {
        let name = case["name"].as_str().expect("name");
        let x_shape = dims::<4>(&case["x_shape"]);
        let w_shape = dims::<4>(&case["weight_shape"]);
        let out_shape = dims::<4>(&case["out_shape"]);
        let [top, bottom, left, right] = dims::<4>(&case["padding"]);
        let (stride, dilation) = (usize_of(&case["stride"]), usize_of(&case["dilation"]));
        let options = ConvOptions::new_with_padding(
            [stride; 2],
            [(top, bottom), (left, right)],
            [dilation; 2],
            usize_of(&case["groups"]),
        );
        let x = Tensor::<4>::from_data(TensorData::new(floats(&case["x"]), x_shape), &device)
            .require_grad();
        let w = Tensor::<4>::from_data(TensorData::new(floats(&case["weight"]), w_shape), &device)
            .require_grad();
        let b = Tensor::<1>::from_data(
            TensorData::new(floats(&case["bias"]), [w_shape[0]]),
            &device,
        )
        .require_grad();
        let upstream = Tensor::<4>::from_data(
            TensorData::new(floats(&case["upstream"]), out_shape),
            &device,
        );
        let y = conv2d(x.clone(), w.clone(), Some(b.clone()), options);
        assert_eq!(y.dims(), out_shape, "{name}: output shape");
        let output = values(y.clone());
        let err = relative_error(&output, &floats(&case["output"]));
        println!("{name}: output, relative error {err:.2e}");
        assert!(err < 1e-5, "{name}: output off by {err} (relative)");
        let grads = (y * upstream).sum().backward();
        let got_w = values(w.grad(&grads).expect("gradient"));
        let got_x = values(x.grad(&grads).expect("gradient"));
        let got_b = values(b.grad(&grads).expect("gradient"));
        for (what, got, want) in [
            ("weight", &got_w, &case["grad_weight"]),
            ("input", &got_x, &case["grad_x"]),
            ("bias", &got_b, &case["grad_bias"]),
        ] {
            let err = relative_error(got, &floats(want));
            println!("{name}: {what} gradient, relative error {err:.2e}");
            assert!(
                err < 1e-5,
                "{name}: {what} gradient off by {err} (relative)"
            );
        }
    }
}

/// Every term of a 2-D convolution's definition: `tap(x_index, w_index, y_index)` for each output
/// element `y[b, co, oh, ow]`, input channel `ci` of its group and kernel offset `(kh, kw)` whose
/// input `x[b, g*cig + ci, ih, iw]` lies inside the image (padding read from its beginning, `pad`:
/// top, left), in that nesting order; indices into row-major `x [batch, c_in, in_h, in_w]`, `w
/// [c_out, c_in / groups, k_h, k_w]` and `y [batch, c_out, out_h, out_w]`. The forward and the
/// input gradient below are this walk with `y += w * x` and `dx += w * dy`.
fn for_each_tap(
    ([batch, c_in, in_h, in_w], [c_out, k_h, k_w], [out_h, out_w]): (
        [usize; 4],
        [usize; 3],
        [usize; 2],
    ),
    stride: [usize; 2],
    pad: [usize; 2],
    dilation: [usize; 2],
    groups: usize,
    mut tap: impl FnMut(usize, usize, usize),
) {
    let (cig, cog) = (c_in / groups, c_out / groups);
    for b in 0..batch {
        for co in 0..c_out {
            for (oh, ow) in (0..out_h).flat_map(|oh| (0..out_w).map(move |ow| (oh, ow))) {
                let yi = ((b * c_out + co) * out_h + oh) * out_w + ow;
                for ci in 0..cig {
                    for (kh, kw) in (0..k_h).flat_map(|kh| (0..k_w).map(move |kw| (kh, kw))) {
                        let ih = (oh * stride[0] + kh * dilation[0]) as isize - pad[0] as isize;
                        let iw = (ow * stride[1] + kw * dilation[1]) as isize - pad[1] as isize;
                        if ih < 0 || iw < 0 || ih >= in_h as isize || iw >= in_w as isize {
                            continue;
                        }
                        let channel = (co / cog) * cig + ci;
                        let xi = ((b * c_in + channel) * in_h + ih as usize) * in_w + iw as usize;
                        tap(xi, ((co * cig + ci) * k_h + kh) * k_w + kw, yi);
                    }
                }
            }
        }
    }
}

/// `dL/dx` of any 2-D convolution from its definition, one term at a time, in f64:
/// `dx[b, g*cig + ci, ih, iw] += W[co, ci, kh, kw] * dy[b, co, oh, ow]` for each output channel `co`
/// of group `g` (a depthwise-like convolution is `groups = c_in`, one input channel each). Padding
/// is read from its beginning (`pad`: top, left).
#[allow(clippy::too_many_arguments)]
fn input_grad_definition(
    w: &[f32],
    g: &[f32],
    [batch, c_in, in_h, in_w]: [usize; 4],
    [c_out, k_h, k_w]: [usize; 3],
    [out_h, out_w]: [usize; 2],
    stride: [usize; 2],
    pad: [usize; 2],
    dilation: [usize; 2],
    groups: usize,
) -> Vec<f32> {
    let mut dx = vec![0f64; batch * c_in * in_h * in_w];
    let taps = ([batch, c_in, in_h, in_w], [c_out, k_h, k_w], [out_h, out_w]);
    for_each_tap(taps, stride, pad, dilation, groups, |xi, wi, yi| {
        dx[xi] += f64::from(w[wi]) * f64::from(g[yi]);
    });
    dx.into_iter().map(|v| v as f32).collect()
}

/// Flex's `dL/dx` of `conv2d(x, w)` through autodiff, with an upstream gradient `g` drawn from a
/// fixed pattern: returns (dL/dx, g, the output's height and width).
fn flex_input_grad(
    x: Vec<f32>,
    w: Vec<f32>,
    x_shape: [usize; 4],
    w_shape: [usize; 4],
    options: ConvOptions<2>,
) -> (Vec<f32>, Vec<f32>, [usize; 2]) {
    let device = Device::flex().autodiff();
    let xt = Tensor::<4>::from_data(TensorData::new(x, x_shape), &device).require_grad();
    let wt = Tensor::<4>::from_data(TensorData::new(w, w_shape), &device);
    let y = conv2d(xt.clone(), wt, None, options);
    let [batch, c_out, out_h, out_w] = y.dims();
    let g: Vec<f32> = (0..batch * c_out * out_h * out_w)
        .map(|i| ((i * 53 % 31) as f32 - 15.0) / 9.0)
        .collect();
    let upstream = Tensor::<4>::from_data(
        TensorData::new(g.clone(), [batch, c_out, out_h, out_w]),
        &device,
    );
    let grads = (y * upstream).sum().backward();
    (
        values(xt.grad(&grads).expect("gradient")),
        g,
        [out_h, out_w],
    )
}

#[test]
fn depthwise_input_gradient_matches_its_definition() {
    // (channels in, multiplier, input h x w, kernel, stride, padding (top, bottom, left, right),
    // dilation)
    let cases = [
        // EfficientNet-Lite0's stride-2 layers: TensorFlow "same", the extra row and column after.
        (8, 1, [10, 12], [3, 3], [2, 2], [0, 1, 0, 1], [1, 1]),
        (5, 1, [11, 9], [5, 5], [2, 2], [1, 2, 1, 2], [1, 1]),
        (6, 1, [9, 40], [3, 3], [1, 1], [1, 1, 1, 1], [1, 1]),
        (3, 2, [8, 8], [3, 3], [2, 2], [1, 1, 0, 0], [1, 1]),
        (2, 1, [12, 7], [3, 3], [1, 2], [2, 2, 1, 1], [2, 1]),
        // A stride that leaves the last row and column unread.
        (3, 1, [8, 8], [3, 3], [2, 2], [0, 0, 0, 0], [1, 1]),
    ];
    for (c_in, m, [in_h, in_w], [k_h, k_w], stride, [top, bottom, left, right], dilation) in cases {
        let batch = 2;
        let c_out = c_in * m;
        let w: Vec<f32> = (0..c_out * k_h * k_w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let x: Vec<f32> = (0..batch * c_in * in_h * in_w)
            .map(|i| ((i * 29 % 17) as f32 - 8.0) / 5.0)
            .collect();
        let options =
            ConvOptions::new_with_padding(stride, [(top, bottom), (left, right)], dilation, c_in);
        let (got, g, out) = flex_input_grad(
            x,
            w.clone(),
            [batch, c_in, in_h, in_w],
            [c_out, 1, k_h, k_w],
            options,
        );
        let want = input_grad_definition(
            &w,
            &g,
            [batch, c_in, in_h, in_w],
            [c_out, k_h, k_w],
            out,
            stride,
            [top, left],
            dilation,
            c_in,
        );
        let err = relative_error(&got, &want);
        let label =
            format!("{c_in}x{m} {in_h}x{in_w} k{k_h} s{stride:?} p{top}{bottom}{left}{right}");
        println!("{label}: input gradient, relative error {err:.2e}");
        assert!(err < 1e-6, "{label}: off by {err} (relative)");
    }
}

/// One depthwise convolution run twice on the Flex backend: with its padding passed to the
/// convolution (the depthwise path pads by bounds, vendor/README.md) and on an explicitly padded
/// copy of the input with no padding of its own (what the EfficientNet backbone did before).
/// Returns (output, dL/dx, dL/dW) of each.
fn both_ways(
    x: &[f32],
    w: &[f32],
    [batch, c, h, wd]: [usize; 4],
    [k_h, k_w]: [usize; 2],
    stride: [usize; 2],
    [top, bottom, left, right]: [usize; 4],
) -> [[Vec<f32>; 3]; 2] {
    let device = Device::flex().autodiff();
    let run = |padded_copy: bool| -> [Vec<f32>; 3] {
        let xt = Tensor::<4>::from_data(TensorData::new(x.to_vec(), [batch, c, h, wd]), &device)
            .require_grad();
        let wt = Tensor::<4>::from_data(TensorData::new(w.to_vec(), [c, 1, k_h, k_w]), &device)
            .require_grad();
        let y = if padded_copy {
            let options = ConvOptions::new(stride, [0, 0], [1, 1], c);
            conv2d(
                xt.clone().pad((left, right, top, bottom), 0.0),
                wt.clone(),
                None,
                options,
            )
        } else {
            let options =
                ConvOptions::new_with_padding(stride, [(top, bottom), (left, right)], [1, 1], c);
            conv2d(xt.clone(), wt.clone(), None, options)
        };
        let [_, _, out_h, out_w] = y.dims();
        let g: Vec<f32> = (0..batch * c * out_h * out_w)
            .map(|i| ((i * 53 % 31) as f32 - 15.0) / 9.0)
            .collect();
        let upstream =
            Tensor::<4>::from_data(TensorData::new(g, [batch, c, out_h, out_w]), &device);
        let output = values(y.clone());
        let grads = (y * upstream).sum().backward();
        [
            output,
            values(xt.grad(&grads).expect("dx")),
            values(wt.grad(&grads).expect("dw")),
        ]
    };
    [run(false), run(true)]
}

#[test]
fn depthwise_padding_by_bounds_equals_a_padded_copy() {
    // (channels, input h x w, kernel, stride, padding (top, bottom, left, right)): EfficientNet-Lite0's
    // layers at TensorFlow "same" padding (one-sided on an even side at stride 2), sizes above and
    // below the depthwise kernel's 16 lanes, and a plane larger than its 8192-element switch.
    let cases = [
        (8, [10, 12], [3, 3], [2, 2], [0, 1, 0, 1]),
        (5, [11, 9], [5, 5], [2, 2], [1, 2, 1, 2]),
        (6, [28, 40], [5, 5], [2, 2], [1, 2, 1, 2]),
        (4, [9, 40], [3, 3], [1, 1], [1, 1, 1, 1]),
        (3, [13, 21], [5, 5], [1, 1], [2, 2, 2, 2]),
        (2, [100, 107], [3, 3], [1, 1], [1, 1, 1, 1]),
        (2, [160, 213], [3, 3], [2, 2], [0, 1, 1, 1]),
    ];
    for (c, [h, wd], [k_h, k_w], stride, pad) in cases {
        let batch = 2;
        let x: Vec<f32> = (0..batch * c * h * wd)
            .map(|i| ((i * 29 % 17) as f32 - 8.0) / 5.0)
            .collect();
        let w: Vec<f32> = (0..c * k_h * k_w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let [bounds, copy] = both_ways(&x, &w, [batch, c, h, wd], [k_h, k_w], stride, pad);
        let label = format!("{c} {h}x{wd} k{k_h} s{stride:?} p{pad:?}");
        for (what, got, want) in [
            ("output", &bounds[0], &copy[0]),
            ("input gradient", &bounds[1], &copy[1]),
            ("weight gradient", &bounds[2], &copy[2]),
        ] {
            assert_eq!(got.len(), want.len(), "{label}: {what} size");
            let same = got
                .iter()
                .zip(want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{label}: {what} differs from the padded copy's");
        }
    }

    // A non-finite weight meets the skipped padding as 0 * inf = NaN, the end padding alone too.
    let (c, h, wd) = (2, 6, 6);
    let x = vec![1.0f32; c * h * wd];
    let mut w = vec![0.5f32; c * 9];
    w[8] = f32::INFINITY; // the bottom-right tap of channel 0 reads the end padding
    let [bounds, copy] = both_ways(&x, &w, [1, c, h, wd], [3, 3], [2, 2], [0, 1, 0, 1]);
    let nan = |v: &[f32]| v.iter().map(|x| x.is_nan()).collect::<Vec<_>>();
    assert!(
        nan(&copy[0]).iter().any(|&n| n),
        "the padded copy has NaN outputs"
    );
    assert_eq!(
        nan(&bounds[0]),
        nan(&copy[0]),
        "NaN outputs where the padded copy has them"
    );
}

/// Forward convolution on Flex (no autodiff) of `x` `[batch, c_in, h, w]`.
fn conv_forward(
    x: &[f32],
    w: &[f32],
    [batch, c_in, h, wd]: [usize; 4],
    [c_out, k_h, k_w]: [usize; 3],
    [top, bottom, left, right]: [usize; 4],
    dilation: [usize; 2],
    groups: usize,
) -> (Vec<f32>, [usize; 4]) {
    let device = Device::flex();
    let xt = Tensor::<4>::from_data(TensorData::new(x.to_vec(), [batch, c_in, h, wd]), &device);
    let wt = Tensor::<4>::from_data(
        TensorData::new(w.to_vec(), [c_out, c_in / groups, k_h, k_w]),
        &device,
    );
    let options =
        ConvOptions::new_with_padding([1, 1], [(top, bottom), (left, right)], dilation, groups);
    let y = conv2d(xt, wt, None, options);
    let dims = y.dims();
    (values(y), dims)
}

#[test]
fn short_rows_at_stride_1_equal_the_row_loops_to_the_bit() {
    // Planes under 64 output columns take the whole-plane loop (vendor/README.md, "Depthwise
    // planes as one loop"); the same plane widened with zero columns to over 64 takes the row
    // loops, and its first columns must hold the same bits: the zeros it reads stand where the
    // narrow plane's end padding was skipped. Depthwise layers (EfficientNet's 3x3 and 5x5,
    // one-sided padding, dilation 2) and the small-channel path (groups 1, 2 -> 3 channels).
    // (input channels, output channels, input h x w, kernel, padding t/b/l/r, dilation)
    type Case = (usize, usize, [usize; 2], [usize; 2], [usize; 4], [usize; 2]);
    let cases: [Case; 6] = [
        (6, 6, [20, 27], [3, 3], [1, 1, 1, 1], [1, 1]),
        (5, 5, [10, 14], [5, 5], [2, 2, 2, 2], [1, 1]),
        (4, 4, [13, 9], [5, 5], [1, 2, 1, 2], [1, 1]),
        (3, 3, [12, 40], [3, 3], [0, 1, 0, 1], [2, 2]),
        (2, 2, [7, 1], [3, 3], [1, 1, 1, 1], [1, 1]),
        (2, 3, [11, 21], [3, 5], [1, 1, 2, 2], [1, 1]),
    ];
    for (c_in, c_out, [h, wd], [k_h, k_w], [top, bottom, left, right], dilation) in cases {
        let groups = if c_in == c_out { c_in } else { 1 };
        let batch = 2;
        let x: Vec<f32> = (0..batch * c_in * h * wd)
            .map(|i| ((i * 29 % 17) as f32 - 8.0) / 5.0 + 1e-3 * (i % 7) as f32)
            .collect();
        let w: Vec<f32> = (0..c_out * (c_in / groups) * k_h * k_w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let label = format!("{c_in}->{c_out} {h}x{wd} k{k_h}x{k_w} p{top},{bottom},{left},{right}");
        let (narrow, [_, _, out_h, out_w]) = conv_forward(
            &x,
            &w,
            [batch, c_in, h, wd],
            [c_out, k_h, k_w],
            [top, bottom, left, right],
            dilation,
            groups,
        );
        assert!(
            out_w < 64,
            "{label}: the narrow plane must take the whole-plane loop"
        );
        let wide_w = 80;
        let mut wide_x = vec![0.0f32; batch * c_in * h * wide_w];
        for (row, src) in x.chunks_exact(wd).enumerate() {
            wide_x[row * wide_w..row * wide_w + wd].copy_from_slice(src);
        }
        let (wide, [_, _, wide_h, wide_out_w]) = conv_forward(
            &wide_x,
            &w,
            [batch, c_in, h, wide_w],
            [c_out, k_h, k_w],
            [top, bottom, left, 0],
            dilation,
            groups,
        );
        assert_eq!(wide_h, out_h, "{label}");
        assert!(
            wide_out_w >= 64,
            "{label}: the wide plane must take the row loops"
        );
        for (plane, rows) in narrow.chunks_exact(out_h * out_w).enumerate() {
            for (oh, row) in rows.chunks_exact(out_w).enumerate() {
                let start = (plane * wide_h + oh) * wide_out_w;
                let want = &wide[start..start + out_w];
                let same = row
                    .iter()
                    .zip(want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{label}: plane {plane} row {oh}: {row:?} against {want:?}"
                );
            }
        }
    }
}

/// The forward of `x [batch, c_in, h, w]` by `w [c_out, c_in / groups, k_h, k_w]` from its
/// definition, in f64.
#[allow(clippy::too_many_arguments)]
fn conv_definition(
    x: &[f32],
    w: &[f32],
    [batch, c_in, in_h, in_w]: [usize; 4],
    [c_out, k_h, k_w]: [usize; 3],
    stride: [usize; 2],
    pad: [usize; 2],
    dilation: [usize; 2],
    groups: usize,
) -> (Vec<f64>, [usize; 2]) {
    let out = |size: usize, k: usize, s: usize, p: usize, d: usize| {
        (size + 2 * p - d * (k - 1) - 1) / s + 1
    };
    let (out_h, out_w) = (
        out(in_h, k_h, stride[0], pad[0], dilation[0]),
        out(in_w, k_w, stride[1], pad[1], dilation[1]),
    );
    let mut y = vec![0f64; batch * c_out * out_h * out_w];
    let taps = ([batch, c_in, in_h, in_w], [c_out, k_h, k_w], [out_h, out_w]);
    for_each_tap(taps, stride, pad, dilation, groups, |xi, wi, yi| {
        y[yi] += f64::from(w[wi]) * f64::from(x[xi]);
    });
    (y, [out_h, out_w])
}

/// Flex's general forward (vendor/burn-flex/src/ops/conv_unfolded.rs: im2col in NCHW and one GEMM
/// per image, group and band of output rows) against the definition in f64, on layouts it takes:
/// enough input channels and columns that the output rows split into bands (and a last, shorter
/// band), a strided 1x1 projection, groups with dilation, a 7x7 stem at stride 2 with a bias.
#[test]
fn general_forward_matches_its_definition_across_bands() {
    let device = Device::flex();
    // (batch, c_in, input h x w, c_out, kernel, stride, padding, dilation, groups, bias)
    let cases = [
        (
            1,
            512,
            [23, 100],
            2,
            [3, 3],
            [1, 1],
            [1, 1],
            [1, 1],
            1,
            false,
        ),
        (2, 16, [9, 11], 8, [1, 1], [2, 2], [0, 0], [1, 1], 1, false),
        (1, 6, [13, 10], 4, [3, 3], [2, 1], [2, 1], [2, 1], 2, false),
        (1, 3, [31, 40], 5, [7, 7], [2, 2], [3, 3], [1, 1], 1, true),
    ];
    for (batch, c_in, [in_h, in_w], c_out, [k_h, k_w], stride, pad, dilation, groups, with_bias) in
        cases
    {
        let w: Vec<f32> = (0..c_out * (c_in / groups) * k_h * k_w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 13.0)
            .collect();
        let x: Vec<f32> = (0..batch * c_in * in_h * in_w)
            .map(|i| ((i * 29 % 17) as f32 - 8.0) / 5.0)
            .collect();
        let bias: Vec<f32> = (0..c_out).map(|i| i as f32 * 0.25 - 0.5).collect();
        let (mut want, [out_h, out_w]) = conv_definition(
            &x,
            &w,
            [batch, c_in, in_h, in_w],
            [c_out, k_h, k_w],
            stride,
            pad,
            dilation,
            groups,
        );
        if with_bias {
            for (i, y) in want.iter_mut().enumerate() {
                *y += f64::from(bias[i / (out_h * out_w) % c_out]);
            }
        }
        let options = ConvOptions::new(stride, pad, dilation, groups);
        let y = conv2d(
            Tensor::<4>::from_data(TensorData::new(x, [batch, c_in, in_h, in_w]), &device),
            Tensor::<4>::from_data(
                TensorData::new(w, [c_out, c_in / groups, k_h, k_w]),
                &device,
            ),
            with_bias.then(|| Tensor::<1>::from_data(TensorData::new(bias, [c_out]), &device)),
            options,
        );
        assert_eq!(y.dims(), [batch, c_out, out_h, out_w], "case c_in {c_in}");
        let got = values(y);
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        let worst = got
            .iter()
            .zip(&want)
            .fold(0f64, |m, (&g, &w)| m.max((f64::from(g) - w).abs()));
        println!(
            "c_in {c_in}, {k_h}x{k_w}/{}: largest error {worst:.2e} of {scale:.2e}",
            stride[0]
        );
        assert!(
            worst <= 2e-6 * scale,
            "c_in {c_in}: off by {worst} (outputs up to {scale})"
        );
    }
}

/// Flex's input gradient of convolutions with several input channels per group
/// (vendor/burn-flex/src/ops/conv_unfolded.rs, `input_grad`: one GEMM per image, group and band of
/// output rows into columns, then col2im; a plain 1x1 as one GEMM into `dx`) against the
/// definition in f64: bands with a shorter last one, the plain 1x1, a strided 1x1, groups with
/// dilation and one-sided padding, the 7x7 stem at stride 2.
#[test]
fn general_input_gradient_matches_its_definition_across_bands() {
    // (batch, c_in, input h x w, c_out, kernel, stride, padding (top, bottom, left, right),
    // dilation, groups)
    let cases = [
        (
            1,
            512,
            [23, 100],
            2,
            [3, 3],
            [1, 1],
            [1, 1, 1, 1],
            [1, 1],
            1,
        ),
        (2, 16, [9, 11], 8, [1, 1], [1, 1], [0, 0, 0, 0], [1, 1], 1),
        (2, 16, [9, 11], 8, [1, 1], [2, 2], [0, 0, 0, 0], [1, 1], 1),
        (1, 6, [13, 10], 4, [3, 3], [2, 1], [2, 2, 1, 1], [2, 1], 2),
        (2, 4, [10, 12], 6, [3, 3], [2, 2], [0, 1, 0, 1], [1, 1], 1),
        (1, 3, [31, 40], 5, [7, 7], [2, 2], [3, 3, 3, 3], [1, 1], 1),
    ];
    for (
        batch,
        c_in,
        [in_h, in_w],
        c_out,
        [k_h, k_w],
        stride,
        [top, bottom, left, right],
        dilation,
        groups,
    ) in cases
    {
        let cig = c_in / groups;
        let w: Vec<f32> = (0..c_out * cig * k_h * k_w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 13.0)
            .collect();
        let x: Vec<f32> = (0..batch * c_in * in_h * in_w)
            .map(|i| ((i * 29 % 17) as f32 - 8.0) / 5.0)
            .collect();
        let options =
            ConvOptions::new_with_padding(stride, [(top, bottom), (left, right)], dilation, groups);
        let (got, g, out) = flex_input_grad(
            x,
            w.clone(),
            [batch, c_in, in_h, in_w],
            [c_out, cig, k_h, k_w],
            options,
        );
        let want = input_grad_definition(
            &w,
            &g,
            [batch, c_in, in_h, in_w],
            [c_out, k_h, k_w],
            out,
            stride,
            [top, left],
            dilation,
            groups,
        );
        let err = relative_error(&got, &want);
        let label = format!(
            "c_in {c_in} {in_h}x{in_w} k{k_h} s{stride:?} p{top}{bottom}{left}{right} g{groups}"
        );
        println!("{label}: input gradient, relative error {err:.2e}");
        assert!(err < 1e-6, "{label}: off by {err} (relative)");
    }
}
