//! The training loop and its run folder (facebookresearch/detr `engine.py` `train_one_epoch` and
//! `evaluate`, `main.py`'s epoch loop and checkpointing).
//!
//! A run folder holds:
//! - `config.json`: the full [`TrainConfig`];
//! - `last.safetensors` (the model, our checkpoint format), `last.optim` (AdamW state, burnpack) and
//!   `state.json` ([`RunState`]: where the run stands, with the parameter ids the optimiser state is
//!   keyed by), written after every epoch and on a stop request as one set: into
//!   `checkpoints/step-N/`, made current by `commit.json`, then linked at the top of the folder
//!   ([`crate::commit`]; resume reads the committed set);
//! - `best.safetensors`: the model with the lowest validation angle error so far;
//! - `metrics.jsonl`: one [`EpochStats`] line per epoch (on resume, lines of epochs that never
//!   committed and a torn last line are dropped);
//! - `lock`: held while a process trains in the folder ([`crate::lock`]).
//!
//! Exact resumption: the data order and augmentation come from `(seed, epoch, image)`, dropout from the
//! device RNG reseeded with `(seed, step)` before every step (with several replicas: from each
//! replica's own generator, seeded with `(seed, step, replica)`), and the optimiser state is reloaded
//! under the ids the parameters had, so 2 epochs == 1 epoch + resume + 1 epoch, bit for bit on a CPU.
//!
//! Data parallelism (`replicas` > 1), as DETR's distributed training: the batch is cut into that many
//! consecutive parts, each part runs forward and backward on its own thread through its own copy of
//! the model (`fork`: the same parameters and ids, its own autodiff graph), with the loss divisors of
//! the whole batch ([`Criterion::forward_part`]), and the parts' gradients are summed before clipping
//! and the optimiser step. The sum is the whole batch's gradient; only the dropout masks differ from a
//! one-replica run.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use detr_pose_dataset::augment::AugmentConfig;
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::classes::{BUILTIN_CLASSES, COCO_NUM_CLASSES, coco_id_note};
use detr_pose_dataset::coco::{Dataset, load_dataset};
use detr_pose_model::config::{DenoisingConfig, DetrPoseConfig};
use detr_pose_model::input::batch_tensors;
use detr_pose_model::io::checkpoint::save_checkpoint;
use detr_pose_model::io::import::efficientnet::load_efficientnet;
use detr_pose_model::io::import::{LoadRequest, load_model};
use detr_pose_model::loss::criterion::{
    Criterion, CriterionConfig, CriterionError, ImageTargets, LossValues,
};
use detr_pose_model::loss::matcher::MatcherConfig;
use detr_pose_model::loss::rotation::angle_error_rad;
use detr_pose_model::loss::rotation_on_truth::rotation_on_truth_loss;
use detr_pose_model::nn::denoising::{DenoisingPlan, groups_for};
use detr_pose_model::nn::detr::DetrPose;
use detr_pose_model::nn::dropout::with_mask_seed;
use serde::{Deserialize, Serialize};

use crate::commit::{COMMIT, commit_set, committed, repair_metrics};
use crate::data::{EpochPlan, Loader, TargetFilter, TrainBatch, TrainSet};
use crate::error::TrainError;
use crate::lock::RunLock;
use crate::optim::{
    GroupedGradients, OptimizerSettings, assign_parameter_ids, clip_global_norm, freeze_untrained,
    parameter_ids, step, train_only,
};

/// Everything a run is made of; saved as `config.json` in the run folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The network.
    pub model: DetrPoseConfig,
    /// Loss weights.
    pub criterion: CriterionConfig,
    /// Matching cost (the paper's scenario).
    pub matcher: MatcherConfig,
    /// Optimiser and schedule.
    pub optimizer: OptimizerSettings,
    /// Which annotations are trained on.
    pub targets: TargetFilter,
    /// Training augmentation (None: only the resize to the model's input size).
    pub augment: Option<AugmentConfig>,
    /// Epochs in all.
    pub epochs: usize,
    /// Images per step.
    pub batch_size: usize,
    /// Seed of initialisation, data order, augmentation and dropout.
    pub seed: u64,
    /// Loader threads.
    pub workers: usize,
    /// Model replicas per step, each on its own thread with its share of the batch, their gradients
    /// summed (data-parallel training on the CPU's cores). 1: the whole batch on one thread.
    #[serde(default = "one_replica")]
    pub replicas: usize,
}

fn one_replica() -> usize {
    1
}

