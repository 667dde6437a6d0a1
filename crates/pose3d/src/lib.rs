//! Stage 2 of DETR-POSE-2D: the 6DoF pose from depth, by fitting a plane around the detection centre and
//! lifting the 2-D direction onto it.
#![warn(missing_docs)]
