//! `launcher` (without a subcommand): starts the learner and N actors on this host as child processes, prints their
//! output with a name prefix and one progress line per policy version, and stops them all
//! cleanly on Ctrl-C / SIGTERM (or after `--updates` versions): actors first, then the learner,
//! which writes its final checkpoint. Children get `PR_SET_PDEATHSIG`, so even a `kill -9` of the
//! launcher leaves no orphan (and an actor's SUMO dies with its actor the same way).
//!
//! With `--restart` a child that exits on its own (a `kill -9`, a crash) is started again: an
//! actor as a new run with the next unused seed, the learner with `--resume-latest` from
//! `--checkpoint-dir`, the scheduler with its own arguments (`--scheduler-args
//! "--resume-latest --checkpoint-dir DIR"` makes a training scheduler resume from its
//! checkpoint). Without it the learner or the scheduler exiting stops everything, and a dead
//! actor stays dead. `--log-dir` keeps every child's stdout lines, all incarnations appended, in
//! `DIR/NAME.jsonl` (`launcher/src/soak.rs` reads them).
//!
//! With `--scheduler-mode` it also starts `scheduler serve` (before the actors, stopped after the
//! learner, so a training scheduler writes its final checkpoint last) and passes `--scheduler`
//! to every actor. With `--frozen-policy DIR` no learner is started: the actors run that policy
//! and stream nothing (the CB-WCE training stage); the launcher then stops once a training
//! scheduler reports `done`.

use std::io::{BufRead, BufReader, Write};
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
    /// The learner's TensorBoard run folder (`tensorboard --logdir` on its parent shows it
    /// while it trains; `make tensorboard`).
    #[arg(long, default_value = "target/run/tensorboard/train")]
    tensorboard: PathBuf,
    /// Write no TensorBoard scalars.
    #[arg(long)]
    no_tensorboard: bool,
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
    /// Further `actor` arguments before `train-worker`, whitespace-separated (e.g. "--backend
    /// traci" or "--set signal.min_green_s=10").
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    actor_args: String,
    /// Further `scheduler serve` arguments, whitespace-separated (e.g. "--group 3" or
    /// "--estimator DIR" or "--iterations 50 --batch-tuples 128 --checkpoint-dir DIR").
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    scheduler_args: String,
    /// Train on a scenario from files instead of the grid: `actor network train-worker`'s
    /// scenario and timing options, whitespace-separated (e.g. "--resco cologne1", or "--net
    /// city.net.xml --routes city.rou.xml --begin 0 --end 3600"). The actors then take
    /// `--actor-args` after them (e.g. "--expert"), and `--horizon`, `--chunk-steps`,
    /// `--actor-config` do not apply (an episode is the scenario's window). The learner config
    /// must hold a phase-competition model (see `configs/network/learner.toml`).
    #[arg(long, allow_hyphen_values = true)]
    network: Option<String>,
    /// Window length for the actors, simulated seconds.
    #[arg(long, default_value_t = 600)]
    window_s: usize,
    /// Warm-up before each scheduled episode, simulated seconds.
    #[arg(long, default_value_t = 300)]
    warmup_s: usize,
    /// Actors run this learner checkpoint's policy and no learner is started.
    #[arg(long)]
    frozen_policy: Option<PathBuf>,
    /// Start a child again when it exits on its own: an actor as a new run, the learner with
    /// `--resume-latest`, the scheduler with the same arguments.
    #[arg(long)]
    restart: bool,
    /// Checkpoint every N updates (the learner's `--checkpoint-every`; default: its config's).
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Append every child's stdout lines to `DIR/NAME.jsonl` (NAME: learner, scheduler,
    /// actor-0, …), every incarnation in one file.
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

