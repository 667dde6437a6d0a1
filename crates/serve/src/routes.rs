//! The routes and their handlers.
//!
//! | route | answers |
//! |---|---|
//! | `POST /v1/detect` | the pick list ([`detr_pose_app::schema::PickList`], `detr-pose/pick-list/v1`) of a PNG or JPEG body, or of the `image` part of a multipart body |
//! | `POST /v1/pose` | the pose list (`detr-pose/poses/v1`) of a multipart body with `image`, `depth` (16-bit PNG) and `camera` (JSON) |
//! | `GET /v1/model` | [`ModelInfo`]: weights, SHA-256, architecture, classes |
//! | `GET /healthz` | 200 while the process is up |
//! | `GET /readyz` | 200 once the model is loaded and warmed, 503 before and while shutting down |
//! | `GET /metrics` | [`crate::metrics`] |
//! | `GET /openapi.json` | the OpenAPI 3.1 description |
//!
//! Both `/v1/detect` and `/v1/pose` take the query `threshold`, `min_visibility`, `min_heading`,
//! `tta`, `max_detections` and `duplicate_iou`, and add to their list the settings and `timings_ms`. The
//! handlers read the whole body first (crate::body), decode on tokio's blocking pool and wait for the worker; none computes on the async
//! threads.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, FromRequest, Multipart, Query, Request, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router, middleware};
use detr_pose_app::lift;
use detr_pose_app::predictor::network_size;
use detr_pose_app::schema::{PickList, PoseList};
use detr_pose_dataset::Detection;
use detr_pose_dataset::classes::class_name;
use detr_pose_dataset::image::RgbImage;
use detr_pose_model::infer::flip_tta::TestTimeAugmentation;
use detr_pose_model::infer::postprocess::{PostProcessConfig, postprocess, widen};
use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;

use crate::body::{declared_length, read_limited};
use crate::config::ServeConfig;
use crate::decode::{decode_camera, decode_depth, decode_rgb};
use crate::error::ApiError;
use crate::metrics::Metrics;
use crate::queue::{BatchKey, Inference, Job, Queue, Refused};
use crate::worker::ModelInfo;
use crate::{auth, observe};

/// The OpenAPI description served at `/openapi.json`.
pub const OPENAPI: &str = include_str!("openapi.json");

/// What every handler shares.
pub struct AppState {
    /// The service's settings.
    pub config: ServeConfig,
    /// Where requests wait for the worker.
    pub queue: Queue,
    /// What `/metrics` exports.
    pub metrics: Arc<Metrics>,
    /// Set by the worker once the model is ready.
    pub model: Arc<OnceLock<ModelInfo>>,
    /// Set when shutdown begins.
    pub draining: AtomicBool,
}

/// The handlers' state.
pub type Shared = Arc<AppState>;

/// Every route, with the body limit, the token check on `/v1/`, and the request log and metrics
/// around all of them.
pub fn router(state: Shared) -> Router {
    let v1 = Router::new()
        .route("/v1/detect", post(detect))
        .route("/v1/pose", post(pose))
        .route("/v1/model", get(model))
        .route_layer(middleware::from_fn_with_state(
            state.clone(),
            auth::require_token,
        ));
    Router::new()
        .merge(v1)
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            observe::observe,
        ))
        .with_state(state)
}

/// The query of `/v1/detect` and `/v1/pose`; each setting defaults to the service's.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectQuery {
    /// Score threshold in [0, 1].
    pub threshold: Option<f32>,
    /// Drop detections predicted less visible than this, in [0, 1].
    pub min_visibility: Option<f32>,
    /// Drop detections whose heading confidence (`polarity`) is under this, in [0, 1].
    pub min_heading: Option<f32>,
    /// `none`, `flip` or `flip4`.
    pub tta: Option<String>,
    /// Keep at most this many detections (the first in pick order), at least 1.
    pub max_detections: Option<usize>,
    /// Duplicate rule: drop a box overlapping a better one above this IoU, in (0, 1].
    pub duplicate_iou: Option<f32>,
}

