//! `detr-pose generate`: flags -> [`GenerateConfig`], a rayon pool of `--threads`, a progress bar.

use std::path::PathBuf;

use anyhow::Context;
use detr_pose_synth::ObjectClass;
use detr_pose_synth::generate::GenerateConfig;
use detr_pose_synth::sample::SceneConfig;

use crate::jobs::generate_with_progress;

/// Flags of `detr-pose generate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (created; an unfinished run with the same flags is resumed).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of images.
    #[arg(long, default_value_t = 100)]
    pub images: u64,
    /// Object counts per image, cycled so each has an equal share.
    #[arg(long, default_value = "5,10,20,30,50")]
    pub objects: String,
    /// Classes: bottle, can, box.
    #[arg(long, default_value = "bottle,can")]
    pub classes: String,
    /// Image width, pixels.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Formats: coco, or coco,bop.
    #[arg(long, default_value = "coco")]
    pub format: String,
    /// First image index (shards: `--start-index K --images N`, then `detr-pose merge`).
    #[arg(long, default_value_t = 0)]
    pub start_index: u64,
    /// Sensor-like depth: noise growing with z^2 and holes (grazing angles, edges, dropouts).
    #[arg(long)]
    pub depth_noise: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Parses a comma-separated list, naming the flag in errors.
fn list(flag: &str, value: &str) -> anyhow::Result<Vec<String>> {
    let items: Vec<String> = value.split(',').map(|s| s.trim().to_string()).collect();
    if items.iter().any(|s| s.is_empty()) {
        anyhow::bail!("invalid {flag}: `{value}` has an empty entry");
    }
    Ok(items)
}

/// Maps the flags onto the job's configuration (the one place that does).
pub fn config(args: &Args) -> anyhow::Result<GenerateConfig> {
    let classes = list("--classes", &args.classes)?
        .iter()
        .map(|name| {
            ObjectClass::from_name(name).with_context(|| {
                let known: Vec<&str> = ObjectClass::ALL.iter().map(|c| c.name()).collect();
                format!(
                    "invalid --classes: unknown class `{name}` (known: {})",
                    known.join(", ")
                )
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let object_counts = list("--objects", &args.objects)?
        .iter()
        .map(|n| {
            n.parse::<usize>()
                .with_context(|| format!("invalid --objects: `{n}` is not a whole number"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let formats = list("--format", &args.format)?;
    if let Some(bad) = formats
        .iter()
        .find(|f| !matches!(f.as_str(), "coco" | "bop"))
    {
        anyhow::bail!("invalid --format: unknown format `{bad}` (known: coco, bop)");
    }
    if !formats.iter().any(|f| f == "coco") {
        anyhow::bail!(
            "invalid --format: `{}` lacks coco, which is always written",
            args.format
        );
    }
    if args.threads == Some(0) {
        anyhow::bail!("invalid --threads: 0; expected at least 1");
    }
    Ok(GenerateConfig {
        scene: SceneConfig {
            width: args.width,
            height: args.height,
            classes,
            object_counts,
        },
        seed: args.seed,
        start_index: args.start_index,
        images: args.images,
        bop: formats.iter().any(|f| f == "bop"),
        depth_noise: args.depth_noise,
        ..GenerateConfig::default()
    })
}

/// Runs `detr-pose generate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = config(&args)?;
    let report = generate_with_progress(&config, &args.out, args.threads)?;
    let s = &report.seconds;
    let total = s.total().max(1e-9);
    let repaired = if report.repaired > 0 {
        format!(
            " ({} of them again: a file their record lists was missing or damaged)",
            report.repaired
        )
    } else {
        String::new()
    };
    println!(
        "wrote {} ({} images rendered{repaired}, {} resumed, {} annotations)",
        args.out.join("annotations.json").display(),
        report.rendered,
        report.resumed,
        report.annotations
    );
    if report.rendered > 0 {
        println!(
            "time per image (one thread): {:.3} s; physics {:.0} %, render {:.0} %, visibility {:.0} %, encode {:.0} %",
            total / report.rendered as f64,
            100.0 * s.physics / total,
            100.0 * s.render / total,
            100.0 * s.visibility / total,
            100.0 * s.encode / total
        );
    }
    Ok(())
}
