//! The dataset job: sample, simulate, render, annotate and write images in parallel, shards and merge.
//!
//! Image `i` depends only on `(seed, i)` and the settings: its scene comes from
//! [`sample_scene`], its sensor noise from [`scene_rng`] streams [`STREAM_RGB_NOISE`] and
//! [`STREAM_DEPTH_NOISE`]. Images are produced in parallel (rayon, whatever pool the caller runs
//! in) and each writes its files to a temporary name and renames them, the per-image record
//! `records/{i:06}.json` last: a record on disk means the image is complete, so a stopped job
//! resumes by skipping those, and [`merge`] assembles shards from records without re-rendering.
//! `annotations.json`, `camera.json` and the BOP scene files are written at the end, atomically.
//!
//! Folder layout (docs/design.md): `annotations.json`, `camera.json` (the first image's camera; each
//! image carries its own, as the sampler frames the bin per image), `images/`, `depth/`,
//! `records/`, `generate.json` (the settings, checked on resume and merge) and with BOP `bop/`
//! ([`crate::bop`]).

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use detr_pose_dataset::classes::CategoryIds;
use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use rand::{Rng, RngCore};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::annotate::annotate;
use crate::bop::{self, BopCameraFile, BopImage};
use crate::coco::{self, BoxKind, CameraJson, CocoAnnotation, CocoDataset, CocoImage, DEPTH_SCALE};
use crate::cycles::{self, Renderer};
use crate::error::SynthError;
use crate::objects::ObjectsSpec;
use crate::render::{self, RenderOptions, SceneGeometry};
use crate::sample::{SceneConfig, sample_scene, scene_rng};
use crate::scene::ObjectClass;

/// Random stream of image `i` for its RGB sensor noise.
pub const STREAM_RGB_NOISE: u64 = 100;
/// Random stream of image `i` for its depth noise.
pub const STREAM_DEPTH_NOISE: u64 = 101;
/// [`scene_rng`] stream of the camera's randomised exposure and blur.
pub const STREAM_CAMERA: u64 = 102;

/// Version of the per-image record and `generate.json` formats.
const FORMAT_VERSION: u32 = 1;

/// Everything a generation job needs.
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateConfig {
    /// Image size, classes and object counts.
    pub scene: SceneConfig,
    /// Dataset seed.
    pub seed: u64,
    /// First image index (`--start-index`, for shards).
    pub start_index: u64,
    /// Number of images (`--images`).
    pub images: u64,
    /// Also write the BOP layout (`--format coco,bop`).
    pub bop: bool,
    /// Sensor-like depth noise and holes ([`render::noisy_depth`], `--depth-noise`).
    pub depth_noise: bool,
    /// RGB sensor noise, sigma in [0, 1] sRGB units (0 = none).
    pub rgb_noise_sigma: f32,
    /// Adaptive 2x2 anti-aliasing at edges.
    pub antialias: bool,
    /// Category numbering (`--category-ids`): ours (1, 2, 3) or COCO's (44, 47, 84).
    pub category_ids: CategoryIds,
    /// Annotation boxes (`--bbox`): amodal (ours) or modal (the visible pixels').
    pub bbox: BoxKind,
    /// Exposure randomisation (`--exposure-stops E`): each image's light times 2^s, s drawn
    /// uniformly in [-E, E] (0 = none).
    pub exposure_stops: f32,
    /// Optical blur randomisation (`--blur-px B`): each image blurred by a Gaussian of a standard
    /// deviation drawn uniformly in [0, B] pixels (0 = none).
    pub blur_px: f32,
    /// The objects spec the scene's classes came from (`--objects-spec`), if any: its digest goes
    /// into generate.json and, with BOP, its meshes into `bop/models/`.
    pub objects_spec: Option<ObjectsSpec>,
    /// What makes the RGB image (`--renderer`): the ray caster, or Blender Cycles on the same scene
    /// (masks, depth and annotations from the ray caster either way).
    pub renderer: Renderer,
}

