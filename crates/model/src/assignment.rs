//! Linear sum assignment (Hungarian) on a plain f32 cost matrix, by the lsap crate (SciPy's algorithm).