/// Writes what the actors will run, as `actor describe` (the grid) or `actor network describe`
/// prints it, beside the checkpoints (`<checkpoint_dir>.describe.json`), for the learner's
/// `Describe`; returns the file.
fn describe(bin_dir: &std::path::Path, args: &LaunchArgs) -> anyhow::Result<PathBuf> {
    let mut cmd = Command::new(bin_dir.join("actor"));
    match &args.network {
        Some(network) => cmd.args(["network", "describe"]).args(network.split_whitespace()),
        None => cmd.arg("--config").arg(&args.actor_config).args(args.actor_args.split_whitespace()).arg("describe"),
    };
    let out = cmd.stderr(Stdio::inherit()).output().context("running actor describe")?;
    if !out.status.success() {
        bail!("actor describe failed ({}): the actors could not start on this scenario either", out.status);
    }
    let mut path = args.checkpoint_dir.clone().into_os_string();
    path.push(".describe.json");
    let path = PathBuf::from(path);
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    std::fs::write(&path, &out.stdout).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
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
    if let Some(dir) = &args.log_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let spawner = Spawner { token, notes: notes_tx, log_dir: args.log_dir.clone() };

    let mut scheduler = None;
    let mut scheduler_url = None;
    if let Some(mode) = &args.scheduler_mode {
        let command = {
            let (program, listen, mode) = (bin_dir.join("scheduler"), args.scheduler_listen.clone(), mode.clone());
            let extra: Vec<String> = args.scheduler_args.split_whitespace().map(str::to_owned).collect();
            move |_restarts: u32| {
                let mut cmd = Command::new(&program);
                cmd.args(["serve", "--listen", &listen, "--mode", &mode]).args(&extra);
                cmd
            }
        };
        let member = Member::start("scheduler", Box::new(command), &spawner)?;
        scheduler_url = match notes.recv_timeout(Duration::from_secs(60)) {
            Ok(Note::Listening(addr)) => Some(format!("http://{addr}")),
            _ => bail!("the scheduler did not start listening"),
        };
        eprintln!("[launcher] scheduler ({mode}) at {}", scheduler_url.as_deref().unwrap_or_default());
        scheduler = Some(member);
    }
    let mut learner = None;
    let mut url = None;
    if args.frozen_policy.is_none() {
        let description = describe(&bin_dir, &args)?;
        let command = {
            let program = bin_dir.join("learner");
            let (listen, rollouts, dir) = (args.listen.clone(), args.rollouts.to_string(), args.checkpoint_dir.clone());
            let (resume, config, every) = (args.resume.clone(), args.learner_config.clone(), args.checkpoint_every);
            let tensorboard = (!args.no_tensorboard).then(|| args.tensorboard.clone());
            move |restarts: u32| {
                let again = restarts > 0;
                let mut cmd = Command::new(&program);
                cmd.args(["serve-train", "--listen", &listen, "--rollouts", &rollouts])
                    .arg("--checkpoint-dir")
                    .arg(&dir);
                if let Some(folder) = &tensorboard {
                    cmd.arg("--tensorboard").arg(folder);
                }
                if let Some(every) = every {
                    cmd.args(["--checkpoint-every", &every.to_string()]);
                }
                // A restart continues from the newest checkpoint of this run; until one is
                // written, it starts as the first incarnation did.
                let latest = again && policy::checkpoint::resolve(&dir).is_ok();
                if latest {
                    cmd.arg("--resume-latest");
                }
                if let (Some(resume), false) = (&resume, latest) {
                    cmd.arg("--resume").arg(resume);
                } else if config.is_file() {
                    cmd.arg("--config").arg(&config);
                } else if !again {
                    eprintln!("[launcher] {} not found: the learner uses its defaults", config.display());
                }
                cmd.arg("--describe").arg(&description);
                cmd
            }
        };
        let member = Member::start("learner", Box::new(command), &spawner)?;
        let learner_url = match notes.recv_timeout(Duration::from_secs(60)) {
            Ok(Note::Listening(addr)) => format!("http://{addr}"),
            _ => bail!("the learner did not start listening"),
        };
        eprintln!("[launcher] learner at {learner_url}");
        url = Some(learner_url);
        learner = Some(member);
    }
    eprintln!("[launcher] starting {} actors", args.actors);
    let mut actors = Vec::new();
    for i in 0..args.actors {
        let name = format!("actor-{i}");
        let command = {
            let (program, config, name) = (bin_dir.join("actor"), args.actor_config.clone(), name.clone());
            let (horizon, chunk_steps, seed) =
                (args.horizon.to_string(), args.chunk_steps.to_string(), args.seed + i as u64);
            let actor_count = args.actors as u64;
            let (url, scheduler_url, policy) = (url.clone(), scheduler_url.clone(), args.frozen_policy.clone());
            let (window_s, warmup_s) = (args.window_s.to_string(), args.warmup_s.to_string());
            let extra: Vec<String> = args.actor_args.split_whitespace().map(str::to_owned).collect();
            let network: Option<Vec<String>> =
                args.network.as_ref().map(|n| n.split_whitespace().map(str::to_owned).collect());
            move |restarts: u32| {
                // A restarted actor takes the next unused seed (seed + i + N·restarts): with the
                // same seed it would replay its predecessor's episodes from the first.
                let seed = seed + actor_count * u64::from(restarts);
                let mut cmd = Command::new(&program);
                match &network {
                    Some(network) => cmd.args(["network", "train-worker"]).args(network).args(&extra),
                    None => cmd.arg("--config").arg(&config).args(&extra).args(["train-worker"]).args([
                        "--horizon",
                        &horizon,
                        "--chunk-steps",
                        &chunk_steps,
                    ]),
                };
                cmd.args(["--actor-id", &name]).args(["--seed", &seed.to_string()]);
                if let Some(url) = &url {
                    cmd.args(["--learner", url]);
                }
                if let Some(scheduler_url) = &scheduler_url {
                    cmd.args(["--scheduler", scheduler_url, "--window-s", &window_s, "--warmup-s", &warmup_s]);
                }
                if let Some(policy) = &policy {
                    cmd.arg("--frozen-policy").arg(policy);
                }
                cmd
            }
        };
        actors.push(Member::start(&name, Box::new(command), &spawner)?);
    }

    let version = AtomicU64::new(0);
    let reason = 'run: loop {
        if stop.load(Ordering::Relaxed) {
            break "stop requested";
        }
        for member in learner.iter_mut().chain(scheduler.iter_mut()).chain(actors.iter_mut()) {
            if member.restart_at.is_some_and(|at| Instant::now() >= at) {
                member.restart(&spawner)?;
            }
            if member.restart_at.is_some() {
                continue;
            }
            let Some(status) = member.child.try_wait()? else { continue };
            if !args.restart {
                if member.name == "learner" || member.name == "scheduler" {
                    eprintln!("[launcher] the {} exited on its own: {status}", member.name);
                    break 'run if member.name == "learner" { "learner exited" } else { "scheduler exited" };
                }
                continue;
            }
            member.exited(status);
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
        // A child waiting for its restart was reaped already: its pid may belong to another process.
        if actor.restart_at.is_none() {
            terminate(&actor.child);
        }
    }
    for actor in &mut actors {
        reap(&mut actor.child, Duration::from_secs(20));
    }
    let mut success = true;
    for member in [learner.as_mut(), scheduler.as_mut()].into_iter().flatten() {
        if member.restart_at.is_none() {
            terminate(&member.child);
        }
        success &= reap(&mut member.child, Duration::from_secs(60)).is_some_and(|s| s.success());
    }
    // The output threads end when their child's stdout closes: let them write its last lines.
    let deadline = Instant::now() + Duration::from_secs(5);
    for member in learner.iter().chain(scheduler.iter()).chain(actors.iter()) {
        while !member.output.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    eprintln!("[launcher] all stopped; checkpoints in {}", args.checkpoint_dir.display());
    Ok(if success { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// What every child is started with: the token, the main loop's channel, the log folder.
struct Spawner {
    token: String,
    notes: mpsc::Sender<Note>,
    log_dir: Option<PathBuf>,
}

/// One supervised child: its name, how to build its command line (given how many restarts came
/// before), and its current incarnation.
struct Member {
    name: String,
    command: Box<dyn Fn(u32) -> Command>,
    child: Child,
    /// The thread that reads the current incarnation's stdout.
    output: std::thread::JoinHandle<()>,
    started: Instant,
    restarts: u32,
    /// When a child that exited is started again (`--restart`).
    restart_at: Option<Instant>,
    /// The wait before the next restart: 1 s, doubled (up to 30 s) while incarnations live less
    /// than 10 s, so that a child that cannot start does not spin.
    backoff: Duration,
}

impl Member {
    fn start(name: &str, command: Box<dyn Fn(u32) -> Command>, spawner: &Spawner) -> anyhow::Result<Self> {
        let (child, output) = spawn(name, command(0), spawner)?;
        Ok(Self {
            name: name.to_owned(),
            command,
            child,
            output,
            started: Instant::now(),
            restarts: 0,
            restart_at: None,
            backoff: Duration::from_secs(1),
        })
    }

    /// Schedules the restart of a child that exited with `status`.
    fn exited(&mut self, status: std::process::ExitStatus) {
        if self.started.elapsed() >= Duration::from_secs(10) {
            self.backoff = Duration::from_secs(1);
        }
        eprintln!("[launcher] {} exited on its own ({status}); restarting in {:?}", self.name, self.backoff);
        self.restart_at = Some(Instant::now() + self.backoff);
        self.backoff = (self.backoff * 2).min(Duration::from_secs(30));
    }

    fn restart(&mut self, spawner: &Spawner) -> anyhow::Result<()> {
        self.restarts += 1;
        (self.child, self.output) = spawn(&self.name, (self.command)(self.restarts), spawner)?;
        self.started = Instant::now();
        self.restart_at = None;
        eprintln!("[launcher] {} started again (restart {}, pid {})", self.name, self.restarts, self.child.id());
        Ok(())
    }
}

/// Spawns a child that dies with the launcher, forwarding its stdout lines with a prefix.
fn spawn(name: &str, mut command: Command, spawner: &Spawner) -> anyhow::Result<(Child, std::thread::JoinHandle<()>)> {
    command.env("LEARNER_TOKEN", &spawner.token).stdin(Stdio::null()).stdout(Stdio::piped());
    die_with_parent(&mut command);
    let mut child = command.spawn().with_context(|| format!("starting {name}"))?;
    let stdout = child.stdout.take().context("stdout is piped")?;
    let name = name.to_owned();
    let started = Instant::now();
    let notes = spawner.notes.clone();
    let mut log = match &spawner.log_dir {
        Some(dir) => {
            let path = dir.join(format!("{name}.jsonl"));
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            Some(file)
        }
        None => None,
    };
    let output = std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(file) = &mut log
                && let Err(error) = writeln!(file, "{line}")
            {
                eprintln!("[launcher] {name}'s log: {error}; it stops");
                log = None;
            }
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
    Ok((child, output))
}
