//! `detr-pose train`: flags -> [`TrainConfig`] in one place ([`config_from_args`]), then the loop of
//! `detr_pose_train` with a progress bar, Ctrl-C handling and the loss-curve figure.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use detr_pose_dataset::augment::AugmentConfig;
use detr_pose_dataset::classes::COCO_NUM_CLASSES;
use detr_pose_model::config::{DenoisingConfig, DetrPoseConfig, VisibilityActivation};
use detr_pose_model::io::import::efficientnet::find_lite0_weights;
use detr_pose_model::loss::criterion::CriterionConfig;
use detr_pose_model::loss::matcher::Preset;
use detr_pose_model::loss::rotation::RotNorm;
use detr_pose_train::data::TargetFilter;
use detr_pose_train::error::TrainError;
use detr_pose_train::optim::{ModelPart, OptimizerSettings};
use detr_pose_train::trainer::{RunPaths, Start, TrainConfig, TrainEvent, files, train};
use indicatif::{ProgressBar, ProgressStyle};

use crate::args::{DeviceArg, PrecisionArg, with_flag};

/// Model presets of `--model`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelPreset {
    /// The paper's DETR-R50 (ResNet-50, d 256, 6+6 layers, 100 queries, short side 800).
    R50,
    /// Small ResNet, d 64, 2+2 layers, 20 queries, short side 160: CPU tests and quick experiments.
    Tiny,
    /// ImageNet EfficientNet-Lite0, stride-16 tokens, query selection, d 128, 3+3 layers, 64 queries,
    /// short side 320: trainable on a CPU.
    Lite,
}

/// The class heads of `--class-head`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClassHead {
    /// A head for the generator's classes: 4 indices (bottle 1, can 2, box 3).
    Own,
    /// COCO's: 91 indices + no object, ids as COCO numbers them (bottle 44).
    Coco,
}

