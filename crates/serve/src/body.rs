//! Reading a request body under the body limit and the request's deadline, so that every refusal
//! reaches the client.
//!
//! A server that answers before it has read the body and then closes the connection makes the
//! client's kernel see a reset, and most clients report "connection reset" instead of the answer.
//! So the body is always read to its end: kept up to `limit` bytes, discarded beyond (memory stays
//! bounded by the limit), and given up on only past [`DRAIN_FACTOR`] times the limit or the
//! deadline. Past the deadline the answer is 408; above the limit, 413.

use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, StatusCode, header};
use http_body_util::BodyExt;

use crate::error::ApiError;

/// How much more than the limit is read (and discarded) so that a 413 reaches the client.
pub const DRAIN_FACTOR: usize = 4;

/// The `Content-Length` a request declares, if any.
pub fn declared_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)
        .and_then(|value| value.to_str().ok())
        .and_then(|value| value.parse().ok())
}

/// The body, if it holds at most `limit` bytes and arrives before `deadline`. A body whose
/// `Content-Length` (`declared`) is beyond [`DRAIN_FACTOR`] times the limit is refused unread.
pub async fn read_limited(
    body: Body,
    declared: Option<u64>,
    limit: usize,
    deadline: Instant,
) -> Result<Bytes, ApiError> {
    if let Some(length) = declared
        && length > limit.saturating_mul(DRAIN_FACTOR) as u64
    {
        return Err(ApiError::too_large(format!(
            "the body is declared as {length} bytes, above the limit of {limit} (--max-body-mb)"
        )));
    }
    let mut body = body;
    let mut kept: Vec<u8> = Vec::new();
    let mut seen: usize = 0;
    loop {
        let frame = match tokio::time::timeout_at(deadline.into(), body.frame()).await {
            Err(_) => {
                return Err(ApiError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    "timeout",
                    "the body did not arrive before the deadline",
                ));
            }
            Ok(None) => break,
            Ok(Some(Err(error))) => {
                return Err(ApiError::bad_request(
                    "bad_body",
                    format!("reading the body: {error}"),
                ));
            }
            Ok(Some(Ok(frame))) => frame,
        };
        let Ok(data) = frame.into_data() else {
            continue; // trailers
        };
        seen = seen.saturating_add(data.len());
        if seen <= limit {
            kept.extend_from_slice(&data);
        } else {
            kept = Vec::new();
            if seen > limit.saturating_mul(DRAIN_FACTOR) {
                break;
            }
        }
    }
    if seen > limit {
        return Err(ApiError::too_large(format!(
            "the body is {}{seen} bytes, above the limit of {limit} (--max-body-mb)",
            if seen > limit.saturating_mul(DRAIN_FACTOR) {
                "over "
            } else {
                ""
            }
        )));
    }
    Ok(Bytes::from(kept))
}

/// Reads and discards the body (at most [`DRAIN_FACTOR`] times `limit`, until `deadline`), so an
/// early refusal reaches the client.
pub async fn drain(body: Body, declared: Option<u64>, limit: usize, deadline: Instant) {
    let _ = read_limited(body, declared, limit.saturating_mul(DRAIN_FACTOR), deadline).await;
}
