//! [`Predictor`]: one model, loaded once, turned into pick lists. Every command that runs a model
//! (`predict`, `pose3d`, `eval`, `demo`) and the HTTP service go through it, so an image is resized,
//! normalised, mirrored, run and post-processed in one place.
//!
//! ```no_run
//! use detr_pose_app::{Predictor, PredictorConfig};
//! let predictor = Predictor::new(PredictorConfig::default())?; // the shipped `lite` model on flex
//! let image = detr_pose_dataset::image::load_rgb(std::path::Path::new("bin.png"))?;
//! for detection in predictor.detect(&image)? {
//!     println!("{} at {:?} pointing {:?}", detection.category_id, detection.center_px(), detection.rotation);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use burn::prelude::Device;
use detr_pose_dataset::Detection;
use detr_pose_dataset::classes::{builtin_categories, class_name, is_flip_symmetric};
use detr_pose_dataset::coco::Category;
use detr_pose_dataset::coco::Dataset;
use detr_pose_dataset::image::{ResizeConfig, RgbImage, load_rgb, prepare_rgb, resized_size};
use detr_pose_eval::{RawOutputs, detections_from_raw};
use detr_pose_model::config::DetrPoseConfig;
use detr_pose_model::device::DeviceChoice;
use detr_pose_model::infer::flip_tta::{TestTimeAugmentation, forward_images};
use detr_pose_model::infer::postprocess::{
    PICK_DUPLICATE_IOU, PostProcessConfig, RawPredictions, postprocess,
};
use detr_pose_model::io::import::LoadReport;
use detr_pose_model::nn::detr::DetrPose;
use detr_pose_pose3d::{Camera, DepthImage, ObjectPose, Pose3dConfig, estimate_pose};

use crate::device::{Precision, open_device};
use crate::error::AppError;
use crate::schema::PickList;
use crate::weights::Weights;

/// Smallest side, pixels at the network's size, of an image a model takes: one token of the
/// backbone's stride-32 map.
pub const MIN_NETWORK_SIDE: usize = 32;

/// Most pixels an image may have at the network's size: 1536 x 1536. The encoder's self-attention
/// holds one weight per pair of tokens and head, so its memory grows with the square of the
/// pixels: at this bound the `lite` model's stride-16 map has 9216 tokens (2.7 GB of attention
/// weights for its 8 heads), while an unresized 8000 x 6000 photo would ask for tens of GB.
pub const MAX_NETWORK_PIXELS: usize = 1536 * 1536;

/// The size `[height, width]` an image of `width` x `height` has at the network's size under
/// `resize`; an error when a side falls below [`MIN_NETWORK_SIDE`] (a 65535 x 1 strip) or the
/// pixels exceed [`MAX_NETWORK_PIXELS`] ([`check_network_shape`]).
pub fn network_size(
    width: u32,
    height: u32,
    resize: &ResizeConfig,
) -> Result<[usize; 2], AppError> {
    let network = resized_size(width as usize, height as usize, resize);
    check_network_shape(width, height, network)?;
    Ok(network)
}

/// Refuses an image of `width` x `height` whose network-size `[height, width]` is `network` when
/// a side is below [`MIN_NETWORK_SIDE`] or its pixels exceed [`MAX_NETWORK_PIXELS`].
pub fn check_network_shape(width: u32, height: u32, network: [usize; 2]) -> Result<(), AppError> {
    if network.iter().any(|&side| side < MIN_NETWORK_SIDE) {
        return Err(AppError::ImageShape {
            width,
            height,
            network,
        });
    }
    if network[0].saturating_mul(network[1]) > MAX_NETWORK_PIXELS {
        return Err(AppError::ImageTooLarge {
            width,
            height,
            network,
        });
    }
    Ok(())
}

