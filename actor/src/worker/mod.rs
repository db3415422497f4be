//! `actor train-worker`: one SUMO, the current policy, trajectories streamed to the learner.
//!
//! - [`clients`]: the gRPC clients with the token and the size limits.
//! - [`episode`]: the environment thread (synchronous): episodes of `horizon` steps with the
//!   learner's inference `Policy` (stochastic), chunked every `chunk_steps`, truncated at the
//!   horizon with the final observation; SUMO restarted (partial episode abandoned) when it fails.
//! - [`host`]: names and seeds of identical replicas, from the host name.
//! - [`link`]: the async side: `PushTrajectories` and `WatchPolicy` with reconnection and backoff.
//! - [`net_episode`]: the environment thread on a scenario from files (a RESCO scenario, a
//!   user's net): one trajectory step per decision, the phase-competition policy's layout.
//! - [`mixtures`]: window reports to the scheduler and its mixtures back (`--scheduler`), with
//!   retries and backoff while it is unreachable (the environment waits).
//! - [`recording`]: the file of chunks `--record` writes and `actor replay` reads.
//! - [`replay`]: `actor replay`, the synthetic actor: recorded chunks pushed from many runs
//!   without SUMO (the learner-ingest benchmark).
//! - [`shm_link`]: the same-host alternative to `PushTrajectories`: chunks published on the
//!   learner's iceoryx2 service (policies still come over `WatchPolicy`); [`shm_link::choose`]
//!   picks the transport.
//!
//! With `--frozen-policy DIR` the worker connects to no learner: it loads the policy of a learner
//! checkpoint once, runs episodes with it (sampled actions) and streams nothing; this is how the
//! CB-WCE is trained against a frozen baseline.
//!
//! The two sides talk over channels only: a bounded chunk queue (the environment waits when the
//! learner is behind) and a `watch` of the newest policy snapshot (swapped in between decisions).
//! Stop: SIGINT/SIGTERM set one flag and one `watch`; the environment thread closes SUMO, the
//! link closes its streams, and [`run`] returns the counters.

pub mod clients;
pub mod episode;
pub mod host;
pub mod link;
pub mod mixtures;
pub mod net_episode;
pub mod recording;
pub mod replay;
pub mod shm_link;

use plumbing::events::{Address, Event, PolicyEvent, Started, WorkerReport};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime};

use plumbing::auth::Token;
use serde::Serialize;
use tokio::sync::{mpsc, watch};

use crate::env::World;
use crate::worker::episode::{DemandSource, EnvThread, PolicyFeed};

/// Settings of one worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The learner's URL, e.g. `http://127.0.0.1:50051`.
    pub learner: String,
    /// The bearer token of the learner's `Trainer` service.
    pub token: Token,
    /// Stable name of this actor, for logs.
    pub actor_id: String,
    /// Episode length, simulated seconds (steps).
    pub horizon: usize,
    /// Steps per trajectory chunk (the 600 s window by default).
    pub chunk_steps: usize,
    /// Seed of SUMO, the demand and the action sampling.
    pub seed: u64,
    /// The scheduler's URL; none: the even baseline demand, no warm-up.
    pub scheduler: Option<String>,
    /// How long a window boundary waits for the scheduler's reply before the window runs on
    /// the demand it has (wall seconds).
    pub scheduler_patience_s: f64,
    /// Window length, simulated seconds (a report at every multiple).
    pub window_s: usize,
    /// Warm-up before each episode with a scheduler, simulated seconds (not in the trajectory).
    pub warmup_s: usize,
    /// The demand SUMO starts with and the warm-up runs under, with a scheduler.
    pub warmup_demand: WarmupDemand,
    /// Run max-pressure beside the policy and send its action at every step (`expert_actions`),
    /// for behaviour cloning.
    pub expert: bool,
    /// With `expert`: episodes that start while the policy's version is below this are
    /// demonstrations (max-pressure's decisions are applied and sent as such).
    pub demonstrate_until_version: u64,
    /// The folder holding `group-0.csv` … `group-8.csv`.
    pub scenarios_dir: PathBuf,
    /// A learner checkpoint (root or directory) whose policy is used instead of the learner's;
    /// then nothing is streamed and `learner` is not contacted.
    pub frozen_policy: Option<PathBuf>,
    /// How chunks travel: gRPC, shared memory, or shared memory when the learner is on this
    /// host and offers it.
    pub transport: plumbing::shm::TransportChoice,
    /// Lockstep with a fresh learner updating every this many episodes: episode e runs wholly
    /// with policy version e / lockstep, waiting for it (reproducible runs; one actor).
    pub lockstep: Option<u64>,
    /// TLS towards the learner and the scheduler (used with `https://` URLs).
    pub tls: plumbing::tls::ClientTlsArgs,
    /// Where to serve Prometheus metrics, if anywhere.
    pub metrics: Option<String>,
    /// A file every chunk sent over gRPC is appended to, as it went over the wire.
    pub record: Option<PathBuf>,
}