impl Default for GenerateConfig {
    /// The paper's scenes, seed 0, 100 images, COCO only, no depth noise, 1 % RGB noise, AA on.
    fn default() -> Self {
        GenerateConfig {
            scene: SceneConfig::default(),
            seed: 0,
            start_index: 0,
            images: 100,
            bop: false,
            depth_noise: false,
            rgb_noise_sigma: 0.01,
            antialias: true,
            category_ids: CategoryIds::Own,
            bbox: BoxKind::Amodal,
            exposure_stops: 0.0,
            blur_px: 0.0,
            objects_spec: None,
            renderer: Renderer::Raycast,
        }
    }
}

/// Most images one job renders: its records are held in memory until annotations.json is written
/// (about 12 kB each at the paper's mix of 23 objects per image), so a larger set is made as shards (`--start-index K --images
/// N`, then `detr-pose merge`).
pub const MAX_IMAGES_PER_JOB: u64 = 1_000_000;

impl GenerateConfig {
    /// Checks every setting; nothing is written before this passes.
    pub fn validate(&self) -> Result<(), SynthError> {
        self.scene.validate()?;
        if self.images == 0 {
            return Err(SynthError::InvalidConfig {
                what: "image count",
                problem: "0 images; expected at least 1".into(),
            });
        }
        if self.images > MAX_IMAGES_PER_JOB {
            return Err(SynthError::InvalidConfig {
                what: "image count",
                problem: format!(
                    "{} images; one job makes at most {MAX_IMAGES_PER_JOB} (make shards with --start-index and --images, then merge them)",
                    self.images
                ),
            });
        }
        if self
            .start_index
            .checked_add(self.images)
            .is_none_or(|end| end > 1_000_000_000)
        {
            return Err(SynthError::InvalidConfig {
                what: "start index",
                problem: format!(
                    "{} + {} images is past the last index 999999999",
                    self.start_index, self.images
                ),
            });
        }
        for (what, value, max) in [
            ("exposure stops", self.exposure_stops, 4.0),
            ("blur", self.blur_px, 10.0),
        ] {
            if !(value.is_finite() && (0.0..=max).contains(&value)) {
                return Err(SynthError::InvalidConfig {
                    what,
                    problem: format!("{value}; expected 0 to {max}"),
                });
            }
        }
        if self.category_ids == CategoryIds::Coco
            && let Some(class) = self.scene.classes.iter().find_map(|c| match c {
                ObjectClass::Mesh(class) if class.coco_id.is_none() => Some(class),
                _ => None,
            })
        {
            return Err(SynthError::InvalidConfig {
                what: "category ids",
                problem: format!(
                    "COCO's numbering needs a `coco_id` for every mesh class of the objects spec; '{}' has none",
                    class.name
                ),
            });
        }
        if let Renderer::Cycles(options) = &self.renderer {
            if self.blur_px > 0.0 {
                return Err(SynthError::InvalidConfig {
                    what: "blur",
                    problem: "the blur is the ray caster's; Cycles renders sharp images (leave --blur-px at 0)".into(),
                });
            }
            if options.samples == 0 || options.samples > 65536 {
                return Err(SynthError::InvalidConfig {
                    what: "cycles samples",
                    problem: format!("{}; expected 1 to 65536", options.samples),
                });
            }
            if !(options.light_radius_m.is_finite()
                && (0.0..=1.0).contains(&options.light_radius_m))
            {
                return Err(SynthError::InvalidConfig {
                    what: "cycles light radius",
                    problem: format!("{} m; expected 0 to 1", options.light_radius_m),
                });
            }
            cycles::check_blender()?;
            if options.denoise {
                cycles::check_denoiser()?;
            }
        }
        if !(self.rgb_noise_sigma.is_finite() && (0.0..=1.0).contains(&self.rgb_noise_sigma)) {
            return Err(SynthError::InvalidConfig {
                what: "rgb noise sigma",
                problem: format!("{}; expected 0 to 1", self.rgb_noise_sigma),
            });
        }
        Ok(())
    }