/// Everything a [`Predictor`] is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictorConfig {
    /// The checkpoint, or the shipped `lite` model.
    pub weights: Weights,
    /// Device name: `flex`, `tch`, `tch-cuda[:N]`, `cuda[:N]` or `wgpu`.
    pub device: String,
    /// The float type the model computes in.
    pub precision: Precision,
    /// Score threshold and duplicate rule of the pick list. Its score threshold gives way to the
    /// checkpoint's own when `model_threshold` is set and the checkpoint records one;
    /// [`Predictor::config`] reports the threshold in force.
    pub postprocess: PostProcessConfig,
    /// Whether a checkpoint's own score threshold (`DetrPoseConfig::score_threshold`, chosen on a
    /// validation split by `detr-pose calibrate`) replaces `postprocess.score_threshold`. On by
    /// default, as the command line has it when `--threshold` is not given; off, the threshold
    /// in `postprocess` holds for every model.
    pub model_threshold: bool,
    /// Test-time mirrors.
    pub tta: TestTimeAugmentation,
    /// Stage 2's settings, for [`Predictor::lift`].
    pub pose3d: Pose3dConfig,
}

impl Default for PredictorConfig {
    /// The shipped model on `flex` in f32, score above the model's own threshold (0.7 for a model
    /// without one), duplicates above IoU 0.7 dropped, no test-time mirrors, stage 2's defaults.
    fn default() -> Self {
        Self {
            weights: Weights::Shipped,
            device: "flex".into(),
            precision: Precision::F32,
            postprocess: PostProcessConfig {
                duplicate_iou: Some(PICK_DUPLICATE_IOU),
                ..PostProcessConfig::default()
            },
            model_threshold: true,
            tta: TestTimeAugmentation::None,
            pose3d: Pose3dConfig::default(),
        }
    }
}

impl PredictorConfig {
    /// Checks the ranges: score threshold in [0, 1], duplicate IoU in (0, 1].
    pub fn validate(&self) -> Result<(), AppError> {
        let threshold = self.postprocess.score_threshold;
        check_score_threshold(threshold, || threshold.to_string())?;
        if let Some(iou) = self.postprocess.duplicate_iou
            && !(iou > 0.0 && iou <= 1.0)
        {
            return Err(AppError::Setting {
                setting: "duplicate IoU",
                value: iou.to_string(),
                expected: "must be in (0, 1]",
            });
        }
        for (setting, min) in self.minimum_filters() {
            if let Some(min) = min
                && !(0.0..=1.0).contains(&min)
            {
                return Err(AppError::Setting {
                    setting,
                    value: min.to_string(),
                    expected: "must be in [0, 1]",
                });
            }
        }
        Ok(())
    }

    /// The post-processing's minimum filters, each with its name in errors: visibility, then the
    /// heading confidence.
    fn minimum_filters(&self) -> [(&'static str, Option<f32>); 2] {
        [
            ("minimum visibility", self.postprocess.min_visibility),
            ("minimum heading confidence", self.postprocess.min_heading),
        ]
    }
}

/// Refuses a score threshold outside [0, 1]; `shown` says what it was, for the error.
fn check_score_threshold(threshold: f32, shown: impl FnOnce() -> String) -> Result<(), AppError> {
    if (0.0..=1.0).contains(&threshold) {
        Ok(())
    } else {
        Err(AppError::Setting {
            setting: "score threshold",
            value: shown(),
            expected: "must be in [0, 1]",
        })
    }
}

/// One detection and its 6DoF pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PosedDetection {
    /// The 2-D detection it was lifted from.
    pub detection: Detection,
    /// Stage 2's result: a status, and the pose when it succeeded.
    pub pose: ObjectPose,
    /// Wall time of the estimate, milliseconds.
    pub ms: f64,
}

/// A loaded model with its device and settings; [`Predictor::detect`] turns an image into a pick
/// list, [`Predictor::lift`] turns a pick list and a depth image into 6DoF poses.
pub struct Predictor {
    model: DetrPose,
    model_config: DetrPoseConfig,
    device: Device,
    device_choice: DeviceChoice,
    config: PredictorConfig,
    categories: Vec<Category>,
    load_report: LoadReport,
}

impl Predictor {
    /// Checks `config`, opens its device and loads its weights for inference.
    pub fn new(config: PredictorConfig) -> Result<Self, AppError> {
        config.validate()?;
        let (device, device_choice) = open_device(&config.device, config.precision)?;
        Self::load(config, device, device_choice)
    }

    /// [`Predictor::new`] on a device already opened (and checked) by [`open_device`].
    pub fn on_device(
        config: PredictorConfig,
        device: Device,
        device_choice: DeviceChoice,
    ) -> Result<Self, AppError> {
        config.validate()?;
        Self::load(config, device, device_choice)
    }

