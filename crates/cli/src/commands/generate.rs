//! `detr-pose generate`: flags -> [`GenerateConfig`], a rayon pool of `--threads`, a progress bar.

use std::path::PathBuf;

use anyhow::Context;
use detr_pose_dataset::classes::CategoryIds;
use detr_pose_synth::ObjectClass;
use detr_pose_synth::coco::BoxKind;
use detr_pose_synth::cycles::{CyclesOptions, Renderer};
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
    /// Take the classes from an objects spec (TOML, or JSON by extension) instead of --classes: the
    /// user's meshes (OBJ, STL, PLY) with units, long axis, symmetry, colours, density, collision
    /// geometry and count weights, and built-in presets (crates/synth/src/objects.rs; an example:
    /// examples/objects/objects.toml).
    #[arg(long, value_name = "FILE", conflicts_with = "classes")]
    pub objects_spec: Option<PathBuf>,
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
    /// Category ids: own (bottle 1, can 2, box 3) or coco (bottle 44, can 47 = COCO's cup, box 84
    /// = COCO's book), for a model that keeps COCO's class head (`train --class-head coco`).
    #[arg(long, value_name = "IDS", default_value = "own", value_parser = crate::args::serde_name::<CategoryIds>)]
    pub category_ids: CategoryIds,
    /// Annotation boxes: amodal (the whole object, hidden parts included, clipped to the image) or
    /// modal (the visible pixels only, as BlenderProc writes them).
    #[arg(long, value_name = "KIND", default_value = "amodal", value_parser = crate::args::serde_name::<BoxKind>)]
    pub bbox: BoxKind,
    /// Shard K of N (K from 0) of the --images set: images [images*K/N, images*(K+1)/N), the same
    /// bytes as those images of one run, so that N processes, machines or array-job tasks each write a
    /// part and `detr-pose merge` joins them.
    #[arg(long, value_name = "K/N", conflicts_with_all = ["start_index", "splits"])]
    pub shard: Option<String>,
    /// Train / validation / test splits `T,V,E` (image counts) instead of one set: OUT/train,
    /// OUT/val and OUT/test, from seeds --seed, --seed + 1 and --seed + 2, so that no scene of one
    /// split is in another; OUT/splits.json records them. Each split resumes on its own.
    #[arg(long, value_name = "T,V,E", conflicts_with_all = ["images", "start_index"])]
    pub splits: Option<String>,
    /// Sensor noise: the standard deviation of the Gaussian noise added to each sRGB channel, in
    /// [0, 1] units (0 = none).
    #[arg(long, value_name = "SIGMA", default_value_t = 0.01)]
    pub rgb_noise: f32,
    /// Exposure randomisation: each image's light times 2^s, s uniform in [-E, E] stops (applied
    /// in linear light, so highlights saturate; 0 = as lit).
    #[arg(long, value_name = "E", default_value_t = 0.0)]
    pub exposure_stops: f32,
    /// Optical blur randomisation: each image blurred by a Gaussian of a standard deviation uniform
    /// in [0, B] pixels, before the sensor noise (0 = sharp). Masks, boxes and depth are unchanged.
    #[arg(long, value_name = "B", default_value_t = 0.0)]
    pub blur_px: f32,
    /// Domain randomisation ranges (TOML): the lights' count, intensity, height, spread and tint,
    /// the ambient level, the camera's distance, tilt, fill and aim, the bin's colour, gloss and
    /// checker (crates/synth/src/look.rs; every default is today's, so a file of defaults changes
    /// nothing).
    #[arg(long, value_name = "FILE")]
    pub look: Option<PathBuf>,
    /// What renders the RGB images: raycast (the project's ray caster) or cycles (Blender's path
    /// tracer on the same scenes, headless; Debian's `blender` package or $DETR_POSE_BLENDER). Masks,
    /// depth, visibility and every annotation come from the ray caster either way.
    #[arg(long, value_name = "R", default_value = "raycast", value_parser = ["raycast", "cycles"])]
    pub renderer: String,
    /// With --renderer cycles: path-tracing samples per pixel.
    #[arg(long, value_name = "N", default_value_t = 64)]
    pub cycles_samples: u32,
    /// With --renderer cycles: denoise with OpenImageDenoise (needs a Blender built with it; Debian's
    /// is not).
    #[arg(long)]
    pub cycles_denoise: bool,
    /// With --renderer cycles: radius of the spherical area lights, metres (shadow softness).
    #[arg(long, value_name = "M", default_value_t = 0.05)]
    pub cycles_light_radius: f32,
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
    let spec = args
        .objects_spec
        .as_deref()
        .map(detr_pose_synth::objects::load_spec)
        .transpose()?;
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
    let (classes, weights) = match &spec {
        Some(spec) => (spec.classes.clone(), spec.weights.clone()),
        None => (classes, Vec::new()),
    };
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
    let (start_index, images) = match &args.shard {
        Some(shard) => shard_range(shard, args.images)?,
        None => (args.start_index, args.images),
    };
    Ok(GenerateConfig {
        scene: SceneConfig {
            width: args.width,
            height: args.height,
            classes,
            weights,
            object_counts,
            look: match &args.look {
                Some(path) => detr_pose_synth::look::load_look(path)?,
                None => Default::default(),
            },
        },
        seed: args.seed,
        start_index,
        images,
        bop: formats.iter().any(|f| f == "bop"),
        depth_noise: args.depth_noise,
        category_ids: args.category_ids,
        bbox: args.bbox,
        rgb_noise_sigma: args.rgb_noise,
        exposure_stops: args.exposure_stops,
        blur_px: args.blur_px,
        objects_spec: spec,
        renderer: renderer(args),
        ..GenerateConfig::default()
    })
}