/// Flags of `detr-pose train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training dataset folder (annotations.json + images/).
    #[arg(long)]
    pub train: PathBuf,
    /// Validation dataset folder.
    #[arg(long)]
    pub val: PathBuf,
    /// Run folder: config.json, checkpoints, metrics.jsonl, loss_curve.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Model preset.
    #[arg(long, value_enum, default_value = "tiny")]
    pub model: ModelPreset,
    /// Start from this checkpoint (ours, the official DETR .pth, or a Hugging Face DETR); the class
    /// head and the pose heads are initialised afresh where the file lacks them.
    #[arg(long, value_name = "CKPT", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// ImageNet EfficientNet-Lite0 weights that `--model lite` starts from (default:
    /// $DETR_POSE_LITE0_WEIGHTS, else .cache/efficientnet-lite0/ as scripts/get_efficientnet_lite0.sh
    /// leaves it).
    #[arg(long, value_name = "PTH", conflicts_with_all = ["init", "resume"])]
    pub backbone_weights: Option<PathBuf>,
    /// Continue the run in --out exactly where it stopped (same flags).
    #[arg(long)]
    pub resume: bool,
    /// Lattice side of the rotation head on the object's pixels (`lite`: 7; 0 = the paper's MLP on
    /// the decoder output). With --init, a value other than the file's gives a fresh rotation head.
    #[arg(long, value_name = "N")]
    pub rotation_roi_grid: Option<usize>,
    /// Heading as axis + polarity (`lite` layouts, with the rotation head on pixels): the rotation
    /// head learns the long axis only and a polarity head, reading the two ends of that axis,
    /// decides which end is the head (crates/model/src/nn/polarity.rs). With --init, a file without
    /// the head gets a fresh one.
    #[arg(long)]
    pub polarity_head: bool,
    /// The class head's second opinion from the object's pixels (`lite` layouts, with the rotation
    /// head on pixels): a correction to each decoder layer's class logits read from the stride-8
    /// samples in its box (crates/model/src/nn/roi_class.rs). With --init, a file without the head
    /// gets a fresh one that starts as a zero correction.
    #[arg(long)]
    pub class_on_pixels: bool,
    /// The heading corrected on a second lattice laid along the predicted axis (`lite` layouts,
    /// with the rotation head on pixels): nine points from tail to head by three across, read on the
    /// object's own strip of the stride-8 map (crates/model/src/nn/axis_lattice.rs). With --init, a
    /// file without it gets one that starts as a zero correction.
    #[arg(long)]
    pub axis_lattice: bool,
    /// The decoder's cross-attention as deformable attention (Deformable DETR) with N points per
    /// head on each of two maps, the encoder's stride-16 memory and the backbone's stride-8 map,
    /// around each query's reference box (`lite` layouts; crates/model/src/nn/deformable_attention.rs;
    /// the paper uses 4). With --init, a file trained with DETR's attention lends each layer that
    /// attention's value and output projections; the offsets and weights start fresh.
    #[arg(long, value_name = "N")]
    pub deformable_points: Option<usize>,
    /// Of the --queries, how many query selection takes from the stride-8 map instead of the
    /// stride-16 tokens (`lite` layouts; 0 = none): four cells to a token, for the objects whose
    /// centres share a token with a neighbour's (crates/model/src/nn/query_selection.rs). With
    /// --init, a file without them gets a projection that starts at zero.
    #[arg(long, value_name = "N")]
    pub fine_queries: Option<usize>,
    /// With --fine-queries: a cell is kept only if its proposal box overlaps no kept token's and no
    /// kept cell's above this IoU (proposal NMS, so the cells go to objects the tokens missed); the
    /// best passed-over cells fill the count when too few pass. Default: by score alone.
    #[arg(long, value_name = "IOU")]
    pub fine_nms_iou: Option<f32>,
    /// With query selection: a stride-16 token is kept only if its proposal box overlaps no kept
    /// token's above this IoU (first-stage NMS, as DETA's: an object covered by several tokens
    /// takes one query, the rest go to other objects); the best passed-over tokens fill the count
    /// when too few pass. Default: by score alone.
    #[arg(long, value_name = "IOU")]
    pub token_nms_iou: Option<f32>,
    /// The class head: own (a fresh head for the dataset's classes, ids 1..3) or coco (DETR's 92-way
    /// head, fine-tuned from --init where the file has it, as the paper keeps it; needs data made
    /// with `generate --category-ids coco`).
    #[arg(long, value_name = "HEAD", default_value = "own")]
    pub class_head: ClassHead,
    /// What the visibility head's output goes through: sigmoid (a fraction in [0, 1]) or none (the
    /// paper's unnormalised score, which can leave [0, 1]). With --init: none asks for it, sigmoid
    /// keeps the file's.
    #[arg(long, value_name = "ACT", default_value = "sigmoid", value_parser = crate::args::serde_name::<VisibilityActivation>)]
    pub visibility_activation: VisibilityActivation,
    /// Weight of the polarity loss (default 2), with --polarity-head.
    #[arg(long, value_name = "W")]
    pub loss_pol: Option<f32>,
    /// Also train the rotation head on each matched object's ground-truth box (lever 5 of
    /// docs/training.md), with this weight relative to the rotation loss's (0 = off, the default);
    /// needs the rotation head on pixels (`lite`). Inference still reads the predicted box.
    #[arg(long, value_name = "W")]
    pub rotation_on_truth: Option<f32>,
    /// IoU-aware classification (lever 4 of docs/training.md): a matched query's class target is
    /// its box's IoU with its object on the object's class, the rest on no object, so the score
    /// estimates how well the box is placed (crates/model/src/loss/criterion.rs).
    #[arg(long)]
    pub iou_aware: bool,
    /// One-to-many matching of the earlier decoder layers (lever 3 of docs/training.md; 0 = off):
    /// each object gets up to K queries there, while the final layer stays one-to-one (H-DETR's
    /// hybrid layers; crates/model/src/loss/criterion.rs).
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub one_to_many: usize,
    /// One-to-many supervision of every encoder token's proposal, kept by query selection or not
    /// (Co-DETR's and H-DETR's idea; 0 = off): each object is matched to K tokens of the map
    /// (crates/model/src/loss/criterion.rs). Needs query selection (`lite`); inference is unchanged.
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub dense_encoder: usize,
    /// Object queries (the preset's: r50 100, tiny 20, lite 64). With --init, a count other than
    /// the file's resizes its learnt query content (rows in rank order, the last repeated, or cut;
    /// the tokens' rows and the stride-8 cells' each on their own); without, the file's count
    /// stands.
    #[arg(long, value_name = "N")]
    pub queries: Option<usize>,
    /// Contrastive query denoising (DINO's CDN; `lite` layouts only): this many noised copies of
    /// the ground truth per image join the decoder in training and must be rebuilt (DINO: 100;
    /// 0 = off). Inference is unchanged.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub denoising: usize,
    /// With --denoising: share of the copies' labels redrawn at random (halved, as DINO's ratio).
    #[arg(long, value_name = "R", default_value_t = 0.5)]
    pub dn_label_noise: f32,
    /// With --denoising: box noise lambda (corners move by up to lambda half-sides in positives,
    /// 1 to 2 times that in negatives).
    #[arg(long, value_name = "L", default_value_t = 0.4)]
    pub dn_box_noise: f32,
    /// Matcher scenario of the paper (s1..s5); the --cost-* flags override its weights.
    #[arg(long, default_value = "s5")]
    pub matcher: String,
    /// Matching cost weight of the class probability.
    #[arg(long)]
    pub cost_class: Option<f32>,
    /// Matching cost weight of the L1 box distance.
    #[arg(long)]
    pub cost_bbox: Option<f32>,
    /// Matching cost weight of the GIoU.
    #[arg(long)]
    pub cost_giou: Option<f32>,
    /// Matching cost weight of the rotation distance.
    #[arg(long)]
    pub cost_rot: Option<f32>,
    /// Norm of the rotation distance: l1 (Manhattan) or l2 (Euclidean).
    #[arg(long)]
    pub cost_rot_norm: Option<String>,
    /// Matching cost weight of the visibility difference.
    #[arg(long)]
    pub cost_vis: Option<f32>,
    /// Loss weight of the rotation term.
    #[arg(long)]
    pub loss_rot: Option<f32>,
    /// Loss weight of the visibility term.
    #[arg(long)]
    pub loss_vis: Option<f32>,
    /// Epochs.
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    /// Images per step.
    #[arg(long, default_value_t = 2)]
    pub batch_size: usize,
    /// Learning rate of the transformer and heads.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Train only these parts, comma-separated (backbone, transformer, class, box, rotation,
    /// polarity, visibility; default: all): every other part is frozen, its dropout off, so a new head
    /// learns in a phase of its own on the features inference computes, at a fraction of a full
    /// step's cost (e.g. `--init CKPT --polarity-head --train-only polarity`).
    #[arg(long, value_name = "PARTS", value_delimiter = ',', value_parser = crate::args::serde_name::<ModelPart>)]
    pub train_only: Vec<ModelPart>,
    /// Learning rate of the backbone (0 freezes it).
    #[arg(long, default_value_t = 1e-5)]
    pub lr_backbone: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 1e-4)]
    pub weight_decay: f32,
    /// AdamW epsilon: 1e-5 is burn's default, which every shipped checkpoint trained with; DETR's
    /// (PyTorch's) is 1e-8.
    #[arg(long, default_value_t = 1e-5)]
    pub adam_epsilon: f32,
    /// Epochs between 10x learning-rate drops.
    #[arg(long, default_value_t = 200)]
    pub lr_drop: usize,
    /// Global gradient-norm bound (0 = none).
    #[arg(long, default_value_t = 0.1)]
    pub clip_max_norm: f32,
    /// Input short side in pixels (default: the preset's).
    #[arg(long)]
    pub short_side: Option<usize>,
    /// Turn DETR's augmentation (flip, multi-scale, crop) and the colour jitter off.
    #[arg(long)]
    pub no_augment: bool,
    /// Seed of initialisation, data order, augmentation and dropout.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Background image-loading threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Model replicas per step, each on its own thread with its share of the batch (data-parallel
    /// training; the gradients are the whole batch's). 2 on a 2-core CPU trains about 1.7x faster.
    #[arg(long, default_value_t = 1)]
    pub replicas: usize,
    /// Compute device.
    #[command(flatten)]
    pub device: DeviceArg,
}

