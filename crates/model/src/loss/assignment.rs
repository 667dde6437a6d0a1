//! Linear sum assignment (the Hungarian problem) on a plain row-major `f32` cost matrix, by the lsap
//! crate, a translation of SciPy's `linear_sum_assignment` (shortest augmenting path, Crouse 2016),
//! which DETR's matcher calls. Costs are solved in f64.

/// Why an assignment could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssignmentError {
    /// The cost slice does not hold `rows * cols` values.
    #[error("cost matrix has {len} values, expected {rows} x {cols}")]
    Shape {
        /// Values given.
        len: usize,
        /// Rows declared.
        rows: usize,
        /// Columns declared.
        cols: usize,
    },
    /// A cost is NaN or infinite (a diverged model output, usually).
    #[error("cost[{row}, {col}] is {value}, costs must be finite")]
    NonFinite {
        /// Row of the first bad value.
        row: usize,
        /// Column of the first bad value.
        col: usize,
        /// The value.
        value: f32,
    },
    /// The solver found no complete assignment (cannot happen for finite costs).
    #[error("no feasible assignment for a {rows} x {cols} cost matrix")]
    Infeasible {
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
    },
}

/// Minimum-cost assignment of `min(rows, cols)` pairs `(row, col)`, each row and column used at most
/// once, sorted by row (as SciPy returns them).
///
/// `cost` is row-major `[rows, cols]`: `cost[r * cols + c]`. In the matcher rows are queries and
/// columns targets (queries >= targets), but either shape works. An empty matrix gives no pairs.
pub fn linear_sum_assignment(
    cost: &[f32],
    rows: usize,
    cols: usize,
) -> Result<Vec<(usize, usize)>, AssignmentError> {
    if cost.len() != rows * cols {
        return Err(AssignmentError::Shape {
            len: cost.len(),
            rows,
            cols,
        });
    }
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        return Err(AssignmentError::NonFinite {
            row: i / cols,
            col: i % cols,
            value: cost[i],
        });
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    let cost64: Vec<f64> = cost.iter().map(|&c| f64::from(c)).collect();
    let (row_ids, col_ids) = lsap::solve(rows, cols, &cost64, false)
        .map_err(|_| AssignmentError::Infeasible { rows, cols })?;
    let mut pairs: Vec<(usize, usize)> = row_ids.into_iter().zip(col_ids).collect();
    pairs.sort_unstable();
    Ok(pairs)
}

#[cfg(test)]
mod tests;