    fn job_file(&self) -> JobFile {
        JobFile {
            version: FORMAT_VERSION,
            width: self.scene.width,
            height: self.scene.height,
            classes: self
                .scene
                .classes
                .iter()
                .map(|c| c.name().to_string())
                .collect(),
            categories: if self.objects_spec.is_some() {
                coco::categories(&self.scene.classes, self.category_ids)
            } else {
                Vec::new()
            },
            objects_spec: self.objects_spec.as_ref().map(|spec| SpecStamp {
                file: spec.path.display().to_string(),
                crc32: spec.digest,
                weights: spec.weights.clone(),
            }),
            object_counts: self.scene.object_counts.clone(),
            // Render threads are the machine's, not the dataset's: a resume on another may differ.
            renderer: match &self.renderer {
                Renderer::Cycles(options) => Renderer::Cycles(cycles::CyclesOptions {
                    threads: 0,
                    ..options.clone()
                }),
                other => other.clone(),
            },
            // The images themselves are not part of the record: their CRC-32 is.
            look: {
                let mut look = self.scene.look.clone();
                look.background.loaded = Default::default();
                look
            },
            seed: self.seed,
            start_index: self.start_index,
            images: self.images,
            bop: self.bop,
            depth_noise: self.depth_noise,
            rgb_noise_sigma: self.rgb_noise_sigma,
            antialias: self.antialias,
            category_ids: self.category_ids,
            bbox: self.bbox,
            exposure_stops: self.exposure_stops,
            blur_px: self.blur_px,
        }
    }
}

/// `generate.json`: the settings a folder was generated with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct JobFile {
    version: u32,
    width: u32,
    height: u32,
    /// Class names (the built-in ones: `--classes`).
    classes: Vec<String>,
    /// The categories annotations.json lists, when an objects spec gave the classes (built-in
    /// classes only: derived from their names, absent).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    categories: Vec<coco::CocoCategory>,
    /// The objects spec, when one gave the classes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    objects_spec: Option<SpecStamp>,
    /// Absent for the ray caster (and in folders generated before the option).
    #[serde(default, skip_serializing_if = "Renderer::is_raycast")]
    renderer: Renderer,
    /// The look file's ranges; absent when they are the sampler's own.
    #[serde(default, skip_serializing_if = "crate::look::Look::is_default")]
    look: crate::look::Look,
    object_counts: Vec<usize>,
    seed: u64,
    start_index: u64,
    images: u64,
    bop: bool,
    depth_noise: bool,
    rgb_noise_sigma: f32,
    antialias: bool,
    /// Absent in folders generated before the option: ours.
    #[serde(default, skip_serializing_if = "CategoryIds::is_own")]
    category_ids: CategoryIds,
    /// Absent in folders generated before the option: amodal.
    #[serde(default, skip_serializing_if = "BoxKind::is_amodal")]
    bbox: BoxKind,
    /// Absent in folders generated before the option, and when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    exposure_stops: f32,
    /// Absent in folders generated before the option, and when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    blur_px: f32,
}

/// What generate.json records of an objects spec: the file, the CRC-32 of its text and meshes (a
/// resumed job or a merge must see the same), and the class weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct SpecStamp {
    file: String,
    crc32: u32,
    weights: Vec<f32>,
}

fn is_zero(value: &f32) -> bool {
    *value == 0.0
}

impl JobFile {
    /// The same settings apart from the index range.
    fn same_dataset(&self, other: &JobFile) -> bool {
        JobFile {
            start_index: 0,
            images: 0,
            ..self.clone()
        } == JobFile {
            start_index: 0,
            images: 0,
            ..other.clone()
        }
    }
}

/// The per-image record `records/{i:06}.json`: what annotations.json and the BOP files need.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageRecord {
    /// Format version.
    pub version: u32,
    /// The COCO image entry.
    pub image: CocoImage,
    /// The COCO annotations (ids 0; numbered when annotations.json is assembled).
    pub annotations: Vec<CocoAnnotation>,
    /// The BOP entries, when BOP is written.
    pub bop: Option<BopImage>,
    /// Every file of the image as written, with its size and checksum: a resumed job or a merge
    /// re-reads each file and trusts it only if both match. Empty in records written before
    /// 2026-12-18 (their files are trusted as found).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub files: Vec<FileDigest>,
}

/// A file of an image as written: its path in the dataset folder, its size and its CRC-32.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    /// Path relative to the dataset folder (`images/000012.png`).
    pub name: String,
    /// Size in bytes.
    pub bytes: u64,
    /// CRC-32 (IEEE) of the contents.
    pub crc32: u32,
}