/// Maps the flags onto the run's config (the only place that does).
pub fn config_from_args(args: &Args) -> anyhow::Result<TrainConfig> {
    let mut model = match args.model {
        ModelPreset::R50 => DetrPoseConfig::r50(),
        ModelPreset::Tiny => DetrPoseConfig::tiny(),
        ModelPreset::Lite => DetrPoseConfig::lite(),
    };
    if let Some(short) = args.short_side {
        anyhow::ensure!(short > 0, "--short-side must be at least 1");
        let ratio = model.image_long_side as f64 / model.image_short_side as f64;
        model.image_short_side = short;
        model.image_long_side = (short as f64 * ratio).round() as usize;
    }
    if args.polarity_head {
        model.polarity_head = true;
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--polarity-head: {reason}"))?;
    }
    if args.class_on_pixels {
        model.class_on_pixels = true;
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--class-on-pixels: {reason}"))?;
    }
    if args.axis_lattice {
        model.axis_lattice = true;
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--axis-lattice: {reason}"))?;
    }
    if let Some(points) = args.deformable_points {
        model.deformable_points = points;
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--deformable-points {points}: {reason}"))?;
    }
    model.visibility_activation = args.visibility_activation;
    if args.class_head == ClassHead::Coco {
        model.num_classes = COCO_NUM_CLASSES;
    }
    if let Some(queries) = args.queries {
        anyhow::ensure!(queries > 0, "--queries must be at least 1");
        model.queries = queries;
    }
    // Before the stride-8 flags: the validation sees the preset's layout, which has query
    // selection, and not a cells' rule whose cell count `--init` only settles at load time.
    if let Some(iou) = args.token_nms_iou {
        model.token_nms_iou = Some(iou);
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--token-nms-iou {iou}: {reason}"))?;
    }
    if let Some(iou) = args.fine_nms_iou {
        // With --init the cells may be the file's, with --resume the run's: the loader checks
        // that it has them.
        anyhow::ensure!(
            args.fine_queries.is_some() || args.init.is_some() || args.resume,
            "--fine-nms-iou needs --fine-queries (or --init from a file with stride-8 proposals, or \
             --resume of a run with them)"
        );
        model.fine_nms_iou = Some(iou);
    }
    if let Some(fine) = args.fine_queries {
        model.fine_queries = fine;
        // With --init the count of queries is the file's, with --resume the run's: the loader
        // checks it there.
        if args.init.is_none() && !args.resume {
            model
                .validate()
                .map_err(|reason| anyhow::anyhow!("--fine-queries {fine}: {reason}"))?;
        }
    }
    if let Some(grid) = args.rotation_roi_grid {
        model.rotation_roi_grid = grid;
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--rotation-roi-grid {grid}: {reason}"))?;
    }
    model.denoising = DenoisingConfig {
        queries: args.denoising,
        label_noise: args.dn_label_noise,
        box_noise: args.dn_box_noise,
    };
    if args.denoising > 0 {
        model
            .validate()
            .map_err(|reason| anyhow::anyhow!("--denoising {}: {reason}", args.denoising))?;
    }
    let preset: Preset = args
        .matcher
        .parse()
        .with_context(|| format!("--matcher {}", args.matcher))?;
    let mut matcher = preset.config();
    if let Some(w) = args.cost_class {
        matcher.cost_class = w;
    }
    if let Some(w) = args.cost_bbox {
        matcher.cost_bbox = w;
    }
    if let Some(w) = args.cost_giou {
        matcher.cost_giou = w;
    }
    if let Some(w) = args.cost_rot {
        matcher.cost_rot = w;
    }
    if let Some(norm) = &args.cost_rot_norm {
        matcher.rot_norm = norm
            .parse::<RotNorm>()
            .with_context(|| format!("--cost-rot-norm {norm}"))?;
    }
    if let Some(w) = args.cost_vis {
        matcher.cost_vis = w;
    }
    let mut criterion = CriterionConfig {
        num_classes: model.num_classes,
        ..CriterionConfig::default()
    };
    if let Some(w) = args.loss_rot {
        criterion.w_rot = w;
    }
    if let Some(w) = args.loss_vis {
        criterion.w_vis = w;
    }
    if let Some(w) = args.loss_pol {
        criterion.w_pol = w;
    }
    if let Some(w) = args.rotation_on_truth {
        if w > 0.0 && model.rotation_roi_grid == 0 {
            bail!(
                "invalid --rotation-on-truth {w}: it trains the rotation head on pixels, and this \
                 model has the paper's MLP head (--rotation-roi-grid 0)"
            );
        }
        criterion.w_rot_truth = w;
    }
    criterion.iou_aware = args.iou_aware;
    if args.one_to_many == 1 {
        bail!("invalid --one-to-many 1: 0 (off) or at least 2 queries per object");
    }
    criterion.one_to_many = args.one_to_many;
    if args.dense_encoder > 0 && !model.query_selection {
        bail!(
            "invalid --dense-encoder {}: it supervises query selection's proposals, and this model \
             has none (the lite model has)",
            args.dense_encoder
        );
    }
    criterion.dense_encoder = args.dense_encoder;
    let augment = (!args.no_augment).then(|| {
        AugmentConfig::for_short_side(model.image_short_side as u32, model.image_long_side as u32)
    });
    Ok(TrainConfig {
        model,
        criterion,
        matcher,
        optimizer: OptimizerSettings {
            lr: args.lr,
            lr_backbone: args.lr_backbone,
            weight_decay: args.weight_decay,
            adam_epsilon: args.adam_epsilon,
            clip_max_norm: args.clip_max_norm,
            lr_drop: args.lr_drop,
            gamma: 0.1,
            train_only: args.train_only.clone(),
        },
        targets: TargetFilter::default(),
        augment,
        epochs: args.epochs,
        batch_size: args.batch_size,
        seed: args.seed,
        workers: args.workers,
        replicas: args.replicas,
    })
}

