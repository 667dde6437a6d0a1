//! Padded batches with padding masks, as DETR's NestedTensor.