impl FileDigest {
    /// The digest of `bytes` written as `name`.
    pub fn of(name: &str, bytes: &[u8]) -> Self {
        Self {
            name: name.to_string(),
            bytes: bytes.len() as u64,
            crc32: crc32fast::hash(bytes),
        }
    }

    /// Reads the file under `folder` and says what is wrong with it, if anything (without its
    /// path): missing, unreadable, another size or another checksum than the record's.
    pub fn check(&self, folder: &Path) -> Result<(), String> {
        let bytes = fs::read(folder.join(&self.name)).map_err(|e| e.to_string())?;
        if bytes.len() as u64 != self.bytes {
            return Err(format!(
                "{} bytes, its record says {}",
                bytes.len(),
                self.bytes
            ));
        }
        let crc = crc32fast::hash(&bytes);
        if crc != self.crc32 {
            return Err(format!(
                "checksum {crc:08x}, its record says {:08x}",
                self.crc32
            ));
        }
        Ok(())
    }
}

/// How one image of a job was obtained.
enum Outcome {
    /// Its record and files were complete.
    Resumed,
    /// Rendered (it had no record).
    Rendered(StageSeconds),
    /// Rendered again: a file its record lists was missing or damaged.
    Repaired(StageSeconds),
}

/// Seconds spent per stage, summed over images and threads.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageSeconds {
    /// Scene sampling and the physics drop.
    pub physics: f64,
    /// Building the BVH and ray casting RGB, depth and ids.
    pub render: f64,
    /// Alone silhouettes, visible masks and the other annotations.
    pub visibility: f64,
    /// PNG and JSON encoding and writing.
    pub encode: f64,
    /// Blender Cycles (`--renderer cycles`): writing the scene, the Blender process, reading back.
    pub cycles: f64,
}

impl StageSeconds {
    fn add(&mut self, other: &StageSeconds) {
        self.physics += other.physics;
        self.render += other.render;
        self.visibility += other.visibility;
        self.encode += other.encode;
        self.cycles += other.cycles;
    }

    /// Sum of the stages.
    pub fn total(&self) -> f64 {
        self.physics + self.render + self.visibility + self.encode + self.cycles
    }
}

/// What a job did.
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateReport {
    /// Images rendered by this call.
    pub rendered: u64,
    /// Images found complete from an earlier call and kept (every file as its record says).
    pub resumed: u64,
    /// Of the rendered images, those rendered again because a file their record lists was
    /// missing or damaged.
    pub repaired: u64,
    /// Annotations written to annotations.json.
    pub annotations: u64,
    /// Stage times of the rendered images.
    pub seconds: StageSeconds,
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |error| SynthError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename
/// ([`detr_pose_fsio::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    detr_pose_fsio::write_atomic(path, bytes).map_err(|e| io_error(&e.path)(e.source))
}

/// PNG bytes of an 8-bit RGB image.
pub fn encode_rgb_png(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .expect("an RGB buffer of the stated size encodes");
    out
}

/// PNG bytes of a 16-bit grey image.
pub fn encode_u16_png(values: &[u16], width: u32, height: u32) -> Vec<u8> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(&bytes, width, height, image::ExtendedColorType::L16)
        .expect("a u16 buffer of the stated size encodes");
    out
}

/// PNG bytes of an 8-bit mask (255 = set).
pub fn encode_mask_png(mask: impl Iterator<Item = bool>, width: u32, height: u32) -> Vec<u8> {
    let bytes: Vec<u8> = mask.map(|m| if m { 255 } else { 0 }).collect();
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(&bytes, width, height, image::ExtendedColorType::L8)
        .expect("a mask of the stated size encodes");
    out
}

fn record_path(out: &Path, index: u64) -> PathBuf {
    out.join(format!("records/{index:06}.json"))
}

/// One image, fully rendered: its files' bytes and its record.
pub struct RenderedImage {
    /// The record.
    pub record: ImageRecord,
    /// `(path relative to the dataset folder, bytes)` of every file of this image.
    pub files: Vec<(String, Vec<u8>)>,
    /// Stage times.
    pub seconds: StageSeconds,
}

