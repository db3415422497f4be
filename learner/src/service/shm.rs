//! The same-host fast path: trajectory chunks over iceoryx2 shared memory.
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

use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Once};
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use proto::shm::Frame;
use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;

use crate::service::convert::{Chunk, ChunkError, chunk_from_frame, with_frame_view};
use crate::service::ingest::{ChunkSource, Ingest, SourceError, Transport};
use policy::config::ModelConfig;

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

fn iox<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ShmError {
    move |e| ShmError::Iceoryx { what, detail: format!("{e:?}") }
}

/// The iceoryx2 service of the learner listening on gRPC port `port`.
pub fn service_name(port: u16) -> String {
    format!("traffic/v1/learner-{port}/trajectories")
}

/// The node name of that learner (actors watch for it to tell whether the learner lives).
fn learner_node_name(port: u16) -> String {
    format!("traffic-learner-{port}")
}

/// iceoryx2 logs a warning on every start when no config file exists; keep only errors.
fn quiet_logs() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error));
}

/// A node that leaves SIGINT/SIGTERM to the process's own handler. Creating it removes the
/// resources of dead nodes (iceoryx2's default), which [`cleanup_dead_nodes`] repeats.
fn node(name: &str) -> Result<Node<ipc::Service>, ShmError> {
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
fn open_service(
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
// The learner's side.

/// Items handed from the receiver thread to a run's ingest task.
type RunItem = Result<(Chunk, usize), ChunkError>;

/// One run's chunks as they came out of shared memory.
struct ShmSource {
    rx: mpsc::Receiver<RunItem>,
}

impl ChunkSource for ShmSource {
    fn transport(&self) -> Transport {
        Transport::Shm
    }

    async fn next_chunk(&mut self) -> Result<Option<(Chunk, usize)>, SourceError> {
        match self.rx.recv().await {
            None => Ok(None),
            Some(Err(error)) => Err(SourceError::Malformed(error)),
            Some(Ok(delivered)) => Ok(Some(delivered)),
        }
    }
}

/// The learner's subscriber: a thread that reads samples and feeds one ingest task per run.
pub struct ShmReceiver {
    thread: Option<std::thread::JoinHandle<()>>,
    /// The service name actors open.
    pub service: String,
}

impl ShmReceiver {
    /// Creates the service for gRPC port `port` (removing dead nodes' resources first) and
    /// starts the receiver thread; it stops when `ingest.stop` is set.
    pub fn start(
        port: u16,
        ingest: Ingest,
        model: ModelConfig,
        runtime: tokio::runtime::Handle,
        max_runs: usize,
    ) -> Result<Self, ShmError> {
        let service = service_name(port);
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let name = service.clone();
        let thread = std::thread::Builder::new().name("shm-ingest".to_owned()).spawn(move || {
            let set_up = (|| {
                let node = node(&learner_node_name(port))?;
                let factory = open_service(&node, &name, Some(max_runs))?;
                let subscriber = factory.subscriber_builder().create().map_err(iox("subscriber"))?;
                Ok::<_, ShmError>((node, factory, subscriber))
            })();
            match set_up {
                Ok((node, factory, subscriber)) => {
                    let _ = ready_tx.send(Ok(()));
                    let mut receiver =
                        Receiving { node, factory, subscriber, ingest, model, runtime, runs: HashMap::new() };
                    receiver.run();
                }
                Err(error) => {
                    let _ = ready_tx.send(Err(error));
                }
            }
        })?;
        match ready_rx.recv() {
            Ok(Ok(())) => {
                tracing::info!(service, "shared-memory trajectories offered");
                Ok(Self { thread: Some(thread), service })
            }
            Ok(Err(error)) => {
                let _ = thread.join();
                Err(error)
            }
            Err(_) => Err(ShmError::Thread(std::io::Error::other("the receiver thread died while starting"))),
        }
    }

    /// Waits for the receiver thread (after the stop signal).
    pub fn join(mut self) {
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// One open run: where its chunks go and which publisher sends them.
struct Run {
    tx: mpsc::Sender<RunItem>,
    publisher: UniquePublisherId,
}

struct Receiving {
    node: Node<ipc::Service>,
    factory: PubSubFactory<ipc::Service, [u8], ()>,
    subscriber: Subscriber<ipc::Service, [u8], ()>,
    ingest: Ingest,
    model: ModelConfig,
    runtime: tokio::runtime::Handle,
    runs: HashMap<u64, Run>,
}

impl Receiving {
    /// The stop signal is set, or its sender is gone (the server ended).
    fn stopped(&self) -> bool {
        *self.ingest.stop.borrow() || self.ingest.stop.has_changed().is_err()
    }

    fn run(&mut self) {
        let mut idle = 0u32;
        let mut last_check = Instant::now();
        while !self.stopped() {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    idle = 0;
                    let origin = sample.origin();
                    let payload = sample.payload();
                    let frame_bytes = payload.len();
                    // Read in place and copied once, straight into the domain chunk.
                    let frame = proto::shm::decode(payload).map(|frame| match frame {
                        Frame::EndOfRun { run_id } => Err(run_id),
                        Frame::Chunk(raw) => {
                            Ok((raw.run_id, chunk_from_frame(&raw, &self.model).map(|c| (c, frame_bytes))))
                        }
                    });
                    let run_hint = payload.get(8..16).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
                    // The sample's slot goes back to the publisher before the ingest waits.
                    drop(sample);
                    match frame {
                        Ok(Err(run_id)) => {
                            if self.runs.remove(&run_id).is_some() {
                                tracing::info!(run_id, "shared-memory run ended by its actor");
                            }
                        }
                        Ok(Ok((run_id, item))) => self.route(run_id, item, origin),
                        Err(error) => match run_hint {
                            Some(run_id) => self.route(run_id, Err(ChunkError::Frame(error)), origin),
                            None => {
                                self.ingest.book.lock().expect("status lock poisoned").chunks_rejected += 1;
                                tracing::warn!(%error, "unreadable shared-memory frame refused");
                            }
                        },
                    }
                }
                Ok(None) => {
                    idle = idle.saturating_add(1);
                    // Poll fast while traffic flows, slowly when idle (~0.1 s of fast polling).
                    std::thread::sleep(if idle < 2_000 { Duration::from_micros(20) } else { Duration::from_millis(1) });
                }
                Err(error) => {
                    tracing::warn!(?error, "shared-memory receive failed");
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
            if last_check.elapsed() >= LIVENESS_PERIOD {
                last_check = Instant::now();
                self.drop_gone_runs();
            }
        }
        // Dropping the senders ends every run's ingest (they also see the stop signal).
        self.runs.clear();
    }

    /// Hands `item` to its run's ingest task (waiting while that run waits on the batcher's
    /// queue: the publishers wait meanwhile), opening the run first when it is new or its
    /// previous ingest ended (a malformed chunk ends it, as it ends a gRPC stream).
    fn route(&mut self, run_id: u64, mut item: RunItem, origin: UniquePublisherId) {
        loop {
            if self.runs.get(&run_id).is_none_or(|r| r.tx.is_closed()) {
                let Some(run) = self.open_run(origin) else { return };
                self.runs.insert(run_id, run);
            }
            let run = self.runs.get(&run_id).expect("inserted above");
            match run.tx.blocking_send(item) {
                Ok(()) => return,
                Err(mpsc::error::SendError(back)) => {
                    self.runs.remove(&run_id);
                    if self.stopped() {
                        return;
                    }
                    item = back;
                }
            }
        }
    }

    fn open_run(&self, publisher: UniquePublisherId) -> Option<Run> {
        let ingest = self.ingest.clone();
        // Runs beyond `max_streams` wait for a slot (the publishers wait meanwhile, nothing drops).
        let permit = self.runtime.block_on(ingest.admit()).ok()?;
        let (tx, rx) = mpsc::channel(1);
        let source = ShmSource { rx };
        self.runtime.spawn(async move {
            match ingest.consume(source, permit).await {
                Ok(summary) => tracing::info!(chunks = summary.chunks, "shared-memory run closed"),
                Err(error) => tracing::warn!(%error, "shared-memory run refused"),
            }
        });
        Some(Run { tx, publisher })
    }

    /// Ends the runs whose publisher left the service (after removing dead nodes, so a killed
    /// actor's publisher leaves too) or whose ingest ended.
    fn drop_gone_runs(&mut self) {
        cleanup_dead_nodes(&self.node);
        let mut live = HashSet::new();
        self.factory.dynamic_config().list_publishers(|p| {
            live.insert(p.publisher_id);
            CallbackProgression::Continue
        });
        self.runs.retain(|run_id, run| {
            let keep = live.contains(&run.publisher) && !run.tx.is_closed();
            if !keep {
                tracing::info!(run_id, "shared-memory run gone (publisher left or died)");
            }
            keep
        });
    }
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