/// A request's settings, checked.
#[derive(Clone, Copy, Debug)]
struct Settings {
    postprocess: PostProcessConfig,
    tta: TestTimeAugmentation,
    min_visibility: Option<f32>,
    min_heading: Option<f32>,
    max_detections: Option<usize>,
}

impl DetectQuery {
    fn settings(&self, model: &ModelInfo) -> Result<Settings, ApiError> {
        let in_unit = |name: &str, value: Option<f32>| match value {
            Some(v) if !(0.0..=1.0).contains(&v) => Err(ApiError::bad_request(
                "bad_query",
                format!("{name} {v}: must be in [0, 1]"),
            )),
            _ => Ok(()),
        };
        in_unit("threshold", self.threshold)?;
        in_unit("min_visibility", self.min_visibility)?;
        in_unit("min_heading", self.min_heading)?;
        if let Some(iou) = self.duplicate_iou
            && !(iou > 0.0 && iou <= 1.0)
        {
            return Err(ApiError::bad_request(
                "bad_query",
                format!("duplicate_iou {iou}: must be in (0, 1]"),
            ));
        }
        if self.max_detections == Some(0) {
            return Err(ApiError::bad_request(
                "bad_query",
                "max_detections 0: must be at least 1",
            ));
        }
        let tta = match self.tta.as_deref() {
            None => model.tta,
            Some("none") => TestTimeAugmentation::None,
            Some("flip") => TestTimeAugmentation::Flip,
            Some("flip4") => TestTimeAugmentation::Flip4,
            Some(other) => {
                return Err(ApiError::bad_request(
                    "bad_query",
                    format!("tta {other:?}: must be none, flip or flip4"),
                ));
            }
        };
        Ok(Settings {
            postprocess: PostProcessConfig {
                score_threshold: self.threshold.unwrap_or(model.postprocess.score_threshold),
                duplicate_iou: self.duplicate_iou.or(model.postprocess.duplicate_iou),
                // The query's `min_visibility` is applied in `pick` below, which keeps the
                // detections of a model without a visibility head (post-processing drops them).
                min_visibility: None,
                min_heading: None,
            },
            tta,
            min_visibility: self.min_visibility,
            min_heading: self.min_heading,
            max_detections: self.max_detections,
        })
    }
}

/// Where a request's time went, milliseconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Decoding the body's images.
    pub decode: f64,
    /// Waiting in the queue for a batch.
    pub queue: f64,
    /// The batch in the network (shared by its images).
    pub inference: f64,
    /// Images in that batch.
    pub batch_size: usize,
    /// Stage 2 (`/v1/pose` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<f64>,
    /// Arrival to answer.
    pub total: f64,
}

/// A list as the service answers it: the file's schema with the request's own settings and its
/// timings added.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Served<T> {
    /// The pick list or pose list.
    #[serde(flatten)]
    pub list: T,
    /// Detections predicted less visible than this were dropped.
    #[serde(default)]
    pub min_visibility: Option<f64>,
    /// Detections whose heading confidence is under this were dropped.
    #[serde(default)]
    pub min_heading: Option<f64>,
    /// At most this many detections were kept.
    #[serde(default)]
    pub max_detections: Option<usize>,
    /// SHA-256 of the weights that made it (as `/v1/model` says).
    pub model_sha256: String,
    /// Where the time went.
    pub timings_ms: Timings,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

/// The model, or 503 while it loads or the service drains.
fn ready(state: &AppState) -> Result<&ModelInfo, ApiError> {
    if state.draining.load(Ordering::Relaxed) {
        return Err(ApiError::unavailable(
            "shutting_down",
            "the service is shutting down",
            5,
        ));
    }
    state
        .model
        .get()
        .ok_or_else(|| ApiError::unavailable("not_ready", "the model is still loading", 1))
}

/// Runs `work` on tokio's blocking pool.
async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| ApiError::internal(format!("a decoding task failed: {e}")))?
}