    /// Loads the weights of a checked `config` onto an opened device.
    fn load(
        mut config: PredictorConfig,
        device: Device,
        device_choice: DeviceChoice,
    ) -> Result<Self, AppError> {
        let (model, model_config, load_report) = config.weights.load_for_inference(&device)?;
        if config.model_threshold
            && let Some(threshold) = model_config.score_threshold
        {
            check_score_threshold(threshold, || {
                format!(
                    "{threshold} (the checkpoint's own, {})",
                    config.weights.path().display()
                )
            })?;
            config.postprocess.score_threshold = threshold;
        }
        // Each filter needs the head whose output it reads.
        let heads = [
            (
                model_config.with_visibility,
                "needs a model with a visibility head",
            ),
            (
                model_config.with_rotation,
                "needs a model with a rotation head",
            ),
        ];
        for ((setting, min), (has_head, expected)) in
            config.minimum_filters().into_iter().zip(heads)
        {
            if let Some(min) = min
                && !has_head
            {
                return Err(AppError::Setting {
                    setting,
                    value: format!("{min} ({})", config.weights.path().display()),
                    expected,
                });
            }
        }
        // The model's own class table when its checkpoint records one, else the generator's.
        let categories = if model_config.categories.is_empty() {
            builtin_categories()
        } else {
            model_config.categories.clone()
        };
        Ok(Self {
            model,
            model_config,
            device,
            device_choice,
            config,
            categories,
            load_report,
        })
    }

    /// The settings it was built with, the score threshold in force included (the checkpoint's
    /// own when [`PredictorConfig::model_threshold`] took it).
    pub fn config(&self) -> &PredictorConfig {
        &self.config
    }

    /// The network's configuration, from its checkpoint.
    pub fn model_config(&self) -> &DetrPoseConfig {
        &self.model_config
    }

    /// The classes it names (the checkpoint's table, else [`builtin_categories`]).
    pub fn categories(&self) -> &[Category] {
        &self.categories
    }

    /// The name of category `id`.
    pub fn class_name(&self, id: u64) -> String {
        class_name(&self.categories, id)
    }

    /// What the load found in the checkpoint.
    pub fn load_report(&self) -> &LoadReport {
        &self.load_report
    }

    /// The device it runs on.
    pub fn device(&self) -> (&Device, DeviceChoice) {
        (&self.device, self.device_choice)
    }

    /// The model's resize rule (short side, long-side cap).
    pub fn resize(&self) -> ResizeConfig {
        self.model_config.resize()
    }

    /// The size `[height, width]` the network sees an image of `width` x `height` at (the model's
    /// resize rule), or why it cannot take it. Images of one network size batch without padding.
    pub fn network_size(&self, width: u32, height: u32) -> Result<[usize; 2], AppError> {
        network_size(width, height, &self.resize())
    }

    /// The network's raw predictions for every query of `image` (boxes normalised by the unpadded
    /// input), after the test-time mirrors are merged.
    pub fn raw(&self, image: &RgbImage) -> Result<RawPredictions, AppError> {
        let mut raws = self.raw_batch(&[image], self.config.tta)?;
        Ok(raws.pop().expect("one image in, one prediction out"))
    }

    /// [`Predictor::raw`] for several images in one network batch, under `tta` (which may differ
    /// from the configured one). Images of one [`Predictor::network_size`] get what each gets
    /// alone, up to the float rounding of a larger batch; images of different sizes are padded, which
    /// changes the features near their bottom and right edges.
    pub fn raw_batch(
        &self,
        images: &[&RgbImage],
        tta: TestTimeAugmentation,
    ) -> Result<Vec<RawPredictions>, AppError> {
        let resize = self.resize();
        let inputs = images
            .iter()
            .map(|image| {
                network_size(image.width(), image.height(), &resize)?;
                Ok(prepare_rgb(image, Some(&resize))?)
            })
            .collect::<Result<Vec<_>, AppError>>()?;
        let flip_symmetric = |class: usize| is_flip_symmetric(&self.categories, class as u64);
        let raws = forward_images(&self.model, &inputs, tta, &flip_symmetric, &self.device)?;
        for raw in &raws {
            check_finite(raw)?;
        }
        Ok(raws)
    }

