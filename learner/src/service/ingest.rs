//! Turning one actor stream's chunks into complete episodes, and the book of what came in.
//!
//! A stream's chunks are buffered until the chunk that ends the episode; only then does the
//! episode leave the stream for the batcher. A window-0 chunk while an episode is buffered
//! means the actor started over (SUMO restarted): the partial episode is discarded. A chunk
//! that does not continue the buffered episode (sent after a reconnect) is an orphan and is
//! dropped. When the stream ends, whatever is buffered is discarded. So **no step of an
//! incomplete episode ever enters a batch**.
//!
//! Every transport feeds the learner through one entry point: it implements [`ChunkSource`] for
//! one run's chunks (already converted to domain [`Chunk`]s) and hands it to
//! [`Ingest::consume`], which validates nothing itself but counts, assembles, applies the flow
//! control and discards partial episodes, the same for gRPC and for shared memory.

use std::collections::{BTreeMap, VecDeque};
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc, watch};

use plumbing::convert::{Chunk, ChunkError, append};
use plumbing::metrics::{Exposition, Histogram};
use policy::rollout::Trajectory;

/// The transports that deliver trajectory chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Transport {
    /// `PushTrajectories` streams (any host).
    Grpc,
    /// iceoryx2 shared memory (same host).
    Shm,
}

impl Transport {
    /// The name used in status and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Grpc => "grpc",
            Self::Shm => "shm",
        }
    }
}

/// Why a source could not give its next chunk.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The chunk arrived but is malformed (nothing of it is kept).
    #[error("malformed chunk: {0}")]
    Malformed(#[from] ChunkError),
    /// The transport broke (the peer went away mid-stream).
    #[error("the stream broke: {0}")]
    Broken(String),
}

/// One run's chunks, in order, as some transport delivers them. `Ok(None)` is the end of the
/// run's stream (the actor closed it, stopped, or died).
pub trait ChunkSource: Send {
    /// Which transport this is (for the counters only: the ingest does not branch on it).
    fn transport(&self) -> Transport;
    /// The next chunk and the bytes it travelled in; waits until one arrives.
    fn next_chunk(&mut self) -> impl Future<Output = Result<Option<(Chunk, usize)>, SourceError>> + Send;
}

/// Why the ingest of a run ended early.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// More runs are open than `max_streams` allows.
    #[error("too many trajectory streams are open")]
    TooManyStreams,
    /// The stop signal was set.
    #[error("the learner is shutting down")]
    ShuttingDown,
    /// The trainer's queue is closed.
    #[error("the trainer has stopped")]
    TrainerStopped,
    /// A chunk of another run arrived on this run's source.
    #[error("run_id changed within a stream (from {from} to {to}); open one stream per run")]
    RunChanged {
        /// The run the stream started with.
        from: u64,
        /// The run of the offending chunk.
        to: u64,
    },
    /// The source failed.
    #[error(transparent)]
    Source(#[from] SourceError),
}

/// What one run's ingest accepted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IngestSummary {
    /// Chunks accepted.
    pub chunks: u64,
    /// Complete episodes handed to the batcher.
    pub episodes: u64,
}

/// What every transport's runs share: the book, the bounded episode queue and the limits.
#[derive(Clone)]
pub struct Ingest {
    /// The status book.
    pub book: Arc<Mutex<Book>>,
    /// Complete episodes to the batcher (bounded: this is the flow control).
    pub episodes: mpsc::Sender<Episode>,
    /// Limits the runs open at once, over all transports.
    pub streams: Arc<Semaphore>,
    /// Set once to stop.
    pub stop: watch::Receiver<bool>,
    /// Longest episode accepted, steps.
    pub max_episode_steps: usize,
}

/// Marks a run disconnected and discards its partial episode however the run's ingest ends
/// (including when a gRPC handler is dropped because its connection died).
struct RunGuard {
    book: Arc<Mutex<Book>>,
    assembler: StreamAssembler,
    run_id: Option<u64>,
    transport: Transport,
}

impl Drop for RunGuard {
    fn drop(&mut self) {
        let mut book = lock(&self.book);
        if let Some(run) = self.run_id.and_then(|id| book.runs.get_mut(&id)) {
            run.connected = false;
            run.pending = None;
        }
        if let Some(partial) = self.assembler.discard() {
            book.discarded(partial);
        }
        tracing::info!(run_id = self.run_id, transport = self.transport.name(), "trajectory stream closed");
    }
}

