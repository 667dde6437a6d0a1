//! [`ServeConfig`]: where the service listens and the limits it keeps (batching, queue, deadline,
//! body and pixel sizes, bearer token).

use std::net::SocketAddr;
use std::time::Duration;

use crate::error::ServeError;

/// The service's settings (the model's own are a [`detr_pose_app::PredictorConfig`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ServeConfig {
    /// Address to listen on; port 0 picks a free one (the bound address is logged and returned).
    pub bind: SocketAddr,
    /// Most requests the worker runs through the network as one batch.
    pub max_batch: usize,
    /// How long the first request of a batch waits for others to join it.
    pub batch_wait: Duration,
    /// Most requests waiting for the worker; one more is answered 503 with `Retry-After`.
    pub queue: usize,
    /// Deadline of a request from its arrival; past it the answer is 504.
    pub timeout: Duration,
    /// Largest request body, bytes (413 above).
    pub max_body_bytes: usize,
    /// Largest decoded image, pixels (413 above), checked on the header before decoding.
    pub max_pixels: u64,
    /// Bearer token the `/v1/` routes require; `None` leaves them open.
    pub token: Option<String>,
}

impl Default for ServeConfig {
    /// Loopback port 8080, batches of up to 4 gathered for 10 ms, 64 waiting, 30 s deadline,
    /// 32 MiB bodies, 40 megapixel images, no token.
    fn default() -> Self {
        Self {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            max_batch: 4,
            batch_wait: Duration::from_millis(10),
            queue: 64,
            timeout: Duration::from_secs(30),
            max_body_bytes: 32 << 20,
            max_pixels: 40_000_000,
            token: None,
        }
    }
}

impl ServeConfig {
    /// Checks the ranges: batch 1 to 64, queue at least 1, a deadline, a body limit and a pixel
    /// limit above zero, a token (when given) without whitespace.
    pub fn validate(&self) -> Result<(), ServeError> {
        let setting = |setting: &'static str, value: String, expected: &'static str| {
            Err(ServeError::Setting {
                setting,
                value,
                expected,
            })
        };
        if !(1..=64).contains(&self.max_batch) {
            return setting("max batch", self.max_batch.to_string(), "must be 1 to 64");
        }
        if self.queue == 0 {
            return setting("queue", "0".into(), "must be at least 1");
        }
        if self.timeout.is_zero() {
            return setting("timeout", "0 ms".into(), "must be above 0");
        }
        if self.max_body_bytes == 0 {
            return setting("body limit", "0".into(), "must be above 0");
        }
        if self.max_pixels == 0 {
            return setting("pixel limit", "0".into(), "must be above 0");
        }
        if let Some(token) = &self.token
            && (token.is_empty() || token.chars().any(char::is_whitespace))
        {
            return setting(
                "token",
                format!("of {} characters", token.len()),
                "must be non-empty, without whitespace",
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_loopback() {
        let config = ServeConfig::default();
        config.validate().unwrap();
        assert!(config.bind.ip().is_loopback());
    }

    #[test]
    fn out_of_range_settings_are_named() {
        let cases: [(ServeConfig, &str); 4] = [
            (
                ServeConfig {
                    max_batch: 0,
                    ..ServeConfig::default()
                },
                "max batch",
            ),
            (
                ServeConfig {
                    queue: 0,
                    ..ServeConfig::default()
                },
                "queue",
            ),
            (
                ServeConfig {
                    timeout: Duration::ZERO,
                    ..ServeConfig::default()
                },
                "timeout",
            ),
            (
                ServeConfig {
                    token: Some("two words".into()),
                    ..ServeConfig::default()
                },
                "token",
            ),
        ];
        for (config, name) in cases {
            let error = config.validate().unwrap_err().to_string();
            assert!(error.starts_with(name), "{error}");
        }
    }
}
