//! The learner as a gRPC service: actors stream trajectories in, policies stream out, anyone
//! queries the live policy.
//!
//! Modules, in data-flow order:
//! - [`ingest`]: the one entry point every transport feeds ([`ingest::ChunkSource`] →
//!   [`ingest::Ingest::consume`]): one run's chunks → complete episodes (partial ones are
//!   discarded), and the status book.
//! - [`admission`]: `AdmitEpisode`'s tickets: actors start an episode only while the admitted
//!   ones will be trained within `max_policy_lag`.
//! - [`shm`]: the learner's receiver of the same-host transport over iceoryx2 shared memory.
//! - [`trainer`]: the training thread: bounded episode queue → batch → PPO update → publish →
//!   checkpoint.
//! - [`grpc`]: the tonic services `Trainer` and `LivePolicy`; the only place `tonic::Status` is made.
//! - [`act`]: server-side micro-batching of `Act` across concurrent callers.
//! - [`config`]: `[service]`, `[model]`, `[ppo]` settings.
//! - [`run`]: the `serve-train` and `serve` commands.
//! - [`bench_transport`]: `learner bench-transport`, gRPC against shared memory into the ingest.
//!
//! Wire ↔ domain conversion of chunks, auth, TLS, metrics and serving until stopped are the
//! `plumbing` crate's, shared with the scheduler and the actors.
//!
//! [`serve`] wires everything in one function: one `watch` channel says "stop", every task and
//! stream selects on it, the trainer writes its checkpoint after it, and `serve` returns only
//! when the server and the trainer have both finished.

pub mod act;
pub mod admission;
pub mod bench_transport;
pub mod config;
pub mod grpc;
pub mod ingest;
pub mod run;
pub mod shm;
pub mod trainer;

use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use proto::MAX_MESSAGE_BYTES;
use proto::v1::live_policy_server::LivePolicyServer;
use proto::v1::trainer_server::TrainerServer;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, mpsc, watch};
use tonic::service::interceptor::InterceptedService;

use crate::error::LearnerError;
use crate::ppo::PpoLearner;
use crate::service::act::{ActBatcher, ActBatching};
use crate::service::admission::Admission;
use crate::service::config::ServeTrainConfig;
use crate::service::grpc::{LivePolicyService, Shared, TrainerService};
use crate::service::ingest::{Book, Episode, Ingest};
use crate::service::shm::ShmReceiver;
use crate::service::trainer::{LivePolicy, Trainer};
use plumbing::auth::Token;
use plumbing::metrics::Exposition;
use plumbing::shm::TransportChoice;
use plumbing::tls::{ServerTlsArgs, TlsError};
use policy::inference::Policy;