/// Locks the book.
pub fn lock(book: &Mutex<Book>) -> std::sync::MutexGuard<'_, Book> {
    // A panic while holding the lock would already have failed the service.
    book.lock().expect("status lock poisoned")
}

impl Ingest {
    /// Takes a slot for a new run now, or fails with [`IngestError::TooManyStreams`].
    pub fn try_admit(&self) -> Result<OwnedSemaphorePermit, IngestError> {
        self.streams.clone().try_acquire_owned().map_err(|_| IngestError::TooManyStreams)
    }

    /// Waits for a slot for a new run (until stopped).
    pub async fn admit(&self) -> Result<OwnedSemaphorePermit, IngestError> {
        let mut stop = self.stop.clone();
        tokio::select! {
            _ = stop.wait_for(|s| *s) => Err(IngestError::ShuttingDown),
            permit = self.streams.clone().acquire_owned() => permit.map_err(|_| IngestError::ShuttingDown),
        }
    }

    /// Consumes one run's chunks until its source ends: counts them, assembles episodes, and
    /// hands each complete one to the batcher, waiting while the queue is full (so the source,
    /// and its actor, wait too). Whatever episode is incomplete when this returns is discarded.
    pub async fn consume(
        &self,
        mut source: impl ChunkSource,
        _permit: OwnedSemaphorePermit,
    ) -> Result<IngestSummary, IngestError> {
        let transport = source.transport();
        let mut stop = self.stop.clone();
        let mut guard =
            RunGuard { book: self.book.clone(), assembler: StreamAssembler::default(), run_id: None, transport };
        let mut summary = IngestSummary::default();
        loop {
            let next = tokio::select! {
                _ = stop.wait_for(|s| *s) => return Err(IngestError::ShuttingDown),
                next = source.next_chunk() => next,
            };
            let (chunk, wire_bytes) = match next {
                Ok(Some(delivered)) => delivered,
                Ok(None) => break,
                Err(error) => {
                    if matches!(error, SourceError::Malformed(_)) {
                        lock(&self.book).chunks_rejected += 1;
                        tracing::warn!(run_id = guard.run_id, transport = transport.name(), %error, "malformed chunk refused");
                    }
                    return Err(error.into());
                }
            };
            let run_id = chunk.header.run_id;
            if let Some(from) = guard.run_id.filter(|&id| id != run_id) {
                lock(&self.book).chunks_rejected += 1;
                return Err(IngestError::RunChanged { from, to: run_id });
            }
            let steps = chunk.trajectory.len();
            let actor_id = chunk.header.actor_id.clone();
            let mut discarded: Option<EpisodeRef> = None;
            let pushed = guard.assembler.push(chunk, self.max_episode_steps, &mut discarded);
            {
                let mut book = lock(&self.book);
                if guard.run_id.is_none() {
                    guard.run_id = Some(run_id);
                    tracing::info!(run_id, actor_id, transport = transport.name(), "trajectory stream opened");
                }
                book.chunks_accepted += 1;
                let counts = book.by_transport(transport);
                counts.chunks += 1;
                counts.bytes += wire_bytes as u64;
                book.steps_received += steps as u64;
                if let Some(partial) = discarded {
                    book.discarded(partial);
                }
                if matches!(pushed, Pushed::Orphan) {
                    book.orphan_chunks += 1;
                }
                if matches!(pushed, Pushed::Complete(_)) {
                    book.episodes_received += 1;
                }
                let run = book.runs.entry(run_id).or_default();
                run.actor_id = actor_id;
                run.connected = true;
                run.transport = transport.name();
                run.chunks += 1;
                run.pending = guard.assembler.pending();
                if matches!(pushed, Pushed::Complete(_)) {
                    run.episodes += 1;
                }
            }
            summary.chunks += 1;
            if let Pushed::Complete(episode) = pushed {
                summary.episodes += 1;
                // Waiting here stops reading the source: its transport makes the actor wait.
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => return Err(IngestError::ShuttingDown),
                    sent = self.episodes.send(*episode) => sent.map_err(|_| IngestError::TrainerStopped)?,
                }
            }
        }
        Ok(summary)
    }
}

/// Entries kept in the status history lists.
pub const HISTORY: usize = 64;