/// The command-line options of a worker (`actor train-worker`, `actor network train-worker`).
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// The learner's URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// File holding the bearer token; without it the token is read from `LEARNER_TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Name of this actor in the learner's logs (default: <host name>-<pid>, or actor-<pid>).
    #[arg(long)]
    pub actor_id: Option<String>,
    /// Episode length, simulated seconds.
    #[arg(long, default_value_t = 900)]
    pub horizon: usize,
    /// Steps per trajectory chunk (the 600 s window).
    #[arg(long, default_value_t = 600)]
    pub chunk_steps: usize,
    /// A seed, or `host` to derive it from the host name (replicas of one container spec
    /// then run different episodes).
    #[arg(long, default_value = "1")]
    pub seed: host::SeedChoice,
    /// Stop after this many complete episodes (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// The scheduler's URL: each episode warms up under a random mixture, then asks it for
    /// every window's demand. Without it: the even baseline demand, no warm-up.
    #[arg(long)]
    pub scheduler: Option<String>,
    /// Wall seconds a window boundary waits for the scheduler; past it the window runs on the
    /// demand it has, the report stays in flight (retried), and the actor reports again once
    /// the scheduler is back.
    #[arg(long, default_value_t = 5.0)]
    pub scheduler_patience_s: f64,
    /// Window length, simulated seconds (one scheduler report per window).
    #[arg(long, default_value_t = 600)]
    pub window_s: usize,
    /// Warm-up before each episode (with --scheduler), simulated seconds; not in the trajectory.
    #[arg(long, default_value_t = 300)]
    pub warmup_s: usize,
    /// The demand SUMO starts with and the warm-up runs under (with --scheduler).
    #[arg(long, value_enum, default_value_t = WarmupDemand::RandomMixture)]
    pub warmup_demand: WarmupDemand,
    /// Run max-pressure beside the policy and send its action at every step, for behaviour
    /// cloning (`ppo.bc_coef`).
    #[arg(long)]
    pub expert: bool,
    /// With --expert: episodes that start while the policy version is below N are
    /// demonstrations, driven by max-pressure.
    #[arg(long, default_value_t = 0, requires = "expert")]
    pub demonstrate_until_version: u64,
    /// The folder of the demand groups `group-0.csv` … `group-8.csv`.
    #[arg(long, default_value = "configs/scenarios")]
    pub scenarios: PathBuf,
    /// Run this learner checkpoint's policy (root or directory) instead of the learner's: no
    /// learner connection, nothing streamed.
    #[arg(long)]
    pub frozen_policy: Option<PathBuf>,
    /// How chunks travel: `auto` (shared memory when the learner is on this host and offers
    /// it), `grpc`, or `shm`. Policies always come over gRPC.
    #[arg(long, value_enum, default_value_t = plumbing::shm::TransportChoice::Auto)]
    pub transport: plumbing::shm::TransportChoice,
    /// Reproducible lockstep with a fresh learner that updates every N episodes: episode e
    /// runs wholly with policy version e / N (waits for it). For one actor.
    #[arg(long)]
    pub lockstep: Option<u64>,
    /// TLS towards the learner and the scheduler (with `https://` URLs).
    #[command(flatten)]
    pub tls: plumbing::tls::ClientTlsArgs,
    /// Serve Prometheus metrics over plain HTTP on this address (e.g. `0.0.0.0:9101`).
    #[arg(long)]
    pub metrics: Option<String>,
    /// Also write every chunk sent, as it goes over the wire, to this file (for `actor
    /// replay`; gRPC transport only).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

