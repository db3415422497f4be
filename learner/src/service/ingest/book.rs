//! The book: what came in (chunks, bytes, episodes, discards, stale drops) per transport and per
//! run, the newest batches, and the histograms; what the status RPC and `/metrics` report.

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use plumbing::metrics::{Exposition, Histogram};

use super::{EpisodeRef, Transport};

/// Entries kept in the status history lists.
pub const HISTORY: usize = 64;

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
