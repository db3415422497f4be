//! The `learner` binary's commands. `main` parses a [`Cli`] and calls [`run`].

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use clap::{Args, Parser, Subcommand};

use crate::bench::{self, BenchSizes};
use crate::cartpole::{self, CartpoleConfig, CartpoleRun, RunControl};
use crate::error::LearnerError;
use policy::config::CriticInput;

/// The PPO learner.
#[derive(Debug, Parser)]
#[command(name = "learner", version, about)]
pub struct Cli {
    /// What to run.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train PPO on CartPole-v1 (or several carts per environment) and print a JSON report line.
    Cartpole(CartpoleArgs),
    /// Time a PPO update on a paper-sized batch and batch-9 inference; print JSON lines.
    Bench(BenchArgs),
    /// Serve the gRPC learner: accept actors' trajectories, train PPO, publish each policy.
    ServeTrain(crate::service::run::ServeTrainArgs),
    /// Serve a checkpoint's policy over gRPC (`Act`, status) without training.
    Serve(crate::service::run::ServeArgs),
    /// A 600-step × 9-agent chunk into the ingest over gRPC and over shared memory: throughput
    /// and latency, JSON lines.
    BenchTransport(crate::service::bench_transport::TransportBenchArgs),
}

/// Options of `learner cartpole`.
#[derive(Debug, Args)]
pub struct CartpoleArgs {
    /// Environment steps to train for, summed over environments.
    #[arg(long, default_value_t = 500_000)]
    pub steps: u64,
    /// Seed of the run.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Carts (agents) per environment; 1 is CartPole-v1.
    #[arg(long, default_value_t = 1)]
    pub agents_per_env: usize,
    /// Critic input.
    #[arg(long, value_enum, default_value_t = CriticInput::Centralized)]
    pub critic: CriticInput,
    /// A TOML file with the full run config (`CartpoleConfig`); overrides the flags above.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue the run checkpointed in this directory; its saved config is used as is.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Where to write checkpoints (every `--checkpoint-every` updates and at the end).
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Checkpoint every this many updates (0: only at the end). Ignored with `--resume`, which
    /// keeps the saved setting.
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: u64,
    /// Stop, with a checkpoint, once this many updates in total have completed.
    #[arg(long)]
    pub stop_after_updates: Option<u64>,
    /// Log diagnostics every this many updates (0: never).
    #[arg(long, default_value_t = 50)]
    pub log_every: u64,
}

/// Options of `learner bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Rollouts per update.
    #[arg(long, default_value_t = 10)]
    pub rollouts: usize,
    /// Steps per rollout.
    #[arg(long, default_value_t = 900)]
    pub steps: usize,
    /// Agents per step.
    #[arg(long, default_value_t = 9)]
    pub agents: usize,
    /// Updates to time.
    #[arg(long, default_value_t = 2)]
    pub updates: usize,
    /// Inference calls to time per mode.
    #[arg(long, default_value_t = 20_000)]
    pub inference_calls: usize,
    /// Minibatches per epoch to time the update with, one set of lines each (the traffic
    /// configs use 32; CleanRL's default is 4).
    #[arg(long, value_delimiter = ',', default_value = "32,8,4")]
    pub minibatches: Vec<usize>,
    /// Threads of the manual gradient engine, one set of lines each (default: 1 up to the
    /// cores present).
    #[arg(long, value_delimiter = ',')]
    pub threads: Vec<usize>,
    /// Gradient engines to time (`manual`, `autodiff`).
    #[arg(long, value_delimiter = ',', default_value = "manual,autodiff")]
    pub gradients: Vec<crate::config::GradientEngine>,
}

/// Runs a parsed command, writing its JSON lines to stdout (logs go to stderr).
///
/// Training stops after the current update, with a checkpoint, once `stop` is set.
pub fn run(cli: Cli, stop: &AtomicBool) -> Result<(), LearnerError> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match cli.command {
        Command::Cartpole(args) => {
            let run = match (&args.resume, &args.config) {
                (Some(dir), _) => CartpoleRun::resume(dir)?,
                (None, Some(path)) => {
                    let text = std::fs::read_to_string(path)
                        .map_err(|source| crate::error::CheckpointError::Io { path: path.clone(), source })?;
                    let config: CartpoleConfig = toml::from_str(&text)
                        .map_err(|source| crate::error::ConfigError::Parse { path: path.clone(), source })?;
                    CartpoleRun::new(config)?
                }
                (None, None) => {
                    let mut config = CartpoleConfig::cleanrl(args.steps, args.seed, args.agents_per_env, args.critic);
                    config.checkpoint_every = args.checkpoint_every;
                    CartpoleRun::new(config)?
                }
            };
            let control = RunControl {
                stop: Some(stop),
                checkpoint_dir: args.checkpoint_dir.clone(),
                stop_after_updates: args.stop_after_updates,
                log_every: args.log_every,
            };
            let report = cartpole::train(run, &control)?;
            writeln!(out, "{}", serde_json::to_string(&report).map_err(std::io::Error::other)?)?;
        }
        Command::Bench(args) => {
            let sizes = BenchSizes {
                rollouts: args.rollouts,
                steps: args.steps,
                agents: args.agents,
                updates: args.updates,
                inference_calls: args.inference_calls,
            };
            let cores = std::thread::available_parallelism().map_or(1, usize::from);
            let threads = if args.threads.is_empty() { (1..=cores).collect() } else { args.threads.clone() };
            if let Some(&zero) = threads.iter().find(|&&t| t == 0) {
                let reason = format!("{zero} is not a thread count (give 1 or more)");
                return Err(policy::config::invalid("--threads", &reason).into());
            }
            let grid =
                bench::UpdateGrid { gradients: args.gradients.clone(), threads, minibatches: args.minibatches.clone() };
            bench::run(&sizes, &grid, &mut out)?;
        }
        Command::ServeTrain(args) => crate::service::run::serve_train(args, stop).map_err(std::io::Error::other)?,
        Command::Serve(args) => crate::service::run::serve_checkpoint(args, stop).map_err(std::io::Error::other)?,
        Command::BenchTransport(args) => {
            crate::service::bench_transport::run(&args, &mut out).map_err(std::io::Error::other)?;
        }
    }
    out.flush()?;
    Ok(())
}