impl WorkerArgs {
    /// The worker's settings and the episode count to stop after, checked.
    pub fn into_config(self) -> anyhow::Result<(WorkerConfig, Option<u64>)> {
        anyhow::ensure!(self.horizon > 0 && self.chunk_steps > 0, "--horizon and --chunk-steps must be positive");
        anyhow::ensure!(self.window_s > 0, "--window-s must be positive");
        anyhow::ensure!(
            self.scheduler_patience_s.is_finite() && self.scheduler_patience_s > 0.0,
            "--scheduler-patience-s must be a positive number of seconds"
        );
        anyhow::ensure!(self.lockstep != Some(0), "--lockstep must be positive");
        let token = plumbing::auth::Token::load(self.token_file.as_deref())?;
        let actor_id = self.actor_id.unwrap_or_else(|| match host::host_name() {
            Ok(host) => format!("{host}-{}", std::process::id()),
            Err(_) => format!("actor-{}", std::process::id()),
        });
        let config = WorkerConfig {
            learner: self.learner,
            token,
            actor_id,
            horizon: self.horizon,
            chunk_steps: self.chunk_steps,
            seed: self.seed.resolve()?,
            scheduler: self.scheduler,
            scheduler_patience_s: self.scheduler_patience_s,
            window_s: self.window_s,
            warmup_s: self.warmup_s,
            warmup_demand: self.warmup_demand,
            expert: self.expert,
            demonstrate_until_version: self.demonstrate_until_version,
            scenarios_dir: self.scenarios,
            frozen_policy: self.frozen_policy,
            transport: self.transport,
            lockstep: self.lockstep,
            tls: self.tls,
            metrics: self.metrics,
            record: self.record,
        };
        Ok((config, self.episodes))
    }
}

/// The demand of the warm-up (and of SUMO's first second) before the scheduler's first window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum WarmupDemand {
    /// A random mixture of groups 0–7 (Dirichlet(1, …, 1)), drawn per episode.
    #[default]
    RandomMixture,
    /// The grid's even baseline demand (the paper's baseline stage).
    Baseline,
}

/// Counters shared by the two sides.
#[derive(Debug, Default)]
pub struct WorkerCounters {
    /// Environment steps taken.
    pub steps: AtomicU64,
    /// Chunks handed to the link.
    pub chunks: AtomicU64,
    /// Chunks and bytes delivered over gRPC.
    pub grpc_sent: SentCounters,
    /// Chunks and bytes delivered over shared memory.
    pub shm_sent: SentCounters,
    /// Wall time the environment waited for the link to take a chunk (flow control), ns.
    pub chunk_wait_ns: AtomicU64,
    /// Wall time the environment waited for the learner to admit an episode, ns.
    pub admission_wait_ns: AtomicU64,
    /// Complete episodes.
    pub episodes: AtomicU64,
    /// Episodes abandoned because SUMO failed.
    pub partial_episodes: AtomicU64,
    /// SUMO restarts.
    pub sumo_restarts: AtomicU64,
    /// Chunks not sent because the stream broke inside their episode.
    pub skipped_chunks: AtomicU64,
    /// Trajectory stream reconnections.
    pub reconnects: AtomicU64,
    /// Version of the policy in use.
    pub policy_version: AtomicU64,
    /// Reports answered by the scheduler.
    pub scheduler_reports: AtomicU64,
    /// Report attempts retried because the scheduler was unreachable.
    pub scheduler_retries: AtomicU64,
    /// Windows that ran on the demand they had because the scheduler had not answered.
    pub scheduler_unanswered: AtomicU64,
    /// Replies that came after their window had passed (discarded).
    pub scheduler_late_replies: AtomicU64,
}

