//! The `learner serve-train` and `learner serve` commands: parse settings, build or resume the
//! learner, bind, print the address as a JSON line, and serve until the stop flag is set.

use plumbing::events::{Address, Event};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Args;

use crate::checkpoint;
use crate::error::{CheckpointError, ConfigError, LearnerError};
use crate::ppo::PpoLearner;
use crate::service::config::ServeTrainConfig;
use crate::service::{Endpoints, Mode, ServiceError, serve};
use plumbing::auth::Token;
use plumbing::shm::TransportChoice;
use plumbing::tls::ServerTlsArgs;
use policy::inference::Policy;

/// Options of `learner serve-train`.
#[derive(Debug, Args)]
pub struct ServeTrainArgs {
    /// Address to listen on (port 0: any free port; the chosen address is printed).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// A TOML file with `[service]`, `[model]` and `[ppo]` tables (all optional).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides `service.rollouts_per_update`.
    #[arg(long)]
    pub rollouts: Option<usize>,
    /// Overrides `service.checkpoint_every`.
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Overrides `service.seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Where checkpoints go (periodic, on request, and on shutdown).
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Continue from this checkpoint (root or directory) with its saved configuration.
    #[arg(long, conflicts_with = "init")]
    pub resume: Option<PathBuf>,
    /// Start from this checkpoint's weights, optimizer state, RNG and version count, but with this
    /// run's configuration (`--config` and the flags; the model's shape must match): how DR-MARL
    /// fine-tunes the baseline.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Continue from the newest checkpoint in `--checkpoint-dir` when it holds one, else start
    /// anew: what a restarted container or pod wants.
    #[arg(long, requires = "checkpoint_dir", conflicts_with = "resume")]
    pub resume_latest: bool,
    /// File holding the bearer token; without it the token is read from `LEARNER_TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// How trajectories may arrive: `auto` offers gRPC and same-host shared memory (iceoryx2),
    /// `grpc` only gRPC, `shm` only shared memory (gRPC pushes are refused).
    #[arg(long, value_enum, default_value_t = TransportChoice::Auto)]
    pub transport: TransportChoice,
    /// Benchmark the ingest alone: count and drop every full batch instead of training on it
    /// (`deploy/bench-ingest.sh`). The policy never changes.
    #[arg(long)]
    pub ingest_only: bool,
    /// Train up to this policy version, then take no more batches: episodes that arrive after it
    /// are counted and dropped, and the final checkpoint holds exactly this version. How a
    /// pipeline stage ends at its budget whatever the stop's timing.
    #[arg(long)]
    pub until_version: Option<u64>,
    /// Write TensorBoard scalars of every update into this run folder (`tensorboard --logdir`
    /// on it or its parent); a resumed run appends without repeating steps.
    #[arg(long)]
    pub tensorboard: Option<PathBuf>,
    /// The network options shared with `learner serve`.
    #[command(flatten)]
    pub net: NetArgs,
}

/// The TLS and metrics options of both commands.
#[derive(Debug, Clone, Default, Args)]
pub struct NetArgs {
    /// TLS of the gRPC listener.
    #[command(flatten)]
    pub tls: ServerTlsArgs,
    /// Serve Prometheus metrics over plain HTTP on this address (e.g. `0.0.0.0:9100`).
    #[arg(long)]
    pub metrics: Option<String>,
    /// A scenario description (`actor describe`, `actor network describe`) for `Describe`;
    /// repeat for actors on several scenarios.
    #[arg(long)]
    pub describe: Vec<PathBuf>,
}

/// Options of `learner serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// The checkpoint (root or directory) whose policy is served.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// File holding the bearer token; without it the token is read from `LEARNER_TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// TLS and metrics.
    #[command(flatten)]
    pub net: NetArgs,
}

