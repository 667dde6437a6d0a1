//! Box math on plain f32 values: cxcywh <-> xyxy, area, IoU, generalised IoU (DETR util/box_ops.py).
