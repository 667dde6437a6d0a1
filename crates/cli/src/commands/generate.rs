//! `detr-pose generate`.

/// Flags of `detr-pose generate`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `detr-pose generate`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`generate` is being built")
}
