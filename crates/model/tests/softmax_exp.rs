//! The softmax rows and the fused attention of burn's CPU backend compute `exp` lanes at a time
//! (the project's patch, vendor/burn-flex/src/simd/exp.rs): their outputs must match the same
//! formulas in f64 on the host. Rows of every length around the vector width (the scalar tail),
//! arguments down to the flush-to-zero bound and past it, masked (`-inf`) entries, NaN, and both
//! attention paths (the whole score matrix, and key tiles with an online softmax).

use burn::prelude::*;
use burn::tensor::activation::softmax;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;

/// Deterministic values in `[lo, hi)` (a Weyl sequence; no RNG crate in the test).
fn spread(n: usize, lo: f32, hi: f32, phase: f64) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let u = ((i as f64 + 1.0) * 0.618_033_988_749_895 + phase).fract();
            lo + (hi - lo) * u as f32
        })
        .collect()
}

fn softmax_f64(row: &[f32]) -> Vec<f64> {
    let max = row.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x as f64));
    let exps: Vec<f64> = row.iter().map(|&x| (x as f64 - max).exp()).collect();
    let sum: f64 = exps.iter().sum();
    exps.iter().map(|e| e / sum).collect()
}

/// Largest error of a softmax row `got` against the f64 `want`, in units of what f32 allows:
/// 1.5e-6 relative (exp's polynomial, the sum, the normalisation) plus the rounding of the f32
/// shift `x - max`, which moves the argument by up to half an ulp of `|x - max|`. Entries the f32
/// result may flush to zero (below 1e-37 in the reference) count by their absolute error.
fn worst_error(row: &[f32], got: &[f32], want: &[f64]) -> f64 {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    row.iter()
        .zip(got.iter().zip(want))
        .map(|(&x, (&g, &w))| {
            let g = g as f64;
            if w.abs() < 1e-37 {
                (g - w).abs() * 1e30
            } else {
                let allowed = 1.5e-6 + 0.6e-7 * (x - max).abs() as f64;
                ((g - w) / w).abs() / allowed
            }
        })
        .fold(0.0, f64::max)
}

#[test]
fn softmax_rows_match_f64_for_every_tail_length() {
    let device = Device::flex();
    for len in (1..=40).chain([63, 64, 65, 540, 1000]) {
        let rows = 3;
        let mut values = spread(rows * len, -30.0, 4.0, len as f64 * 0.1);
        // A wide row: arguments past exp's flush-to-zero bound (-87.3) after the shift.
        for (i, v) in values[len..2 * len].iter_mut().enumerate() {
            *v = -95.0 + 100.0 * ((i as f32 * 0.37).sin() * 0.5 + 0.5);
        }
        // Masked entries in the last row (never all of them).
        for i in (2 * len + 1..3 * len).step_by(3) {
            values[i] = f32::NEG_INFINITY;
        }
        let out = softmax(
            Tensor::<2>::from_data(TensorData::new(values.clone(), [rows, len]), &device),
            1,
        )
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
        for r in 0..rows {
            let want = softmax_f64(&values[r * len..(r + 1) * len]);
            let row = &values[r * len..(r + 1) * len];
            let got = &out[r * len..(r + 1) * len];
            let err = worst_error(row, got, &want);
            assert!(
                err < 1.0,
                "row {r} of length {len}: {err} times the allowed error"
            );
            for (g, &w) in got.iter().zip(&want) {
                if w == 0.0 {
                    assert_eq!(*g, 0.0, "a masked entry of row {r}, length {len}");
                }
            }
            let sum: f64 = got.iter().map(|&g| g as f64).sum();
            assert!(
                (sum - 1.0).abs() < 2e-6,
                "row {r} of length {len} sums to {sum}"
            );
        }
    }
}

#[test]
fn a_nan_score_makes_its_row_nan_and_leaves_the_others() {
    let device = Device::flex();
    let len = 21;
    let mut values = spread(2 * len, -5.0, 5.0, 0.3);
    values[len + 9] = f32::NAN;
    let out = softmax(
        Tensor::<2>::from_data(TensorData::new(values.clone(), [2, len]), &device),
        1,
    )
    .into_data()
    .try_to_vec::<f32>()
    .unwrap();
    assert!(out[len..].iter().all(|x| x.is_nan()), "{:?}", &out[len..]);
    assert!(worst_error(&values[..len], &out[..len], &softmax_f64(&values[..len])) < 1.0);
}