/// A complete episode of one run.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The run that produced it.
    pub run_id: u64,
    /// Its number within the run.
    pub episode_id: u64,
    /// The actor's name.
    pub actor_id: String,
    /// All its steps.
    pub trajectory: Trajectory,
}

/// One run and episode, with a step count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeRef {
    /// The run.
    pub run_id: u64,
    /// The episode within the run.
    pub episode_id: u64,
    /// Steps held.
    pub steps: usize,
}

/// What [`StreamAssembler::push`] did with a chunk.
#[derive(Debug)]
pub enum Pushed {
    /// The chunk completed an episode.
    Complete(Box<Episode>),
    /// The chunk was buffered.
    Buffered,
    /// The chunk did not continue the buffered episode and was dropped.
    Orphan,
}

/// The buffered episode of one stream.
#[derive(Debug)]
struct Pending {
    episode_id: u64,
    next_window: u32,
    trajectory: Trajectory,
}

/// Assembles one stream's chunks into episodes.
#[derive(Debug, Default)]
pub struct StreamAssembler {
    pending: Option<Pending>,
    run_id: u64,
    actor_id: String,
}

impl StreamAssembler {
    /// Takes the next chunk of the stream; `discarded` receives a partial episode it replaced.
    /// `max_steps` bounds an episode's length (a longer one is discarded as it grows).
    pub fn push(&mut self, chunk: Chunk, max_steps: usize, discarded: &mut Option<EpisodeRef>) -> Pushed {
        let Chunk { header, trajectory } = chunk;
        self.run_id = header.run_id;
        self.actor_id = header.actor_id;
        let continues = matches!(&self.pending,
            Some(p) if p.episode_id == header.episode_id && p.next_window == header.window_index);
        if header.window_index == 0 || !continues {
            *discarded = self.discard();
            if header.window_index != 0 {
                return Pushed::Orphan;
            }
            self.pending =
                Some(Pending { episode_id: header.episode_id, next_window: 0, trajectory: Trajectory::default() });
        }
        // Just set or checked above.
        let pending = self.pending.as_mut().expect("an episode is buffered");
        append(&mut pending.trajectory, trajectory);
        pending.next_window += 1;
        if pending.trajectory.len() > max_steps {
            *discarded = self.discard();
            return Pushed::Orphan;
        }
        if header.last_in_episode {
            // Buffered just above.
            let p = self.pending.take().expect("an episode is buffered");
            return Pushed::Complete(Box::new(Episode {
                run_id: self.run_id,
                episode_id: p.episode_id,
                actor_id: self.actor_id.clone(),
                trajectory: p.trajectory,
            }));
        }
        Pushed::Buffered
    }

    /// Drops the buffered episode, if any, and says which it was.
    pub fn discard(&mut self) -> Option<EpisodeRef> {
        self.pending.take().map(|p| EpisodeRef {
            run_id: self.run_id,
            episode_id: p.episode_id,
            steps: p.trajectory.len(),
        })
    }

    /// The buffered episode's id and steps.
    pub fn pending(&self) -> Option<(u64, usize)> {
        self.pending.as_ref().map(|p| (p.episode_id, p.trajectory.len()))
    }
}

/// Counters of one run.
#[derive(Debug, Clone, Default)]
pub struct RunBook {
    /// The actor's name.
    pub actor_id: String,
    /// A stream of the run is open.
    pub connected: bool,
    /// Chunks accepted.
    pub chunks: u64,
    /// Complete episodes.
    pub episodes: u64,
    /// The buffered episode and its steps.
    pub pending: Option<(u64, usize)>,
    /// The transport of its newest chunk ("grpc" or "shm").
    pub transport: &'static str,
}

/// The rollouts one update trained on.
#[derive(Debug, Clone)]
pub struct BatchBook {
    /// Policy version after the update.
    pub policy_version: u64,
    /// The episodes.
    pub episodes: Vec<EpisodeRef>,
    /// Samples dropped as stale.
    pub dropped_stale: u64,
    /// Mean summed team reward of the episodes.
    pub mean_episode_reward: f64,
    /// [`policy::rollout::RolloutBatch::digest`] of the batch.
    pub digest: u64,
}

