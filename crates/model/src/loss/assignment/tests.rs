use super::*;

/// Lowest total cost over every injective map of the smaller side into the larger.
fn brute_force(cost: &[f32], rows: usize, cols: usize) -> f32 {
    fn go(cost: &[f32], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>) -> f32 {
        if r == rows {
            return 0.0;
        }
        let mut best = f32::INFINITY;
        for c in 0..cols {
            if !used[c] {
                used[c] = true;
                best = best.min(cost[r * cols + c] + go(cost, rows, cols, r + 1, used));
                used[c] = false;
            }
        }
        best
    }
    if rows <= cols {
        go(cost, rows, cols, 0, &mut vec![false; cols])
    } else {
        let t: Vec<f32> = (0..cols * rows)
            .map(|i| cost[(i % rows) * cols + i / rows])
            .collect();
        go(&t, cols, rows, 0, &mut vec![false; rows])
    }
}

#[test]
fn known_3x3() {
    // SciPy's docstring example: optimum rows [0, 1, 2] -> cols [1, 0, 2], total 5.
    let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
    let pairs = linear_sum_assignment(&cost, 3, 3).expect("finite");
    assert_eq!(pairs, vec![(0, 1), (1, 0), (2, 2)]);
}

#[test]
fn rectangular_matches_brute_force() {
    // A fixed LCG so the cases are reproducible without a rand dependency here.
    let mut state = 12345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32) / ((1u64 << 24) as f32)
    };
    for (rows, cols) in [(5, 3), (3, 5), (6, 6), (4, 1), (1, 4)] {
        for _ in 0..20 {
            let cost: Vec<f32> = (0..rows * cols).map(|_| next() * 10.0 - 3.0).collect();
            let pairs = linear_sum_assignment(&cost, rows, cols).expect("finite");
            assert_eq!(pairs.len(), rows.min(cols));
            let mut seen_r = vec![false; rows];
            let mut seen_c = vec![false; cols];
            for &(r, c) in &pairs {
                assert!(!seen_r[r] && !seen_c[c]);
                seen_r[r] = true;
                seen_c[c] = true;
            }
            let total: f32 = pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum();
            assert!((total - brute_force(&cost, rows, cols)).abs() < 1e-4);
            assert!(pairs.windows(2).all(|w| w[0].0 < w[1].0));
        }
    }
}

#[test]
fn empty_and_bad_input() {
    assert_eq!(linear_sum_assignment(&[], 5, 0), Ok(vec![]));
    assert_eq!(linear_sum_assignment(&[], 0, 3), Ok(vec![]));
    assert!(matches!(
        linear_sum_assignment(&[1.0, 2.0, 3.0], 2, 2),
        Err(AssignmentError::Shape { len: 3, .. })
    ));
    let err = linear_sum_assignment(&[1.0, 2.0, f32::NAN, 0.0], 2, 2).unwrap_err();
    assert!(matches!(
        err,
        AssignmentError::NonFinite { row: 1, col: 0, .. }
    ));
    let err = linear_sum_assignment(&[1.0, f32::INFINITY, 0.0, 0.0], 2, 2).unwrap_err();
    assert!(matches!(
        err,
        AssignmentError::NonFinite { row: 0, col: 1, .. }
    ));
}