impl TrainConfig {
    /// Checks the settings that would otherwise fail deep inside the loop, the model's layout
    /// included.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.validate_settings()?;
        self.model
            .validate()
            .map_err(|problem| TrainError::InvalidConfig {
                what: "model",
                problem,
            })
    }

    /// [`TrainConfig::validate`] but for the model's layout: what a run from a file checks before
    /// loading it, since the layout is then the file's with the run's requests applied (the loader
    /// validates that one). The recipe's part (i) asks for the stride-8 cells' suppression from a
    /// file that has the cells while the preset it names has none.
    pub fn validate_settings(&self) -> Result<(), TrainError> {
        let invalid = |what, problem: &str| {
            Err(TrainError::InvalidConfig {
                what,
                problem: problem.to_string(),
            })
        };
        if self.epochs == 0 {
            return invalid("epochs", "must be at least 1");
        }
        if self.batch_size == 0 {
            return invalid("batch size", "must be at least 1");
        }
        if self.replicas == 0 || self.replicas > self.batch_size {
            return invalid(
                "replicas",
                &format!("must be between 1 and the batch size ({})", self.batch_size),
            );
        }
        // Settings that are numbers must be finite: NaN or infinity would only surface steps later
        // as a NaN matching cost naming no cause.
        let o = &self.optimizer;
        let c = &self.criterion;
        let numbers: [(&'static str, f64, bool); 14] = [
            ("learning rate", o.lr, true),
            ("backbone learning rate", o.lr_backbone, false),
            ("weight decay", f64::from(o.weight_decay), false),
            ("AdamW epsilon", f64::from(o.adam_epsilon), true),
            ("gradient clipping norm", f64::from(o.clip_max_norm), false),
            ("learning-rate drop factor", o.gamma, true),
            ("no-object weight", f64::from(c.eos_coef), false),
            ("class loss weight", f64::from(c.w_ce), false),
            ("box loss weight", f64::from(c.w_bbox), false),
            ("GIoU loss weight", f64::from(c.w_giou), false),
            ("rotation loss weight", f64::from(c.w_rot), false),
            ("visibility loss weight", f64::from(c.w_vis), false),
            ("polarity loss weight", f64::from(c.w_pol), false),
            (
                "ground-truth-box rotation loss weight",
                f64::from(c.w_rot_truth),
                false,
            ),
        ];
        for (what, value, positive) in numbers {
            if !value.is_finite() {
                return invalid(what, &format!("must be a finite number, not {value}"));
            }
            if positive && value <= 0.0 {
                return invalid(what, &format!("must be positive, not {value}"));
            }
            if value < 0.0 {
                return invalid(what, &format!("must not be negative, not {value}"));
            }
        }
        if self.optimizer.lr_drop == 0 {
            return invalid("learning-rate drop epoch", "must be at least 1");
        }
        if self.criterion.num_classes != self.model.num_classes {
            return invalid(
                "classes",
                &format!(
                    "criterion has {} classes but the model {}",
                    self.criterion.num_classes, self.model.num_classes
                ),
            );
        }
        Ok(())
    }

    /// The augmentation actually used for training: the configured one, or a plain resize to the
    /// model's input size.
    fn train_augment(&self) -> AugmentConfig {
        self.augment.clone().unwrap_or_else(|| self.val_augment())
    }

    /// Validation images: resized to the model's short side, no randomness.
    fn val_augment(&self) -> AugmentConfig {
        AugmentConfig::none(
            self.model.image_short_side as u32,
            self.model.image_long_side as u32,
        )
    }
}

/// Where a run stands; `state.json` in the run folder.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs fully done.
    pub epochs_done: usize,
    /// Optimiser steps done in all.
    pub global_step: usize,
    /// Batches of epoch `epochs_done` already trained (a stop mid-epoch).
    pub batches_done: usize,
    /// Running sums of the partial epoch (so its mean is the same as without the stop).
    pub partial: EpochAccumulator,
    /// Best validation angle error so far, degrees.
    pub best_angle_error_deg: Option<f32>,
    /// Float parameter ids in visiting order, the keys of the optimiser state.
    pub parameter_ids: Vec<u64>,
}

/// Sums over the steps of an epoch.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpochAccumulator {
    /// Steps summed.
    pub steps: usize,
    /// Images seen.
    pub images: usize,
    /// Sum of the weighted total loss (all layers).
    pub total: f64,
    /// Sums of the final layer's unweighted terms.
    pub ce: f64,
    /// See `ce`.
    pub bbox: f64,
    /// See `ce`.
    pub giou: f64,
    /// See `ce`.
    pub rotation: f64,
    /// See `ce`.
    pub visibility: f64,
    /// See `ce` (0 without the polarity head).
    #[serde(default)]
    pub polarity: f64,
    /// Sum of the denoising queries' weighted loss (all layers; part of `total`; 0 without
    /// denoising).
    #[serde(default)]
    pub denoising: f64,
    /// Seconds spent in training steps.
    pub seconds: f64,
    /// Seconds the loop waited for the loader's next batch (0 in state files written before
    /// this field).
    #[serde(default)]
    pub waiting_seconds: f64,
}

impl EpochAccumulator {
    fn add(&mut self, step: &StepGradients, images: usize, seconds: f64) {
        let (total, terms) = (step.total, &step.terms);
        self.steps += 1;
        self.denoising += f64::from(step.denoising);
        self.images += images;
        self.total += f64::from(total);
        self.ce += f64::from(terms.ce);
        self.bbox += f64::from(terms.bbox);
        self.giou += f64::from(terms.giou);
        self.rotation += f64::from(terms.rotation);
        self.visibility += f64::from(terms.visibility);
        self.polarity += f64::from(terms.polarity);
        self.seconds += seconds;
    }

    fn mean(&self, sum: f64) -> f64 {
        sum / self.steps.max(1) as f64
    }
}

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch number, 1-based.
    pub epoch: usize,
    /// Mean weighted total loss over the epoch's steps (all decoder layers).
    pub loss: f64,
    /// Mean final-layer cross-entropy.
    pub loss_ce: f64,
    /// Mean final-layer L1 box loss.
    pub loss_bbox: f64,
    /// Mean final-layer GIoU loss.
    pub loss_giou: f64,
    /// Mean final-layer rotation loss.
    pub loss_rotation: f64,
    /// Mean final-layer visibility loss.
    pub loss_visibility: f64,
    /// Mean final-layer polarity loss (0 without the polarity head).
    #[serde(default)]
    pub loss_polarity: f64,
    /// Mean weighted loss of the denoising queries (all decoder layers; part of `loss`; 0 without
    /// denoising).
    #[serde(default)]
    pub loss_denoising: f64,
    /// Learning rate of the transformer and heads in this epoch.
    pub lr: f64,
    /// Learning rate of the backbone in this epoch.
    pub lr_backbone: f64,
    /// Training images per second (step time only; the loader's waits are in `loader_wait_share`).
    pub images_per_s: f64,
    /// Share of the epoch's training time the loop spent waiting for a batch from the loader:
    /// waits / (waits + steps); 0 when the loader always had the next batch ready.
    #[serde(default)]
    pub loader_wait_share: f64,
    /// Mean weighted total loss on the validation set.
    pub val_loss: f64,
    /// Mean angle error over matched validation objects with a defined direction, degrees.
    pub val_angle_error_deg: f64,
    /// Matched validation objects the angle error is over.
    pub val_angle_count: usize,
}

