//! `detr-pose`: the command line over the detr-pose crates. Each subcommand lives in `commands/<name>.rs`:
//! flags -> the library's config -> one library call (most through `detr_pose_app::Predictor`) ->
//! printing. Flag groups shared by several commands are in `args.rs`, progress bars for long jobs in
//! `jobs.rs`; no command calls another.

use clap::{Parser, Subcommand};

mod args;
mod commands;
mod jobs;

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
    /// Train DETR-POSE-2D (the paper's matcher scenarios, losses and recipe) on a generated dataset.
    // Boxed: its flags make it the largest variant by far (clippy::large_enum_variant).
    Train(Box<commands::train::Args>),
    /// Score predictions against a dataset: Table 1, Fig. 5/6, COCO AP, orientation AP, report.
    Eval(commands::eval::Args),
    /// Choose a checkpoint's pick-list score threshold on a validation split and record it in a copy.
    Calibrate(commands::calibrate::Args),
    /// Convert a checkpoint to this project's format, optionally f16, measuring the output change.
    Export(commands::export::Args),
    /// Write a classical baseline's prediction file (PCA of image edges inside ground-truth boxes).
    Baseline(commands::baseline::Args),
    /// Write the network's raw outputs for one image as float32 safetensors.
    Forward(commands::forward::Args),
    /// Detect objects with their planar pose: JSON and an overlay PNG per image.
    Predict(commands::predict::Args),
    /// Stage 2: 6DoF pose of each detection from the depth image (plane fit + lifted direction).
    Pose3d(commands::pose3d::Args),
    /// Score stage 2 against ground-truth poses (ground-truth or predicted boxes and directions).
    #[command(name = "pose3d-eval")]
    Pose3dEval(commands::pose3d_eval::Args),
    /// Serve pick lists and 6DoF poses over HTTP: batching, a bounded queue, metrics.
    Serve(commands::serve::Args),
    /// Draw a contact sheet of a dataset's first images with their annotations.
    Sheet(commands::sheet::Args),
}

fn main() {
    // Before any thread starts: glibc keeps freed tensor buffers for reuse
    // (crates/model/src/allocator.rs).
    if let detr_pose_model::allocator::Tuning::Refused(setting) =
        detr_pose_model::allocator::tune_for_tensors()
    {
        eprintln!("warning: the C allocator refused {setting}; running with its defaults");
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Generate(args) => commands::generate::run(args),
        Command::Merge(args) => commands::merge::run(args),
        Command::Demo(args) => commands::demo::run(args),
        Command::Train(args) => commands::train::run(*args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Calibrate(args) => commands::calibrate::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Baseline(args) => commands::baseline::run(args),
        Command::Forward(args) => commands::forward::run(args),
        Command::Predict(args) => commands::predict::run(args),
        Command::Pose3d(args) => commands::pose3d::run(args),
        Command::Pose3dEval(args) => commands::pose3d_eval::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Sheet(args) => commands::sheet::run(args),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
