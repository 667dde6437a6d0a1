//! Image loading, aspect-preserving resize and ImageNet normalisation.