/// What one transport delivered.
#[derive(Debug, Default)]
pub struct SentCounters {
    /// Chunks handed to the transport.
    pub chunks: AtomicU64,
    /// Their bytes as they travel (protobuf message or shared-memory frame).
    pub bytes: AtomicU64,
}

impl SentCounters {
    /// Counts one chunk of `bytes`.
    pub fn add(&self, bytes: usize) {
        self.chunks.fetch_add(1, Ordering::Relaxed);
        self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }
}

impl WorkerCounters {
    /// The counters in the Prometheus text format (`actor_*`); `started` is the worker's start.
    pub fn exposition(&self, started: Instant) -> String {
        let load = |x: &AtomicU64| x.load(Ordering::Relaxed) as f64;
        let mut page = plumbing::metrics::Exposition::new();
        page.counter("actor_env_steps_total", "Environment steps (simulated seconds) taken.", load(&self.steps));
        page.gauge(
            "actor_env_steps_per_second",
            "Environment steps per wall second since the worker started.",
            load(&self.steps) / started.elapsed().as_secs_f64().max(1e-9),
        );
        page.counter("actor_episodes_total", "Complete episodes.", load(&self.episodes));
        page.counter("actor_chunks_total", "Chunks handed to the link.", load(&self.chunks));
        let sent = [("grpc", &self.grpc_sent), ("shm", &self.shm_sent)];
        let chunks = sent.map(|(name, s)| (name, load(&s.chunks)));
        let bytes = sent.map(|(name, s)| (name, load(&s.bytes)));
        page.labelled("actor_chunks_sent_total", "counter", "Chunks delivered, per transport.", "transport", &chunks);
        page.labelled(
            "actor_chunk_bytes_sent_total",
            "counter",
            "Bytes delivered, per transport.",
            "transport",
            &bytes,
        );
        page.counter(
            "actor_chunk_wait_seconds_total",
            "Wall time the environment waited for the link to take a chunk (learner behind).",
            load(&self.chunk_wait_ns) / 1e9,
        );
        page.counter(
            "actor_admission_wait_seconds_total",
            "Wall time the environment waited for the learner to admit an episode (learner behind).",
            load(&self.admission_wait_ns) / 1e9,
        );
        page.counter(
            "actor_skipped_chunks_total",
            "Chunks not sent because their stream broke.",
            load(&self.skipped_chunks),
        );
        page.counter("actor_reconnects_total", "Trajectory stream reconnections.", load(&self.reconnects));
        page.counter("actor_sumo_restarts_total", "SUMO restarts.", load(&self.sumo_restarts));
        page.counter(
            "actor_partial_episodes_total",
            "Episodes abandoned because SUMO failed.",
            load(&self.partial_episodes),
        );
        page.gauge("actor_policy_version", "Version of the policy in use.", load(&self.policy_version));
        page.counter(
            "actor_scheduler_reports_total",
            "Window reports answered by the scheduler.",
            load(&self.scheduler_reports),
        );
        page.counter(
            "actor_scheduler_retries_total",
            "Window reports retried because the scheduler was unreachable.",
            load(&self.scheduler_retries),
        );
        page.counter(
            "actor_scheduler_unanswered_total",
            "Windows that kept their demand because the scheduler had not answered in time.",
            load(&self.scheduler_unanswered),
        );
        page.counter(
            "actor_scheduler_late_replies_total",
            "Scheduler replies that came after their window had passed (discarded).",
            load(&self.scheduler_late_replies),
        );
        page.finish()
    }
}

