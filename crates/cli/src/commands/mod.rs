//! One module per subcommand.

pub mod demo;
pub mod forward;
pub mod generate;
pub mod merge;
pub mod predict;
