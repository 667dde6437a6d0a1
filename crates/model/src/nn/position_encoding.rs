//! DETR's `PositionEmbeddingSine` (facebookresearch/detr `models/position_encoding.py`) with
//! `normalize=True`, temperature 10000, scale 2 pi, honouring the padding mask: positions are the
//! cumulative count of real (not padded) pixels along each axis, normalised by the row / column total.
//!
//! Same formula as DETR; the interleave of sin (even channels) and cos (odd channels) is written as a
//! parity select instead of stack + flatten.

use burn::prelude::*;

/// DETR's temperature.
pub const TEMPERATURE: f32 = 10000.0;
/// DETR's scale of the normalised position (2 pi).
pub const SCALE: f32 = 2.0 * std::f32::consts::PI;
/// DETR's epsilon in the normalisation.
const EPS: f32 = 1e-6;

/// Sine position encoding of a feature map's padding mask.
///
/// # Shapes
/// - `mask`: `[batch, h, w]`, true = padding.
/// - returns `[batch, d_model, h, w]`: channels `0..d_model/2` encode y, the rest x; within each half
///   channel `2k` is `sin(p / T^(2k / (d_model/2)))`, `2k + 1` the cosine at the same frequency, with
///   p = (cumulative real pixels) / (total real pixels in that column or row + 1e-6) * 2 pi.
pub fn sine_position_encoding(mask: Tensor<3, Bool>, d_model: usize) -> Tensor<4> {
    assert!(d_model.is_multiple_of(2), "d_model {d_model} must be even");
    let [batch, h, w] = mask.dims();
    let device = mask.device();
    let features = d_model / 2;
    let not_mask = mask.bool_not().float(); // [batch, h, w]
    let y_embed = not_mask.clone().cumsum(1);
    let x_embed = not_mask.cumsum(2);
    let y_total = y_embed.clone().slice([0..batch, h - 1..h, 0..w]); // [batch, 1, w]
    let x_total = x_embed.clone().slice([0..batch, 0..h, w - 1..w]); // [batch, h, 1]
    let y_embed = y_embed / (y_total + EPS) * SCALE;
    let x_embed = x_embed / (x_total + EPS) * SCALE;

    let dim_t: Vec<f32> = (0..features)
        .map(|i| TEMPERATURE.powf((2 * (i / 2)) as f32 / features as f32))
        .collect();
    let even: Vec<f32> = (0..features)
        .map(|i| if i % 2 == 0 { 1.0 } else { 0.0 })
        .collect();
    let dim_t = Tensor::<1>::from_floats(dim_t.as_slice(), &device).reshape([1, 1, 1, features]);
    let even = Tensor::<1>::from_floats(even.as_slice(), &device).reshape([1, 1, 1, features]);
    let odd = even.clone().neg() + 1.0;

    let encode = |embed: Tensor<3>| {
        let phase = embed.unsqueeze_dim::<4>(3) / dim_t.clone(); // [batch, h, w, features]
        phase.clone().sin() * even.clone() + phase.cos() * odd.clone()
    };
    let pos_y = encode(y_embed);
    let pos_x = encode(x_embed);
    Tensor::cat(vec![pos_y, pos_x], 3).permute([0, 3, 1, 2]) // [batch, d_model, h, w]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_mask_by_hand() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        // One image, 3x3 feature map, last column padded: 3 real rows, 2 real columns.
        let row = [false, false, true];
        let mask = Tensor::<3, Bool>::from_data(TensorData::from([[row, row, row]]), &device);
        let pos = sine_position_encoding(mask, 4); // 2 features per axis: sin(p), cos(p) (dim_t 1, 1)
        assert_eq!(pos.dims(), [1, 4, 3, 3]);
        let v: Vec<f32> = pos.into_data().try_to_vec().expect("f32");
        let at = |c: usize, y: usize, x: usize| v[c * 9 + y * 3 + x];
        let turn = 2.0 * std::f32::consts::PI;
        for y in 0..3 {
            for x in 0..3 {
                // y counts real pixels down the column: 1, 2, 3 of 3; a padded column counts none.
                let py = if x == 2 {
                    0.0
                } else {
                    (y + 1) as f32 / (3.0 + 1e-6) * turn
                };
                // x counts along the row: 1, 2, then the padded column repeats 2; of 2 real.
                let px = (x + 1).min(2) as f32 / (2.0 + 1e-6) * turn;
                assert!((at(0, y, x) - py.sin()).abs() < 1e-5, "sin y at {y},{x}");
                assert!((at(1, y, x) - py.cos()).abs() < 1e-5, "cos y at {y},{x}");
                assert!((at(2, y, x) - px.sin()).abs() < 1e-5, "sin x at {y},{x}");
                assert!((at(3, y, x) - px.cos()).abs() < 1e-5, "cos x at {y},{x}");
            }
        }
        // Concretely: the first real column sits at half a turn, the first row at a third.
        assert!((at(3, 0, 0) + 1.0).abs() < 1e-4);
        assert!((at(1, 0, 0) + 0.5).abs() < 1e-4);
    }

    #[test]
    fn frequencies_follow_temperature() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let mask = Tensor::<3, Bool>::from_data(TensorData::from([[[false; 4]; 1]]), &device);
        let pos = sine_position_encoding(mask, 8); // features 4: dim_t = [1, 1, 100, 100]
        let v: Vec<f32> = pos.into_data().try_to_vec().expect("f32");
        // x channels 4..8 at column 0: p = 1/4 * 2pi = pi/2.
        let p = std::f32::consts::FRAC_PI_2;
        let want = [p.sin(), p.cos(), (p / 100.0).sin(), (p / 100.0).cos()];
        for (k, want) in want.iter().enumerate() {
            let got = v[(4 + k) * 4];
            assert!(
                (got - want).abs() < 1e-5,
                "channel {}: {got} vs {want}",
                4 + k
            );
        }
    }
}