/// Samples, renders and annotates image `index` and encodes its files (writes nothing).
pub fn render_image(config: &GenerateConfig, index: u64) -> Result<RenderedImage, SynthError> {
    let mut seconds = StageSeconds::default();
    let t0 = Instant::now();
    let scene = sample_scene(&config.scene, config.seed, index)?;
    let t1 = Instant::now();
    let geometry = SceneGeometry::new(&scene);
    // The camera's randomised exposure and blur, from a stream of their own (drawn only when
    // asked for, so other images and settings are unchanged).
    let (exposure_gain, blur_sigma_px) = if config.exposure_stops > 0.0 || config.blur_px > 0.0 {
        let mut rng = scene_rng(config.seed, index, STREAM_CAMERA);
        let stops = config.exposure_stops * (2.0 * rng.random::<f32>() - 1.0);
        (2f32.powf(stops), config.blur_px * rng.random::<f32>())
    } else {
        (1.0, 0.0)
    };
    let options = RenderOptions {
        antialias: config.antialias,
        rgb_noise_sigma: config.rgb_noise_sigma,
        noise_seed: scene_rng(config.seed, index, STREAM_RGB_NOISE).next_u64(),
        exposure_gain,
        blur_sigma_px,
    };
    let mut rendered = render::render(&scene, &geometry, &options);
    let t2 = Instant::now();
    let objects = annotate(&scene, &geometry, &rendered);
    let t3 = Instant::now();
    if let Renderer::Cycles(cycles_options) = &config.renderer {
        // The path-traced image replaces the ray caster's RGB; everything else stays the ray
        // caster's, from the same geometry.
        let stops = exposure_gain.log2();
        let work = std::env::temp_dir().join("detr-pose-cycles");
        let path_traced =
            cycles::render_cycles(&scene, cycles_options, stops, options.noise_seed, &work)?;
        rendered.rgb = path_traced.rgb;
        seconds.cycles = t3.elapsed().as_secs_f64();
    }
    let encode_start = Instant::now();
    let depth_m = if config.depth_noise {
        render::noisy_depth(
            &rendered,
            &mut scene_rng(config.seed, index, STREAM_DEPTH_NOISE),
        )
    } else {
        rendered.depth_m.clone()
    };
    let depth_raw = render::depth_to_u16(&depth_m, DEPTH_SCALE);
    let k = &scene.camera.intrinsics;
    let (width, height) = (k.width, k.height);
    let rgb_png = encode_rgb_png(&rendered.rgb, width, height);
    let depth_png = encode_u16_png(&depth_raw, width, height);
    let mut files = vec![
        (coco::image_file(index), rgb_png.clone()),
        (coco::depth_file(index), depth_png.clone()),
    ];
    let bop = if config.bop {
        files.push((bop::rgb_file(index), rgb_png));
        files.push((bop::depth_file(index), depth_png));
        for (gt_id, o) in objects.iter().enumerate() {
            let silhouette =
                (0..height as i32).flat_map(|y| (0..width as i32).map(move |x| (x, y)));
            let alone = &o.alone;
            files.push((
                bop::mask_file(index, gt_id),
                encode_mask_png(silhouette.map(|(x, y)| alone.contains(x, y)), width, height),
            ));
            let id = o.index as u16;
            files.push((
                bop::mask_visib_file(index, gt_id),
                encode_mask_png(rendered.instance.iter().map(|&i| i == id), width, height),
            ));
        }
        Some(bop::bop_image(
            &scene,
            &objects,
            &depth_raw,
            config.category_ids,
        ))
    } else {
        None
    };
    let record = ImageRecord {
        version: FORMAT_VERSION,
        image: coco::image_entry(index, k, scene.objects.len()),
        annotations: coco::image_annotations(index, k, &objects, config.category_ids, config.bbox),
        bop,
        files: files
            .iter()
            .map(|(name, bytes)| FileDigest::of(name, bytes))
            .collect(),
    };
    let t4 = Instant::now();
    seconds.physics = (t1 - t0).as_secs_f64();
    seconds.render = (t2 - t1).as_secs_f64();
    seconds.visibility = (t3 - t2).as_secs_f64();
    seconds.encode = (t4 - encode_start).as_secs_f64();
    Ok(RenderedImage {
        record,
        files,
        seconds,
    })
}

