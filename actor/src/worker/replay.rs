//! `actor replay`: a synthetic actor without SUMO. It loads chunks recorded by
//! `actor train-worker --record FILE` and pushes them to the learner as fast as its flow control
//! lets them through, from `runs` concurrent runs, each on its own connection with its own run
//! id, looping over the recorded episodes with new episode ids. Every step is stamped with the
//! newest policy version the learner published when it is sent, as if it had just been
//! simulated, and every episode waits for `AdmitEpisode` as a real actor's does (unless
//! `--no-admission`): what is still dropped as stale went stale inside the learner. This measures how many actors one learner keeps
//! up with (`deploy/bench-ingest.sh`).
//!
//! The recording ([`crate::worker::recording`]) holds the chunks as they went over the wire. Only
//! whole episodes are replayed (from a window-0 chunk to the chunk that ends its episode).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use plumbing::auth::Token;
use plumbing::tls::{ClientTlsArgs, TlsError};
use prost::Message;
use proto::v1;
use serde::Serialize;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use crate::worker::clients::trainer_client;
use crate::worker::recording::{RecordedEpisode, RecordingError, load_recording};

/// Settings of a replay.
#[derive(Debug, Clone)]
pub struct ReplayConfig {
    /// The learner's URL.
    pub learner: String,
    /// The bearer token.
    pub token: Token,
    /// TLS towards the learner.
    pub tls: ClientTlsArgs,
    /// The recording.
    pub chunks: PathBuf,
    /// Concurrent runs (synthetic actors).
    pub runs: usize,
    /// How long to push, wall seconds.
    pub seconds: f64,
    /// Prefix of the runs' actor ids (`<prefix>-<i>`).
    pub actor_id: String,
    /// Ask `AdmitEpisode` before every episode, as a real actor does (false: push regardless,
    /// as actors did before admission).
    pub admission: bool,
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording cannot be used.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The learner's endpoint cannot be built.
    #[error(transparent)]
    Endpoint(#[from] TlsError),
    /// The runtime could not start.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// What one replay did, printed as a JSON line.
#[derive(Debug, Serialize)]
pub struct ReplayReport {
    event: &'static str,
    runs: usize,
    wall_s: f64,
    /// Chunks the learner took.
    chunks: u64,
    /// Their environment steps.
    env_steps: u64,
    env_steps_per_s: f64,
    /// Bytes of those chunks as protobuf messages.
    bytes: u64,
    mib_per_s: f64,
    /// Complete episodes pushed.
    episodes: u64,
    /// Share of the runs' time spent waiting for the learner to take a chunk (flow control):
    /// near 0, the learner keeps up; near 1, it is the bottleneck.
    blocked_share: f64,
    /// Share of the runs' time spent waiting for an episode's admission.
    admission_share: f64,
    /// Whether the runs asked for admission.
    admission: bool,
    /// Policy versions published while replaying.
    policy_versions: u64,
    /// Streams that ended with an error status.
    failed_streams: u64,
    /// Streams still held by the learner 5 s after the stop (their last episode waiting for
    /// the learner's queue); the learner discards their partial episodes.
    abandoned_streams: u64,
    /// Agents per step in the recording.
    num_agents: u32,
}

/// Counters shared by the runs.
#[derive(Default)]
struct Totals {
    chunks: AtomicU64,
    steps: AtomicU64,
    bytes: AtomicU64,
    episodes: AtomicU64,
    blocked_ns: AtomicU64,
    admission_ns: AtomicU64,
    failed: AtomicU64,
    abandoned: AtomicU64,
}

/// Replays the recording from `config.runs` runs for `config.seconds`, then returns the totals.
pub fn run(config: ReplayConfig) -> Result<ReplayReport, ReplayError> {
    let episodes = Arc::new(load_recording(&config.chunks)?);
    let steps_in_recording: usize = episodes.iter().flatten().map(chunk_steps).sum();
    tracing::info!(episodes = episodes.len(), steps = steps_in_recording, "recording loaded");
    let endpoint = plumbing::tls::endpoint(&config.learner, &config.tls)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let totals = Arc::new(Totals::default());
    let version = Arc::new(AtomicU64::new(0));
    let first_version = Arc::new(AtomicU64::new(u64::MAX));
    let (stop_tx, stop_rx) = watch::channel(false);
    let wall_s = runtime.block_on(async {
        // One policy watch for all runs: they stamp the newest version on what they push.
        let watcher = tokio::spawn(follow_versions(
            endpoint.connect_lazy(),
            config.token.clone(),
            version.clone(),
            first_version.clone(),
            stop_rx.clone(),
        ));
        let started = Instant::now();
        let mut runs = Vec::new();
        for i in 0..config.runs {
            // A connection per run, as separate actors would have.
            let channel = endpoint.connect_lazy();
            let run = Run {
                channel,
                token: config.token.clone(),
                actor_id: format!("{}-{i}", config.actor_id),
                run_id: super::new_run_id() ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                episodes: episodes.clone(),
                offset: i,
                version: version.clone(),
                totals: totals.clone(),
                admission: config.admission,
            };
            runs.push(tokio::spawn(run.push(stop_rx.clone())));
        }
        tokio::time::sleep(Duration::from_secs_f64(config.seconds)).await;
        let _ = stop_tx.send(true);
        let wall_s = started.elapsed().as_secs_f64();
        for run in runs {
            let _ = run.await;
        }
        let _ = watcher.await;
        wall_s
    });
    let load = |x: &AtomicU64| x.load(Ordering::Relaxed);
    let first = load(&first_version);
    let policy_versions = if first == u64::MAX { 0 } else { load(&version) - first };
    Ok(ReplayReport {
        event: "replay",
        runs: config.runs,
        wall_s,
        chunks: load(&totals.chunks),
        env_steps: load(&totals.steps),
        env_steps_per_s: load(&totals.steps) as f64 / wall_s,
        bytes: load(&totals.bytes),
        mib_per_s: load(&totals.bytes) as f64 / wall_s / (1024.0 * 1024.0),
        episodes: load(&totals.episodes),
        blocked_share: load(&totals.blocked_ns) as f64 / 1e9 / (wall_s * config.runs as f64),
        admission_share: load(&totals.admission_ns) as f64 / 1e9 / (wall_s * config.runs as f64),
        admission: config.admission,
        policy_versions,
        failed_streams: load(&totals.failed),
        abandoned_streams: load(&totals.abandoned),
        num_agents: episodes[0][0].num_agents,
    })
}

/// Steps of a wire chunk.
fn chunk_steps(chunk: &v1::TrajectoryChunk) -> usize {
    chunk.team_rewards.len()
}

/// Keeps `version` at the learner's newest policy version until stopped.
async fn follow_versions(
    channel: tonic::transport::Channel,
    token: Token,
    version: Arc<AtomicU64>,
    first: Arc<AtomicU64>,
    mut stop: watch::Receiver<bool>,
) {
    let mut client = trainer_client(channel, token);
    let request = v1::WatchPolicyRequest { actor_id: "replay".to_owned() };
    let opened = tokio::select! {
        _ = stop.wait_for(|s| *s) => return,
        opened = client.watch_policy(request) => opened,
    };
    let Ok(response) = opened else {
        tracing::warn!("cannot watch policies; replayed steps keep version 0");
        return;
    };
    let mut stream = response.into_inner();
    loop {
        tokio::select! {
            _ = stop.wait_for(|s| *s) => return,
            message = stream.message() => match message {
                Ok(Some(snapshot)) => {
                    let _ = first.compare_exchange(u64::MAX, snapshot.version, Ordering::Relaxed, Ordering::Relaxed);
                    version.store(snapshot.version, Ordering::Relaxed);
                }
                _ => return,
            },
        }
    }
}

/// One synthetic actor.
struct Run {
    channel: tonic::transport::Channel,
    token: Token,
    actor_id: String,
    run_id: u64,
    episodes: Arc<Vec<RecordedEpisode>>,
    /// Which recorded episode this run starts with (runs differ).
    offset: usize,
    version: Arc<AtomicU64>,
    totals: Arc<Totals>,
    admission: bool,
}

impl Run {
    /// Pushes episodes on one stream until stopped; a partial episode at the stop is discarded
    /// by the learner, as for a real actor.
    async fn push(self, mut stop: watch::Receiver<bool>) {
        let mut client = trainer_client(self.channel.clone(), self.token.clone());
        let mut admission = self.admission.then(|| client.clone());
        let (tx, rx) = mpsc::channel::<v1::TrajectoryChunk>(1);
        let call = tokio::spawn(async move { client.push_trajectories(ReceiverStream::new(rx)).await });
        'episodes: for episode_id in 0u64.. {
            if let Some(admitter) = &mut admission {
                let request =
                    v1::AdmitEpisodeRequest { run_id: self.run_id, episode_id, actor_id: self.actor_id.clone() };
                let waiting = Instant::now();
                let reply = tokio::select! {
                    _ = stop.wait_for(|s| *s) => break 'episodes,
                    reply = admitter.admit_episode(request) => reply,
                };
                self.totals.admission_ns.fetch_add(waiting.elapsed().as_nanos() as u64, Ordering::Relaxed);
                if let Err(status) = reply {
                    tracing::warn!(run_id = self.run_id, code = ?status.code(), message = status.message(), "admission refused; pushing without it");
                    admission = None;
                }
            }
            let recorded = &self.episodes[(self.offset + episode_id as usize) % self.episodes.len()];
            for chunk in recorded {
                let mut chunk = chunk.clone();
                chunk.actor_id.clone_from(&self.actor_id);
                chunk.run_id = self.run_id;
                chunk.episode_id = episode_id;
                let version = self.version.load(Ordering::Relaxed);
                chunk.policy_versions.iter_mut().for_each(|v| *v = version);
                let (steps, bytes) = (chunk_steps(&chunk) as u64, chunk.encoded_len() as u64);
                let waiting = Instant::now();
                let sent = tokio::select! {
                    _ = stop.wait_for(|s| *s) => break 'episodes,
                    sent = tx.send(chunk) => sent,
                };
                self.totals.blocked_ns.fetch_add(waiting.elapsed().as_nanos() as u64, Ordering::Relaxed);
                if sent.is_err() {
                    self.totals.failed.fetch_add(1, Ordering::Relaxed);
                    break 'episodes;
                }
                self.totals.chunks.fetch_add(1, Ordering::Relaxed);
                self.totals.steps.fetch_add(steps, Ordering::Relaxed);
                self.totals.bytes.fetch_add(bytes, Ordering::Relaxed);
            }
            self.totals.episodes.fetch_add(1, Ordering::Relaxed);
        }
        drop(tx);
        match tokio::time::timeout(Duration::from_secs(5), call).await {
            Ok(Ok(Ok(_))) => {}
            Ok(Ok(Err(status))) => {
                tracing::warn!(run_id = self.run_id, code = ?status.code(), message = status.message(), "stream failed");
                self.totals.failed.fetch_add(1, Ordering::Relaxed);
            }
            Ok(Err(_)) => {
                self.totals.failed.fetch_add(1, Ordering::Relaxed);
            }
            Err(_) => {
                self.totals.abandoned.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}