/// Everything the status RPC reports; one per learner, behind a mutex.
#[derive(Debug)]
pub struct Book {
    /// When the learner started.
    pub started: Instant,
    /// Current policy version.
    pub policy_version: u64,
    /// Updates completed.
    pub updates: u64,
    /// Chunks accepted.
    pub chunks_accepted: u64,
    /// Chunks refused as malformed.
    pub chunks_rejected: u64,
    /// Chunks and bytes accepted over gRPC.
    pub grpc: TransportBook,
    /// Chunks and bytes accepted over shared memory.
    pub shm: TransportBook,
    /// The iceoryx2 service offered to same-host actors, when there is one.
    pub shm_service: Option<String>,
    /// Complete episodes received.
    pub episodes_received: u64,
    /// Partial episodes discarded.
    pub partial_episodes_discarded: u64,
    /// Orphan chunks dropped.
    pub orphan_chunks: u64,
    /// Stale samples dropped.
    pub dropped_stale_samples: u64,
    /// Steps of accepted chunks.
    pub steps_received: u64,
    /// Per run.
    pub runs: BTreeMap<u64, RunBook>,
    /// The newest batches.
    pub recent_batches: VecDeque<BatchBook>,
    /// The newest discarded partial episodes.
    pub discarded_partials: VecDeque<EpisodeRef>,
    /// Policy lag of the trained samples (agent-steps): the learner's version at the update
    /// minus the version that acted.
    pub policy_lag: Histogram,
    /// Wall time of each PPO update, seconds.
    pub update_seconds: Histogram,
    /// Episodes waiting in the batch being filled.
    pub batch_fill: usize,
    /// Full batches dropped untrained (`--ingest-only`).
    pub batches_dropped: u64,
}

/// Upper bounds of the policy-lag histogram, versions.
pub const POLICY_LAG_BUCKETS: [f64; 7] = [0.0, 1.0, 2.0, 3.0, 4.0, 8.0, 16.0];
/// Upper bounds of the update-time histogram, seconds.
pub const UPDATE_SECONDS_BUCKETS: [f64; 8] = [0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// What one transport delivered.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TransportBook {
    /// Chunks accepted.
    pub chunks: u64,
    /// Their bytes as they travelled (protobuf message or shared-memory frame).
    pub bytes: u64,
}

impl Book {
    /// An empty book at `policy_version` (non-zero after a resume).
    pub fn new(policy_version: u64, updates: u64) -> Self {
        Self {
            started: Instant::now(),
            policy_version,
            updates,
            chunks_accepted: 0,
            chunks_rejected: 0,
            grpc: TransportBook::default(),
            shm: TransportBook::default(),
            shm_service: None,
            episodes_received: 0,
            partial_episodes_discarded: 0,
            orphan_chunks: 0,
            dropped_stale_samples: 0,
            steps_received: 0,
            runs: BTreeMap::new(),
            recent_batches: VecDeque::new(),
            discarded_partials: VecDeque::new(),
            policy_lag: Histogram::new(&POLICY_LAG_BUCKETS),
            update_seconds: Histogram::new(&UPDATE_SECONDS_BUCKETS),
            batch_fill: 0,
            batches_dropped: 0,
        }
    }

    /// The counters of `transport`.
    pub fn by_transport(&mut self, transport: Transport) -> &mut TransportBook {
        match transport {
            Transport::Grpc => &mut self.grpc,
            Transport::Shm => &mut self.shm,
        }
    }

    /// Records a discarded partial episode.
    pub fn discarded(&mut self, episode: EpisodeRef) {
        self.partial_episodes_discarded += 1;
        push_bounded(&mut self.discarded_partials, episode);
        tracing::info!(
            run_id = episode.run_id,
            episode_id = episode.episode_id,
            steps = episode.steps,
            "partial episode discarded"
        );
    }

    /// Records a batch.
    pub fn batch(&mut self, batch: BatchBook) {
        push_bounded(&mut self.recent_batches, batch);
    }

