//! Starting and stopping: [`Service::bind`] listens and starts the worker (the model loads while
//! `/healthz` already answers), [`Service::run`] serves until `shutdown` resolves, then stops
//! accepting, lets every request in flight finish (their jobs still run), closes the queue, joins the
//! worker and returns. A model that fails to load stops the service with that error.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;

use detr_pose_app::{AppError, PredictorConfig};
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use crate::config::ServeConfig;
use crate::error::ServeError;
use crate::metrics::Metrics;
use crate::queue::Queue;
use crate::routes::{AppState, Shared, router};
use crate::worker::{self, WorkerSettings};

/// A bound service whose model is loading.
pub struct Service {
    listener: TcpListener,
    address: SocketAddr,
    state: Shared,
    worker: JoinHandle<()>,
    failed: oneshot::Receiver<AppError>,
}

impl Service {
    /// Checks `config`, binds its address and starts loading `predictor` on the worker thread.
    pub async fn bind(config: ServeConfig, predictor: PredictorConfig) -> Result<Self, ServeError> {
        config.validate()?;
        predictor.validate()?;
        let listener = TcpListener::bind(config.bind)
            .await
            .map_err(|source| ServeError::Bind {
                address: config.bind,
                source,
            })?;
        let address = listener.local_addr().map_err(|source| ServeError::Bind {
            address: config.bind,
            source,
        })?;
        let metrics = Arc::new(Metrics::new(config.max_batch));
        let queue = Queue::new(config.queue);
        let model = Arc::new(OnceLock::new());
        let (failed_tx, failed) = oneshot::channel();
        let worker = worker::spawn(
            WorkerSettings {
                predictor,
                max_batch: config.max_batch,
                batch_wait: config.batch_wait,
            },
            queue.clone(),
            metrics.clone(),
            model.clone(),
            failed_tx,
        )
        .map_err(|e| ServeError::Runtime(format!("cannot start the inference thread: {e}")))?;
        let state = Arc::new(AppState {
            config,
            queue,
            metrics,
            model,
            draining: AtomicBool::new(false),
        });
        Ok(Self {
            listener,
            address,
            state,
            worker,
            failed,
        })
    }

    /// The address it listens on (the port chosen when the config said 0).
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Serves until `shutdown` resolves or the model fails to load, then drains (module doc).
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let Self {
            listener,
            address,
            state,
            worker,
            failed,
        } = self;
        tracing::info!(%address, "listening on http://{address}");
        let load_error: Arc<Mutex<Option<AppError>>> = Arc::default();
        let stop = {
            let state = state.clone();
            let load_error = load_error.clone();
            async move {
                tokio::select! {
                    () = shutdown => tracing::info!("shutting down: finishing the requests in flight"),
                    outcome = failed => match outcome {
                        Ok(error) => {
                            tracing::error!("the model could not be loaded: {error}");
                            *load_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(error);
                        }
                        // The worker ended without an error: only after the queue closed.
                        Err(_) => std::future::pending::<()>().await,
                    },
                }
                state.draining.store(true, Ordering::Relaxed);
                state.metrics.ready.set(0);
            }
        };
        let served = axum::serve(listener, router(state.clone()))
            .with_graceful_shutdown(stop)
            .await;
        state.queue.close();
        let joined = tokio::task::spawn_blocking(move || worker.join()).await;
        served.map_err(|e| ServeError::Runtime(format!("the HTTP server failed: {e}")))?;
        if let Some(error) = load_error.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return Err(ServeError::Model(error));
        }
        match joined {
            Ok(Ok(())) => {
                tracing::info!("stopped");
                Ok(())
            }
            _ => Err(ServeError::Runtime("the inference thread panicked".into())),
        }
    }
}

/// Resolves on SIGTERM or SIGINT (Ctrl-C).
pub async fn shutdown_signal() {
    let interrupt = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {},
        () = terminate => {},
    }
}
