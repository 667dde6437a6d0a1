//! Weights on disk: reading checkpoints of every supported kind ([`import`]) and writing ours
//! ([`checkpoint`]).

pub mod checkpoint;
pub mod import;