/// The flag of each setting the trainer may refuse (its errors name settings, not flags).
const TRAIN_FLAGS: &[(&str, &str)] = &[
    ("epochs", "--epochs"),
    ("batch size", "--batch-size"),
    ("replicas", "--replicas"),
    ("learning rate", "--lr"),
    ("backbone learning rate", "--lr-backbone"),
    ("learning-rate drop epoch", "--lr-drop"),
    ("weight decay", "--weight-decay"),
    ("AdamW epsilon", "--adam-epsilon"),
    ("gradient clipping norm", "--clip-max-norm"),
    ("rotation loss weight", "--loss-rot"),
    ("visibility loss weight", "--loss-vis"),
    ("training set", "--train"),
    ("validation set", "--val"),
    ("backbone weights", "--backbone-weights"),
    ("parts to train", "--train-only"),
    ("run folder", "--out (--resume resumes it)"),
];

/// A refused setting as `invalid FLAG: problem`; other errors as they are.
fn flag_advice(error: TrainError) -> anyhow::Error {
    match &error {
        TrainError::InvalidConfig { what, problem } => {
            with_flag(what, problem, TRAIN_FLAGS).unwrap_or_else(|| error.into())
        }
        _ => error.into(),
    }
}

/// Steps between progress lines when stderr is not a terminal.
const LOG_EVERY_STEPS: usize = 25;

