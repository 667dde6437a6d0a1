//! The elementwise loops of burn's CPU backend split across rayon's threads above 64K elements (the
//! project's patch, vendor/burn-flex/src/elementwise.rs and `ZipNest::par_segments` in
//! vendor/burn-flex/src/zip.rs): every op must give, to the bit, what the same op gives in a
//! one-thread pool (where the patch keeps the serial loops) and what the element's own expression
//! gives on the host. Each path is reached: in place on a uniquely owned tensor, into a new buffer
//! from a shared or offset one, same-shape, broadcast rows and columns, transposed operands, masks.

use burn::prelude::*;

const ROWS: usize = 517;
const COLS: usize = 263; // 135,971 elements: above the threshold, not a multiple of the chunk

fn values(n: usize, phase: f32) -> Vec<f32> {
    (0..n).map(|i| (i as f32 * phase).sin() * 3.0).collect()
}

/// Every op's output on the current rayon pool, as bits.
fn outputs(a: &[f32], b: &[f32], row: &[f32], col: &[f32]) -> Vec<Vec<u32>> {
    let device = Device::flex();
    let fresh = |v: &[f32], shape: [usize; 2]| {
        Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), &device)
    };
    let a2 = || fresh(a, [ROWS, COLS]);
    let b2 = || fresh(b, [ROWS, COLS]);
    let row2 = || fresh(row, [1, COLS]);
    let col2 = || fresh(col, [ROWS, 1]);
    let shared = a2();
    let outs: Vec<Tensor<2>> = vec![
        a2().exp(),                                          // unary, in place
        shared.clone().exp(),                                // unary, new buffer (shared storage)
        a2().slice([1..ROWS, 0..COLS]).exp(),                // unary, offset view
        a2() * 1.5 + 0.25,                                   // scalar ops, in place
        shared.clone() * 1.5,                                // scalar op, new buffer
        a2() + b2(),                                         // same shape, in place (SIMD kernel)
        a2() / b2().abs().add_scalar(1.0),                   // the same, division
        shared.clone() - shared.clone(),                     // same shape, neither operand owned
        a2() * row2(),                                       // broadcast row, in place
        a2() - col2(),                                       // broadcast column, in place
        row2() - col2(),                                     // both broadcast: new buffer
        a2().transpose() + b2().transpose(),                 // transposed operands
        a2().transpose().exp(),                              // unary on a transposed view
        a2().mask_fill(b2().greater_elem(0.0), 6.0),         // mask, in place
        a2().mask_fill(row2().greater_elem(0.0), -1.0),      // broadcast mask
        shared.clone().mask_fill(b2().lower_elem(0.5), 2.0), // mask, new buffer
        a2().clamp(0.0, 6.0),                                // ReLU6 as the backbone runs it
        a2().greater(b2()).float(),                          // comparison
        // One long run (a one-element tensor broadcast over the whole flattened one): cut by elements.
        a2().reshape([ROWS * COLS])
            .mul(Tensor::<1>::from_floats([2.5], &device))
            .reshape([ROWS, COLS]),
        shared
            .clone()
            .reshape([ROWS * COLS])
            .sub(Tensor::<1>::from_floats([0.5], &device))
            .reshape([ROWS, COLS]),
    ];
    outs.into_iter()
        .map(|t| {
            t.into_data()
                .try_to_vec::<f32>()
                .expect("f32 data")
                .iter()
                .map(|x| x.to_bits())
                .collect()
        })
        .collect()
}

#[test]
fn elementwise_ops_split_across_threads_equal_the_serial_loops_to_the_bit() {
    let a = values(ROWS * COLS, 0.37);
    let b = values(ROWS * COLS, 0.11);
    let row = values(COLS, 0.7);
    let col = values(ROWS, 0.3);
    let parallel = outputs(&a, &b, &row, &col);
    let serial = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool")
        .install(|| outputs(&a, &b, &row, &col));
    assert_eq!(parallel.len(), serial.len());
    for (op, (p, s)) in parallel.iter().zip(&serial).enumerate() {
        assert_eq!(p.len(), s.len(), "op {op}: lengths");
        let first = p.iter().zip(s).position(|(x, y)| x != y);
        assert_eq!(first, None, "op {op}: first differing element");
    }
    // And against each element's expression on the host.
    let host = |f: &dyn Fn(usize) -> f32| -> Vec<u32> {
        (0..ROWS * COLS).map(|i| f(i).to_bits()).collect()
    };
    // exp runs lanes at a time (vendor/burn-flex/src/simd/exp.rs), not as libm's expf: within
    // a few ulp of the true value (tests/softmax_exp.rs), the same bits on any thread count.
    let exp_close = parallel[0].iter().zip(&a).all(|(&bits, &x)| {
        let want = (x as f64).exp();
        ((f32::from_bits(bits) as f64 - want) / want).abs() < 4e-7
    });
    assert!(exp_close, "exp");
    // An offset view takes the scalar loop, by the lanes' arithmetic: the same bits.
    assert_eq!(parallel[2], parallel[0][COLS..], "exp of an offset view");
    assert_eq!(parallel[3], host(&|i| a[i] * 1.5 + 0.25), "scalar ops");
    assert_eq!(parallel[5], host(&|i| a[i] + b[i]), "sum");
    assert_eq!(
        parallel[8],
        host(&|i| a[i] * row[i % COLS]),
        "broadcast row"
    );
    assert_eq!(
        parallel[9],
        host(&|i| a[i] - col[i / COLS]),
        "broadcast column"
    );
    assert_eq!(
        parallel[13],
        host(&|i| if b[i] > 0.0 { 6.0 } else { a[i] }),
        "mask"
    );
    assert_eq!(parallel[16], host(&|i| a[i].clamp(0.0, 6.0)), "clamp");
    assert_eq!(
        parallel[18],
        host(&|i| a[i] * 2.5),
        "one long broadcast run, in place"
    );
    assert_eq!(
        parallel[19],
        host(&|i| a[i] - 0.5),
        "one long broadcast run, new buffer"
    );
}
