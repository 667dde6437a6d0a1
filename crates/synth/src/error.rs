//! Errors of the synth crate.