/// `--resume` takes the run's own flags, so that one command starts and resumes a run; the model's
/// shape comes from the run, and a `--queries` that disagrees with it is refused, naming the file.
fn check_resumed_queries(args: &Args) -> anyhow::Result<()> {
    let Some(queries) = args.queries else {
        return Ok(());
    };
    let path = args.out.join(files::CONFIG);
    // A missing or unreadable run folder is the trainer's to report, as for any resume.
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let saved: TrainConfig = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not a run's config: {e}", path.display()))?;
    anyhow::ensure!(
        saved.model.queries == queries,
        "{}: the run has {} queries, not --queries {queries}; resume with its flags",
        path.display(),
        saved.model.queries
    );
    Ok(())
}

/// Runs `detr-pose train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = config_from_args(&args)?;
    anyhow::ensure!(
        args.device.precision == PrecisionArg::F32,
        "--precision {:?}: training runs in f32 (bf16 / f16 are for inference)",
        args.device.precision
    );
    let (device, _) = args.device.resolve()?;
    let start = match (&args.init, args.resume) {
        (_, true) => {
            check_resumed_queries(&args)?;
            Start::Resume
        }
        (Some(path), false) => Start::Init {
            path: path.clone(),
            queries: args.queries,
        },
        (None, false) if args.model == ModelPreset::Lite => Start::PretrainedBackbone(
            find_lite0_weights(args.backbone_weights.as_deref())
                .map_err(|e| anyhow::anyhow!("{e}, or pass --backbone-weights PATH"))?,
        ),
        (None, false) => {
            anyhow::ensure!(
                args.backbone_weights.is_none(),
                "--backbone-weights is for --model lite only"
            );
            Start::Scratch
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    let signals = StopSignals::install(&stop)?;
    let paths = RunPaths {
        train: args.train.clone(),
        val: args.val.clone(),
        run: args.out.clone(),
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {prefix} [{bar:30}] {pos}/{len} steps  {msg}  eta {eta}",
        )
        .expect("progress template is valid")
        .progress_chars("=> "),
    );
    // Epoch lines go above the bar, or straight to stderr when it is hidden (not a terminal: logs, CI).
    let say = |line: String| {
        if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
    };
    let summary = train(
        &config,
        &paths,
        start,
        &device,
        &stop,
        |event| match event {
            TrainEvent::Start {
                epochs_done,
                epochs,
                steps_per_epoch,
            } => {
                bar.set_length(steps_per_epoch as u64);
                bar.set_prefix(format!("{}/{epochs}", epochs_done + 1));
            }
            TrainEvent::Step {
                epoch,
                step,
                steps,
                running_loss,
                running_rotation,
                images_per_s,
                ..
            } => {
                let message = format!(
                    "loss {running_loss:.4}  rotation {running_rotation:.4}  {images_per_s:.2} img/s"
                );
                // Without a terminal (a log file, CI) the bar is hidden: a line every
                // LOG_EVERY_STEPS steps instead.
                if bar.is_hidden() && (step % LOG_EVERY_STEPS == 0 || step == steps) {
                    eprintln!(
                        "epoch {epoch}/{} step {step}/{steps}  {message}",
                        config.epochs
                    );
                }
                bar.set_prefix(format!("{epoch}/{}", config.epochs));
                bar.set_position(step as u64);
                bar.set_message(message);
            }
            TrainEvent::Validating { epoch } => {
                bar.set_message(format!("validating epoch {epoch}"))
            }
            TrainEvent::Epoch(stats) => {
                say(format!(
                    "epoch {:>3}  loss {:.4}  val loss {:.4}  val angle error {:.2} deg over {} objects  {:.2} img/s  loader waits {:.1} %",
                    stats.epoch,
                    stats.loss,
                    stats.val_loss,
                    stats.val_angle_error_deg,
                    stats.val_angle_count,
                    stats.images_per_s,
                    100.0 * stats.loader_wait_share
                ));
                bar.set_position(0);
            }
            TrainEvent::Stopped {
                epoch,
                batches_done,
            } => say(format!(
                "stopped in epoch {epoch} after {batches_done} steps; continue with --resume"
            )),
        },
    );
    bar.finish_and_clear();
    let summary = summary.map_err(flag_advice)?;
    if let Some((loaded, initialised, unused)) = summary.init_report {
        let source = if args.init.is_some() {
            "--init"
        } else {
            "backbone weights"
        };
        eprintln!(
            "{source}: {loaded} tensors loaded, {initialised} initialised afresh, {unused} in the file unused"
        );
    }
    let metrics = args.out.join(files::METRICS);
    if metrics.exists() {
        let curve = args.out.join("loss_curve.png");
        detr_pose_eval::training_curve::write_loss_curve(&metrics, &curve)
            .with_context(|| format!("drawing {}", curve.display()))?;
    }
    println!(
        "{} epochs done; run folder {} (last.safetensors, best.safetensors, metrics.jsonl, loss_curve.png)",
        summary.epochs_done,
        args.out.display()
    );
    if summary.stopped {
        // A stopped run is not a finished one: a pipeline must not go on as if it were.
        let (name, code) = signals.received();
        eprintln!("stopped by {name}; the checkpoint is written: continue with --resume");
        std::process::exit(code);
    }
    Ok(())
}

