//! The `scheduler` binary's commands: `serve` (the gRPC service in any mode), `bench`, and `init` (an
//! untrained estimator checkpoint, e.g. to serve Dirichlet(1, …, 1) through frozen mode or to
//! fix a training run's starting weights).

use plumbing::events::{Address, CheckpointEvent, Event};
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use plumbing::auth::Token;

use crate::checkpoint;
use crate::config::{Action, FileConfig, ModeKind};
use crate::estimator::Estimator;
use crate::service::serve;

/// Hands out demand mixtures to actors (fixed, random, or chosen by the CB-WCE).
#[derive(Debug, Parser)]
#[command(name = "scheduler", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serves `Scheduler` (and health, reflection) until SIGINT/SIGTERM.
    Serve(Box<ServeArgs>),
    /// Writes an untrained estimator checkpoint to `--out` and prints its directory.
    Init(InitArgs),
    /// Times training iterations of the default (paper-sized) estimator on synthetic tuples and
    /// answers to single contexts; prints one JSON line.
    Bench {
        /// Iterations to time.
        #[arg(long, default_value_t = 10)]
        iterations: u64,
        /// Seed of the weights and the synthetic tuples.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

/// Options of `scheduler serve`; each overrides the `--config` file's field of the same name.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0: any free port; the chosen address is printed).
    #[arg(long, default_value = "127.0.0.1:50061")]
    pub listen: SocketAddr,
    /// TLS of the gRPC listener.
    #[command(flatten)]
    pub tls: plumbing::tls::ServerTlsArgs,
    /// A TOML file with `[scheduler]` and `[estimator]` tables (every field optional).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `scheduler.mode`.
    #[arg(long, value_enum)]
    pub mode: Option<ModeKind>,
    /// `scheduler.group`: fixed mode, this group (0–7) every window.
    #[arg(long, conflicts_with_all = ["mixture", "even"])]
    pub group: Option<usize>,
    /// `scheduler.mixture`: fixed mode, these 8 comma-separated weights every window.
    #[arg(long, value_delimiter = ',', conflicts_with = "even")]
    pub mixture: Option<Vec<f64>>,
    /// `scheduler.even`: fixed mode, the grid's even baseline demand (not a group mixture).
    #[arg(long)]
    pub even: bool,
    /// `scheduler.estimator`: frozen mode's checkpoint, or training's starting point.
    #[arg(long)]
    pub estimator: Option<PathBuf>,
    /// `scheduler.checkpoint_dir`: where training writes checkpoints and training.csv.
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Training mode: continue from the newest checkpoint in `--checkpoint-dir` when it holds
    /// one (in place of `--estimator`), else start as configured: what a restarted process,
    /// container or pod wants.
    #[arg(long, requires = "checkpoint_dir")]
    pub resume_latest: bool,
    /// `scheduler.action`: sample from π_ψ or take its mean.
    #[arg(long, value_enum)]
    pub action: Option<Action>,
    /// `scheduler.continue_training`: keep learning after the iterations (co-training).
    #[arg(long = "continue")]
    pub continue_training: bool,
    /// `scheduler.seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// `scheduler.decision_timeout_s`.
    #[arg(long)]
    pub decision_timeout_s: Option<f64>,
    /// `scheduler.even_share`: the share of windows given the even demand instead of the
    /// estimator's mixture (frozen and training modes).
    #[arg(long)]
    pub even_share: Option<f64>,
    /// `scheduler.held_share`: the share of episodes held on one training group, drawn by its
    /// hardness so far (frozen and training modes).
    #[arg(long)]
    pub held_share: Option<f64>,
    /// `scheduler.held_temperature`: the held draw's softmax temperature.
    #[arg(long)]
    pub held_temperature: Option<f64>,
    /// `estimator.iterations`.
    #[arg(long)]
    pub iterations: Option<u64>,
    /// `estimator.batch_tuples`.
    #[arg(long)]
    pub batch_tuples: Option<usize>,
    /// `estimator.epochs`.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// `estimator.minibatches`.
    #[arg(long)]
    pub minibatches: Option<usize>,
    /// `estimator.learning_rate`.
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// `estimator.entropy_coef`.
    #[arg(long)]
    pub entropy_coef: Option<f64>,
    /// `scheduler.metrics`: serve Prometheus metrics over HTTP on this address.
    #[arg(long)]
    pub metrics: Option<String>,
    /// `scheduler.tensorboard`: write TensorBoard scalars into this run folder.
    #[arg(long)]
    pub tensorboard: Option<PathBuf>,
    /// File holding the bearer token; without it the token is read from `LEARNER_TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

/// Options of `scheduler init`.
#[derive(Debug, Args)]
pub struct InitArgs {
    /// The checkpoint root to write.
    #[arg(long)]
    pub out: PathBuf,
    /// A TOML file with an `[estimator]` table.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the initial weights.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl ServeArgs {
    /// The file config (or defaults) with every given flag applied, validated.
    pub fn resolve(&self) -> anyhow::Result<FileConfig> {
        let mut config = match &self.config {
            Some(path) => FileConfig::load(path)?,
            None => FileConfig::default(),
        };
        let s = &mut config.scheduler;
        if let Some(mode) = self.mode {
            s.mode = mode;
        }
        if self.group.is_some() || self.mixture.is_some() || self.even {
            s.group = self.group;
            s.mixture = self.mixture.clone();
            s.even = self.even;
        }
        if let Some(path) = &self.estimator {
            s.estimator = Some(path.clone());
        }
        if let Some(path) = &self.checkpoint_dir {
            s.checkpoint_dir = Some(path.clone());
            if self.resume_latest && s.mode == ModeKind::Training && crate::checkpoint::resolve(path).is_ok() {
                s.estimator = Some(path.clone());
            }
        }
        if let Some(action) = self.action {
            s.action = action;
        }
        s.continue_training |= self.continue_training;
        if let Some(seed) = self.seed {
            s.seed = seed;
        }
        if let Some(share) = self.even_share {
            s.even_share = share;
        }
        if let Some(share) = self.held_share {
            s.held_share = share;
        }
        if let Some(t) = self.held_temperature {
            s.held_temperature = t;
        }
        if let Some(t) = self.decision_timeout_s {
            s.decision_timeout_s = t;
        }
        if let Some(dir) = &self.tensorboard {
            s.tensorboard = Some(dir.clone());
        }
        if let Some(addr) = &self.metrics {
            s.metrics = Some(addr.clone());
        }
        let e = &mut config.estimator;
        if let Some(n) = self.iterations {
            e.iterations = n;
        }
        if let Some(n) = self.batch_tuples {
            e.batch_tuples = n;
        }
        if let Some(n) = self.epochs {
            e.epochs = n;
        }
        if let Some(n) = self.minibatches {
            e.minibatches = n;
        }
        if let Some(x) = self.learning_rate {
            e.learning_rate = x;
        }
        if let Some(x) = self.entropy_coef {
            e.entropy_coef = x;
        }
        config.validate()?;
        Ok(config)
    }
}

/// Runs a command. `serve` stops on SIGINT/SIGTERM.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Init(args) => {
            let config = match &args.config {
                Some(path) => FileConfig::load(path)?.estimator,
                None => Default::default(),
            };
            let estimator = Estimator::new(config, args.seed)?;
            let dir = checkpoint::save(&args.out, &estimator)?;
            let line =
                Event::Checkpoint(CheckpointEvent { path: dir, policy_version: None, estimator_version: Some(0) });
            println!("{}", line.to_line());
            Ok(())
        }
        Command::Bench { iterations, seed } => {
            let line = bench(iterations, seed)?;
            println!("{line}");
            Ok(())
        }
        Command::Serve(args) => {
            let config = args.resolve()?;
            let token = Token::load(args.token_file.as_deref())?;
            let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::bind(args.listen).await?;
                let addr = listener.local_addr()?;
                let mode = Some(config.scheduler.mode.name().to_owned());
                println!("{}", Event::Listening(Address { addr: addr.to_string(), mode, run_id: None }).to_line());
                let (events_tx, mut events) = tokio::sync::mpsc::unbounded_channel::<String>();
                let printer = tokio::spawn(async move {
                    while let Some(line) = events.recv().await {
                        println!("{line}");
                    }
                });
                let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
                let shutdown = async move {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = terminate.recv() => {}
                    }
                };
                serve(listener, config, token, &args.tls, Some(events_tx), shutdown).await?;
                // The core (and so every event sender) is gone once `serve` returned.
                let _ = printer.await;
                Ok(())
            })
        }
    }
}

