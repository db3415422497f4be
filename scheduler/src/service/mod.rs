//! The scheduler as a gRPC service.
//!
//! - [`core`]: reports into tuples, the mode's chooser, training and checkpoints (no transport).
//! - [`ledger`]: the open decisions and their runs; what a restart, a later episode or silence
//!   drops.
//! - [`grpc`]: the tonic `Scheduler` service; wire ↔ domain at the edge; `tonic::Status`.
//! - [`metrics`]: Prometheus text over plain HTTP (`--metrics ADDR`).
//!
//! [`serve`] wires everything in one function: the `Scheduler` service, health
//! (tonic-health) and reflection (tonic-reflection) on one server; one `watch<bool>` says
//! "stop"; a sweeper task drops decisions of silent runs every second until it; after the
//! server has stopped, training mode writes its final checkpoint, and `serve` returns.

pub mod core;
pub mod grpc;
pub mod held;
pub mod ledger;
pub mod metrics;

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use plumbing::auth::Token;
use plumbing::server::serve_until_stopped;
use plumbing::tls::{self, ServerTlsArgs, TlsError};
use policy::rng::Rng;
use proto::v1::scheduler_server::SchedulerServer;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::checkpoint;
use crate::config::{FileConfig, ModeKind};
use crate::error::{ConfigError, EstimatorError};
use crate::estimator::Estimator;
use crate::service::core::{Chooser, Core, Events};
use crate::service::grpc::{SchedulerService, lock};

/// How often silent runs are looked for.
const SWEEP_EVERY: Duration = Duration::from_secs(1);