/// What the loop reports while it runs.
#[derive(Clone, Debug)]
pub enum TrainEvent {
    /// The run starts or resumes.
    Start {
        /// Epochs already done.
        epochs_done: usize,
        /// Epochs in all.
        epochs: usize,
        /// Training steps per epoch.
        steps_per_epoch: usize,
    },
    /// One optimiser step is done.
    Step {
        /// Epoch number, 1-based.
        epoch: usize,
        /// Step within the epoch, 1-based.
        step: usize,
        /// Steps in the epoch.
        steps: usize,
        /// Weighted total loss of this step.
        loss: f32,
        /// Mean loss over the epoch so far.
        running_loss: f64,
        /// Mean unweighted rotation term of the final layer over the epoch so far (0 without the
        /// rotation head): the figure to watch while the boxes already converge.
        running_rotation: f64,
        /// Images per second so far in this epoch.
        images_per_s: f64,
    },
    /// Validation of an epoch is running.
    Validating {
        /// Epoch number, 1-based.
        epoch: usize,
    },
    /// An epoch ended; its metrics line was written.
    Epoch(EpochStats),
    /// A stop was requested; the checkpoint is written and the loop ends.
    Stopped {
        /// Epoch number, 1-based, in which it stopped.
        epoch: usize,
        /// Batches of it done.
        batches_done: usize,
    },
}

/// Where the data and the run folder are.
#[derive(Clone, Debug)]
pub struct RunPaths {
    /// Training dataset folder.
    pub train: PathBuf,
    /// Validation dataset folder.
    pub val: PathBuf,
    /// Run folder.
    pub run: PathBuf,
}

/// How the run starts.
#[derive(Clone, Debug)]
pub enum Start {
    /// Fresh weights from the config (seeded).
    Scratch,
    /// Weights from a checkpoint of any kind (the fine-tuning rules of the model crate apply).
    /// `queries`: the run's query count where it is to differ from the file's (the learnt query
    /// content is resized, `detr_pose_model::io::import::resize_rows`); `None` keeps the file's.
    Init {
        /// The checkpoint.
        path: PathBuf,
        /// Object queries of the run, `None` = the file's.
        queries: Option<usize>,
    },
    /// Fresh transformer and heads (seeded) on an EfficientNet-Lite backbone filled from these ImageNet
    /// weights (lukemelas `.pth`, see `detr_pose_model::io::import::efficientnet`).
    PretrainedBackbone(PathBuf),
    /// Continue the run in the run folder exactly where it stopped.
    Resume,
}

/// How a run ended.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Epochs done in all.
    pub epochs_done: usize,
    /// Whether it ended on a stop request before the last epoch.
    pub stopped: bool,
    /// The last epoch's statistics (None if no epoch ended in this call).
    pub last: Option<EpochStats>,
    /// What `--init` loaded (parameter counts: loaded, initialised, unused), when given.
    pub init_report: Option<(usize, usize, usize)>,
}

/// Names of the run folder's files.
pub mod files {
    /// The run's config.
    pub const CONFIG: &str = "config.json";
    /// Where the run stands.
    pub const STATE: &str = "state.json";
    /// Latest weights.
    pub const LAST: &str = "last.safetensors";
    /// Latest optimiser state.
    pub const OPTIMIZER: &str = "last.optim";
    /// Best weights by validation angle error.
    pub const BEST: &str = "best.safetensors";
    /// Per-epoch metrics.
    pub const METRICS: &str = "metrics.jsonl";
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename ([`detr_pose_fsio::write_atomic`]).
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    detr_pose_fsio::write_atomic(path, bytes).map_err(|e| io_error(&e.path)(e.source))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).expect("run files serialise to JSON");
    write_atomic(path, text.as_bytes())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    let text = fs::read_to_string(path).map_err(io_error(path))?;
    serde_json::from_str(&text).map_err(|e| TrainError::RunFile {
        path: path.to_path_buf(),
        problem: e.to_string(),
    })
}

/// SplitMix64 of (seed, step): the device seed before each step, so dropout is a function of the step.
/// What a run freezes: DETR's untrained parameters, and with `train_only` every part it does not
/// name (refused, as the setting, when it names a part the model lacks).
fn freeze_for(model: DetrPose, optimizer: &OptimizerSettings) -> Result<DetrPose, TrainError> {
    let model = freeze_untrained(model, optimizer.lr_backbone);
    train_only(model, &optimizer.train_only).map_err(|problem| TrainError::InvalidConfig {
        what: "parts to train",
        problem,
    })
}

