//! Training augmentation as DETR: horizontal flip (rotation [dx, dy] -> [-dx, dy]), multi-scale resize, random crop, colour jitter.