/// Reads a per-image record.
fn read_record(path: &Path) -> Result<ImageRecord, SynthError> {
    let bytes = fs::read(path).map_err(io_error(path))?;
    let record: ImageRecord =
        serde_json::from_slice(&bytes).map_err(|e| SynthError::invalid_file(path, e))?;
    if record.version != FORMAT_VERSION {
        return Err(SynthError::invalid_file(
            path,
            format!(
                "record version {} (expected {FORMAT_VERSION})",
                record.version
            ),
        ));
    }
    Ok(record)
}

fn read_job(path: &Path) -> Result<JobFile, SynthError> {
    let bytes = fs::read(path).map_err(io_error(path))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| SynthError::invalid_file(path, format!("not a generate.json: {e}")))
}

/// Creates `out` if needed and checks that it can be written and is free for this job: a folder
/// generated with other settings is refused. Returns whether the folder was created.
fn prepare_output(out: &Path, job: &JobFile) -> Result<bool, SynthError> {
    if out.exists() && !out.is_dir() {
        return Err(SynthError::invalid_file(out, "exists and is not a folder"));
    }
    let created = !out.exists();
    fs::create_dir_all(out).map_err(io_error(out))?;
    let probe = out.join(".detr-pose-write-test");
    let probed = fs::File::create(&probe).and_then(|mut f| f.write_all(b"ok"));
    let _ = fs::remove_file(&probe);
    if let Err(error) = probed {
        if created {
            let _ = fs::remove_dir(out);
        }
        return Err(SynthError::Io {
            path: out.to_path_buf(),
            error,
        });
    }
    let job_path = out.join("generate.json");
    if job_path.exists() {
        let existing = read_job(&job_path)?;
        if &existing != job {
            return Err(SynthError::invalid_file(
                &job_path,
                "this folder was generated with other settings; use another --out or the same flags",
            ));
        }
    } else if !created {
        // A run killed while it wrote its first generate.json leaves only that file's temporary:
        // the folder holds nothing of a dataset yet, so it is taken as empty (and the leftover
        // removed) rather than refused, or that one kill would make the folder unusable.
        let leftover = detr_pose_fsio::temporary_path(&job_path);
        let mut others = false;
        for entry in fs::read_dir(out).map_err(io_error(out))? {
            let path = entry.map_err(io_error(out))?.path();
            if path != leftover || !path.is_file() {
                others = true;
                break;
            }
        }
        if others {
            return Err(SynthError::invalid_file(
                out,
                "folder is not empty and holds no generate.json; use an empty or new folder",
            ));
        }
        if leftover.exists() {
            fs::remove_file(&leftover).map_err(io_error(&leftover))?;
        }
    }
    Ok(created)
}

/// Runs the job into `out`; `progress(done, total)` is called after each image (from any thread).
pub fn generate(
    config: &GenerateConfig,
    out: &Path,
    progress: impl Fn(u64, u64) + Sync,
) -> Result<GenerateReport, SynthError> {
    config.validate()?;
    let job = config.job_file();
    prepare_output(out, &job)?;
    write_atomic(&out.join("generate.json"), &to_json(&job))?;
    if config.bop {
        for (name, bytes) in bop::model_files(&config.scene.classes, config.category_ids) {
            write_atomic(&out.join(name), &bytes)?;
        }
    }
    let total = config.images;
    let done = AtomicU64::new(0);
    let indices: Vec<u64> = (config.start_index..config.start_index + total).collect();
    let results: Vec<Result<(ImageRecord, Outcome), SynthError>> = indices
        .par_iter()
        .map(|&index| {
            let path = record_path(out, index);
            // A record is reused only when every file it lists is as it was written; a damaged
            // or missing file makes the image be rendered again (the same bytes: it is seeded).
            let mut damaged = false;
            if path.exists() {
                let record = read_record(&path);
                match record {
                    Ok(r) if r.files.iter().any(|f| f.check(out).is_err()) => damaged = true,
                    other => {
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                        return other.map(|r| (r, Outcome::Resumed));
                    }
                }
            }
            let result = render_image(config, index).and_then(|image| {
                for (name, bytes) in &image.files {
                    write_atomic(&out.join(name), bytes)?;
                }
                write_atomic(&path, &to_json(&image.record))?;
                let outcome = if damaged {
                    Outcome::Repaired(image.seconds)
                } else {
                    Outcome::Rendered(image.seconds)
                };
                Ok((image.record, outcome))
            });
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            result
        })
        .collect();
    let mut records = Vec::with_capacity(results.len());
    let mut seconds = StageSeconds::default();
    let (mut rendered, mut resumed, mut repaired) = (0, 0, 0);
    for result in results {
        let (record, outcome) = result?;
        match outcome {
            Outcome::Rendered(s) | Outcome::Repaired(s) => {
                seconds.add(&s);
                rendered += 1;
                repaired += u64::from(matches!(outcome, Outcome::Repaired(_)));
            }
            Outcome::Resumed => resumed += 1,
        }
        records.push(record);
    }
    let annotations = write_dataset_files(out, &job, &records)?;
    Ok(GenerateReport {
        rendered,
        resumed,
        repaired,
        annotations,
        seconds,
    })
}

fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut bytes = serde_json::to_vec(value).expect("dataset types serialise");
    bytes.push(b'\n');
    bytes
}

/// Writes annotations.json, camera.json and the BOP scene files from the records (in index order);
/// returns the number of annotations.
fn write_dataset_files(
    out: &Path,
    job: &JobFile,
    records: &[ImageRecord],
) -> Result<u64, SynthError> {
    let first = records.first().expect("a job has at least one image");
    write_atomic(&out.join("camera.json"), &to_json(&first.image.camera))?;
    if job.bop {
        let camera: &CameraJson = &first.image.camera;
        let bop_camera = BopCameraFile {
            cx: camera.cx,
            cy: camera.cy,
            depth_scale: camera.depth_scale,
            fx: camera.fx,
            fy: camera.fy,
            height: camera.height,
            width: camera.width,
        };
        write_atomic(&out.join("bop/camera.json"), &to_json(&bop_camera))?;
        let mut cameras = Vec::new();
        let mut gts = Vec::new();
        let mut infos = Vec::new();
        for r in records {
            let b = r.bop.as_ref().ok_or_else(|| {
                SynthError::invalid_file(
                    &record_path(out, r.image.id),
                    "record has no BOP entries but the job writes BOP",
                )
            })?;
            cameras.push((r.image.id, &b.camera));
            gts.push((r.image.id, &b.gt));
            infos.push((r.image.id, &b.gt_info));
        }
        let scene = out.join(bop::SCENE_DIR);
        write_atomic(
            &scene.join("scene_camera.json"),
            bop::numbered_json(&cameras).as_bytes(),
        )?;
        write_atomic(
            &scene.join("scene_gt.json"),
            bop::numbered_json(&gts).as_bytes(),
        )?;
        write_atomic(
            &scene.join("scene_gt_info.json"),
            bop::numbered_json(&infos).as_bytes(),
        )?;
    }
    let mut dataset = CocoDataset {
        images: records.iter().map(|r| r.image.clone()).collect(),
        annotations: records
            .iter()
            .flat_map(|r| r.annotations.iter().cloned())
            .collect(),
        categories: job_categories(job)?,
    };
    coco::number_annotations(&mut dataset.annotations);
    write_atomic(&out.join("annotations.json"), &to_json(&dataset))?;
    Ok(dataset.annotations.len() as u64)
}