    /// The pick list of `image`: detections above the score threshold, duplicates dropped, in pixels
    /// of `image`, unit directions, in pick order (score times predicted visibility times the heading
    /// confidence, highest first: [`Detection::pick_priority`]).
    pub fn detect(&self, image: &RgbImage) -> Result<Vec<Detection>, AppError> {
        let raw = self.raw(image)?;
        let size = [image.height() as usize, image.width() as usize];
        Ok(postprocess(&raw, size, &self.config.postprocess))
    }

    /// Every query of `image` as a detection of image `image_id` (what `eval` scores: the class
    /// distribution in `probs`, the raw direction, the most probable of `category_ids` as the
    /// class), in pixels of `image`.
    pub fn every_query(
        &self,
        image: &RgbImage,
        image_id: u64,
        category_ids: &[u64],
    ) -> Result<Vec<Detection>, AppError> {
        let raw = self.raw(image)?;
        let outputs = RawOutputs {
            logits: &raw.logits,
            boxes: &raw.boxes,
            rotation: raw.rotation.as_deref(),
            visibility: raw.visibility.as_deref(),
            polarity: raw.polarity.as_deref(),
        };
        // Boxes are normalised by the unpadded input, which keeps the image's aspect: scale by its
        // size.
        Ok(detections_from_raw(
            image_id,
            image.width(),
            image.height(),
            &outputs,
            category_ids,
        ))
    }

    /// Stage 2: each detection's 6DoF pose from `depth` seen by `camera` (one status per detection;
    /// a detection without a direction fails as `degenerate_direction`).
    pub fn lift(
        &self,
        detections: &[Detection],
        depth: &DepthImage,
        camera: &Camera,
    ) -> Vec<PosedDetection> {
        lift(detections, depth, camera, &self.config.pose3d)
    }

    /// The pick list file of `detections` found in an image `width` x `height` named `image`.
    pub fn pick_list(
        &self,
        image: String,
        [width, height]: [usize; 2],
        detections: &[Detection],
    ) -> PickList {
        PickList::new(
            image,
            [width, height],
            self.config.weights.display_name(),
            &self.config.postprocess,
            self.config.tta,
            detections,
            |id| self.class_name(id),
        )
    }

    /// Every query of every image of `dataset` ([`Predictor::every_query`]), images in file order;
    /// `progress(done, total)` after each image.
    pub fn every_query_of_dataset(
        &self,
        dataset: &Dataset,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Vec<Detection>, AppError> {
        let category_ids: Vec<u64> = dataset.categories().iter().map(|c| c.id).collect();
        let total = dataset.images().len();
        let mut detections = Vec::new();
        for (done, info) in dataset.images().iter().enumerate() {
            let rgb = load_rgb(&dataset.image_path(info))?;
            detections.extend(self.every_query(&rgb, info.id, &category_ids)?);
            progress(done + 1, total);
        }
        Ok(detections)
    }

    /// Refuses stage 2 for a model without a rotation head.
    pub fn require_rotation(&self) -> Result<(), AppError> {
        if self.model_config.with_rotation {
            Ok(())
        } else {
            Err(AppError::NoRotationHead {
                weights: self.config.weights.display_name(),
            })
        }
    }
}

/// Stage 2 without a model: each detection's 6DoF pose, timed.
pub fn lift(
    detections: &[Detection],
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> Vec<PosedDetection> {
    detections
        .iter()
        .map(|detection| {
            let start = std::time::Instant::now();
            let pose = estimate_pose(detection, depth, camera, config);
            PosedDetection {
                detection: detection.clone(),
                pose,
                ms: start.elapsed().as_secs_f64() * 1000.0,
            }
        })
        .collect()
}
/// Refuses outputs with a NaN or infinite value, naming the first such output: postprocessing would
/// drop every such query (a NaN score passes no threshold) and report an empty bin.
fn check_finite(raw: &RawPredictions) -> Result<(), AppError> {
    let outputs = [
        ("class logits", Some(&raw.logits)),
        ("boxes", Some(&raw.boxes)),
        ("rotation", raw.rotation.as_ref()),
        ("visibility", raw.visibility.as_ref()),
        ("polarity", raw.polarity.as_ref()),
    ];
    for (output, values) in outputs {
        let Some(values) = values else { continue };
        let count = values.iter().filter(|v| !v.is_finite()).count();
        if count > 0 {
            return Err(AppError::NonFiniteOutput {
                output,
                count,
                total: values.len(),
            });
        }
    }
    Ok(())
}
