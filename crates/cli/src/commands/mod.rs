//! One module per subcommand.

pub mod baseline;
pub mod calibrate;
pub mod demo;
pub mod eval;
pub mod export;
pub mod forward;
pub mod generate;
pub mod merge;
pub mod pose3d;
pub mod pose3d_eval;
pub mod predict;
pub mod serve;
pub mod sheet;
pub mod train;
