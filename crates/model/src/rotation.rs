//! 2-D direction vectors: flip symmetry, angle error.
