//! Training: the Hungarian matcher (costs and the paper's scenarios s1..s5, the assignment solver),
//! the criterion (every loss term, auxiliary layers included), the flip-symmetric angle error, and
//! the rotation head's extra term on ground-truth boxes.

pub mod assignment;
pub mod criterion;
pub mod matcher;
pub mod rotation;
pub mod rotation_on_truth;
