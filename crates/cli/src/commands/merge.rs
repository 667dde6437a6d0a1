//! `detr-pose merge`.

/// Flags of `detr-pose merge`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `detr-pose merge`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`merge` is being built")
}
