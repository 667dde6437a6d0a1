//! The two kinds of error: [`ServeError`] stops the service (a setting, the address, the model), and
//! [`ApiError`] answers one request (`{"error": "...", "detail": "..."}` with a 4xx or 5xx status)
//! while the service goes on.

use std::net::SocketAddr;

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use detr_pose_app::AppError;
use serde::Serialize;

/// Why the service could not start or had to stop.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// A setting is outside its range.
    #[error("{setting} {value}: {expected}")]
    Setting {
        /// Which setting.
        setting: &'static str,
        /// The value given.
        value: String,
        /// What it must be.
        expected: &'static str,
    },
    /// The address could not be bound.
    #[error("cannot listen on {address}: {source}")]
    Bind {
        /// The address.
        address: SocketAddr,
        /// The system's error.
        source: std::io::Error,
    },
    /// The model could not be loaded or warmed up.
    #[error(transparent)]
    Model(#[from] AppError),
    /// The HTTP server or the inference thread failed.
    #[error("{0}")]
    Runtime(String),
}

/// The body of every error answer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct ErrorBody {
    /// A short, stable code (`bad_image`, `too_large`, `queue_full`, ...).
    pub error: String,
    /// What was wrong, for a person.
    pub detail: String,
}

/// One request's failure: its status, code and detail, and for 503 the seconds to wait.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ApiError {
    /// The HTTP status.
    pub status: StatusCode,
    /// [`ErrorBody::error`].
    pub code: &'static str,
    /// [`ErrorBody::detail`].
    pub detail: String,
    /// `Retry-After` seconds, for 503.
    pub retry_after_s: Option<u32>,
}

impl ApiError {
    /// An error with `status`, `code` and `detail`.
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> Self {
        Self {
            status,
            code,
            detail: detail.into(),
            retry_after_s: None,
        }
    }

    /// 400: the request is malformed.
    pub fn bad_request(code: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, detail)
    }

    /// 413: the body or the image is larger than the limits.
    pub fn too_large(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", detail)
    }

    /// 415: neither PNG nor JPEG, or a content type the route does not take.
    pub fn unsupported(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            detail,
        )
    }

    /// 422: the parts are each well formed but do not fit together (depth of another size, ...).
    pub fn unprocessable(code: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, code, detail)
    }

    /// 503 with `Retry-After`: the queue is full, the model is not ready, or the service is
    /// draining.
    pub fn unavailable(code: &'static str, detail: impl Into<String>, retry_after_s: u32) -> Self {
        Self {
            retry_after_s: Some(retry_after_s),
            ..Self::new(StatusCode::SERVICE_UNAVAILABLE, code, detail)
        }
    }

    /// 500: the model failed on this request.
    pub fn internal(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
    }
}

/// The error's detail, kept on the response for the request log.
#[derive(Clone, Debug)]
pub struct LoggedDetail(pub String);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: self.code.to_string(),
            detail: self.detail.clone(),
        };
        let mut response = (self.status, Json(body)).into_response();
        if let Some(seconds) = self.retry_after_s {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(seconds));
        }
        response
            .extensions_mut()
            .insert(LoggedDetail(format!("{}: {}", self.code, self.detail)));
        response
    }
}