/// `softmax(q k^T / sqrt(d) with masked keys at -inf) v` in f64, one (batch, head) at a time.
fn attention_f64(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: &[bool],
    [heads, seq_q, seq_kv, dim]: [usize; 4],
) -> Vec<f64> {
    let scale = 1.0 / (dim as f64).sqrt();
    let mut out = vec![0.0; heads * seq_q * dim];
    for h in 0..heads {
        for i in 0..seq_q {
            let scores: Vec<f32> = (0..seq_kv)
                .map(|j| {
                    if mask[(h * seq_q + i) * seq_kv + j] {
                        return f32::NEG_INFINITY;
                    }
                    let dot: f64 = (0..dim)
                        .map(|c| {
                            q[(h * seq_q + i) * dim + c] as f64
                                * k[(h * seq_kv + j) * dim + c] as f64
                        })
                        .sum();
                    (dot * scale) as f32
                })
                .collect();
            let weights = softmax_f64(&scores);
            for c in 0..dim {
                out[(h * seq_q + i) * dim + c] = (0..seq_kv)
                    .map(|j| weights[j] * v[(h * seq_kv + j) * dim + c] as f64)
                    .sum();
            }
        }
    }
    out
}

#[test]
fn fused_attention_matches_f64_on_both_paths() {
    let device = Device::flex();
    // 37 x 45 scores take the whole-matrix path; 300 x 900 (above its 256K-score budget) the key
    // tiles (32 keys each, the last one short) with the online softmax's rescaling.
    for (seq_q, seq_kv) in [(37, 45), (300, 900)] {
        let (heads, dim) = (3, 8);
        let q = spread(heads * seq_q * dim, -2.0, 2.0, 0.11);
        let k = spread(heads * seq_kv * dim, -2.0, 2.0, 0.52);
        let v = spread(heads * seq_kv * dim, -1.0, 1.0, 0.77);
        // Keys masked per query: every fifth key of the first head's rows, and the whole first
        // tile of the second head's, so a tile is skipped entirely.
        let mut mask = vec![false; heads * seq_q * seq_kv];
        for i in 0..seq_q {
            for j in (0..seq_kv).step_by(5) {
                mask[i * seq_kv + j] = true;
            }
            for j in 0..32.min(seq_kv - 1) {
                mask[(seq_q + i) * seq_kv + j] = true;
            }
        }
        let t = |x: &[f32], n: usize| {
            Tensor::<4>::from_data(TensorData::new(x.to_vec(), [1, heads, n, dim]), &device)
        };
        let mask_t = Tensor::<4, Bool>::from_data(
            TensorData::new(mask.clone(), [1, heads, seq_q, seq_kv]),
            &device,
        );
        let got = attention(
            t(&q, seq_q),
            t(&k, seq_kv),
            t(&v, seq_kv),
            Some(mask_t),
            None,
            AttentionModuleOptions::default(),
        )
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
        let want = attention_f64(&q, &k, &v, &mask, [heads, seq_q, seq_kv, dim]);
        let worst = got
            .iter()
            .zip(&want)
            .map(|(&g, &w)| (g as f64 - w).abs())
            .fold(0.0, f64::max);
        assert!(
            worst < 2e-6,
            "{seq_q} x {seq_kv}: largest difference {worst:e}"
        );
    }
}

#[test]
fn elementwise_exp_matches_f64_over_the_whole_range() {
    // Flex's f32 `exp` (the decomposed softmax of a training graph takes it) runs lanes at a
    // time: in place on an owned tensor, into a new buffer from a shared one, split over the pool
    // above 64K elements. Arguments from below the flush bound (-87.34: 0, where libm gives a
    // subnormal under 1.2e-38) to past ln(f32::MAX) (inf), the infinities and NaN.
    let device = Device::flex();
    for n in [1usize, 7, 8, 9, 33, 1000, 70_001] {
        let mut values = spread(n, -104.0, 90.0, n as f64 * 0.01);
        if n > 8 {
            values[0] = f32::NEG_INFINITY;
            values[1] = f32::INFINITY;
            values[2] = f32::NAN;
            values[3] = 0.0;
            values[4] = 88.72;
            values[5] = -87.3;
        }
        let owned = Tensor::<1>::from_data(TensorData::new(values.clone(), [n]), &device);
        let shared = owned.clone();
        let from_shared = shared.clone().exp(); // `owned` still holds the storage: a new buffer
        drop(owned);
        let in_place = shared.exp(); // now the only owner: in place
        for (how, got) in [("shared", from_shared), ("in place", in_place)] {
            let got = got.into_data().try_to_vec::<f32>().unwrap();
            for (&x, &g) in values.iter().zip(&got) {
                let want = (x as f64).exp();
                let ok = if x.is_nan() {
                    g.is_nan()
                } else if want > f32::MAX as f64 {
                    g == f32::INFINITY
                } else if want < f32::MIN_POSITIVE as f64 {
                    (g as f64 - want).abs() < 1.2e-38
                } else {
                    ((g as f64 - want) / want).abs() < 4e-7
                };
                assert!(ok, "{how}, {n} elements: exp({x}) = {g}, f64 says {want:e}");
            }
        }
    }
}
