//! What `GET /metrics` exports, in the Prometheus / OpenMetrics text format (the `prometheus-client`
//! crate, Prometheus' own Rust client):
//!
//! | metric | kind | labels |
//! |---|---|---|
//! | `detr_pose_http_requests_total` | counter | `route`, `status` |
//! | `detr_pose_http_request_duration_seconds` | histogram | `route` |
//! | `detr_pose_queue_depth` | gauge: requests waiting for the worker | |
//! | `detr_pose_queue_wait_seconds` | histogram: arrival in the queue to the start of its batch | |
//! | `detr_pose_batch_size` | histogram: images per network batch | |
//! | `detr_pose_inference_seconds` | histogram: one batch through the network | |
//! | `detr_pose_ready` | gauge: 1 once the model is loaded and warmed | |
//!
//! `route` is the route's pattern (`/v1/detect`), or `unmatched`, so a scan of random paths cannot
//! grow the label set.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// The `route` and `status` of a request.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// The route's pattern.
    pub route: String,
    /// The status code, as digits.
    pub status: String,
}

/// The `route` of a request.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    /// The route's pattern.
    pub route: String,
}

/// Latency buckets: 5 ms doubling to about 20 s.
fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.005, 2.0, 13))
}

/// The service's metrics and the registry that encodes them.
pub struct Metrics {
    registry: Registry,
    /// Requests answered, by route and status.
    pub requests: Family<RequestLabels, Counter>,
    /// Time from a request's arrival to its answer, by route.
    pub request_seconds: Family<RouteLabels, Histogram>,
    /// Requests waiting for the worker.
    pub queue_depth: Gauge,
    /// Time a request waited in the queue.
    pub queue_wait_seconds: Histogram,
    /// Images per network batch.
    pub batch_size: Histogram,
    /// Time of one network batch.
    pub inference_seconds: Histogram,
    /// 1 once the model is ready.
    pub ready: Gauge,
}

impl Metrics {
    /// Registers every metric; `max_batch` sets the batch-size buckets (1, 2, ... `max_batch`).
    pub fn new(max_batch: usize) -> Self {
        let mut registry = Registry::with_prefix("detr_pose");
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "http_requests",
            "HTTP requests answered, by route and status",
            requests.clone(),
        );
        let request_seconds =
            Family::<RouteLabels, Histogram>::new_with_constructor(latency_histogram as fn() -> _);
        registry.register(
            "http_request_duration_seconds",
            "Time from a request's arrival to its answer",
            request_seconds.clone(),
        );
        let queue_depth = Gauge::default();
        registry.register(
            "queue_depth",
            "Requests waiting for the inference worker",
            queue_depth.clone(),
        );
        let queue_wait_seconds = latency_histogram();
        registry.register(
            "queue_wait_seconds",
            "Time from joining the queue to the start of the request's batch",
            queue_wait_seconds.clone(),
        );
        let batch_size = Histogram::new((1..=max_batch.max(1)).map(|n| n as f64));
        registry.register("batch_size", "Images per network batch", batch_size.clone());
        let inference_seconds = latency_histogram();
        registry.register(
            "inference_seconds",
            "Time of one batch through the network",
            inference_seconds.clone(),
        );
        let ready = Gauge::default();
        registry.register(
            "ready",
            "1 once the model is loaded and warmed up",
            ready.clone(),
        );
        Self {
            registry,
            requests,
            request_seconds,
            queue_depth,
            queue_wait_seconds,
            batch_size,
            inference_seconds,
            ready,
        }
    }

    /// Counts one answered request.
    pub fn record_request(&self, route: &str, status: u16, seconds: f64) {
        self.requests
            .get_or_create(&RequestLabels {
                route: route.to_string(),
                status: status.to_string(),
            })
            .inc();
        self.request_seconds
            .get_or_create(&RouteLabels {
                route: route.to_string(),
            })
            .observe(seconds);
    }

    /// The text exposition of every metric.
    pub fn encode(&self) -> String {
        let mut text = String::new();
        encode(&mut text, &self.registry).expect("writing to a String cannot fail");
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_names_routes_statuses_and_batches() {
        let metrics = Metrics::new(4);
        metrics.record_request("/v1/detect", 200, 0.2);
        metrics.record_request("/v1/detect", 200, 0.3);
        metrics.record_request("/v1/detect", 503, 0.001);
        metrics.batch_size.observe(3.0);
        metrics.queue_depth.set(2);
        let text = metrics.encode();
        assert!(
            text.contains(r#"detr_pose_http_requests_total{route="/v1/detect",status="200"} 2"#),
            "{text}"
        );
        assert!(text.contains(r#"status="503"} 1"#), "{text}");
        assert!(text.contains("detr_pose_queue_depth 2"), "{text}");
        // Batch size 3 lands in the bucket le=3 and above, not in le=2.
        assert!(
            text.contains(r#"detr_pose_batch_size_bucket{le="2.0"} 0"#),
            "{text}"
        );
        assert!(
            text.contains(r#"detr_pose_batch_size_bucket{le="3.0"} 1"#),
            "{text}"
        );
    }
}