fn step_seed(seed: u64, step: usize) -> u64 {
    let mut z = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Trains: builds or reloads the run in `paths.run`, runs the remaining epochs, writes the run files.
/// `device` is the plain device (the loop adds autodiff); `stop` ends the run cleanly after the current
/// step, with a checkpoint; `on_event` receives progress.
pub fn train(
    config: &TrainConfig,
    paths: &RunPaths,
    start: Start,
    device: &Device,
    stop: &AtomicBool,
    mut on_event: impl FnMut(TrainEvent),
) -> Result<TrainSummary, TrainError> {
    match start {
        // The layout is the file's (or the run folder's): the loader validates what it builds.
        Start::Init { .. } | Start::Resume => config.validate_settings()?,
        Start::Scratch | Start::PretrainedBackbone(_) => config.validate()?,
    }
    // The model config actually trained: `--init` takes the architecture from the file, `--resume`
    // from the run folder; it is what config.json and every checkpoint record.
    let mut config = config.clone();
    let train_data = load_dataset(&paths.train)?;
    let train_set = Arc::new(TrainSet::from_dataset(&train_data, &config.targets));
    let val_data = load_dataset(&paths.val)?;
    let val_set = Arc::new(TrainSet::from_dataset(&val_data, &config.targets));
    if train_set.is_empty() {
        return Err(TrainError::InvalidConfig {
            what: "training set",
            problem: format!("{} has no images", paths.train.display()),
        });
    }
    // Without validation images no epoch has a validation loss or angle (it read 0.0000) and no
    // best.safetensors is ever written.
    if val_set.is_empty() {
        return Err(TrainError::InvalidConfig {
            what: "validation set",
            problem: format!("{} has no images", paths.val.display()),
        });
    }
    let autodiff = device.clone().autodiff();
    let run = &paths.run;
    // One writer per run folder, for the whole call (a resume of a missing folder fails below).
    if !matches!(start, Start::Resume) {
        fs::create_dir_all(run).map_err(io_error(run))?;
    }
    let _lock = if run.is_dir() {
        Some(RunLock::acquire(run)?)
    } else {
        None
    };
    let (mut model, mut optimizer, mut state, init_report) = match start {
        Start::Resume => {
            let (model, optimizer, state) = resume(&mut config, run, &autodiff)?;
            (model, optimizer, state, None)
        }
        Start::Scratch | Start::Init { .. } | Start::PretrainedBackbone(_) => {
            if run.join(files::STATE).exists() || run.join(COMMIT).exists() {
                return Err(TrainError::InvalidConfig {
                    what: "run folder",
                    problem: format!(
                        "{} already holds a run; resume it or choose another folder",
                        run.display()
                    ),
                });
            }
            grow_own_class_head(&mut config, &train_data);
            let (model, report) = match &start {
                Start::Init { path, queries } => {
                    let request = LoadRequest {
                        num_classes: Some(config.model.num_classes),
                        with_rotation: Some(config.model.with_rotation),
                        with_visibility: Some(config.model.with_visibility),
                        // Files without a head count are DETR's: 8 (the loader's default).
                        heads: None,
                        dropout: Some(config.model.dropout),
                        // The preset's rotation head on pixels (`lite`) replaces an older file's
                        // MLP; a preset without one keeps what the file has.
                        rotation_roi_grid: (config.model.rotation_roi_grid > 0)
                            .then_some(config.model.rotation_roi_grid),
                        // Denoising is a training setting: the run's, whatever the file was
                        // trained with.
                        denoising: Some(config.model.denoising),
                        // Asked for: a file without the head gets a fresh one; not asked for:
                        // as the file (a trained head is kept).
                        polarity_head: config.model.polarity_head.then_some(true),
                        // The same for the class head on pixels (a file without it gets a
                        // zero correction: the file's predictions, to start from).
                        class_on_pixels: config.model.class_on_pixels.then_some(true),
                        // And for the axis lattice (a zero correction: the file's headings).
                        axis_lattice: config.model.axis_lattice.then_some(true),
                        // Asked for: deformable cross-attention (a file with DETR's attention
                        // lends it its value and output projections); not asked for: as the file.
                        deformable_points: (config.model.deformable_points > 0)
                            .then_some(config.model.deformable_points),
                        // Asked for: that many stride-8 proposals (a file without them gets a
                        // zero projection); not asked for: as the file.
                        fine_queries: (config.model.fine_queries > 0)
                            .then_some(config.model.fine_queries),
                        fine_nms_iou: config.model.fine_nms_iou,
                        token_nms_iou: config.model.token_nms_iou,
                        // Likewise: asked for `none`, the paper's raw output; else as the file.
                        visibility_activation: (!config.model.visibility_activation.is_sigmoid())
                            .then_some(config.model.visibility_activation),
                        queries: *queries,
                        seed: config.seed,
                    };
                    let (model, loaded, report) = load_model(path, &request, &autodiff)?;
                    config.model = DetrPoseConfig {
                        image_short_side: config.model.image_short_side,
                        image_long_side: config.model.image_long_side,
                        ..loaded
                    };
                    let counts = (
                        report.loaded.len(),
                        report.initialised.len(),
                        report.unused.len(),
                    );
                    (model, Some(counts))
                }
                Start::PretrainedBackbone(path) => {
                    autodiff.seed(config.seed);
                    let mut model = config.model.init(&autodiff);
                    let net = model.backbone.as_efficientnet_mut().ok_or_else(|| {
                        TrainError::InvalidConfig {
                            what: "backbone weights",
                            problem: "ImageNet backbone weights are for the EfficientNet-Lite (`lite`) model only".to_string(),
                        }
                    })?;
                    let report = load_efficientnet(net, path)?;
                    (model, Some((report.loaded.len(), 0, report.unused.len())))
                }
                _ => {
                    autodiff.seed(config.seed);
                    (config.model.init(&autodiff), None)
                }
            };
            // The checkpoints name the classes they detect: the training set's table.
            config.model.categories = train_data.categories().to_vec();
            write_json(&run.join(files::CONFIG), &config)?;
            let model = freeze_for(model, &config.optimizer)?;
            (
                model,
                config.optimizer.optimizer(),
                RunState::default(),
                report,
            )
        }
    };

    for (what, data, path) in [
        ("training set", &train_data, &paths.train),
        ("validation set", &val_data, &paths.val),
    ] {
        check_category_ids(what, data, path, config.model.num_classes)?;
    }
    let criterion = Criterion::new(config.criterion, config.matcher);
    let steps_per_epoch = train_set.len().div_ceil(config.batch_size);
    on_event(TrainEvent::Start {
        epochs_done: state.epochs_done,
        epochs: config.epochs,
        steps_per_epoch,
    });
    let mut last = None;
    while state.epochs_done < config.epochs {
        let epoch = state.epochs_done;
        let (lr, lr_backbone) = config.optimizer.rates_at(epoch);
        let plan = EpochPlan {
            batch_size: config.batch_size,
            augment: Some(config.train_augment()),
            seed: config.seed,
            epoch,
            shuffle: true,
            skip_batches: state.batches_done,
            workers: config.workers.max(1),
        };
        let mut loader = Loader::start(train_set.clone(), plan);
        loop {
            let asked = Instant::now();
            let Some(batch) = loader.next() else {
                break;
            };
            state.partial.waiting_seconds += asked.elapsed().as_secs_f64();
            let batch = batch?;
            let started = Instant::now();
            let seed = step_seed(config.seed, state.global_step);
            let mut gradients = forward_backward(
                &model,
                &criterion,
                &batch,
                &autodiff,
                &config.model.denoising,
                config.replicas,
                seed,
            )
            .map_err(|e| TrainError::Loss {
                step: state.global_step + 1,
                problem: e.to_string(),
            })?;
            let total = gradients.total;
            check_finite(state.global_step + 1, total, &gradients.terms)?;
            clip_global_norm(&model, &mut gradients.grads, config.optimizer.clip_max_norm);
            state.partial.add(
                &gradients,
                batch.indices.len(),
                started.elapsed().as_secs_f64(),
            );
            model = step(&mut optimizer, model, gradients.grads, lr, lr_backbone);
            state.global_step += 1;
            state.batches_done += 1;
            on_event(TrainEvent::Step {
                epoch: epoch + 1,
                step: state.batches_done,
                steps: steps_per_epoch,
                loss: total,
                running_loss: state.partial.mean(state.partial.total),
                running_rotation: state.partial.mean(state.partial.rotation),
                images_per_s: state.partial.images as f64 / state.partial.seconds.max(1e-9),
            });
            if stop.load(Ordering::SeqCst) && state.batches_done < steps_per_epoch {
                write_run(run, &config, &model, &optimizer, &mut state)?;
                on_event(TrainEvent::Stopped {
                    epoch: epoch + 1,
                    batches_done: state.batches_done,
                });
                return Ok(TrainSummary {
                    epochs_done: state.epochs_done,
                    stopped: true,
                    last,
                    init_report,
                });
            }
        }
        on_event(TrainEvent::Validating { epoch: epoch + 1 });
        let (val_loss, val_angle, val_count) = validate(&config, &criterion, &model, &val_set)?;
        let acc = std::mem::take(&mut state.partial);
        let stats = EpochStats {
            epoch: epoch + 1,
            loss: acc.mean(acc.total),
            loss_ce: acc.mean(acc.ce),
            loss_bbox: acc.mean(acc.bbox),
            loss_giou: acc.mean(acc.giou),
            loss_rotation: acc.mean(acc.rotation),
            loss_visibility: acc.mean(acc.visibility),
            loss_polarity: acc.mean(acc.polarity),
            loss_denoising: acc.mean(acc.denoising),
            lr,
            lr_backbone,
            images_per_s: acc.images as f64 / acc.seconds.max(1e-9),
            loader_wait_share: acc.waiting_seconds / (acc.waiting_seconds + acc.seconds).max(1e-9),
            val_loss,
            val_angle_error_deg: val_angle,
            val_angle_count: val_count,
        };
        state.epochs_done += 1;
        state.batches_done = 0;
        append_metrics(&run.join(files::METRICS), &stats)?;
        let improved = val_count > 0
            && state
                .best_angle_error_deg
                .is_none_or(|best| (val_angle as f32) < best);
        if improved {
            state.best_angle_error_deg = Some(val_angle as f32);
            save_checkpoint(&model.valid(), &config.model, &run.join(files::BEST))?;
        }
        write_run(run, &config, &model, &optimizer, &mut state)?;
        on_event(TrainEvent::Epoch(stats.clone()));
        last = Some(stats);
        if stop.load(Ordering::SeqCst) && state.epochs_done < config.epochs {
            on_event(TrainEvent::Stopped {
                epoch: state.epochs_done,
                batches_done: 0,
            });
            return Ok(TrainSummary {
                epochs_done: state.epochs_done,
                stopped: true,
                last,
                init_report,
            });
        }
    }
    Ok(TrainSummary {
        epochs_done: state.epochs_done,
        stopped: false,
        last,
        init_report,
    })
}

/// One step's gradients and its loss read back (the whole batch's, also when computed in parts).
pub struct StepGradients {
    /// The gradients, by parameter group.
    pub grads: GroupedGradients,
    /// The total loss.
    pub total: f32,
    /// The final decoder layer's terms (of the selected queries).
    pub terms: LossValues,
    /// The denoising queries' weighted loss over all layers (part of `total`; 0 without).
    pub denoising: f32,
}

/// Forward and backward of one batch on `replicas` threads (see the module doc) on the autodiff
/// `device`; `seed` is the step's dropout seed: each replica's mask generator is seeded from it and
/// the replica's index (one replica included: its masks come from ChaCha8 in bulk rather than from
/// the device generator element by element, which took 13 % of a `lite` step), and the device
/// generator is reseeded with it for anything else that draws. With `denoising` on, each replica
/// also rebuilds noised copies of its images' objects ([`DenoisingPlan`]: the group layout from
/// the whole batch, each image's noise from `seed` and its place in the batch, so any replica count
/// trains on the same queries).
pub fn forward_backward(
    model: &DetrPose,
    criterion: &Criterion,
    batch: &TrainBatch,
    device: &Device,
    denoising: &DenoisingConfig,
    replicas: usize,
    seed: u64,
) -> Result<StepGradients, CriterionError> {
    let whole: Vec<usize> = batch.targets.iter().map(ImageTargets::len).collect();
    let most = whole.iter().copied().max().unwrap_or(0);
    let dn = (!denoising.is_off()).then(|| DenoisingLayout {
        config: *denoising,
        groups: groups_for(denoising.queries, most),
        per_group: most,
    });
    let dn = dn.as_ref();
    if replicas <= 1 {
        device.seed(seed);
        return with_mask_seed(step_seed(seed, 0), || {
            replica_step(
                model,
                criterion,
                &batch.images,
                &batch.targets,
                None,
                device,
                dn.map(|layout| (layout, seed, 0)),
            )
        });
    }
    let parts = consecutive_parts(batch.targets.len(), replicas);
    let pools = replica_pools(parts.len());
    let results: Vec<Result<StepGradients, CriterionError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = parts
            .iter()
            .zip(pools.iter())
            .enumerate()
            .map(|(replica, (images, pool))| {
                let model = model.clone().fork(device);
                let (pixels, targets) = (
                    batch.images.slice(images.clone()),
                    &batch.targets[images.clone()],
                );
                let whole = &whole;
                let first_image = images.start;
                scope.spawn(move || {
                    pool.install(|| {
                        with_mask_seed(step_seed(seed, replica), || {
                            replica_step(
                                &model,
                                criterion,
                                &pixels,
                                targets,
                                Some(whole),
                                device,
                                dn.map(|layout| (layout, seed, first_image)),
                            )
                        })
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect()
    });
    let mut sum: Option<StepGradients> = None;
    for part in results {
        let part = part?;
        sum = Some(match sum {
            None => part,
            Some(acc) => StepGradients {
                grads: acc.grads.add(part.grads, model),
                total: acc.total + part.total,
                terms: acc.terms.add(&part.terms),
                denoising: acc.denoising + part.denoising,
            },
        });
    }
    Ok(sum.expect("at least one part"))
}

/// One thread pool per replica, each with an equal share of the global pool's threads (at least
/// one): a replica's parallel kernels then run on its own threads instead of queueing in the pool
/// every replica shares, where on two cores two replicas' matrix products and elementwise loops
/// fought over two workers (docs/benchmarks.md, "Elementwise loops on both cores"). The kernels'
/// results do not depend on the thread count, so the step's numbers are unchanged. Built once per
/// replica count and kept: threads started anew every step took fresh allocator arenas.
fn replica_pools(replicas: usize) -> Arc<[rayon::ThreadPool]> {
    static POOLS: Mutex<Vec<(usize, Arc<[rayon::ThreadPool]>)>> = Mutex::new(Vec::new());
    let mut pools = POOLS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((_, kept)) = pools.iter().find(|(count, _)| *count == replicas) {
        return kept.clone();
    }
    let threads = (rayon::current_num_threads() / replicas).max(1);
    let built: Arc<[rayon::ThreadPool]> = (0..replicas)
        .map(|replica| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |i| format!("replica-{replica}-{i}"))
                .build()
                .expect("a replica's thread pool starts")
        })
        .collect();
    pools.push((replicas, built.clone()));
    built
}

/// The denoising queries' layout of one step, shared by its replicas.
struct DenoisingLayout {
    config: DenoisingConfig,
    groups: usize,
    /// The whole batch's largest object count.
    per_group: usize,
}

/// Refuses a dataset whose category ids the model's class head cannot hold (index 0 is unused and
/// `num_classes` is no object, so ids run 1..num_classes-1), and, for a model with COCO's class head
/// (`train --class-head coco`, [`COCO_NUM_CLASSES`] indices), a built-in class under another id than
/// its COCO one: bottle 1 would train COCO's person. `what` names the set in the error.
/// A fresh own class head (not COCO's) holds every id of a training set whose classes are not all
/// the built-in ones (an objects spec's): the head grows to the largest id + 1 when the preset's is
/// smaller. Built-in classes keep the preset's head, so data numbered as COCO's still meets the
/// refusal that names `--class-head coco`.
fn grow_own_class_head(config: &mut TrainConfig, data: &Dataset) {
    let custom = data
        .categories()
        .iter()
        .any(|c| !BUILTIN_CLASSES.iter().any(|b| b.name == c.name));
    let top = data.categories().iter().map(|c| c.id).max().unwrap_or(0) as usize;
    if custom && config.model.num_classes != COCO_NUM_CLASSES && top >= config.model.num_classes {
        config.model.num_classes = top + 1;
        config.criterion.num_classes = top + 1;
    }
}

fn check_category_ids(
    what: &'static str,
    data: &Dataset,
    path: &Path,
    num_classes: usize,
) -> Result<(), TrainError> {
    let set = |problem: String| TrainError::InvalidConfig {
        what,
        problem: format!("{}: {problem}", path.display()),
    };
    for category in data.categories() {
        let id = category.id;
        if id == 0 || id >= num_classes as u64 {
            let hint = if num_classes < COCO_NUM_CLASSES && id < COCO_NUM_CLASSES as u64 {
                "; a dataset with COCO's ids trains with --class-head coco"
            } else {
                ""
            };
            return Err(set(format!(
                "category {id} ({}) is outside the model's class ids 1..{}{hint}",
                category.name,
                num_classes.saturating_sub(1)
            )));
        }
        if num_classes == COCO_NUM_CLASSES
            && let Some(class) = BUILTIN_CLASSES.iter().find(|c| c.name == category.name)
            && class.coco_id != id
        {
            return Err(set(format!(
                "category {id} ({}) is not COCO's id for it ({}), and COCO's class head reads \
                 id {id} as another COCO class: generate the data with --category-ids coco \
                 ({})",
                category.name,
                class.coco_id,
                coco_id_note()
            )));
        }
    }
    Ok(())
}

/// One replica's forward and backward over `images` (all of the batch, or the part `whole`'s counts
/// say it is of), with the denoising queries of `dn` (layout, noise seed, the part's first image in
/// the whole batch) when given.
fn replica_step(
    model: &DetrPose,
    criterion: &Criterion,
    images: &ImageBatch,
    targets: &[ImageTargets],
    whole: Option<&[usize]>,
    device: &Device,
    dn: Option<(&DenoisingLayout, u64, usize)>,
) -> Result<StepGradients, CriterionError> {
    let (pixels, mask) = batch_tensors(images, device);
    let plan = dn.and_then(|(layout, seed, first_image)| {
        DenoisingPlan::new(
            &layout.config,
            criterion.config.num_classes,
            targets,
            layout.groups,
            layout.per_group,
            seed,
            first_image,
        )
    });
    let (output, rebuilt) = model.forward_training(
        pixels,
        mask,
        plan.as_ref(),
        criterion.wants_dense_proposals(),
    );
    let losses = match whole {
        None => criterion.forward(&output, targets)?,
        Some(whole) => criterion.forward_part(&output, targets, whole)?,
    };
    let mut total = losses.total.clone();
    if let Some(term) = rotation_on_truth_loss(model, criterion, &output, targets, &losses) {
        total = total + term;
    }
    let mut denoising = 0.0;
    if let (Some(plan), Some(rebuilt)) = (&plan, rebuilt) {
        let dn_losses = criterion.denoising(&rebuilt, targets, plan, whole)?;
        denoising = dn_losses.total.clone().into_scalar();
        total = total + dn_losses.total;
    }
    let terms = losses.final_layer.values();
    let total_value: f32 = total.clone().into_scalar();
    let grads = GroupedGradients::split(total.backward(), model);
    Ok(StepGradients {
        grads,
        total: total_value,
        terms,
        denoising,
    })
}

/// `len` items cut into at most `parts` consecutive ranges whose sizes differ by at most one, the
/// larger first.
fn consecutive_parts(len: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, len.max(1));
    let (size, extra) = (len / parts, len % parts);
    let mut start = 0;
    (0..parts)
        .map(|k| {
            let end = start + size + usize::from(k < extra);
            let range = start..end;
            start = end;
            range
        })
        .filter(|r| !r.is_empty())
        .collect()
}

/// A NaN or infinite loss stops the run, naming the step and the term: the first non-finite term
/// of the final layer (every term, polarity included), else the total (an earlier layer's or the
/// denoising terms).
fn check_finite(step: usize, total: f32, terms: &LossValues) -> Result<(), TrainError> {
    let found = terms
        .first_non_finite()
        .or_else(|| (!total.is_finite()).then_some(("total", total)));
    match found {
        Some((term, value)) => Err(TrainError::NonFinite { step, term, value }),
        None => Ok(()),
    }
}

/// Writes model, optimiser and state as one committed set ([`crate::commit`]).
fn write_run(
    run: &Path,
    config: &TrainConfig,
    model: &DetrPose,
    optimizer: &ModuleOptimizer,
    state: &mut RunState,
) -> Result<(), TrainError> {
    state.parameter_ids = parameter_ids(model);
    let state = &*state;
    commit_set(run, state.global_step, state.epochs_done, |folder| {
        save_checkpoint(&model.valid(), &config.model, &folder.join(files::LAST))?;
        // burn-pack writes through its own temporary file and renames it into place (and adds no
        // extension, since `last.optim` has one).
        let optim_path = folder.join(files::OPTIMIZER);
        optimizer
            .save(&optim_path)
            .map_err(|e| TrainError::RunFile {
                path: optim_path.clone(),
                problem: e.to_string(),
            })?;
        write_json(&folder.join(files::STATE), state)
    })
}

/// Reloads a run: seed and batch size must match; the network is the run's own (from its config.json,
/// which may come from `--init`), weights from `last.safetensors` with the saved parameter ids, the
/// optimiser state from `last.optim`.
fn resume(
    config: &mut TrainConfig,
    run: &Path,
    device: &Device,
) -> Result<(DetrPose, ModuleOptimizer, RunState), TrainError> {
    let saved: TrainConfig = read_json(&run.join(files::CONFIG))?;
    if saved.seed != config.seed
        || saved.batch_size != config.batch_size
        || saved.replicas != config.replicas
    {
        return Err(TrainError::RunFile {
            path: run.join(files::CONFIG),
            problem: format!(
                "the run was started with seed {}, batch size {} and replicas {}; resume with the same settings",
                saved.seed, saved.batch_size, saved.replicas
            ),
        });
    }
    let changed = changed_settings(&saved, config);
    if !changed.is_empty() {
        return Err(TrainError::RunFile {
            path: run.join(files::CONFIG),
            problem: format!(
                "resume with the run's settings (only --epochs and --lr-drop may change); changed: {}",
                changed.join("; ")
            ),
        });
    }
    config.model = saved.model;
    // The committed set, or the top-level files of a run written before commits.
    let (commit, set) = match committed(run)? {
        Some((commit, folder)) => (Some(commit), folder),
        None => (None, run.to_path_buf()),
    };
    let state_path = set.join(files::STATE);
    let state: RunState = read_json(&state_path)?;
    if let Some(commit) = &commit
        && (commit.global_step, commit.epochs_done) != (state.global_step, state.epochs_done)
    {
        return Err(TrainError::RunFile {
            path: state_path,
            problem: format!(
                "step {} / epoch {} does not belong to the commit of step {} / epoch {}",
                state.global_step, state.epochs_done, commit.global_step, commit.epochs_done
            ),
        });
    }
    repair_metrics(&run.join(files::METRICS), state.epochs_done)?;
    let request = LoadRequest {
        seed: config.seed,
        ..LoadRequest::default()
    };
    let (model, _, _) = load_model(&set.join(files::LAST), &request, device)?;
    let model = freeze_for(model, &config.optimizer)?;
    let model =
        assign_parameter_ids(model, &state.parameter_ids).ok_or_else(|| TrainError::RunFile {
            path: set.join(files::STATE),
            problem: "parameter list does not match the checkpoint".to_string(),
        })?;
    let optim_path = set.join(files::OPTIMIZER);
    let optimizer = config
        .optimizer
        .optimizer()
        .load(&optim_path)
        .map_err(|e| TrainError::RunFile {
            path: optim_path.clone(),
            problem: e.to_string(),
        })?;
    Ok((model, optimizer, state))
}

/// The settings that shape training and differ between the run's `saved` config and the `given`
/// one, as `name: run's -> given` (JSON values, field names as in config.json): the loss, the matcher,
/// the optimiser but for the schedule's length (`epochs`, `lr_drop`, which a resume may extend), the
/// targets, the augmentation, and the model's input size and denoising (settings the flags give
/// alike with or without `--init`; the network's own layout comes from the run's config).
fn changed_settings(saved: &TrainConfig, given: &TrainConfig) -> Vec<String> {
    fn diff<T: Serialize>(name: &str, a: &T, b: &T, skip: &[&str], out: &mut Vec<String>) {
        let (a, b) = (
            serde_json::to_value(a).expect("settings serialise"),
            serde_json::to_value(b).expect("settings serialise"),
        );
        match (a, b) {
            (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                for (key, value) in &a {
                    let other = b.get(key).unwrap_or(&serde_json::Value::Null);
                    if !skip.contains(&key.as_str()) && value != other {
                        out.push(format!("{name}.{key}: {value} -> {other}"));
                    }
                }
            }
            (a, b) if a != b => out.push(format!("{name}: {a} -> {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    diff(
        "criterion",
        &saved.criterion,
        &given.criterion,
        &[],
        &mut out,
    );
    diff("matcher", &saved.matcher, &given.matcher, &[], &mut out);
    diff(
        "optimizer",
        &saved.optimizer,
        &given.optimizer,
        &["lr_drop"],
        &mut out,
    );
    diff("targets", &saved.targets, &given.targets, &[], &mut out);
    diff("augment", &saved.augment, &given.augment, &[], &mut out);
    let input = |c: &TrainConfig| {
        (
            c.model.image_short_side,
            c.model.image_long_side,
            c.model.denoising,
        )
    };
    diff(
        "model (input size, denoising)",
        &input(saved),
        &input(given),
        &[],
        &mut out,
    );
    out
}

fn append_metrics(path: &Path, stats: &EpochStats) -> Result<(), TrainError> {
    use std::io::Write;
    let mut file = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io_error(path))?;
    let line = serde_json::to_string(stats).expect("stats serialise to JSON");
    writeln!(file, "{line}").map_err(io_error(path))
}

/// Validation loss and the mean angle error over matched objects with a defined direction (degrees).
/// Runs without autodiff or dropout.
fn validate(
    config: &TrainConfig,
    criterion: &Criterion,
    model: &DetrPose,
    val_set: &Arc<TrainSet>,
) -> Result<(f64, f64, usize), TrainError> {
    let model = model.valid();
    let device = model.devices()[0].clone();
    let plan = EpochPlan {
        batch_size: config.batch_size,
        augment: Some(config.val_augment()),
        seed: config.seed,
        epoch: 0,
        shuffle: false,
        skip_batches: 0,
        workers: config.workers.max(1),
    };
    let (mut loss_sum, mut batches) = (0.0f64, 0usize);
    let (mut angle_sum, mut angle_count) = (0.0f64, 0usize);
    for batch in Loader::start(val_set.clone(), plan) {
        let batch = batch?;
        let (images, mask) = batch_tensors(&batch.images, &device);
        // The same terms as the training loss, the dense encoder term included when it is on.
        let dense = criterion.wants_dense_proposals();
        let (output, _) = model.forward_training(images, mask, None, dense);
        let losses = criterion
            .forward(&output, &batch.targets)
            .map_err(|e| TrainError::Loss {
                step: 0,
                problem: format!("validation: {e}"),
            })?;
        loss_sum += f64::from(losses.total.clone().into_scalar::<f32>());
        batches += 1;
        if let Some(rotation) = &output.rotation {
            let (sum, count) = matched_angle_errors(&batch, rotation, &losses.matches);
            angle_sum += sum;
            angle_count += count;
        }
    }
    let mean_angle = if angle_count > 0 {
        angle_sum / angle_count as f64
    } else {
        f64::NAN
    };
    Ok((loss_sum / batches.max(1) as f64, mean_angle, angle_count))
}

/// Sum of angle errors (degrees) over the matched pairs whose direction is defined, and their count.
fn matched_angle_errors(
    batch: &TrainBatch,
    rotation: &Tensor<3>,
    matches: &[Vec<(usize, usize)>],
) -> (f64, usize) {
    let [_, queries, _] = rotation.dims();
    let values: Vec<f32> = rotation
        .clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("rotation reads as f32");
    let (mut sum, mut count) = (0.0f64, 0usize);
    for (image, pairs) in matches.iter().enumerate() {
        let targets = &batch.targets[image];
        for &(query, target) in pairs {
            if !batch.angle_defined[image][target] {
                continue;
            }
            let at = (image * queries + query) * 2;
            let pred = [values[at], values[at + 1]];
            let truth = [
                targets.rotation[2 * target],
                targets.rotation[2 * target + 1],
            ];
            sum += f64::from(angle_error_rad(pred, truth, targets.flip[target]).to_degrees());
            count += 1;
        }
    }
    (sum, count)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_term_is_named_with_its_step() {
        let terms = LossValues {
            giou: f32::NAN,
            ..Default::default()
        };
        let err = check_finite(12, 1.0, &terms).expect_err("NaN");
        assert!(
            err.to_string()
                .starts_with("step 12: loss term `giou` is NaN; likely"),
            "{err}"
        );
        assert!(err.to_string().contains("--lr"), "names a cause: {err}");
        let err = check_finite(3, f32::INFINITY, &LossValues::default()).expect_err("inf");
        assert!(
            err.to_string()
                .starts_with("step 3: loss term `total` is inf"),
            "{err}"
        );
        // The specific term, not the total it spoils.
        let polarity = LossValues {
            polarity: f32::NAN,
            ..Default::default()
        };
        let err = check_finite(5, f32::NAN, &polarity).expect_err("NaN");
        assert!(
            err.to_string()
                .starts_with("step 5: loss term `polarity` is NaN"),
            "{err}"
        );
        assert!(check_finite(1, 0.5, &LossValues::default()).is_ok());
    }

    #[test]
    fn non_finite_and_negative_settings_are_refused_by_name() {
        let base = TrainConfig {
            model: DetrPoseConfig::tiny(),
            criterion: CriterionConfig {
                num_classes: DetrPoseConfig::tiny().num_classes,
                ..CriterionConfig::default()
            },
            matcher: detr_pose_model::loss::matcher::Preset::S5.config(),
            optimizer: OptimizerSettings::default(),
            targets: TargetFilter::default(),
            augment: None,
            epochs: 1,
            batch_size: 2,
            seed: 0,
            workers: 1,
            replicas: 1,
        };
        assert!(base.validate().is_ok());
        let refused = |edit: &dyn Fn(&mut TrainConfig)| {
            let mut config = base.clone();
            edit(&mut config);
            config.validate().expect_err("refused").to_string()
        };
        let message = refused(&|c| c.optimizer.lr = f64::INFINITY);
        assert!(
            message.contains("learning rate") && message.contains("finite"),
            "{message}"
        );
        let message = refused(&|c| c.optimizer.weight_decay = f32::NAN);
        assert!(
            message.contains("weight decay") && message.contains("NaN"),
            "{message}"
        );
        let message = refused(&|c| c.optimizer.lr = 0.0);
        assert!(message.contains("positive"), "{message}");
        let message = refused(&|c| c.optimizer.adam_epsilon = 0.0);
        assert!(
            message.contains("AdamW epsilon") && message.contains("positive"),
            "{message}"
        );
        let message = refused(&|c| c.optimizer.clip_max_norm = -1.0);
        assert!(
            message.contains("clipping") && message.contains("negative"),
            "{message}"
        );
        let message = refused(&|c| c.criterion.w_rot = f32::NEG_INFINITY);
        assert!(message.contains("rotation loss weight"), "{message}");
        let message = refused(&|c| c.criterion.w_vis = f32::NAN);
        assert!(message.contains("visibility loss weight"), "{message}");
    }

    #[test]
    fn step_seeds_differ_per_step_and_seed() {
        assert_ne!(step_seed(0, 0), step_seed(0, 1));
        assert_ne!(step_seed(0, 5), step_seed(1, 5));
        assert_eq!(step_seed(3, 9), step_seed(3, 9));
    }
}