/// Errors of the service's set-up and shutdown.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The learner library failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// The gRPC server failed.
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection could not be built from the descriptors.
    #[error("gRPC reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The trainer thread panicked.
    #[error("the trainer thread panicked")]
    TrainerPanicked,
    /// Socket set-up failed.
    #[error("socket: {0}")]
    Io(#[from] std::io::Error),
    /// `--transport shm` was asked for but shared memory could not be set up.
    #[error("shared-memory transport: {0}")]
    Shm(#[from] plumbing::shm::ShmError),
    /// TLS could not be set up.
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// How the service meets the network, besides its gRPC listener.
pub struct Endpoints {
    /// The bearer token of the write and control RPCs.
    pub token: Token,
    /// Which trajectory transports are offered.
    pub transport: TransportChoice,
    /// TLS of the gRPC listener.
    pub tls: ServerTlsArgs,
    /// The Prometheus endpoint's listener, when there is one.
    pub metrics: Option<TcpListener>,
    /// The scenarios the actors run, as `Describe` reports them.
    pub descriptions: Vec<plumbing::describe::ScenarioDescription>,
}

/// What the server does besides answering `Act`.
pub enum Mode {
    /// Train: accept trajectories and publish each new policy.
    Train {
        /// The learner (new or resumed).
        learner: Box<PpoLearner>,
        /// Where checkpoints go.
        checkpoint_dir: Option<PathBuf>,
        /// Benchmark the ingest: every full batch is counted and dropped, never trained on.
        ingest_only: bool,
        /// Train no further than this policy version (later episodes are dropped).
        until_version: Option<u64>,
        /// Where each update's scalars go, if anywhere.
        tensorboard: Option<plumbing::tensorboard::EventWriter>,
    },
    /// Serve a fixed policy (a checkpoint) without training; trajectory pushes are refused.
    Serve {
        /// The policy.
        policy: Box<Policy>,
    },
}

/// Runs the learner service on `listener` until `shutdown` completes; then stops every stream,
/// lets the trainer finish its update and write its checkpoint, and returns. `events` receives
/// the trainer's JSON lines (one per update and per checkpoint).
pub async fn serve(
    listener: TcpListener,
    config: ServeTrainConfig,
    mode: Mode,
    endpoints: Endpoints,
    events: Option<mpsc::UnboundedSender<String>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    config.validate().map_err(LearnerError::from)?;
    let Endpoints { token, transport, tls, metrics, descriptions } = endpoints;
    let mut builder = plumbing::tls::server_builder(&tls)?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let (version, updates, policy) = match &mode {
        Mode::Train { learner, .. } => {
            (learner.counters().policy_version, learner.counters().updates, learner.policy())
        }
        Mode::Serve { policy } => (policy.version(), 0, (**policy).clone()),
    };
    let (publish, live) = watch::channel(Arc::new(LivePolicy::new(policy)?));
    let book = Arc::new(Mutex::new(Book::new(version, updates)));
    let admission = Arc::new(Admission::new(
        config.admission_budget(),
        std::time::Duration::from_secs_f64(config.service.admission_timeout_s),
    ));
    let shared = Shared {
        book: book.clone(),
        live,
        stop: stop_rx.clone(),
        model: config.model.clone(),
        descriptions: Arc::new(descriptions),
    };

    let (episode_tx, control_tx, trainer) = match mode {
        Mode::Train { learner, checkpoint_dir, ingest_only, until_version, tensorboard } => {
            let (episode_tx, episode_rx) = mpsc::channel(config.service.queue_episodes);
            let (control_tx, control_rx) = mpsc::channel(4);
            let trainer = Trainer {
                learner: *learner,
                config: config.clone(),
                checkpoint_dir,
                book: book.clone(),
                publish,
                events,
                ingest_only,
                until_version,
                admission: admission.clone(),
                tensorboard,
            };
            let handle = tokio::runtime::Handle::current();
            let stop = stop_rx.clone();
            let thread = std::thread::Builder::new()
                .name("trainer".to_owned())
                .spawn(move || trainer.run(handle, episode_rx, control_rx, stop))?;
            (Some(episode_tx), Some(control_tx), Some(thread))
        }
        Mode::Serve { .. } => (None, None, None),
    };

    let addr = listener.local_addr()?;
    let ingest = episode_tx.clone().map(|episodes| Ingest {
        book: book.clone(),
        episodes,
        streams: Arc::new(Semaphore::new(config.service.max_streams)),
        stop: stop_rx.clone(),
        max_episode_steps: config.service.max_episode_steps,
        admission: admission.clone(),
    });
    // Tickets of runs that never streamed expire; checked every second until the stop.
    let expiry_task = ingest.is_some().then(|| {
        let (admission, mut stop) = (admission.clone(), stop_rx.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
            loop {
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => break,
                    _ = tick.tick() => admission.expire(std::time::Instant::now()),
                }
            }
        })
    });
    let metrics_task = metrics.map(|listener| {
        let (book, queue, streams) = (book.clone(), episode_tx.clone(), config.service.max_streams);
        let open_streams = ingest.as_ref().map(|i| i.streams.clone());
        let admission = ingest.as_ref().map(|i| i.admission.clone());
        let render = move || {
            let mut page = Exposition::new();
            crate::service::ingest::lock(&book).exposition(&mut page);
            if let Some(admission) = &admission {
                admission.exposition(&mut page);
            }
            queue_metrics(&mut page, queue.as_ref(), open_streams.as_deref(), streams);
            page.finish()
        };
        tokio::spawn(plumbing::metrics::serve_metrics(listener, render, stop_rx.clone()))
    });

    // The same-host path feeds the same ingest; a learner that serves a checkpoint has none.
    let shm_receiver = match (&ingest, transport) {
        (Some(ingest), TransportChoice::Auto | TransportChoice::Shm) => {
            let started = ShmReceiver::start(
                addr.port(),
                ingest.clone(),
                config.model.clone(),
                tokio::runtime::Handle::current(),
                config.service.max_streams,
            );
            match (started, transport) {
                (Ok(receiver), _) => {
                    book.lock().expect("status lock poisoned").shm_service = Some(receiver.service.clone());
                    Some(receiver)
                }
                (Err(error), TransportChoice::Shm) => return Err(error.into()),
                (Err(error), _) => {
                    tracing::warn!(%error, "shared memory unavailable; trajectories over gRPC only");
                    None
                }
            }
        }
        _ => None,
    };
    let trainer_service = TrainerService {
        shared: shared.clone(),
        ingest,
        accept_grpc: transport != TransportChoice::Shm,
        control: control_tx,
    };
    let trainer_server = TrainerServer::new(trainer_service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let token_check = token.clone();
    let trainer_server = InterceptedService::new(trainer_server, move |request: tonic::Request<()>| {
        plumbing::auth::check(&token_check, &request).map(|()| request)
    });
    let batching = ActBatching {
        max_rows: config.service.act_max_batch,
        window: std::time::Duration::from_micros(config.service.act_batch_window_us),
    };
    let batcher = ActBatcher::start(shared.live.clone(), batching)?;
    let policy_server = LivePolicyServer::new(LivePolicyService { shared, queue: episode_tx, batcher })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<TrainerServer<TrainerService>>().await;
    health_reporter.set_serving::<LivePolicyServer<LivePolicyService>>().await;
    let (reflection, reflection_v1alpha) = plumbing::server::reflection()?;

    tracing::info!(%addr, "learner service listening");
    let stop_on_shutdown = async move {
        shutdown.await;
        tracing::info!("stopping: closing streams, then the final checkpoint");
        health_reporter.set_not_serving::<TrainerServer<TrainerService>>().await;
        // Receivers may all be gone already; then nothing is left to stop.
        let _ = stop_tx.send(true);
    };
    let router = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(trainer_server)
        .add_service(policy_server);
    let served = plumbing::server::serve_until_stopped(router, listener, stop_on_shutdown, stop_rx.clone()).await;
    for task in metrics_task.into_iter().chain(expiry_task) {
        let _ = task.await;
    }
    // Whatever ended the server, the trainer must stop and checkpoint: it watches `stop`, whose
    // sender was dropped or set by now. The shared-memory receiver watches it too.
    if let Some(receiver) = shm_receiver {
        let _ = tokio::task::spawn_blocking(move || receiver.join()).await;
    }
    let trained = match trainer {
        Some(thread) => tokio::task::spawn_blocking(move || thread.join())
            .await
            .map_err(|_| ServiceError::TrainerPanicked)?
            .map_err(|_| ServiceError::TrainerPanicked)?
            .map_err(ServiceError::from),
        None => Ok(()),
    };
    served?;
    trained
}

/// The queue gauges: episodes waiting for the trainer and trajectory streams open.
fn queue_metrics(
    page: &mut Exposition,
    queue: Option<&mpsc::Sender<Episode>>,
    open_streams: Option<&Semaphore>,
    max_streams: usize,
) {
    let depth = queue.map_or(0, |q| q.max_capacity() - q.capacity());
    page.gauge("learner_episode_queue_depth", "Complete episodes waiting for the trainer.", depth as f64);
    page.gauge(
        "learner_episode_queue_capacity",
        "Capacity of the episode queue (streams wait when it is full).",
        queue.map_or(0, |q| q.max_capacity()) as f64,
    );
    let open = open_streams.map_or(0, |s| max_streams.saturating_sub(s.available_permits()));
    page.gauge("learner_open_streams", "Trajectory streams open, over all transports.", open as f64);
}
