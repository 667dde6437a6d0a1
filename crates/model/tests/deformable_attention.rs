//! Deformable attention (crates/model/src/nn/deformable_attention.rs) against PyTorch: the sampling
//! core against `F.grid_sample` (bilinear, zeros outside, `align_corners=False`), output and the
//! gradients to the values, the sampling locations and the attention weights; and the whole
//! attention (projections, box-form locations, the softmax over a head's points) with the
//! fixture's weights, output and the gradients to the query and the levels' rows. The cases
//! (tests/data/deformable_reference.json, made in f64 by scripts/make_deformable_fixture.py) put
//! points past every border, on maps one cell high or wide, and on two levels of different sizes.
//! The outputs are checked on the autodiff device (the tensor form training runs) and off it (on
//! Flex, inference's host loop).

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use detr_pose_model::nn::deformable_attention::{DeformableAttentionConfig, Levels, sample};
use serde_json::Value;

mod common;

use common::{floats, relative_error, values};

fn size(v: &Value, key: &str) -> usize {
    v[key].as_u64().expect("int") as usize
}

fn check(name: &str, what: &str, got: &[f32], want: &Value) {
    let err = relative_error(got, &floats(want));
    println!("{name}: {what}, relative error {err:.2e}");
    assert!(err < 1e-5, "{name}: {what} off by {err} (relative)");
}

fn shapes(case: &Value) -> Vec<(usize, usize)> {
    case["shapes"]
        .as_array()
        .expect("shapes")
        .iter()
        .map(|s| {
            let s = s.as_array().expect("pair");
            (
                s[0].as_u64().expect("h") as usize,
                s[1].as_u64().expect("w") as usize,
            )
        })
        .collect()
}

/// A PyTorch linear layer (`weight` `[out, in]`) as burn's (`[in, out]`).
fn linear(layer: &Value, d_in: usize, device: &Device) -> Linear {
    let weight = floats(&layer["weight"]);
    let bias = floats(&layer["bias"]);
    let d_out = bias.len();
    let mut out = LinearConfig::new(d_in, d_out).init(device);
    let w = Tensor::<2>::from_data(TensorData::new(weight, [d_out, d_in]), device).transpose();
    out.weight = Param::from_tensor(w);
    out.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(bias, [d_out]),
        device,
    )));
    out
}