/// `scheduler bench`: mean wall time of one iteration (batch_tuples tuples, epochs × minibatches
/// Adam steps) and of one answer (forward pass and Dirichlet draw) with the default config.
fn bench(iterations: u64, seed: u64) -> anyhow::Result<serde_json::Value> {
    use std::time::Instant;
    let config = crate::config::EstimatorConfig::default();
    let mut estimator = Estimator::new(config.clone(), seed)?;
    let mut rng = policy::rng::Rng::seed_from_u64(seed ^ 0xBE7C);
    let context = |rng: &mut policy::rng::Rng| -> Vec<f32> {
        (0..config.context_dim).map(|i| if i % 2 == 0 { 14.0 } else { 130.0 } * rng.next_f64() as f32).collect()
    };
    let (mut answer_s, mut answers, mut iterate_s) = (0.0, 0u64, 0.0);
    for _ in 0..iterations.max(1) {
        loop {
            let s = context(&mut rng);
            let started = Instant::now();
            let draw = estimator.choose(&s, Action::Sample)?;
            answer_s += started.elapsed().as_secs_f64();
            answers += 1;
            let log_weights = draw.log_weights.iter().map(|&l| l as f32).collect();
            let tuple = crate::estimator::Tuple { context: s, log_weights, reward_s: 5000.0 * rng.next_f64() };
            if estimator.push(tuple) {
                break;
            }
        }
        let started = Instant::now();
        estimator.iterate()?;
        iterate_s += started.elapsed().as_secs_f64();
    }
    Ok(serde_json::json!({
        "bench": "cbwce",
        "batch_tuples": config.batch_tuples,
        "epochs": config.epochs,
        "minibatches": config.minibatches,
        "iterations": iterations.max(1),
        "iteration_ms": 1e3 * iterate_s / iterations.max(1) as f64,
        "answer_us": 1e6 * answer_s / answers as f64,
    }))
}