/// Errors of the service's set-up and shutdown.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The estimator could not be built, loaded or saved.
    #[error(transparent)]
    Estimator(#[from] EstimatorError),
    /// The gRPC server failed.
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection could not be built from the descriptors.
    #[error("gRPC reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// Socket set-up failed.
    #[error("socket: {0}")]
    Io(#[from] std::io::Error),
    /// A blocking task panicked.
    #[error("a scheduler task panicked")]
    Panicked,
    /// TLS could not be set up.
    #[error(transparent)]
    Tls(#[from] TlsError),
    /// The TensorBoard folder cannot be written.
    #[error("scheduler.tensorboard: {0}")]
    Tensorboard(#[from] plumbing::tensorboard::TensorboardError),
}

/// Builds the chooser of a validated `config`: the fixed demand, the random stream, or the
/// estimator (new, or loaded from `scheduler.estimator`).
///
/// Training from a checkpoint keeps the checkpoint's network settings and counters and takes
/// the training settings (`batch_tuples`, `iterations`, `replay_capacity`, `epochs`,
/// `minibatches`, `learning_rate`, `entropy_coef`, `max_grad_norm`, `reward_std_floor_s`) from
/// `config`; `training.csv` in the checkpoint directory is cut back to the resumed iteration.
pub fn build_chooser(config: &FileConfig) -> Result<Chooser, ServiceError> {
    config.validate()?;
    let s = &config.scheduler;
    Ok(match s.mode {
        ModeKind::Fixed => {
            if s.even {
                Chooser::Baseline
            } else if let Some(k) = s.group {
                let mut w = vec![0.0; config.estimator.groups];
                w[k] = 1.0;
                Chooser::Mixture(w)
            } else {
                // `validate` guarantees one of the three.
                Chooser::Mixture(s.mixture.clone().unwrap_or_default())
            }
        }
        ModeKind::Random => Chooser::Random(Rng::seed_from_u64(s.seed)),
        ModeKind::Frozen => {
            // `validate` guarantees the path in frozen mode.
            let path = s.estimator.clone().unwrap_or_default();
            let (estimator, dir) = checkpoint::load(&path)?;
            tracing::info!(path = %dir.display(), version = estimator.version(), "serving a frozen estimator");
            Chooser::Estimator { estimator: Box::new(estimator), learning: false, action: s.action }
        }
        ModeKind::Training => {
            let estimator = match &s.estimator {
                Some(path) => {
                    let (mut estimator, dir) = checkpoint::load(path)?;
                    estimator.set_training_settings(&config.estimator)?;
                    tracing::info!(path = %dir.display(), version = estimator.version(), "training from a checkpoint");
                    if let Some(root) = &s.checkpoint_dir {
                        checkpoint::truncate_training_log(root, estimator.version())?;
                    }
                    estimator
                }
                None => Estimator::new(config.estimator.clone(), s.seed)?,
            };
            Chooser::Estimator { estimator: Box::new(estimator), learning: true, action: s.action }
        }
    })
}

/// Runs the scheduler on `listener` until `shutdown` completes; then stops the server, writes
/// the final checkpoint (training mode) and returns. `events` receives JSON lines (iterations,
/// checkpoints, dropped decisions).
pub async fn serve(
    listener: TcpListener,
    config: FileConfig,
    token: Token,
    tls: &ServerTlsArgs,
    events: Option<Events>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    let mut builder = tls::server_builder(tls)?;
    let chooser = tokio::task::spawn_blocking({
        let config = config.clone();
        move || build_chooser(&config)
    })
    .await
    .map_err(|_| ServiceError::Panicked)??;
    let metrics_listener = plumbing::metrics::bind(config.scheduler.metrics.as_deref()).await?;
    if let (Some(listener), Some(events)) = (&metrics_listener, &events) {
        let bound = listener.local_addr()?;
        let _ = events.send(plumbing::events::Event::Metrics(plumbing::events::Address::of(bound)).to_line());
    }
    let mut core = Core::new(&config, chooser, events);
    if let Some(dir) = &config.scheduler.tensorboard {
        core.tensorboard = Some(plumbing::tensorboard::EventWriter::open(dir)?);
    }
    let core = Arc::new(Mutex::new(core));
    let (stop_tx, stop_rx) = watch::channel(false);
    let metrics_task =
        metrics_listener.map(|listener| tokio::spawn(metrics::serve_metrics(listener, core.clone(), stop_rx.clone())));

    let service = SchedulerService { core: core.clone(), token };
    let server = SchedulerServer::new(service)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<SchedulerServer<SchedulerService>>().await;
    let (reflection, reflection_v1alpha) = plumbing::server::reflection()?;

    let sweeper = tokio::spawn({
        let core = core.clone();
        let mut stop = stop_rx.clone();
        async move {
            let mut tick = tokio::time::interval(SWEEP_EVERY);
            loop {
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => return,
                    _ = tick.tick() => lock(&core).sweep(Instant::now()),
                }
            }
        }
    });

    let addr = listener.local_addr()?;
    tracing::info!(%addr, mode = config.scheduler.mode.name(), "scheduler listening");
    let stop_on_shutdown = async move {
        shutdown.await;
        tracing::info!("stopping: closing connections, then the final checkpoint");
        health_reporter.set_not_serving::<SchedulerServer<SchedulerService>>().await;
        // Receivers may all be gone already; then nothing is left to stop.
        let _ = stop_tx.send(true);
    };
    let router =
        builder.add_service(health_service).add_service(reflection).add_service(reflection_v1alpha).add_service(server);
    let served = serve_until_stopped(router, listener, stop_on_shutdown, stop_rx.clone()).await;
    let _ = sweeper.await;
    if let Some(task) = metrics_task {
        let _ = task.await;
    }
    let saved = tokio::task::spawn_blocking(move || {
        let mut core = lock(&core);
        let saved = if core.checkpoints() { core.checkpoint().map(|_| ()) } else { Ok(()) };
        core.close_events();
        saved
    })
    .await
    .map_err(|_| ServiceError::Panicked)?;
    served?;
    saved.map_err(|e| match e {
        crate::service::core::CoreError::Estimator(e) => ServiceError::Estimator(e),
        crate::service::core::CoreError::Precondition(m) => {
            ServiceError::Estimator(EstimatorError::Format { path: Default::default(), message: m.to_owned() })
        }
    })
}
