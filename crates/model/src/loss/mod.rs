//! Training: the Hungarian matcher (costs and the paper's scenarios s1..s5, the assignment solver),
//! the criterion (every loss term, auxiliary layers included) and the flip-symmetric angle error.

pub mod assignment;
pub mod criterion;
pub mod matcher;
pub mod rotation;