/// SIGINT (Ctrl-C) and SIGTERM (systemd, docker, `timeout`, Slurm): the first sets the loop's stop
/// flag, so that it writes a checkpoint after the current step and ends (the process then exits
/// 130 or 143, the shells' convention for death by that signal); a second signal while it does so
/// ends the process at once with the same code.
struct StopSignals {
    interrupt: Arc<AtomicBool>,
    terminate: Arc<AtomicBool>,
}

impl StopSignals {
    fn install(stop: &Arc<AtomicBool>) -> anyhow::Result<Self> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        use signal_hook::flag;
        let signals = Self {
            interrupt: Arc::new(AtomicBool::new(false)),
            terminate: Arc::new(AtomicBool::new(false)),
        };
        for (signal, code, seen) in [
            (SIGINT, EXIT_SIGINT, &signals.interrupt),
            (SIGTERM, EXIT_SIGTERM, &signals.terminate),
        ] {
            // Registered first, so it sees the flag as the previous signal left it.
            flag::register_conditional_shutdown(signal, code, stop.clone())
                .and_then(|_| flag::register(signal, stop.clone()))
                .and_then(|_| flag::register(signal, seen.clone()))
                .context("installing the SIGINT / SIGTERM handlers")?;
        }
        Ok(signals)
    }

    /// The signal that stopped the run, and the exit code for it (SIGTERM's when both came).
    fn received(&self) -> (&'static str, i32) {
        if self.terminate.load(Ordering::SeqCst) {
            ("SIGTERM", EXIT_SIGTERM)
        } else {
            ("SIGINT", EXIT_SIGINT)
        }
    }
}

