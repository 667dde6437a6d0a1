//! Scene sampling: every random choice of a scene from (seed, image index).
