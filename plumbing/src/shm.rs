//! The same-host fast path: trajectory chunks over iceoryx2 shared memory. This module holds
//! what both sides agree on (the service's name and settings, node set-up and clean-up) and the
//! actor's [`ShmSender`]; the learner's receiver is `learner::service::shm`.
//!
//! One publish–subscribe service per learner, named after its gRPC port
//! ([`service_name`]): every same-host actor publishes on it, the learner is its one subscriber.
//! A sample is one [`proto::shm`] frame (a `[u8]` slice sized for the chunk); the learner
//! decodes it into the same wire message gRPC would have delivered and validates it with the
//! same function, then feeds [`Ingest::consume`] exactly as a gRPC stream does. Policy
//! snapshots, `Act` and control keep flowing over gRPC.
//!
//! - **Lossless**: the service is created with `enable_safe_overflow(false)` and publishers use
//!   `RetryUntilDelivered` with a handler that waits between retries, so a full buffer makes
//!   the publisher wait (and, through its bounded channel, the actor's environment thread);
//!   nothing is ever overwritten. The handler gives up only when the actor stops or the learner
//!   is gone, and then the send fails visibly. A send that reached no subscriber is reported.
//! - **One run per publisher**: the receiver thread gives each run id its own ingest task. A
//!   run ends when its end-of-run frame arrives (clean stop), when its publisher disappears
//!   from the service (checked every [`LIVENESS_PERIOD`], after removing dead nodes, so a
//!   `kill -9`'d actor counts), or when the learner stops; its partial episode is discarded.
//! - **Stale resources**: a node of a process killed with `kill -9` leaves files in `/dev/shm`
//!   (`iox2_*`) and `/tmp/iceoryx2/`. Every process removes dead nodes' resources when it
//!   creates its node (iceoryx2's `cleanup_dead_nodes_on_creation`, and [`cleanup_dead_nodes`]
//!   explicitly), and the learner again every [`LIVENESS_PERIOD`].
//! - **Memory**: each publisher's data segment holds (buffer + borrowed + loaned) =
//!   [`SUBSCRIBER_BUFFER`] + 2 samples of the largest frame (~1.8 MB for a 600 s × 9 chunk).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Once};
use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use serde::{Deserialize, Serialize};

use crate::convert::{Chunk, with_frame_view};

/// Samples the learner's subscriber buffers per publisher before publishers wait.
pub const SUBSCRIBER_BUFFER: usize = 2;
/// How often the learner looks for runs whose publisher is gone.
pub const LIVENESS_PERIOD: Duration = Duration::from_millis(250);
/// How often an actor looks for its learner's node.
const LEARNER_WATCH_PERIOD: Duration = Duration::from_millis(100);

/// Which transport carries trajectories (`--transport`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TransportChoice {
    /// Learner: offer both. Actor: shared memory when the learner is on this host and offers
    /// it, else gRPC.
    #[default]
    Auto,
    /// gRPC only.
    Grpc,
    /// Shared memory only (an actor waits until the learner's service appears).
    Shm,
}

/// Errors of the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx {
        /// The operation.
        what: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// No live learner offers the service.
    #[error("no live learner offers the shared-memory service {service} on this host")]
    NotFound {
        /// The service name.
        service: String,
    },
    /// The receiver thread could not be started.
    #[error("shared-memory receiver thread: {0}")]
    Thread(#[from] std::io::Error),
}

/// Turns an iceoryx2 error of the operation `what` into a [`ShmError`].
pub fn iox<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx { what, detail: format!("{e:?}") }
}

/// The iceoryx2 service of the learner listening on gRPC port `port`.
pub fn service_name(port: u16) -> String {
    format!("traffic/v1/learner-{port}/trajectories")
}

/// The node name of that learner (actors watch for it to tell whether the learner lives).
pub fn learner_node_name(port: u16) -> String {
    format!("traffic-learner-{port}")
}

/// iceoryx2 logs a warning on every start when no config file exists; keep only errors.
fn quiet_logs() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error));
}

