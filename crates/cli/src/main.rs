//! `detr-pose`: the command line over the detr-pose crates. Each subcommand lives in `commands/<name>.rs`,
//! maps its flags onto the library configs in one place, and owns all printing and progress output.

use clap::{Parser, Subcommand};

mod commands;

/// Position and planar orientation of every object in a bin from one RGB image (DETR-POSE-2D).
#[derive(Parser, Debug)]
#[command(name = "detr-pose", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate a synthetic bin-picking dataset (COCO+pose, optionally BOP).
    Generate(commands::generate::Args),
    /// Merge dataset shards written with --start-index into one dataset.
    Merge(commands::merge::Args),
    /// Run the whole pipeline on a few generated images and write every result.
    Demo(commands::demo::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Generate(args) => commands::generate::run(args),
        Command::Merge(args) => commands::merge::run(args),
        Command::Demo(args) => commands::demo::run(args),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