/// Queues `image` for the worker and waits for its predictions until `deadline`.
async fn infer(
    state: &AppState,
    model: &ModelInfo,
    image: RgbImage,
    tta: TestTimeAugmentation,
    deadline: Instant,
) -> Result<Inference, ApiError> {
    let [height, width] = network_size(image.width(), image.height(), &model.resize)
        .map_err(|e| ApiError::unprocessable("image_shape", e.to_string()))?;
    let (reply, receiver) = oneshot::channel();
    let job = Job {
        image,
        key: BatchKey {
            network_size: [height, width],
            tta,
        },
        enqueued: Instant::now(),
        deadline,
        reply,
    };
    match state.queue.submit(job) {
        Ok(depth) => {
            state.metrics.queue_depth.set(depth as i64);
        }
        Err(Refused::Full(_)) => {
            return Err(ApiError::unavailable(
                "queue_full",
                format!(
                    "{} requests are already waiting; retry later",
                    state.config.queue
                ),
                1,
            ));
        }
        Err(Refused::Closed(_)) => {
            return Err(ApiError::unavailable(
                "shutting_down",
                "the service is shutting down",
                5,
            ));
        }
    }
    match tokio::time::timeout_at(deadline.into(), receiver).await {
        Ok(Ok(answer)) => answer,
        Ok(Err(_)) => Err(ApiError::internal("the inference worker stopped")),
        Err(_) => Err(ApiError::new(
            StatusCode::GATEWAY_TIMEOUT,
            "timeout",
            format!(
                "no answer within the deadline of {} ms",
                state.config.timeout.as_millis()
            ),
        )),
    }
}

/// The pick list of one inference under `settings`.
fn pick(inference: &Inference, [width, height]: [u32; 2], settings: &Settings) -> Vec<Detection> {
    let mut detections = postprocess(
        &inference.raw,
        [height as usize, width as usize],
        &settings.postprocess,
    );
    if let Some(min) = settings.min_visibility {
        detections.retain(|d| d.visibility.is_none_or(|v| v >= f64::from(min)));
    }
    if let Some(min) = settings.min_heading {
        detections.retain(|d| d.heading_confidence().is_none_or(|c| c >= f64::from(min)));
    }
    if let Some(max) = settings.max_detections {
        detections.truncate(max);
    }
    detections
}

/// One part of a multipart body.
struct Part {
    file_name: Option<String>,
    bytes: Bytes,
}

/// The value of a content type without its parameters, lower case.
fn media_type(request: &Request) -> Option<String> {
    request.headers().get(header::CONTENT_TYPE).map(|value| {
        String::from_utf8_lossy(value.as_bytes())
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    })
}

/// Reads a multipart body whose parts are all named in `expected`, each at most once.
async fn read_multipart(
    request: Request,
    expected: &[&str],
) -> Result<HashMap<String, Part>, ApiError> {
    let list = expected.join(", ");
    let mut multipart = Multipart::from_request(request, &())
        .await
        .map_err(|e| ApiError::bad_request("bad_multipart", e.body_text()))?;
    let mut parts = HashMap::new();
    loop {
        let field = match multipart.next_field().await {
            Ok(Some(field)) => field,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(e.status(), e.body_text())),
        };
        let name = field.name().unwrap_or("").to_string();
        if !expected.contains(&name.as_str()) {
            return Err(ApiError::bad_request(
                "bad_multipart",
                format!("unexpected part {name:?}; the parts are {list}"),
            ));
        }
        if parts.contains_key(&name) {
            return Err(ApiError::bad_request(
                "bad_multipart",
                format!("part {name:?} given twice"),
            ));
        }
        let file_name = field.file_name().map(str::to_string);
        let bytes = field
            .bytes()
            .await
            .map_err(|e| multipart_error(e.status(), e.body_text()))?;
        parts.insert(name, Part { file_name, bytes });
    }
    Ok(parts)
}

fn multipart_error(status: StatusCode, detail: String) -> ApiError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(detail)
    } else {
        ApiError::bad_request("bad_multipart", detail)
    }
}

