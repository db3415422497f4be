//! `launcher` (without a subcommand): starts the learner and N actors on this host as child processes, prints their
//! output with a name prefix and one progress line per policy version, and stops them all
//! cleanly on Ctrl-C / SIGTERM (or after `--updates` versions): actors first, then the learner,
//! which writes its final checkpoint. Children get `PR_SET_PDEATHSIG`, so even a `kill -9` of the
//! launcher leaves no orphan (and an actor's SUMO dies with its actor the same way).
//!
//! With `--scheduler-mode` it also starts `scheduler serve` (before the actors, stopped after the
//! learner, so a training scheduler writes its final checkpoint last) and passes `--scheduler`
//! to every actor. With `--frozen-policy DIR` no learner is started: the actors run that policy
//! and stream nothing (the CB-WCE training stage); the launcher then stops once a training
//! scheduler reports `done`.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use plumbing::events::Event;
use plumbing::process::{die_with_parent, random_token, reap, terminate};

/// Starts a learner and N actors, and stops them all cleanly.
#[derive(Debug, clap::Args)]
pub struct LaunchArgs {
    /// Actor processes (one SUMO each).
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Episode length, simulated seconds.
    #[arg(long, default_value_t = 900)]
    horizon: usize,
    /// Steps per trajectory chunk.
    #[arg(long, default_value_t = 600)]
    chunk_steps: usize,
    /// Complete episodes per PPO update.
    #[arg(long, default_value_t = 2)]
    rollouts: usize,
    /// Stop everything once the learner has published this many policy versions (default: run
    /// until Ctrl-C).
    #[arg(long)]
    updates: Option<u64>,
    /// Where the learner writes checkpoints.
    #[arg(long, default_value = "target/run/checkpoints")]
    checkpoint_dir: PathBuf,
    /// Continue from this checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// The learner's address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Actor configuration.
    #[arg(long, default_value = "configs/actor.toml")]
    actor_config: PathBuf,
    /// Learner configuration (`serve-train --config`); CleanRL's defaults when the file is
    /// missing. Not used with `--resume`, which continues with the checkpoint's own config.
    #[arg(long, default_value = "configs/learner.toml")]
    learner_config: PathBuf,
    /// Folder holding the `learner` and `actor` binaries (default: this binary's folder).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Seed of actor i is `seed + i`.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Start a scheduler in this mode (`fixed`, `random`, `frozen`, `training`) and let the
    /// actors ask it for every window's demand; without it the actors run the baseline demand.
    #[arg(long)]
    scheduler_mode: Option<String>,
    /// The scheduler's address.
    #[arg(long, default_value = "127.0.0.1:50061")]
    scheduler_listen: String,
    /// Further `scheduler serve` arguments, whitespace-separated (e.g. "--group 3" or
    /// "--estimator DIR" or "--iterations 50 --batch-tuples 128 --checkpoint-dir DIR").
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    scheduler_args: String,
    /// Window length for the actors, simulated seconds.
    #[arg(long, default_value_t = 600)]
    window_s: usize,
    /// Warm-up before each scheduled episode, simulated seconds.
    #[arg(long, default_value_t = 300)]
    warmup_s: usize,
    /// Actors run this learner checkpoint's policy and no learner is started.
    #[arg(long)]
    frozen_policy: Option<PathBuf>,
}

/// What the output threads tell the main loop.
enum Note {
    Listening(String),
    Version(u64),
    /// A training scheduler reached its iterations.
    SchedulerDone,
}

