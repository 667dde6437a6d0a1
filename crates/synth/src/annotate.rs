//! Per-object annotations from a render: boxes, masks, visibility, rotation, axis length, pose.