/// A node that leaves SIGINT/SIGTERM to the process's own handler. Creating it removes the
/// resources of dead nodes (iceoryx2's default), which [`cleanup_dead_nodes`] repeats.
pub fn node(name: &str) -> Result<Node<ipc::Service>, ShmError> {
    quiet_logs();
    let name = NodeName::new(name).map_err(iox("node name"))?;
    let node = NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(iox("node"))?;
    cleanup_dead_nodes(&node);
    Ok(node)
}

/// Removes the shared-memory resources of every dead node (processes killed with `kill -9`).
pub fn cleanup_dead_nodes(node: &Node<ipc::Service>) {
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(cleaned = state.cleanups, failed = state.failed_cleanups, "stale iceoryx2 nodes removed");
    }
}

/// Opens (actor: `max_runs` none) or opens-or-creates (learner) the service, with the settings
/// every process must agree on written in this one place.
pub fn open_service(
    node: &Node<ipc::Service>,
    name: &str,
    max_runs: Option<usize>,
) -> Result<PubSubFactory<ipc::Service, [u8], ()>, ShmError> {
    let service_name = ServiceName::new(name).map_err(iox("service name"))?;
    let builder = node
        .service_builder(&service_name)
        .publish_subscribe::<[u8]>()
        // Lossless: a full subscriber buffer makes publishers wait instead of overwriting.
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .max_subscribers(1);
    match max_runs {
        Some(runs) => builder.max_publishers(runs).max_nodes(runs + 4).open_or_create().map_err(iox("service")),
        None => builder.open().map_err(|e| match e {
            PublishSubscribeOpenError::DoesNotExist => ShmError::NotFound { service: name.to_owned() },
            e => ShmError::Iceoryx { what: "open service", detail: format!("{e:?}") },
        }),
    }
}