/// Exit code after SIGINT (128 + 2).
const EXIT_SIGINT: i32 = 130;
/// Exit code after SIGTERM (128 + 15).
const EXIT_SIGTERM: i32 = 143;

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// `train`'s flags alone, as the binary parses them.
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn config(extra: &[&str]) -> anyhow::Result<TrainConfig> {
        let mut argv = vec!["train", "--train", "t", "--val", "v", "--out", "o"];
        argv.extend_from_slice(extra);
        config_from_args(&Cli::try_parse_from(argv).expect("flags parse").args)
    }

    #[test]
    fn token_nms_iou_reaches_the_model_config_or_is_refused_naming_the_flag() {
        let lite = config(&["--model", "lite", "--token-nms-iou", "0.6"]).expect("valid");
        assert_eq!(lite.model.token_nms_iou, Some(0.6));
        assert_eq!(
            config(&["--model", "lite"])
                .expect("valid")
                .model
                .token_nms_iou,
            None
        );
        for (extra, said) in [
            (
                &["--model", "r50", "--token-nms-iou", "0.6"][..],
                "query selection",
            ),
            (&["--model", "lite", "--token-nms-iou", "1.5"][..], "(0, 1]"),
        ] {
            let message = config(extra).expect_err("refused").to_string();
            assert!(message.contains("--token-nms-iou"), "{message}");
            assert!(message.contains(said), "{message}");
        }
    }

    /// Recipe part (i)'s flags (scripts/train_lite_cpu.sh, stage `model-nms`): both rules beside
    /// `--init` and the stride-8 cells. The token rule was once validated after the cells' IoU was
    /// set and before their count was, and refused this line as "fine_nms_iou needs stride-8
    /// proposals".
    #[test]
    fn both_proposal_rules_are_taken_beside_init_and_the_cells() {
        let flags = [
            "--model",
            "lite",
            "--init",
            "part-h.safetensors",
            "--queries",
            "192",
            "--fine-queries",
            "64",
            "--fine-nms-iou",
            "0.7",
            "--token-nms-iou",
            "0.6",
        ];
        let model = config(&flags).expect("recipe part (i) is valid").model;
        assert_eq!(model.token_nms_iou, Some(0.6));
        assert_eq!(model.fine_nms_iou, Some(0.7));
        assert_eq!((model.queries, model.fine_queries), (192, 64));
        let without_init = [&flags[..2], &flags[4..]].concat();
        let model = config(&without_init).expect("valid without --init").model;
        assert_eq!(model.token_nms_iou, Some(0.6));
        // The recipe's own line: the layout is the file's, only the rules are asked for.
        let recipe = [&flags[..4], &flags[8..]].concat();
        let model = config(&recipe).expect("the recipe's flags are valid").model;
        assert_eq!(
            (model.fine_nms_iou, model.token_nms_iou),
            (Some(0.7), Some(0.6))
        );
        // Part (h) rerun to resume (the script drops --init and --queries for --resume, keeps
        // --fine-queries): the layout is the run's, so the preset's 64 queries do not refuse 64
        // cells. This line was refused, and a rerun of the recipe stopped at its finished part.
        let resumed = config(&["--model", "lite", "--resume", "--fine-queries", "64"])
            .expect("part (h)'s resume line is valid");
        assert_eq!(resumed.model.fine_queries, 64);
        // Without --init nothing supplies the cells.
        let message = config(&[&flags[..2], &flags[8..]].concat())
            .expect_err("no cells")
            .to_string();
        assert!(
            message.contains("--fine-nms-iou needs --fine-queries"),
            "{message}"
        );
    }
    /// Recipe part (c) with `DEFORMABLE_POINTS=4` (scripts/train_lite_cpu.sh): from part (b)'s
    /// file, which has the paper's rotation MLP, and rerun to resume (`--resume` in place of
    /// `--init`, the same flags). The preset's layout has what deformable attention needs (query
    /// selection, the rotation head on pixels), so neither line is refused before loading.
    #[test]
    fn recipe_part_c_with_deformable_attention_starts_and_resumes() {
        let part = [
            "--epochs",
            "4",
            "--lr-drop",
            "3",
            "--matcher",
            "s1",
            "--deformable-points",
            "4",
        ];
        for start in [
            &["--init", "model-s1/last.safetensors"][..],
            &["--resume"][..],
        ] {
            let flags = [&["--model", "lite"][..], start, &part[..]].concat();
            let model = config(&flags).expect("part (c)'s line is valid").model;
            assert_eq!(model.deformable_points, 4, "{flags:?}");
            assert!(model.rotation_roi_grid > 0 && model.query_selection);
        }
        // Without the head on pixels there are no reference boxes to sample around.
        let message = config(&[
            "--model",
            "lite",
            "--rotation-roi-grid",
            "0",
            "--deformable-points",
            "4",
        ])
        .expect_err("refused")
        .to_string();
        assert!(message.contains("deformable"), "{message}");
    }

    /// Recipe part (c) with `EARLY_LAYOUT=1` and deformable attention (scripts/train_lite_cpu.sh):
    /// (b)'s 64-query file grown at once to part (j)'s layout, IoU-aware, and the same line rerun
    /// to resume. Fresh, the flags set the layout; resumed, the run's layout stands and the same
    /// flags must not be refused (a refusal would stop the recipe at its first rerun).
    #[test]
    fn recipe_part_c_with_the_early_layout_starts_and_resumes() {
        let part = [
            "--matcher",
            "s1",
            "--deformable-points",
            "4",
            "--queries",
            "256",
            "--fine-queries",
            "64",
            "--class-on-pixels",
            "--token-nms-iou",
            "0.6",
            "--fine-nms-iou",
            "0.7",
            "--iou-aware",
        ];
        for start in [
            &["--init", "model-s1/last.safetensors"][..],
            &["--resume"][..],
        ] {
            let flags = [&["--model", "lite"][..], start, &part[..]].concat();
            let config = config(&flags).expect("part (c)'s early line is valid");
            let model = &config.model;
            assert_eq!(
                (model.queries, model.fine_queries, model.deformable_points),
                (256, 64, 4),
                "{flags:?}"
            );
            assert!(model.class_on_pixels, "{flags:?}");
            assert_eq!(
                (model.token_nms_iou, model.fine_nms_iou),
                (Some(0.6), Some(0.7))
            );
            assert!(config.criterion.iou_aware, "{flags:?}");
        }
        // Parts (d)-(g) add only --iou-aware to the file's layout; part (h) asks for the file's
        // own 256 queries, so its resize is none.
        for extra in [
            &["--iou-aware"][..],
            &[
                "--queries",
                "256",
                "--fine-queries",
                "64",
                "--class-on-pixels",
                "--iou-aware",
            ][..],
        ] {
            let flags = [
                &["--model", "lite", "--init", "part.safetensors"][..],
                extra,
            ]
            .concat();
            let config = config(&flags).expect("the later parts' early lines are valid");
            assert!(config.criterion.iou_aware, "{flags:?}");
        }
    }

    /// The recipe with `ADAM_EPSILON=1e-8` (scripts/train_lite_cpu.sh adds `--adam-epsilon` to
    /// every part's line, fresh and resumed): the value reaches the optimizer's settings; unset,
    /// the lines carry no flag and keep burn's 1e-5, with which the shipped parts trained.
    #[test]
    fn recipe_lines_with_adam_epsilon_reach_the_optimizer() {
        for start in [
            &["--init", "model-s1/last.safetensors"][..],
            &["--resume"][..],
            &["--backbone-weights", "lite0.pth"][..],
        ] {
            let flags = [
                &["--model", "lite"][..],
                start,
                &["--adam-epsilon", "1e-8"][..],
            ]
            .concat();
            let optimizer = config(&flags)
                .expect("the recipe's line is valid")
                .optimizer;
            assert_eq!(optimizer.adam_epsilon, 1e-8, "{flags:?}");
            let without = [&["--model", "lite"][..], start].concat();
            assert_eq!(
                config(&without).expect("valid").optimizer.adam_epsilon,
                1e-5
            );
        }
        // The trainer refuses a value that is not positive by its setting's name
        // (crates/train/src/trainer.rs); the command line names the flag.
        let message = flag_advice(TrainError::InvalidConfig {
            what: "AdamW epsilon",
            problem: "must be positive, got 0".into(),
        })
        .to_string();
        assert!(message.contains("--adam-epsilon"), "{message}");
    }
}
