//! `detr-pose demo`.

/// Flags of `detr-pose demo`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `detr-pose demo`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`demo` is being built")
}
