//! The learner's side of the same-host fast path: trajectory chunks over iceoryx2 shared memory.
//!
//! The service, its settings and the actors' sender are in [`plumbing::shm`], whose module
//! documentation describes the transport (lossless, one run per publisher, stale resources,
//! memory). Here one receiver thread reads every publisher's samples, decodes each frame into the
//! chunk gRPC would have delivered, validates it with the same function, and feeds one
//! [`Ingest::consume`] task per run, exactly as a gRPC stream does.

use std::collections::{HashMap, HashSet};
use std::time::Duration;
use std::time::Instant;

use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use plumbing::convert::{Chunk, ChunkError, chunk_from_frame};
use plumbing::shm::{
    LIVENESS_PERIOD, ShmError, cleanup_dead_nodes, iox, learner_node_name, node, open_service, service_name,
};
use policy::config::ModelConfig;
use proto::shm::Frame;
use tokio::sync::mpsc;

use crate::service::ingest::{ChunkSource, Ingest, SourceError, Transport};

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