/// The categories of a job: those it recorded (an objects spec), else its built-in classes'.
fn job_categories(job: &JobFile) -> Result<Vec<coco::CocoCategory>, SynthError> {
    if !job.categories.is_empty() {
        return Ok(job.categories.clone());
    }
    let classes = job
        .classes
        .iter()
        .map(|name| {
            ObjectClass::from_name(name).ok_or_else(|| SynthError::InvalidConfig {
                what: "classes",
                problem: format!("generate.json names an unknown class '{name}'"),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(coco::categories(&classes, job.category_ids))
}

/// What [`merge`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct MergeReport {
    /// Images in the merged dataset.
    pub images: u64,
    /// Annotations in the merged annotations.json.
    pub annotations: u64,
}

/// Merges shard folders (each written by [`generate`] with the same settings apart from
/// `start_index` and `images`, together covering one contiguous index range without overlap)
/// into `out`, byte-identical to one run over the whole range. Everything is checked before
/// anything is written.
pub fn merge(out: &Path, shards: &[PathBuf]) -> Result<MergeReport, SynthError> {
    if shards.is_empty() {
        return Err(SynthError::InvalidConfig {
            what: "SHARD",
            problem: "no shard folders given".into(),
        });
    }
    let mut jobs = Vec::new();
    for shard in shards {
        let path = shard.join("generate.json");
        let job = read_job(&path)?;
        if !shard.join("annotations.json").exists() {
            return Err(SynthError::invalid_file(
                shard,
                "shard is unfinished (no annotations.json); run its generate again to finish it",
            ));
        }
        jobs.push((shard.clone(), job));
    }
    jobs.sort_by_key(|(_, j)| j.start_index);
    let first = jobs[0].1.clone();
    let mut next = first.start_index;
    for (shard, job) in &jobs {
        if !job.same_dataset(&first) {
            return Err(SynthError::invalid_file(
                &shard.join("generate.json"),
                format!("settings differ from {}'s", jobs[0].0.display()),
            ));
        }
        if job.start_index != next {
            return Err(SynthError::invalid_file(
                shard,
                format!(
                    "shard starts at index {} but the shards before end at {next} (gap or overlap)",
                    job.start_index
                ),
            ));
        }
        next = job.start_index + job.images;
    }
    let merged = JobFile {
        start_index: first.start_index,
        images: next - first.start_index,
        ..first.clone()
    };
    // Read every record first: all inputs are checked before anything is written.
    let mut records = Vec::new();
    let mut copies = Vec::new();
    for (shard, job) in &jobs {
        for index in job.start_index..job.start_index + job.images {
            let record = read_record(&record_path(shard, index))?;
            let mut names = vec![coco::image_file(index), coco::depth_file(index)];
            if job.bop {
                names.push(bop::rgb_file(index));
                names.push(bop::depth_file(index));
                let objects = record.bop.as_ref().map_or(0, |b| b.gt.len());
                for gt_id in 0..objects {
                    names.push(bop::mask_file(index, gt_id));
                    names.push(bop::mask_visib_file(index, gt_id));
                }
            }
            names.push(format!("records/{index:06}.json"));
            for name in names {
                let source = shard.join(&name);
                if !source.is_file() {
                    return Err(SynthError::invalid_file(&source, "missing from its shard"));
                }
                copies.push((source, name));
            }
            // Every file as its record says (records from before the digests: as found).
            for digest in &record.files {
                digest.check(shard).map_err(|problem| {
                    SynthError::invalid_file(
                        &shard.join(&digest.name),
                        format!(
                            "damaged in its shard ({problem}); run the shard's generate again to repair it"
                        ),
                    )
                })?;
            }
            records.push(record);
        }
    }
    // The mesh classes' BOP models: the same in every shard (one spec digest), copied from the first.
    let models = jobs[0].0.join(bop::MODELS_DIR);
    if first.bop && models.is_dir() {
        let entries = fs::read_dir(&models).map_err(io_error(&models))?;
        for entry in entries {
            let entry = entry.map_err(io_error(&models))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            copies.push((entry.path(), format!("{}/{name}", bop::MODELS_DIR)));
        }
    }
    if out.exists() && fs::read_dir(out).map_err(io_error(out))?.next().is_some() {
        return Err(SynthError::invalid_file(
            out,
            "merge output folder is not empty",
        ));
    }
    prepare_output(out, &merged)?;
    write_atomic(&out.join("generate.json"), &to_json(&merged))?;
    for (source, name) in &copies {
        let bytes = fs::read(source).map_err(io_error(source))?;
        write_atomic(&out.join(name), &bytes)?;
    }
    let annotations = write_dataset_files(out, &merged, &records)?;
    Ok(MergeReport {
        images: merged.images,
        annotations,
    })
}