/// The id of the live node of the learner on port `port`, if there is one.
fn live_learner(port: u16) -> Option<UniqueIdKey> {
    quiet_logs();
    let wanted = learner_node_name(port);
    let mut found = None;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = &state
            && view.details().as_ref().is_some_and(|d| d.name().as_str() == wanted)
        {
            found = Some(UniqueIdKey(format!("{:?}", view.id())));
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    found
}

/// A node id in comparable form.
#[derive(Debug, Clone, PartialEq, Eq)]
struct UniqueIdKey(String);

/// Whether a live learner on port `port` of this host offers the shared-memory service.
pub fn learner_offers_shm(port: u16) -> bool {
    let name = service_name(port);
    let exists = ServiceName::new(&name).is_ok_and(|n| {
        <ipc::Service as iceoryx2::service::Service>::does_exist(
            &n,
            Config::global_config(),
            MessagingPattern::PublishSubscribe,
        )
        .unwrap_or(false)
    });
    exists && live_learner(port).is_some()
}

// ---------------------------------------------------------------------------------------------
// The actor's side.

/// What the learner watch found, shared with the backpressure handler.
#[derive(Default)]
struct LearnerWatch {
    alive: AtomicBool,
    /// Incremented whenever the learner's node changes (it restarted).
    generation: AtomicU64,
    closed: AtomicBool,
}

/// An actor's publisher on its learner's service. Lives on one thread (iceoryx2 ports are not
/// `Send`).
pub struct ShmSender {
    _node: Node<ipc::Service>,
    factory: PubSubFactory<ipc::Service, [u8], ()>,
    publisher: Publisher<ipc::Service, [u8], ()>,
    watch: Arc<LearnerWatch>,
    watcher: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
}

impl ShmSender {
    /// Opens the service of the learner on gRPC port `port` (fails with
    /// [`ShmError::NotFound`] when there is none) with a publisher whose samples start at
    /// `initial_frame_bytes` (larger frames grow the segment). `stop` makes a waiting send give up.
    pub fn open(port: u16, initial_frame_bytes: usize, stop: Arc<AtomicBool>) -> Result<Self, ShmError> {
        let service = service_name(port);
        if live_learner(port).is_none() {
            return Err(ShmError::NotFound { service });
        }
        let node = node(&format!("traffic-actor-{}", std::process::id()))?;
        let factory = open_service(&node, &service, None)?;
        let watch = Arc::new(LearnerWatch::default());
        watch.alive.store(true, Ordering::Relaxed);
        let (handler_watch, handler_stop) = (watch.clone(), stop.clone());
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(initial_frame_bytes.max(proto::shm::HEADER_BYTES))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if handler_stop.load(Ordering::Relaxed) || !handler_watch.alive.load(Ordering::Relaxed) {
                    return BackpressureAction::DiscardDataAndFail;
                }
                // The learner is behind: wait for it (spinning briefly first), never drop.
                if info.retries > 64 {
                    std::thread::sleep(Duration::from_micros(200));
                } else {
                    std::thread::yield_now();
                }
                BackpressureAction::Retry
            })
            .create()
            .map_err(iox("publisher"))?;
        let thread_watch = watch.clone();
        let watcher = std::thread::Builder::new()
            .name("shm-learner-watch".to_owned())
            .spawn(move || {
                let mut last = live_learner(port);
                while !thread_watch.closed.load(Ordering::Relaxed) {
                    std::thread::sleep(LEARNER_WATCH_PERIOD);
                    let now = live_learner(port);
                    thread_watch.alive.store(now.is_some(), Ordering::Relaxed);
                    if now.is_some() && now != last {
                        thread_watch.generation.fetch_add(1, Ordering::Relaxed);
                    }
                    if now.is_some() {
                        last = now;
                    }
                }
            })
            .map_err(ShmError::Thread)?;
        Ok(Self { _node: node, factory, publisher, watch, watcher: Some(watcher), stop })
    }

    /// Whether the learner lives and its subscriber is connected.
    pub fn learner_ready(&self) -> bool {
        self.watch.alive.load(Ordering::Relaxed) && self.factory.dynamic_config().number_of_subscribers() > 0
    }

    /// A number that changes when the learner restarts.
    pub fn learner_generation(&self) -> u64 {
        self.watch.generation.load(Ordering::Relaxed)
    }

    /// Publishes `chunk`, waiting while the learner's buffer is full. `Ok(true)`: delivered;
    /// `Ok(false)`: no subscriber received it (the learner went away).
    pub fn send(&self, chunk: &Chunk) -> Result<bool, ShmError> {
        with_frame_view(chunk, |view| {
            loop {
                let mut sample = self.publisher.loan_slice(proto::shm::encoded_len(view)).map_err(iox("loan"))?;
                proto::shm::encode(view, sample.payload_mut());
                if sample.send().map_err(iox("send"))? > 0 {
                    return Ok(true);
                }
                // Not delivered. iceoryx2 refuses to wait on a full buffer whose subscriber has
                // not attached to this publisher yet (it attaches on its next receive): when the
                // learner is there, wait and send again; nothing of the failed send was kept.
                if !self.learner_ready() || self.stop.load(Ordering::Relaxed) {
                    return Ok(false);
                }
                std::thread::sleep(Duration::from_micros(500));
            }
        })
    }

    /// Tells the learner this run ends (best effort: a learner that is gone sees the publisher
    /// leave instead).
    pub fn send_end_of_run(&self, run_id: u64) {
        let frame = proto::shm::end_of_run(run_id);
        match self.publisher.loan_slice(frame.len()) {
            Ok(mut sample) => {
                sample.payload_mut().copy_from_slice(&frame);
                let _ = sample.send();
            }
            Err(error) => tracing::debug!(?error, "no end-of-run frame"),
        }
    }
}

impl Drop for ShmSender {
    fn drop(&mut self) {
        self.watch.closed.store(true, Ordering::Relaxed);
        if let Some(watcher) = self.watcher.take() {
            let _ = watcher.join();
        }
    }
}

/// Bytes of `chunk`'s frame as it travels.
pub fn frame_len(chunk: &Chunk) -> usize {
    with_frame_view(chunk, proto::shm::encoded_len)
}

/// Bytes of the frame of a `steps`-step chunk of `agents` agents with `obs_dim` features (the
/// size actors preallocate).
pub fn frame_bytes(steps: usize, agents: usize, obs_dim: usize, actor_id_len: usize) -> usize {
    proto::shm::HEADER_BYTES
        + actor_id_len
        + steps * agents * (4 * obs_dim + 4 + 4 + 4 + 4 + 1)
        + steps * (4 + 1 + 1 + 8)
        + 2 * (8 + 4 * agents * obs_dim)
}