    /// Writes the book's metrics (`learner_*`) on `page`.
    pub fn exposition(&self, page: &mut Exposition) {
        let elapsed = self.started.elapsed().as_secs_f64().max(1e-9);
        page.gauge("learner_policy_version", "Current policy version.", self.policy_version as f64);
        page.counter("learner_updates_total", "PPO updates completed.", self.updates as f64);
        page.counter("learner_env_steps_total", "Environment steps of accepted chunks.", self.steps_received as f64);
        page.gauge(
            "learner_env_steps_per_second",
            "Environment steps of accepted chunks per wall second since the learner started.",
            self.steps_received as f64 / elapsed,
        );
        let transports = [(Transport::Grpc, &self.grpc), (Transport::Shm, &self.shm)];
        let per = |f: fn(&TransportBook) -> u64| transports.map(|(t, b)| (t.name(), f(b) as f64));
        page.labelled(
            "learner_chunks_total",
            "counter",
            "Chunks accepted, per transport.",
            "transport",
            &per(|b| b.chunks),
        );
        page.labelled(
            "learner_chunk_bytes_total",
            "counter",
            "Bytes of accepted chunks as they travelled, per transport.",
            "transport",
            &per(|b| b.bytes),
        );
        page.counter("learner_chunks_rejected_total", "Chunks refused as malformed.", self.chunks_rejected as f64);
        page.counter(
            "learner_orphan_chunks_total",
            "Chunks dropped as not continuing an episode.",
            self.orphan_chunks as f64,
        );
        page.counter("learner_episodes_total", "Complete episodes received.", self.episodes_received as f64);
        page.counter(
            "learner_partial_episodes_discarded_total",
            "Partial episodes discarded (restarted or vanished runs).",
            self.partial_episodes_discarded as f64,
        );
        page.counter(
            "learner_dropped_stale_samples_total",
            "Agent-steps dropped as older than max_policy_lag.",
            self.dropped_stale_samples as f64,
        );
        page.gauge(
            "learner_connected_runs",
            "Actor runs with an open trajectory stream.",
            self.runs.values().filter(|r| r.connected).count() as f64,
        );
        page.gauge("learner_batch_fill_episodes", "Episodes in the batch being filled.", self.batch_fill as f64);
        page.counter(
            "learner_batches_dropped_total",
            "Full batches dropped untrained (--ingest-only).",
            self.batches_dropped as f64,
        );
        page.histogram(
            "learner_policy_lag",
            "Policy lag of trained agent-steps: learner version at the update minus the acting version.",
            &self.policy_lag,
        );
        page.histogram("learner_update_seconds", "Wall time of a PPO update.", &self.update_seconds);
    }
}

fn push_bounded<T>(list: &mut VecDeque<T>, item: T) {
    if list.len() == HISTORY {
        list.pop_front();
    }
    list.push_back(item);
}

#[cfg(test)]
mod tests {
    use super::*;
    use plumbing::convert::{Chunk, ChunkHeader};

    fn chunk(episode_id: u64, window_index: u32, last: bool) -> Chunk {
        let mut t = Trajectory::new(1, 2);
        t.observations = vec![0.0; 2];
        t.actions = vec![0];
        t.behaviour_log_probs = vec![0.0];
        t.values = vec![0.0];
        t.team_rewards = vec![0.0];
        t.terminated = vec![false];
        t.truncated = vec![last];
        t.can_act = vec![true];
        t.policy_versions = vec![0];
        Chunk {
            header: ChunkHeader { run_id: 1, episode_id, window_index, last_in_episode: last, ..Default::default() },
            trajectory: t,
        }
    }

    #[test]
    fn only_complete_episodes_leave_and_restarts_discard_partials() {
        let mut a = StreamAssembler::default();
        let mut d = None;
        assert!(matches!(a.push(chunk(0, 0, false), 100, &mut d), Pushed::Buffered));
        assert!(matches!(a.push(chunk(0, 1, false), 100, &mut d), Pushed::Buffered));
        // The actor restarted its episode: episode 0 is discarded.
        assert!(matches!(a.push(chunk(1, 0, false), 100, &mut d), Pushed::Buffered));
        assert_eq!(d.take(), Some(EpisodeRef { run_id: 1, episode_id: 0, steps: 2 }));
        match a.push(chunk(1, 1, true), 100, &mut d) {
            Pushed::Complete(e) => assert_eq!((e.episode_id, e.trajectory.len()), (1, 2)),
            other => panic!("expected a complete episode, got {other:?}"),
        }
        // A chunk from the middle of an episode never seen from its start is an orphan.
        assert!(matches!(a.push(chunk(2, 3, true), 100, &mut d), Pushed::Orphan));
        assert!(d.is_none());
        assert!(a.discard().is_none());
    }
}