fn take_part(parts: &mut HashMap<String, Part>, name: &'static str) -> Result<Part, ApiError> {
    parts.remove(name).ok_or_else(|| {
        ApiError::bad_request(
            "missing_part",
            format!("the multipart body has no {name:?} part"),
        )
    })
}

/// `request` with its body read to the end first ([`read_limited`]): every answer after this one
/// reaches the client.
async fn buffered(
    request: Request,
    state: &AppState,
    deadline: Instant,
) -> Result<Request, ApiError> {
    let (parts, body) = request.into_parts();
    let declared = declared_length(&parts.headers);
    let bytes = read_limited(body, declared, state.config.max_body_bytes, deadline).await?;
    Ok(Request::from_parts(parts, Body::from(bytes)))
}

/// The image of a `/v1/detect` body and how to name it.
async fn image_body(request: Request) -> Result<(Bytes, String), ApiError> {
    match media_type(&request).as_deref() {
        Some("multipart/form-data") => {
            let mut parts = read_multipart(request, &["image"]).await?;
            let part = take_part(&mut parts, "image")?;
            Ok((part.bytes, part.file_name.unwrap_or_else(|| "image".into())))
        }
        None | Some("image/png" | "image/jpeg" | "application/octet-stream") => {
            let bytes = Bytes::from_request(request, &()).await.map_err(|e| {
                if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::too_large(e.body_text())
                } else {
                    ApiError::bad_request("bad_body", e.body_text())
                }
            })?;
            Ok((bytes, "body".into()))
        }
        Some(other) => Err(ApiError::unsupported(format!(
            "content type {other:?}; send image/png, image/jpeg, or multipart/form-data with an \"image\" part"
        ))),
    }
}

/// A `/v1/` request past the checks both routes make: its body read, its query parsed, the model
/// ready.
struct Accepted<'a> {
    arrived: Instant,
    deadline: Instant,
    request: Request,
    model: &'a ModelInfo,
    settings: Settings,
}

/// The checks `/v1/detect` and `/v1/pose` share, in the order that lets every refusal reach the
/// client: body first ([`buffered`]), then query, readiness and settings.
async fn accept<'a>(
    state: &'a AppState,
    query: Result<Query<DetectQuery>, QueryRejection>,
    request: Request,
) -> Result<Accepted<'a>, ApiError> {
    let arrived = Instant::now();
    let deadline = arrived + state.config.timeout;
    let request = buffered(request, state, deadline).await?;
    let Query(query) = query.map_err(|e| ApiError::bad_request("bad_query", e.body_text()))?;
    let model = ready(state)?;
    let settings = query.settings(model)?;
    Ok(Accepted {
        arrived,
        deadline,
        request,
        model,
        settings,
    })
}

async fn detect(
    State(state): State<Shared>,
    query: Result<Query<DetectQuery>, QueryRejection>,
    request: Request,
) -> Result<Json<Served<PickList>>, ApiError> {
    let Accepted {
        arrived,
        deadline,
        request,
        model,
        settings,
    } = accept(&state, query, request).await?;
    let (bytes, name) = image_body(request).await?;
    let decode_start = Instant::now();
    let max_pixels = state.config.max_pixels;
    let image = blocking(move || decode_rgb(&bytes, max_pixels, "image")).await?;
    let decode = ms(decode_start);
    let size = [image.width(), image.height()];
    let inference = infer(&state, model, image, settings.tta, deadline).await?;
    let detections = pick(&inference, size, &settings);
    let list = PickList::new(
        name,
        [size[0] as usize, size[1] as usize],
        model.weights.clone(),
        &settings.postprocess,
        settings.tta,
        &detections,
        |id| class_name(&model.classes, id),
    );
    Ok(Json(served(
        list, model, &settings, &inference, decode, None, arrived,
    )))
}

