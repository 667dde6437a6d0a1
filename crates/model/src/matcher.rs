//! The Hungarian matcher of DETR-POSE-2D: DETR's cost plus rotation and visibility terms, presets s1..s5.
