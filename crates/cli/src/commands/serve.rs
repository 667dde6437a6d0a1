//! `detr-pose serve`: the HTTP service (crates/serve): pick lists and 6DoF poses for a robot cell
//! from one long-running process. Logs one line per request to stderr (`--log-format json` for a
//! log collector); stops on SIGTERM or Ctrl-C after the requests in flight.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use detr_pose_app::Weights;
use detr_pose_serve::{ServeConfig, Service, shutdown_signal};

use crate::args::{
    DEFAULT_DUPLICATE_IOU, DeviceArg, FitArgs, TtaArg, model_threshold, pick_list, predictor_config,
};

/// Arguments of `detr-pose serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (any kind `predict` takes); default: the shipped `lite` model.
    #[arg(long, value_name = "CKPT")]
    pub weights: Option<PathBuf>,
    /// Address to listen on. The default is loopback only; another address (0.0.0.0:8080) makes
    /// the service reachable from the network: give it --token-file. Port 0 picks a free port.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    #[command(flatten)]
    pub device: DeviceArg,
    /// Default score threshold (a request's `threshold` overrides it), in [0, 1]. Default: the
    /// model's own (recorded by `detr-pose calibrate`), else 0.7.
    #[arg(long, value_name = "T")]
    pub threshold: Option<f32>,
    /// Default duplicate rule (a request's `duplicate_iou` overrides it); 1 keeps every detection.
    #[arg(long, value_name = "IOU", default_value_t = DEFAULT_DUPLICATE_IOU)]
    pub duplicate_iou: f32,
    /// Default test-time augmentation (a request's `tta` overrides it).
    #[arg(long, value_enum, default_value_t = TtaArg::None)]
    pub tta: TtaArg,
    /// Most requests run through the network as one batch (requests of one image size batch).
    #[arg(long, value_name = "N", default_value_t = ServeConfig::default().max_batch)]
    pub max_batch: usize,
    /// How long a batch's first request waits for others, milliseconds.
    #[arg(long, value_name = "MS", default_value_t = ServeConfig::default().batch_wait.as_millis() as u64)]
    pub batch_wait_ms: u64,
    /// Most requests waiting for the model; beyond, 503 with Retry-After.
    #[arg(long, value_name = "N", default_value_t = ServeConfig::default().queue)]
    pub queue: usize,
    /// Deadline of a request from its arrival, milliseconds; beyond, 504.
    #[arg(long, value_name = "MS", default_value_t = ServeConfig::default().timeout.as_millis() as u64)]
    pub timeout_ms: u64,
    /// Largest request body, MiB; beyond, 413.
    #[arg(long, value_name = "M", default_value_t = ServeConfig::default().max_body_bytes >> 20)]
    pub max_body_mb: usize,
    /// Largest image, megapixels, read from its header before decoding; beyond, 413.
    #[arg(long, value_name = "MP", default_value_t = ServeConfig::default().max_pixels as f64 / 1e6)]
    pub max_megapixels: f64,
    /// File holding the bearer token the /v1/ routes require (surrounding whitespace ignored).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Log lines as text or as one JSON object each.
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Stage 2's settings for /v1/pose.
    #[command(flatten)]
    pub fit: FitArgs,
}

/// `--log-format`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    /// `time level message key=value ...`.
    Text,
    /// One JSON object per line.
    Json,
}

/// Reads the token: the file's text without surrounding whitespace, not empty.
fn read_token(path: &Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the token file", path.display()))?;
    let token = text.trim();
    if token.is_empty() {
        bail!("{}: the token file is empty", path.display());
    }
    if token.chars().any(char::is_whitespace) {
        bail!("{}: the token holds whitespace", path.display());
    }
    Ok(token.to_string())
}

/// The service's settings from the flags, checked.
fn serve_config(args: &Args) -> anyhow::Result<ServeConfig> {
    if !(args.max_megapixels.is_finite() && args.max_megapixels > 0.0) {
        bail!("--max-megapixels {}: must be above 0", args.max_megapixels);
    }
    let config = ServeConfig {
        bind: args.bind,
        max_batch: args.max_batch,
        batch_wait: Duration::from_millis(args.batch_wait_ms),
        queue: args.queue,
        timeout: Duration::from_millis(args.timeout_ms),
        max_body_bytes: args.max_body_mb.saturating_mul(1 << 20),
        max_pixels: (args.max_megapixels * 1e6) as u64,
        token: args.token_file.as_deref().map(read_token).transpose()?,
    };
    config.validate().map_err(|e| {
        let text = e.to_string();
        let flag = [
            ("max batch", "--max-batch"),
            ("queue", "--queue"),
            ("timeout", "--timeout-ms"),
            ("body limit", "--max-body-mb"),
            ("pixel limit", "--max-megapixels"),
            ("token", "--token-file"),
        ]
        .iter()
        .find(|(setting, _)| text.starts_with(setting))
        .map_or("", |(_, flag)| flag);
        anyhow::anyhow!("invalid {flag}: {text}")
    })?;
    Ok(config)
}

/// Runs `detr-pose serve`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = serve_config(&args)?;
    let postprocess = pick_list(args.threshold, args.duplicate_iou)?;
    let fit = args.fit.config()?;
    if let Some(weights) = &args.weights
        && !weights.exists()
    {
        bail!("{}: no such checkpoint", weights.display());
    }
    // The device is opened (and checked) here for the flag's error; the worker opens its own.
    args.device.resolve()?;
    let predictor = predictor_config(
        Weights::or_shipped(args.weights.as_deref()),
        &args.device,
        postprocess,
        model_threshold(args.threshold, false),
        args.tta,
        fit,
    );
    let subscriber = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    match args.log_format {
        LogFormat::Text => subscriber.init(),
        LogFormat::Json => subscriber.json().init(),
    }
    if !config.bind.ip().is_loopback() && config.token.is_none() {
        tracing::warn!(
            "listening on {} without --token-file: anyone on the network can use the service",
            config.bind
        );
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("detr-pose-http")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let service = Service::bind(config, predictor).await?;
        service.run(shutdown_signal()).await
    })?;
    Ok(())
}