/// Errors of the commands.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The service failed.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// The learner library failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// No usable token.
    #[error(transparent)]
    Token(#[from] plumbing::auth::TokenError),
    /// The runtime or the socket could not be set up.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// A `--describe` file cannot be used.
    #[error("--describe {0}")]
    Describe(#[from] plumbing::describe::DescribeError),
    /// The `--tensorboard` folder cannot be written.
    #[error("--tensorboard {0}")]
    Tensorboard(#[from] plumbing::tensorboard::TensorboardError),
}

/// `learner serve-train`.
pub fn serve_train(args: ServeTrainArgs, stop: &AtomicBool) -> Result<(), RunError> {
    let token = Token::load(args.token_file.as_deref())?;
    let resume = match (&args.resume, &args.checkpoint_dir) {
        (Some(path), _) => Some(path.clone()),
        (None, Some(dir)) if args.resume_latest && policy::checkpoint::resolve(dir).is_ok() => Some(dir.clone()),
        (None, Some(dir)) if args.resume_latest => {
            tracing::info!(dir = %dir.display(), "no checkpoint to resume from yet; starting anew");
            None
        }
        (None, _) => None,
    };
    let (config, learner) = match &resume {
        Some(path) => {
            let files = checkpoint::read_files(path)?;
            let config: ServeTrainConfig = toml::from_str(&files.config_toml)
                .map_err(|source| ConfigError::Parse { path: files.path.join("config.toml"), source })
                .map_err(LearnerError::from)?;
            let learner = checkpoint::load_learner(&files.path, config.model.clone(), config.ppo.clone())?;
            tracing::info!(path = %files.path.display(), version = learner.counters().policy_version, "resumed");
            (config, learner)
        }
        None => {
            let mut config = match &args.config {
                Some(path) => {
                    let text = std::fs::read_to_string(path)
                        .map_err(|source| CheckpointError::Io { path: path.clone(), source })
                        .map_err(LearnerError::from)?;
                    toml::from_str(&text)
                        .map_err(|source| ConfigError::Parse { path: path.clone(), source })
                        .map_err(LearnerError::from)?
                }
                None => ServeTrainConfig::default(),
            };
            if let Some(n) = args.rollouts {
                config.service.rollouts_per_update = n;
            }
            if let Some(n) = args.checkpoint_every {
                config.service.checkpoint_every = n;
            }
            if let Some(seed) = args.seed {
                config.service.seed = seed;
            }
            config.validate().map_err(LearnerError::from)?;
            let learner = match &args.init {
                Some(path) => {
                    let (saved, _) = load_checkpoint_policy(path)?;
                    if saved.model != config.model {
                        return Err(LearnerError::from(ConfigError::Invalid {
                            field: "model",
                            reason: format!("differs from the model of the --init checkpoint {}", path.display()),
                        })
                        .into());
                    }
                    let files = checkpoint::read_files(path)?;
                    let mut learner = checkpoint::load_learner(&files.path, config.model.clone(), config.ppo.clone())?;
                    // The anchor is the policy this run fine-tunes, not the one the checkpoint
                    // itself may have been anchored to. With `ppo.anchor_coef` 0 it only
                    // measures how far fine-tuning moves (`anchor_kl` in the update stats).
                    learner.anchor_to_current();
                    tracing::info!(path = %files.path.display(), version = learner.counters().policy_version, anchor_coef = config.ppo.anchor_coef, "initialised");
                    learner
                }
                None => PpoLearner::new(config.model.clone(), config.ppo.clone(), config.service.seed)?,
            };
            (config, learner)
        }
    };
    tracing::info!(
        bytes = config.memory_bound_bytes(9),
        "trajectory memory bound for 9 agents (open streams + queue + batch, each at most max_episode_steps)"
    );
    if args.ingest_only {
        tracing::warn!("--ingest-only: batches are dropped, nothing is trained");
    }
    let tensorboard = args.tensorboard.as_deref().map(plumbing::tensorboard::EventWriter::open).transpose()?;
    if let Some(writer) = &tensorboard {
        tracing::info!(dir = %args.tensorboard.as_deref().unwrap_or(std::path::Path::new("")).display(), resumed_after = ?writer.resumed_after(), "TensorBoard scalars");
    }
    let mode = Mode::Train {
        learner: Box::new(learner),
        checkpoint_dir: args.checkpoint_dir.clone(),
        ingest_only: args.ingest_only,
        until_version: args.until_version,
        tensorboard,
    };
    run_server(args.listen, config, mode, token, args.transport, args.net, stop)
}

/// `learner serve`.
pub fn serve_checkpoint(args: ServeArgs, stop: &AtomicBool) -> Result<(), RunError> {
    let token = Token::load(args.token_file.as_deref())?;
    let (config, policy) = load_checkpoint_policy(&args.checkpoint)?;
    let mode = Mode::Serve { policy: Box::new(policy) };
    run_server(args.listen, config, mode, token, TransportChoice::Grpc, args.net, stop)
}

/// The policy of a checkpoint (its root, which follows `LATEST`, or one `update-*` directory),
/// with the configuration it was trained with: what `learner serve`, the actors' frozen-policy
/// mode and the evaluation run.
pub fn load_checkpoint_policy(path: &std::path::Path) -> Result<(ServeTrainConfig, Policy), LearnerError> {
    let files = checkpoint::read_files(path)?;
    let config: ServeTrainConfig = toml::from_str(&files.config_toml)
        .map_err(|source| ConfigError::Parse { path: files.path.join("config.toml"), source })
        .map_err(LearnerError::from)?;
    let learner = checkpoint::load_learner(&files.path, config.model.clone(), config.ppo.clone())?;
    let policy: Policy = learner.policy();
    Ok((config, policy))
}

fn run_server(
    listen: SocketAddr,
    config: ServeTrainConfig,
    mode: Mode,
    token: Token,
    transport: TransportChoice,
    net: NetArgs,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(listen).await?;
        let addr = listener.local_addr()?;
        let metrics = plumbing::metrics::bind(net.metrics.as_deref()).await?;
        if let Some(bound) = metrics.as_ref().map(|m| m.local_addr()).transpose()? {
            println!("{}", Event::Metrics(Address::of(bound)).to_line());
        }
        println!("{}", Event::Listening(Address::of(addr)).to_line());
        let descriptions = net
            .describe
            .iter()
            .map(|path| plumbing::describe::ScenarioDescription::load(path))
            .collect::<Result<Vec<_>, _>>()?;
        let endpoints = Endpoints { token, transport, tls: net.tls, metrics, descriptions };
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        // The trainer's lines are printed here: the caller holds stdout's lock on this thread.
        let (events_tx, mut events) = tokio::sync::mpsc::unbounded_channel();
        let server = tokio::spawn(serve(listener, config, mode, endpoints, Some(events_tx), async move {
            let _ = stop_rx.await;
        }));
        let mut stop_tx = Some(stop_tx);
        let mut poll = tokio::time::interval(Duration::from_millis(50));
        loop {
            tokio::select! {
                event = events.recv() => match event {
                    Some(text) => println!("{text}"),
                    None => break,
                },
                _ = poll.tick() => {
                    if stop.load(Ordering::Relaxed)
                        && let Some(tx) = stop_tx.take()
                    {
                        let _ = tx.send(());
                    }
                }
            }
        }
        server.await.map_err(|e| std::io::Error::other(e.to_string()))??;
        Ok(())
    })
}
