//! The optional bearer token of the `/v1/` routes: `Authorization: Bearer <token>`, compared in
//! constant time (`subtle`), so the time of a refusal does not tell how much of a guess was right.
//! Only the token's length can be learnt that way. `/healthz`, `/readyz`, `/metrics` and
//! `/openapi.json` stay open for probes and scrapers, and tell nothing about an image.

use std::time::Instant;

use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use crate::body::{declared_length, drain};
use crate::error::ApiError;
use crate::routes::Shared;

/// Whether `authorization` (the header's value) carries `expected`.
pub fn token_matches(authorization: Option<&[u8]>, expected: &str) -> bool {
    let Some(given) = authorization.and_then(|value| value.strip_prefix(b"Bearer ")) else {
        return false;
    };
    bool::from(given.ct_eq(expected.as_bytes()))
}

/// Middleware: passes the request on when no token is configured or the right one is given, else
/// answers 401 with `WWW-Authenticate: Bearer`.
pub async fn require_token(State(state): State<Shared>, request: Request, next: Next) -> Response {
    let Some(expected) = state.config.token.as_deref() else {
        return next.run(request).await;
    };
    let authorization = request
        .headers()
        .get(header::AUTHORIZATION)
        .map(HeaderValue::as_bytes);
    if token_matches(authorization, expected) {
        return next.run(request).await;
    }
    let refused_with_token = authorization.is_some();
    // Read the body away first, so that the 401 reaches the client (crate::body).
    let declared = declared_length(request.headers());
    drain(
        request.into_body(),
        declared,
        state.config.max_body_bytes,
        Instant::now() + state.config.timeout,
    )
    .await;
    let detail = if refused_with_token {
        "the bearer token is wrong"
    } else {
        "send Authorization: Bearer <token>"
    };
    let mut response =
        ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", detail).into_response();
    response
        .headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_bearer_token_matches() {
        assert!(token_matches(Some(b"Bearer s3cret"), "s3cret"));
        assert!(!token_matches(Some(b"Bearer s3cre"), "s3cret"));
        assert!(!token_matches(Some(b"Bearer s3cretX"), "s3cret"));
        assert!(!token_matches(Some(b"bearer s3cret"), "s3cret"));
        assert!(!token_matches(Some(b"s3cret"), "s3cret"));
        assert!(!token_matches(None, "s3cret"));
    }
}
