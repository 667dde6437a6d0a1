//! `detr-pose merge`: shard folders written with `--start-index` -> one dataset, the same bytes as
//! one run.

use std::path::PathBuf;

use detr_pose_synth::generate::merge;

/// Flags of `detr-pose merge`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (must be new or empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Shard folders, in any order.
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
}

/// Runs `detr-pose merge`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let report = merge(&args.out, &args.shards)?;
    println!(
        "merged {} shards into {} ({} images, {} annotations)",
        args.shards.len(),
        args.out.display(),
        report.images,
        report.annotations
    );
    Ok(())
}