/// `--renderer` and its settings. Each image is one Blender process; with W workers each takes
/// cores / W render threads.
fn renderer(args: &Args) -> Renderer {
    if args.renderer != "cycles" {
        return Renderer::Raycast;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let workers = args.threads.unwrap_or(cores).max(1);
    Renderer::Cycles(CyclesOptions {
        samples: args.cycles_samples,
        denoise: args.cycles_denoise,
        light_radius_m: args.cycles_light_radius,
        threads: (cores / workers).max(1),
    })
}

/// The image range of `--shard K/N` over `images` images: (first index, count).
fn shard_range(shard: &str, images: u64) -> anyhow::Result<(u64, u64)> {
    let invalid = |why: &str| anyhow::anyhow!("invalid --shard {shard}: {why}");
    let (k, n) = shard
        .split_once('/')
        .and_then(|(k, n)| Some((k.trim().parse::<u64>().ok()?, n.trim().parse::<u64>().ok()?)))
        .ok_or_else(|| invalid("expected K/N, two whole numbers (shard K of N, K from 0)"))?;
    if n == 0 || k >= n {
        return Err(invalid("K must be below N (shards are numbered 0 to N-1)"));
    }
    if n > images {
        return Err(invalid(&format!(
            "{n} shards of {images} images leave some empty"
        )));
    }
    // In u128: images * n fits whatever the u64s are.
    let first = |k: u64| (u128::from(images) * u128::from(k) / u128::from(n)) as u64;
    Ok((first(k), first(k + 1) - first(k)))
}

/// The folders of `--splits`, in order; the k-th (from 0) takes seed `--seed + k`.
pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// Parses `--splits T,V,E` into the three image counts.
fn split_counts(value: &str) -> anyhow::Result<[u64; 3]> {
    let items = list("--splits", value)?;
    let counts = items
        .iter()
        .map(|n| {
            n.parse::<u64>()
                .ok()
                .filter(|&n| n > 0)
                .with_context(|| format!("invalid --splits: `{n}` is not a whole number above 0"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    counts.try_into().map_err(|counts: Vec<u64>| {
        anyhow::anyhow!(
            "invalid --splits: `{value}` has {} counts; expected three (train,val,test)",
            counts.len()
        )
    })
}

/// One stderr line per mesh class: its mesh, size and collision geometry.
fn describe_mesh_classes(classes: &[ObjectClass]) {
    for class in classes {
        if let ObjectClass::Mesh(mesh) = class {
            let m = &mesh.model;
            let [x, y, z] = m.half_extents.map(|h| 2000.0 * h);
            eprintln!(
                "class {} (id {}): {} ({} triangles), {x:.0} x {y:.0} x {z:.0} mm, {} convex part(s) in {:.2} s",
                mesh.name,
                mesh.id,
                m.source.display(),
                m.triangles().len(),
                m.convex_parts.len(),
                m.collision_seconds
            );
        }
    }
}

/// Runs `detr-pose generate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = config(&args)?;
    describe_mesh_classes(&config.scene.classes);
    let Some(splits) = &args.splits else {
        return run_one(&config, &args.out, args.threads);
    };
    let counts = split_counts(splits)?;
    // Every split's settings are checked before the first is written.
    let jobs: Vec<(&str, GenerateConfig)> = SPLITS
        .iter()
        .zip(counts)
        .enumerate()
        .map(|(offset, (name, images))| {
            let seed = args.seed.checked_add(offset as u64).with_context(|| {
                format!(
                    "invalid --seed {}: the test split's seed overflows",
                    args.seed
                )
            })?;
            let job = GenerateConfig {
                images,
                seed,
                ..config.clone()
            };
            job.validate().map_err(crate::jobs::flag_advice)?;
            Ok((*name, job))
        })
        .collect::<anyhow::Result<_>>()?;
    let record: serde_json::Map<String, serde_json::Value> = jobs
        .iter()
        .map(|(name, job)| {
            let entry = serde_json::json!({"folder": name, "images": job.images, "seed": job.seed});
            (name.to_string(), entry)
        })
        .collect();
    for (name, job) in &jobs {
        println!("split {name}: {} images, seed {}", job.images, job.seed);
        run_one(job, &args.out.join(name), args.threads)?;
    }
    // Written once every split is complete, so its presence says the three are.
    let text = serde_json::to_string_pretty(&record).expect("json") + "\n";
    let path = args.out.join("splits.json");
    detr_pose_fsio::write_atomic(&path, text.as_bytes())
        .with_context(|| format!("could not write {}", path.display()))?;
    Ok(())
}

/// One dataset into `out`.
fn run_one(
    config: &GenerateConfig,
    out: &std::path::Path,
    threads: Option<usize>,
) -> anyhow::Result<()> {
    let report = generate_with_progress(config, out, threads)?;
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
        out.join("annotations.json").display(),
        report.rendered,
        report.resumed,
        report.annotations
    );
    if report.rendered > 0 {
        let cycles = if s.cycles > 0.0 {
            format!(
                ", cycles {:.0} % ({:.2} s per image)",
                100.0 * s.cycles / total,
                s.cycles / report.rendered as f64
            )
        } else {
            String::new()
        };
        println!(
            "time per image (one thread): {:.3} s; physics {:.0} %, render {:.0} %, visibility {:.0} %, encode {:.0} %{cycles}",
            total / report.rendered as f64,
            100.0 * s.physics / total,
            100.0 * s.render / total,
            100.0 * s.visibility / total,
            100.0 * s.encode / total
        );
    }
    Ok(())
}
