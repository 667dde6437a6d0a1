//! The dataset job: sample, simulate, render, annotate and write images in parallel, shards and merge.
