//! The inference worker: one thread, never one of the async runtime's, that builds the
//! [`Predictor`] (so the model never crosses threads), warms it up, publishes a [`ModelInfo`], and
//! then runs [`Queue::next_batch`] through [`Predictor::raw_batch`] until the queue closes.
//!
//! A batch that fails (an error, or a panic inside the network) answers each of its jobs with a 500
//! and the worker goes on with the next one.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use detr_pose_app::{AppError, Predictor, PredictorConfig};
use detr_pose_dataset::coco::Category;
use detr_pose_dataset::image::{ResizeConfig, RgbImage};
use detr_pose_model::infer::flip_tta::TestTimeAugmentation;
use detr_pose_model::infer::postprocess::PostProcessConfig;
use detr_pose_pose3d::Pose3dConfig;
use serde::Serialize;
use tokio::sync::oneshot;

use crate::error::ApiError;
use crate::metrics::Metrics;
use crate::queue::{Inference, Job, Queue};

/// Size of the blank image the model is warmed up on (the dataset's camera).
const WARMUP_SIZE: [u32; 2] = [640, 480];

/// What `GET /v1/model` answers, and what the handlers need to know of the model.
#[derive(Clone, Debug, Serialize)]
pub struct ModelInfo {
    /// How the weights are named (a path, or the shipped model).
    pub weights: String,
    /// SHA-256 of the checkpoint's bytes: the model's id.
    pub sha256: String,
    /// The network's configuration, from its checkpoint.
    pub architecture: serde_json::Value,
    /// The classes it names.
    pub classes: Vec<Category>,
    /// Whether the model predicts each object's long axis (needed by `/v1/pose`).
    pub rotation_head: bool,
    /// Whether the model predicts each object's visible fraction (the pick order).
    pub visibility_head: bool,
    /// How images are resized for the network.
    pub resize: ResizeConfig,
    /// The compute device.
    pub device: String,
    /// The float type it computes in.
    pub precision: String,
    /// Score threshold and duplicate rule when a request names none.
    pub postprocess: PostProcessConfig,
    /// Test-time mirrors when a request names none.
    #[serde(serialize_with = "tta_name")]
    pub tta: TestTimeAugmentation,
    /// Stage 2's settings for `/v1/pose`.
    #[serde(skip)]
    pub pose3d: Pose3dConfig,
    /// The warm-up inference on a blank 640 x 480 image, milliseconds.
    pub warmup_ms: f64,
}

fn tta_name<S: serde::Serializer>(tta: &TestTimeAugmentation, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(tta.name())
}

impl ModelInfo {
    fn of(predictor: &Predictor, sha256: String, warmup_ms: f64) -> Self {
        let config = predictor.config();
        let mut architecture =
            serde_json::to_value(predictor.model_config()).expect("model configs serialise");
        if let Some(map) = architecture.as_object_mut() {
            // Listed once, as `classes`.
            map.remove("categories");
        }
        Self {
            weights: config.weights.display_name(),
            sha256,
            architecture,
            classes: predictor.categories().to_vec(),
            rotation_head: predictor.model_config().with_rotation,
            visibility_head: predictor.model_config().with_visibility,
            resize: predictor.resize(),
            device: config.device.clone(),
            precision: config.precision.name().to_string(),
            postprocess: config.postprocess,
            tta: config.tta,
            pose3d: config.pose3d.clone(),
            warmup_ms,
        }
    }
}

/// What the worker needs besides its queue.
pub struct WorkerSettings {
    /// The model to build.
    pub predictor: PredictorConfig,
    /// Most jobs per batch.
    pub max_batch: usize,
    /// How long a batch waits for company.
    pub batch_wait: Duration,
}

/// Starts the worker thread. `ready` is set once the model is loaded and warmed; `failed` gets the
/// error when it cannot be.
pub fn spawn(
    settings: WorkerSettings,
    queue: Queue,
    metrics: Arc<Metrics>,
    ready: Arc<OnceLock<ModelInfo>>,
    failed: oneshot::Sender<AppError>,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name("detr-pose-inference".into())
        .spawn(move || {
            let predictor = match load(&settings.predictor) {
                Ok(loaded) => loaded,
                Err(error) => {
                    let _ = failed.send(error);
                    return;
                }
            };
            let (predictor, info) = predictor;
            tracing::info!(
                weights = %info.weights,
                sha256 = %info.sha256,
                warmup_ms = format!("{:.0}", info.warmup_ms),
                "model ready"
            );
            let _ = ready.set(info);
            metrics.ready.set(1);
            while let Some(batch) = queue.next_batch(settings.max_batch, settings.batch_wait) {
                metrics.queue_depth.set(queue.depth() as i64);
                run_batch(&predictor, batch, &metrics);
            }
        })
}

/// Builds the predictor, hashes its weights and runs one blank image through it.
fn load(config: &PredictorConfig) -> Result<(Predictor, ModelInfo), AppError> {
    let sha256 = config.weights.sha256()?;
    let predictor = Predictor::new(config.clone())?;
    let start = Instant::now();
    predictor.raw(&RgbImage::new(WARMUP_SIZE[0], WARMUP_SIZE[1]))?;
    let warmup_ms = start.elapsed().as_secs_f64() * 1000.0;
    let info = ModelInfo::of(&predictor, sha256, warmup_ms);
    Ok((predictor, info))
}

/// Runs one batch and answers each of its jobs.
fn run_batch(predictor: &Predictor, batch: Vec<Job>, metrics: &Metrics) {
    let start = Instant::now();
    let (jobs, abandoned): (Vec<Job>, Vec<Job>) =
        batch.into_iter().partition(|job| job.is_wanted(start));
    for job in abandoned {
        // Past its deadline (its handler answers 504) or its caller is gone: not worth the network.
        let _ = job.reply.send(Err(ApiError::new(
            axum::http::StatusCode::GATEWAY_TIMEOUT,
            "timeout",
            "the deadline passed while the request waited",
        )));
    }
    let Some(first) = jobs.first() else {
        return;
    };
    let tta = first.key.tta;
    let images: Vec<&RgbImage> = jobs.iter().map(|job| &job.image).collect();
    let outcome = catch_unwind(AssertUnwindSafe(|| predictor.raw_batch(&images, tta)));
    let seconds = start.elapsed().as_secs_f64();
    metrics.batch_size.observe(jobs.len() as f64);
    metrics.inference_seconds.observe(seconds);
    let batch_size = jobs.len();
    let failure = match outcome {
        Ok(Ok(raws)) => {
            for (job, raw) in jobs.into_iter().zip(raws) {
                let queue_seconds = start.duration_since(job.enqueued).as_secs_f64();
                metrics.queue_wait_seconds.observe(queue_seconds);
                let _ = job.reply.send(Ok(Inference {
                    raw,
                    batch_size,
                    queue_seconds,
                    inference_seconds: seconds,
                }));
            }
            return;
        }
        Ok(Err(error)) => error.to_string(),
        Err(panic) => format!(
            "the model panicked: {}",
            panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)")
        ),
    };
    tracing::error!(batch_size, "inference failed: {failure}");
    for job in jobs {
        let _ = job.reply.send(Err(ApiError::internal(failure.clone())));
    }
}
