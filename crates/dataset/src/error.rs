//! Errors of the dataset crate.