/// Errors that end the worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The learner or scheduler address is not a usable endpoint.
    #[error(transparent)]
    Address(#[from] plumbing::tls::TlsError),
    /// Threads or the runtime could not start.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The recording file cannot be created, or cannot be used with this transport.
    #[error("--record {path}: {message}")]
    Record {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// The transport asked for cannot be used with this learner address.
    #[error(transparent)]
    Transport(#[from] shm_link::ChooseError),
    /// The environment thread panicked.
    #[error("the environment thread panicked")]
    EnvPanicked,
    /// The frozen policy's checkpoint cannot be loaded.
    #[error("frozen policy: {0}")]
    FrozenPolicy(#[from] policy::PolicyError),
    /// The demand groups cannot be loaded.
    #[error("demand groups: {0}")]
    Scenarios(#[from] crate::scenarios::ScenarioError),
    /// An option this scenario cannot run with.
    #[error("{0}")]
    Unsupported(String),
}

/// The policy of a learner checkpoint (a root with LATEST or a checkpoint directory).
pub fn load_frozen_policy(path: &std::path::Path) -> Result<policy::inference::Policy, policy::PolicyError> {
    policy::checkpoint::load_policy(path)
}

/// A run id drawn anew at every start (time and process id, mixed).
pub fn new_run_id() -> u64 {
    let nanos = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    episode::mix(nanos, u64::from(std::process::id()))
}

/// Prints one JSON line on stdout.
pub fn emit<T: Serialize>(value: &T) {
    if let Ok(text) = serde_json::to_string(value) {
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        // A closed stdout must not stop the worker.
        let _ = writeln!(out, "{text}");
        let _ = out.flush();
    }
}

/// What a worker simulates.
pub enum Scenario {
    /// The paper's grid.
    Grid(Arc<World>),
    /// A scenario from files: its world, the reward's weights, the simulated seconds per chunk
    /// and, for the scheduler's mixtures, its demand groups (the world then loads only their
    /// vehicle types).
    Net {
        world: Arc<crate::netenv::NetWorld>,
        reward: crate::config::RewardConfig,
        chunk_seconds: u32,
        groups: Option<Arc<crate::route_groups::RouteGroups>>,
    },
}

/// Runs the worker until SIGINT/SIGTERM (or `stop_after_episodes` episodes, when set).
pub fn run(
    scenario: Scenario,
    config: WorkerConfig,
    stop_after_episodes: Option<u64>,
) -> Result<WorkerReport, WorkerError> {
    if let Scenario::Net { groups, .. } = &scenario {
        match (config.scheduler.is_some(), groups.is_some()) {
            (true, false) => {
                return Err(WorkerError::Unsupported(
                    "--scheduler on a scenario from files mixes its demand groups: give --groups DIR \
                     (written by `actor network derive`)"
                        .into(),
                ));
            }
            (false, true) => {
                return Err(WorkerError::Unsupported(
                    "--groups: the demand groups are mixed by the scheduler's windows: give --scheduler URL".into(),
                ));
            }
            _ => {}
        }
        if config.transport == plumbing::shm::TransportChoice::Shm {
            return Err(WorkerError::Unsupported(
                "--transport shm: a scenario from files streams over gRPC only (use auto or grpc)".into(),
            ));
        }
        if config.record.is_some() {
            return Err(WorkerError::Unsupported("--record: not available for a scenario from files".into()));
        }
    }
    let started = Instant::now();
    let run_id = new_run_id();
    emit(&Event::Started(Started { run_id, actor_id: config.actor_id.clone(), pid: std::process::id() }));
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let counters = Arc::new(WorkerCounters::default());
    let stop_flag = Arc::new(AtomicBool::new(false));
    let (stop_tx, stop_rx) = watch::channel(false);
    let (policy_tx, policy_rx) = watch::channel(None);
    let (chunk_tx, chunk_rx) = mpsc::channel(2);

    let channel =
        runtime.block_on(async { plumbing::tls::endpoint(&config.learner, &config.tls).map(|e| e.connect_lazy()) })?;
    let metrics = runtime.block_on(plumbing::metrics::bind(config.metrics.as_deref()))?;
    if let Some(bound) = metrics.as_ref().map(|m| m.local_addr()).transpose()? {
        emit(&Event::Metrics(Address { addr: bound.to_string(), mode: None, run_id: Some(run_id) }));
    }
    let frozen = match &config.frozen_policy {
        Some(path) => {
            let policy = load_frozen_policy(path)?;
            counters.policy_version.store(policy.version(), Ordering::Relaxed);
            emit(&Event::Policy(PolicyEvent { run_id, version: policy.version(), frozen: true }));
            Some(policy)
        }
        None => None,
    };
    // The grid's demand (for a scenario from files, always the baseline: unused) and a scenario
    // from files' own.
    let mut net_demand = net_episode::NetDemand::RouteFiles;
    let (demand, mixture_requests) = match (&config.scheduler, &scenario) {
        (Some(url), Scenario::Grid(world)) => {
            let groups = crate::scenarios::ScenarioSet::load(&config.scenarios_dir, &world.network.grid)?;
            let channel =
                runtime.block_on(async { plumbing::tls::endpoint(url, &config.tls).map(|e| e.connect_lazy()) })?;
            let patience = Duration::from_secs_f64(config.scheduler_patience_s);
            let (client, requests) = mixtures::channel(patience, counters.clone());
            (DemandSource::Scheduler { client, groups: Arc::new(groups) }, Some((channel, requests)))
        }
        (Some(url), Scenario::Net { groups: Some(groups), .. }) => {
            let channel =
                runtime.block_on(async { plumbing::tls::endpoint(url, &config.tls).map(|e| e.connect_lazy()) })?;
            let patience = Duration::from_secs_f64(config.scheduler_patience_s);
            let (client, requests) = mixtures::channel(patience, counters.clone());
            net_demand = net_episode::NetDemand::Scheduler { client, groups: groups.clone() };
            (DemandSource::Baseline, Some((channel, requests)))
        }
        _ => (DemandSource::Baseline, None),
    };
    let streams = frozen.is_none();
    // Chosen before anything starts: a forced transport that cannot work is an error at once.
    let chosen = match &scenario {
        Scenario::Grid(_) if streams => shm_link::choose(config.transport, &config.learner)?,
        _ => shm_link::Chosen::Grpc,
    };
    let world_sizes = match &scenario {
        Scenario::Grid(world) => shm_link::Sizes { agents: world.intersections(), obs_dim: world.observation_dim() },
        Scenario::Net { world, .. } => shm_link::Sizes { agents: world.lights.len(), obs_dim: 0 },
    };
    let record = match (&config.record, &chosen) {
        (None, _) => None,
        (Some(path), shm_link::Chosen::Grpc) if streams => Some(
            std::fs::File::create(path)
                .map(std::io::BufWriter::new)
                .map_err(|e| WorkerError::Record { path: path.clone(), message: e.to_string() })?,
        ),
        (Some(path), _) => {
            let message = "recording needs chunks streamed over gRPC (--transport grpc, no --frozen-policy)";
            return Err(WorkerError::Record { path: path.clone(), message: message.to_owned() });
        }
    };
    let admission = streams.then(|| link::AdmissionClient {
        runtime: runtime.handle().clone(),
        channel: channel.clone(),
        token: config.token.clone(),
        run_id,
        actor_id: config.actor_id.clone(),
        stop: stop_rx.clone(),
        counters: counters.clone(),
        supported: true,
    });
    let feed = PolicyFeed { policies: policy_rx, run_id, stop: stop_flag.clone(), counters: counters.clone() };
    let chunks = streams.then_some(chunk_tx);
    let env = match scenario {
        Scenario::Grid(world) => {
            let env_thread = EnvThread {
                world,
                config: config.clone(),
                run_id,
                admission,
                feed,
                chunks,
                frozen,
                demand,
                stop: stop_flag.clone(),
                counters: counters.clone(),
            };
            std::thread::Builder::new().name("env".to_owned()).spawn(move || env_thread.run())?
        }
        Scenario::Net { world, reward, chunk_seconds, .. } => {
            let env_thread = net_episode::NetEnvThread {
                world,
                reward,
                config: config.clone(),
                chunk_seconds,
                run_id,
                feed,
                admission,
                chunks,
                frozen,
                stop: stop_flag.clone(),
                counters: counters.clone(),
                trips_dir: tempfile::tempdir()?,
                demand: net_demand,
            };
            std::thread::Builder::new().name("env".to_owned()).spawn(move || env_thread.run())?
        }
    };

    runtime.block_on(async {
        let mut tasks = Vec::new();
        if let Some(listener) = metrics {
            let counters = counters.clone();
            let render = move || counters.exposition(started);
            tasks.push(tokio::spawn(plumbing::metrics::serve_metrics(listener, render, stop_rx.clone())));
        }
        if streams {
            tasks.push(tokio::spawn(link::watch_policies(
                channel.clone(),
                config.token.clone(),
                config.actor_id.clone(),
                policy_tx,
                stop_rx.clone(),
            )));
            match chosen {
                shm_link::Chosen::Grpc => tasks.push(tokio::spawn(link::push_chunks(
                    channel,
                    config.token.clone(),
                    chunk_rx,
                    counters.clone(),
                    record,
                    stop_rx.clone(),
                ))),
                shm_link::Chosen::Shm { port } => {
                    let link = shm_link::ShmLink {
                        port,
                        frame_bytes: shm_link::frame_bytes_for(&world_sizes, &config),
                        run_id,
                        counters: counters.clone(),
                        stop: stop_flag.clone(),
                    };
                    let thread =
                        std::thread::Builder::new().name("shm-link".to_owned()).spawn(move || link.run(chunk_rx))?;
                    tasks.push(tokio::task::spawn_blocking(move || {
                        let _ = thread.join();
                    }));
                }
            }
        }
        if let Some((channel, requests)) = mixture_requests {
            tasks.push(tokio::spawn(mixtures::serve_requests(
                channel,
                config.token.clone(),
                requests,
                counters.clone(),
                stop_rx.clone(),
            )));
        }
        let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let mut tick = tokio::time::interval(std::time::Duration::from_millis(100));
        loop {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => break,
                _ = terminate.recv() => break,
                _ = tick.tick() => {
                    let done = stop_after_episodes.is_some_and(|n| counters.episodes.load(Ordering::Relaxed) >= n);
                    if done || env.is_finished() {
                        break;
                    }
                }
            }
        }
        tracing::info!("worker stopping");
        stop_flag.store(true, Ordering::Relaxed);
        let _ = stop_tx.send(true);
        for task in tasks {
            let _ = task.await;
        }
        Ok::<(), std::io::Error>(())
    })?;
    env.join().map_err(|_| WorkerError::EnvPanicked)?;
    let c = &counters;
    let load = |x: &AtomicU64| x.load(Ordering::Relaxed);
    let wall_s = started.elapsed().as_secs_f64();
    Ok(WorkerReport {
        run_id,
        actor_id: config.actor_id,
        wall_s,
        steps: load(&c.steps),
        steps_per_s: load(&c.steps) as f64 / wall_s,
        chunks: load(&c.chunks),
        episodes: load(&c.episodes),
        partial_episodes: load(&c.partial_episodes),
        sumo_restarts: load(&c.sumo_restarts),
        skipped_chunks: load(&c.skipped_chunks),
        admission_wait_s: load(&c.admission_wait_ns) as f64 / 1e9,
        reconnects: load(&c.reconnects),
        policy_version: load(&c.policy_version),
        scheduler_reports: load(&c.scheduler_reports),
        scheduler_retries: load(&c.scheduler_retries),
        scheduler_unanswered: load(&c.scheduler_unanswered),
        scheduler_late_replies: load(&c.scheduler_late_replies),
    })
}
