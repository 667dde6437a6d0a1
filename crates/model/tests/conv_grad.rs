//! A 2-D convolution on the Flex backend against PyTorch, output and gradients. Two are the
//! project's patches of burn's CPU backend (vendor/README.md): the weight gradient
//! (vendor/burn-flex/src/ops/conv_weight_grad.rs) and the forward of strided depthwise and narrow
//! convolutions (`conv_plane_accumulate_strided` in vendor/burn-flex/src/ops/conv.rs); the input
//! and bias gradients are burn's own. The cases (tests/data/conv_grad_reference.json, made by
//! scripts/make_conv_grad_fixture.py) cover a narrow stem, depthwise layers at stride 1 and 2,
//! channel multipliers, groups, dilation, 1x1 projections and padding on one side only.

use burn::prelude::*;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use serde_json::Value;

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number") as f32)
        .collect()
}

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

/// Largest difference relative to the reference's largest magnitude (at least 1).
fn relative_error(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0f32, f32::max)
        / scale
}

#[test]
fn convolution_gradients_match_pytorch() {
    let doc: Value = serde_json::from_str(include_str!("data/conv_grad_reference.json"))
        .expect("fixture is JSON");
    let device = Device::flex().autodiff();
    let cases = doc["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 12);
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
        let output: Vec<f32> = y.clone().into_data().try_into_vec::<f32>().expect("f32");
        let err = relative_error(&output, &floats(&case["output"]));
        println!("{name}: output, relative error {err:.2e}");
        assert!(err < 1e-5, "{name}: output off by {err} (relative)");
        let grads = (y * upstream).sum().backward();
        let grad = |t: Tensor<4>| -> Vec<f32> {
            t.grad(&grads)
                .expect("gradient")
                .into_data()
                .try_into_vec::<f32>()
                .expect("f32")
        };
        let got_w = grad(w);
        let got_x = grad(x);
        let got_b: Vec<f32> = b
            .grad(&grads)
            .expect("gradient")
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32");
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