/// Runs the cluster until `stop` is set (SIGINT/SIGTERM), `--updates` versions are published, or
/// a training scheduler is done; then stops every child, actors first.
pub fn run(args: LaunchArgs, stop: &AtomicBool) -> anyhow::Result<ExitCode> {
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => std::env::current_exe()?.parent().context("the launcher has a folder")?.to_path_buf(),
    };
    let token = match std::env::var("LEARNER_TOKEN") {
        Ok(token) => token,
        Err(_) => random_token().context("reading /dev/urandom for a token")?,
    };
    let (notes_tx, notes) = mpsc::channel();

    let mut scheduler = None;
    let mut scheduler_url = None;
    if let Some(mode) = &args.scheduler_mode {
        let mut cmd = Command::new(bin_dir.join("scheduler"));
        cmd.args(["serve", "--listen", &args.scheduler_listen, "--mode", mode])
            .args(args.scheduler_args.split_whitespace());
        scheduler = Some(spawn("scheduler", cmd, &token, notes_tx.clone())?);
        scheduler_url = match notes.recv_timeout(Duration::from_secs(60)) {
            Ok(Note::Listening(addr)) => Some(format!("http://{addr}")),
            _ => bail!("the scheduler did not start listening"),
        };
        eprintln!("[launcher] scheduler ({mode}) at {}", scheduler_url.as_deref().unwrap_or_default());
    }
    let mut learner = None;
    let mut url = None;
    if args.frozen_policy.is_none() {
        let mut learner_cmd = Command::new(bin_dir.join("learner"));
        learner_cmd
            .args(["serve-train", "--listen", &args.listen, "--rollouts", &args.rollouts.to_string()])
            .arg("--checkpoint-dir")
            .arg(&args.checkpoint_dir);
        if let Some(resume) = &args.resume {
            learner_cmd.arg("--resume").arg(resume);
        } else if args.learner_config.is_file() {
            learner_cmd.arg("--config").arg(&args.learner_config);
        } else {
            eprintln!("[launcher] {} not found: the learner uses its defaults", args.learner_config.display());
        }
        learner = Some(spawn("learner", learner_cmd, &token, notes_tx.clone())?);
        let learner_url = match notes.recv_timeout(Duration::from_secs(60)) {
            Ok(Note::Listening(addr)) => format!("http://{addr}"),
            _ => bail!("the learner did not start listening"),
        };
        eprintln!("[launcher] learner at {learner_url}");
        url = Some(learner_url);
    }
    eprintln!("[launcher] starting {} actors", args.actors);
    let mut actors = Vec::new();
    for i in 0..args.actors {
        let name = format!("actor-{i}");
        let mut cmd = Command::new(bin_dir.join("actor"));
        cmd.arg("--config")
            .arg(&args.actor_config)
            .args(["train-worker", "--actor-id", &name])
            .args(["--horizon", &args.horizon.to_string(), "--chunk-steps", &args.chunk_steps.to_string()])
            .args(["--seed", &(args.seed + i as u64).to_string()]);
        if let Some(url) = &url {
            cmd.args(["--learner", url]);
        }
        if let Some(scheduler_url) = &scheduler_url {
            cmd.args(["--scheduler", scheduler_url]).args([
                "--window-s",
                &args.window_s.to_string(),
                "--warmup-s",
                &args.warmup_s.to_string(),
            ]);
        }
        if let Some(policy) = &args.frozen_policy {
            cmd.arg("--frozen-policy").arg(policy);
        }
        actors.push(spawn(&name, cmd, &token, notes_tx.clone())?);
    }
    drop(notes_tx);

    let version = AtomicU64::new(0);
    let reason = loop {
        if stop.load(Ordering::Relaxed) {
            break "stop requested";
        }
        if let Some(learner) = &mut learner
            && let Some(status) = learner.try_wait()?
        {
            eprintln!("[launcher] the learner exited on its own: {status}");
            break "learner exited";
        }
        if let Some(scheduler) = &mut scheduler
            && let Some(status) = scheduler.try_wait()?
        {
            eprintln!("[launcher] the scheduler exited on its own: {status}");
            break "scheduler exited";
        }
        match notes.recv_timeout(Duration::from_millis(100)) {
            Ok(Note::Version(v)) => version.store(v, Ordering::Relaxed),
            Ok(Note::SchedulerDone) if learner.is_none() => break "the scheduler's training is done",
            Ok(Note::Listening(_) | Note::SchedulerDone) | Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break "all outputs closed",
        }
        if args.updates.is_some_and(|n| version.load(Ordering::Relaxed) >= n) {
            break "update budget reached";
        }
    };
    eprintln!("[launcher] stopping ({reason}): actors first, then the learner and the scheduler (final checkpoints)");
    for actor in &mut actors {
        terminate(actor);
    }
    for actor in &mut actors {
        reap(actor, Duration::from_secs(20));
    }
    let mut success = true;
    for child in [learner.as_mut(), scheduler.as_mut()].into_iter().flatten() {
        terminate(child);
        success &= reap(child, Duration::from_secs(60)).is_some_and(|s| s.success());
    }
    eprintln!("[launcher] all stopped; checkpoints in {}", args.checkpoint_dir.display());
    Ok(if success { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Spawns a child that dies with the launcher, forwarding its stdout lines with a prefix.
fn spawn(name: &str, mut command: Command, token: &str, notes: mpsc::Sender<Note>) -> anyhow::Result<Child> {
    command.env("LEARNER_TOKEN", token).stdin(Stdio::null()).stdout(Stdio::piped());
    die_with_parent(&mut command);
    let mut child = command.spawn().with_context(|| format!("starting {name}"))?;
    let stdout = child.stdout.take().context("stdout is piped")?;
    let name = name.to_owned();
    let started = Instant::now();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            match Event::parse(&line) {
                Some(Event::Listening(address)) => {
                    let _ = notes.send(Note::Listening(address.addr));
                }
                Some(Event::Update(update)) => {
                    let version = update.stats.policy_version;
                    eprintln!(
                        "[progress] {:>6.0} s | policy version {version} | {:.0} env steps/s | mean episode team reward {:.1}",
                        started.elapsed().as_secs_f64(),
                        update.env_steps_per_s,
                        update.mean_episode_reward,
                    );
                    let _ = notes.send(Note::Version(version));
                }
                Some(Event::Iteration(iteration)) => {
                    eprintln!(
                        "[progress] {:>6.0} s | estimator iteration {} | mean window reward {:.0} veh·s | mean weights {}",
                        started.elapsed().as_secs_f64(),
                        iteration.stats.iteration,
                        iteration.stats.mean_reward_s,
                        iteration.stats.mean_weights_text(),
                    );
                    if iteration.done {
                        let _ = notes.send(Note::SchedulerDone);
                    }
                }
                _ => {}
            }
            if !line.contains("\"episode\"") && !line.contains("\"policy\"") {
                println!("[{name}] {line}");
            }
        }
    });
    Ok(child)
}
