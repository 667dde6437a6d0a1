//! Every request, counted and logged: one line per request (`tracing`, fields method, route,
//! status, ms, and the error's code and detail when it failed), and the request counter and latency
//! histogram of [`crate::metrics`].

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

use crate::error::LoggedDetail;
use crate::routes::Shared;

/// Longest path written to the log for a request no route matched.
const LOGGED_PATH_CHARS: usize = 120;

/// Middleware: times the request, counts it by route and status, logs it.
pub async fn observe(State(state): State<Shared>, request: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = request.method().clone();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let path: String = request
        .uri()
        .path()
        .chars()
        .take(LOGGED_PATH_CHARS)
        .collect();
    let response = next.run(request).await;
    let status = response.status().as_u16();
    let seconds = start.elapsed().as_secs_f64();
    state.metrics.record_request(&route, status, seconds);
    let ms = format!("{:.1}", seconds * 1000.0);
    match response.extensions().get::<LoggedDetail>() {
        Some(LoggedDetail(detail)) if status >= 500 => {
            tracing::error!(%method, route, ?path, status, ms, detail, "request failed")
        }
        Some(LoggedDetail(detail)) => {
            tracing::warn!(%method, route, ?path, status, ms, detail, "request refused")
        }
        None => tracing::info!(%method, route, status, ms, "request"),
    }
    response
}