fn served<T>(
    list: T,
    model: &ModelInfo,
    settings: &Settings,
    inference: &Inference,
    decode: f64,
    pose: Option<f64>,
    arrived: Instant,
) -> Served<T> {
    Served {
        list,
        min_visibility: settings.min_visibility.map(widen),
        min_heading: settings.min_heading.map(widen),
        max_detections: settings.max_detections,
        model_sha256: model.sha256.clone(),
        timings_ms: Timings {
            decode,
            queue: inference.queue_seconds * 1000.0,
            inference: inference.inference_seconds * 1000.0,
            batch_size: inference.batch_size,
            pose,
            total: ms(arrived),
        },
    }
}

async fn pose(
    State(state): State<Shared>,
    query: Result<Query<DetectQuery>, QueryRejection>,
    request: Request,
) -> Result<Json<Served<PoseList>>, ApiError> {
    let Accepted {
        arrived,
        deadline,
        request,
        model,
        settings,
    } = accept(&state, query, request).await?;
    if !model.rotation_head {
        return Err(ApiError::unprocessable(
            "no_rotation_head",
            format!(
                "{}: the model has no rotation head, so stage 2 has no direction to lift",
                model.weights
            ),
        ));
    }
    if media_type(&request).as_deref() != Some("multipart/form-data") {
        return Err(ApiError::unsupported(
            "send multipart/form-data with \"image\", \"depth\" and \"camera\" parts",
        ));
    }
    let mut parts = read_multipart(request, &["image", "depth", "camera"]).await?;
    let image_part = take_part(&mut parts, "image")?;
    let depth_part = take_part(&mut parts, "depth")?;
    let camera_part = take_part(&mut parts, "camera")?;
    let camera = decode_camera(&camera_part.bytes, "camera")?;
    let decode_start = Instant::now();
    let max_pixels = state.config.max_pixels;
    let decode_camera_copy = camera.clone();
    let (image, depth) = blocking(move || {
        let image = decode_rgb(&image_part.bytes, max_pixels, "image")?;
        let depth = decode_depth(&depth_part.bytes, &decode_camera_copy, max_pixels, "depth")?;
        Ok((image, depth))
    })
    .await?;
    let decode = ms(decode_start);
    for (part, width, height) in [
        ("image", image.width(), image.height()),
        ("depth", depth.width(), depth.height()),
    ] {
        if (width, height) != (camera.width, camera.height) {
            return Err(ApiError::unprocessable(
                "size_mismatch",
                format!(
                    "{part} is {width}x{height}, but the camera says {}x{}",
                    camera.width, camera.height
                ),
            ));
        }
    }
    let size = [image.width(), image.height()];
    let inference = infer(&state, model, image, settings.tta, deadline).await?;
    let detections = pick(&inference, size, &settings);
    let pose_start = Instant::now();
    let (fit, lift_camera) = (model.pose3d.clone(), camera.clone());
    let posed = blocking(move || Ok(lift(&detections, &depth, &lift_camera, &fit))).await?;
    let pose = ms(pose_start);
    let list = PoseList::new(
        image_part.file_name.unwrap_or_else(|| "image".into()),
        depth_part.file_name.unwrap_or_else(|| "depth".into()),
        camera,
        &posed,
        |id| class_name(&model.classes, id),
    );
    Ok(Json(served(
        list,
        model,
        &settings,
        &inference,
        decode,
        Some(pose),
        arrived,
    )))
}

async fn model(State(state): State<Shared>) -> Result<Json<ModelInfo>, ApiError> {
    Ok(Json(ready(&state)?.clone()))
}

async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

async fn readyz(State(state): State<Shared>) -> Result<Json<serde_json::Value>, ApiError> {
    let model = ready(&state)?;
    Ok(Json(
        serde_json::json!({ "ready": true, "sha256": model.sha256 }),
    ))
}

async fn metrics(State(state): State<Shared>) -> Response {
    state.metrics.queue_depth.set(state.queue.depth() as i64);
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        state.metrics.encode(),
    )
        .into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

async fn not_found(request: Request) -> ApiError {
    let path: String = request.uri().path().chars().take(120).collect();
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        format!("no route {} {path}", request.method()),
    )
}