#[test]
fn deformable_attention_matches_pytorch() {
    let doc: Value = serde_json::from_str(include_str!("data/deformable_reference.json"))
        .expect("fixture is JSON");
    let device = common::test_device().autodiff();
    let cases = doc["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 4);
    for case in cases {
        let name = case["name"].as_str().expect("name");
        let shapes = shapes(case);
        let levels = shapes.len();
        let tokens: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let (batch, queries, heads, points) = (
            size(case, "batch"),
            size(case, "queries"),
            size(case, "heads"),
            size(case, "points"),
        );
        // The fixture's locations are in [0, 1] of each whole map.
        let extent: Vec<[f32; 2]> = (0..batch)
            .flat_map(|_| shapes.iter().map(|&(h, w)| [w as f32, h as f32]))
            .collect();
        let tensor = |key: &str| floats(&case[key]);
        match case["kind"].as_str().expect("kind") {
            "core" => {
                let head_dim = size(case, "head_dim");
                let value = Tensor::<4>::from_data(
                    TensorData::new(tensor("value"), [batch, tokens, heads, head_dim]),
                    &device,
                )
                .require_grad();
                let locations = Tensor::<6>::from_data(
                    TensorData::new(
                        tensor("locations"),
                        [batch, queries, heads, levels, points, 2],
                    ),
                    &device,
                )
                .require_grad();
                let weights = Tensor::<5>::from_data(
                    TensorData::new(tensor("weights"), [batch, queries, heads, levels, points]),
                    &device,
                )
                .require_grad();
                let grad_out = Tensor::<3>::from_data(
                    TensorData::new(tensor("grad_out"), [batch, queries, heads * head_dim]),
                    &device,
                );
                let out = sample(
                    value.clone(),
                    &shapes,
                    &extent,
                    locations.clone(),
                    weights.clone(),
                );
                check(name, "output", &values(out.clone()), &case["out"]);
                // Off the autodiff device Flex samples on the host (`sample_on_host`).
                let inference = sample(
                    value.clone().inner(),
                    &shapes,
                    &extent,
                    locations.clone().inner(),
                    weights.clone().inner(),
                );
                check(name, "inference output", &values(inference), &case["out"]);
                let grads = (out * grad_out).sum().backward();
                check(
                    name,
                    "value gradient",
                    &values(value.grad(&grads).expect("gradient")),
                    &case["grad_value"],
                );
                check(
                    name,
                    "location gradient",
                    &values(locations.grad(&grads).expect("gradient")),
                    &case["grad_locations"],
                );
                check(
                    name,
                    "weight gradient",
                    &values(weights.grad(&grads).expect("gradient")),
                    &case["grad_weights"],
                );
            }
            "module" => {
                let d_model = size(case, "d_model");
                let mut attention = DeformableAttentionConfig {
                    d_model,
                    heads,
                    levels,
                    points,
                }
                .init(&device);
                let layers = &case["layers"];
                attention.value_proj = linear(&layers["value_proj"], d_model, &device);
                attention.sampling_offsets = linear(&layers["sampling_offsets"], d_model, &device);
                attention.attention_weights =
                    linear(&layers["attention_weights"], d_model, &device);
                attention.output_proj = linear(&layers["output_proj"], d_model, &device);
                let query = Tensor::<3>::from_data(
                    TensorData::new(tensor("query"), [batch, queries, d_model]),
                    &device,
                )
                .require_grad();
                let rows = Tensor::<3>::from_data(
                    TensorData::new(tensor("inputs"), [batch, tokens, d_model]),
                    &device,
                )
                .require_grad();
                let reference = Tensor::<3>::from_data(
                    TensorData::new(tensor("reference"), [batch, queries, 4]),
                    &device,
                );
                let grad_out = Tensor::<3>::from_data(
                    TensorData::new(tensor("grad_out"), [batch, queries, d_model]),
                    &device,
                );
                let levels = Levels {
                    rows: rows.clone(),
                    shapes: shapes.clone(),
                    extent,
                    padding: None,
                };
                let out = attention.forward(query.clone(), reference.clone(), &levels);
                check(name, "output", &values(out.clone()), &case["out"]);
                let inference = attention.valid().forward(
                    query.clone().inner(),
                    reference.clone().inner(),
                    &Levels {
                        rows: rows.clone().inner(),
                        ..levels.clone()
                    },
                );
                check(name, "inference output", &values(inference), &case["out"]);
                let grads = (out * grad_out).sum().backward();
                check(
                    name,
                    "query gradient",
                    &values(query.grad(&grads).expect("gradient")),
                    &case["grad_query"],
                );
                check(
                    name,
                    "input gradient",
                    &values(rows.grad(&grads).expect("gradient")),
                    &case["grad_inputs"],
                );
            }
            other => panic!("{name}: unknown case kind {other}"),
        }
    }
}

/// Padding cells are read as zeros: the same attention on a map padded on the right reads what it
/// reads on the unpadded map when the extent says where the image ends.
#[test]
fn padding_cells_read_as_zeros_and_the_extent_keeps_locations_on_the_image() {
    let device = common::test_device();
    let attention = DeformableAttentionConfig {
        d_model: 8,
        heads: 2,
        levels: 1,
        points: 3,
    }
    .init(&device);
    let (h, w, padded_w) = (3usize, 4usize, 6usize);
    let rows: Vec<f32> = (0..h * w * 8)
        .map(|i| ((i * 37) % 11) as f32 / 11.0 - 0.5)
        .collect();
    let plain = Tensor::<3>::from_data(TensorData::new(rows.clone(), [1, h * w, 8]), &device);
    // The same cells in a map two columns wider whose extra cells hold garbage, marked padding.
    let mut wide = Vec::new();
    let mut padding = Vec::new();
    for y in 0..h {
        for x in 0..padded_w {
            if x < w {
                wide.extend_from_slice(&rows[(y * w + x) * 8..(y * w + x + 1) * 8]);
            } else {
                wide.extend([9.0f32; 8]);
            }
            padding.push(x >= w);
        }
    }
    let query = Tensor::<3>::from_data(
        TensorData::new(
            (0..16).map(|i| (i as f32 * 0.3).sin()).collect::<Vec<_>>(),
            [1, 2, 8],
        ),
        &device,
    );
    // Boxes whose points reach past the image's right edge.
    let reference = Tensor::<3>::from_data(
        TensorData::new(vec![0.9f32, 0.5, 0.6, 0.6, 0.2, 0.3, 0.3, 0.4], [1, 2, 4]),
        &device,
    );
    let on = |rows: Tensor<3>, shape: (usize, usize), padding: Option<Tensor<2, Bool>>| {
        let levels = Levels {
            rows,
            shapes: vec![shape],
            extent: vec![[w as f32, h as f32]],
            padding,
        };
        values(attention.forward(query.clone(), reference.clone(), &levels))
    };
    let want = on(plain, (h, w), None);
    let cells = h * padded_w;
    let got = on(
        Tensor::from_data(TensorData::new(wide, [1, cells, 8]), &device),
        (h, padded_w),
        Some(Tensor::from_data(
            TensorData::new(padding, [1, cells]),
            &device,
        )),
    );
    let err = relative_error(&got, &want);
    assert!(err < 1e-6, "padded map read {err} off the unpadded one");
}
