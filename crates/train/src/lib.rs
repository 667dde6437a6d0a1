//! Training DETR-POSE-2D: the dataset as training samples with background loading ([`data`]), the
//! optimiser groups, gradient clipping and step schedule ([`optim`]), and the loop with its run folder,
//! checkpoints and logs ([`trainer`]), checkpoint sets committed as a unit ([`commit`]), one writer per run
//! folder ([`lock`]); a fixed synthetic batch for benchmarks ([`synthetic`]).
#![warn(missing_docs)]

pub mod adamw;
pub mod commit;
pub mod data;
pub mod error;
pub mod lock;
pub mod optim;
pub mod synthetic;
pub mod trainer;
