//! `launcher pipeline --config FILE --out DIR`: the paper's three stages and the evaluation, each
//! stage run by the real service (a learner, a scheduler and actor processes on this host), then
//! the report.
//!
//! 1. `baseline`: PPO from scratch on the even demand (the scheduler in `fixed --even` mode);
//!    with `baseline.init = "max-pressure"` first `clone`: `demonstration_updates` updates on
//!    max-pressure's demonstrations (evaluated as `mp-clone`), from whose checkpoint the baseline
//!    resumes with a decaying cloning term on max-pressure's relabelled decisions.
//! 2. `estimator`: the CB-WCE trained by the scheduler (`training` mode) from the window reports
//!    of actors that run the frozen baseline policy (`--frozen-policy`, nothing streamed).
//! 3. `dr-marl`: PPO fine-tuning initialised from the baseline (`serve-train --init`) while the
//!    frozen estimator picks every window's mixture; with `dr_marl.co_train`, also `dr-marl-cotrain`,
//!    whose estimator starts from stage 2's and keeps learning against the evolving policy.
//! 4. `evaluation`: `actor evaluate` for every controller and group, `evaluation.workers` at once.
//! 5. the report ([`report`]): `report.md`, `results.csv`, PNG figures.
//!
//! Resumable stage by stage: a finished stage leaves `DIR/<stage>/done.json` and is skipped; an
//! interrupted training stage resumes from its latest checkpoint; an evaluation job's records are
//! written (renamed into place) only when the job completed. `DIR/pipeline.toml` is the resolved
//! configuration; a second run with a different configuration into the same DIR is refused.
//!
//! A configuration with a `[network]` table is the same three stages on a network from files (a
//! RESCO scenario) and its evaluation under demand shift ([`network`]).

pub mod ablate;
pub mod cluster;
pub mod config;
pub mod network;
pub mod report;
pub mod seeds;
pub mod trips;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use clap::Args;
use serde::{Deserialize, Serialize};

use crate::evaluation::RolloutRecord;
use cluster::{Cluster, Event};
pub use config::PipelineConfig;
use config::{BaselineInit, Candidates};
use plumbing::events;

/// Options of `launcher pipeline`.
#[derive(Debug, Args)]
pub struct PipelineArgs {
    /// The pipeline configuration (`configs/quick.toml`, ...).
    #[arg(long)]
    pub config: PathBuf,
    /// The output folder (created; a finished stage in it is not run again).
    #[arg(long)]
    pub out: PathBuf,
    /// Folder holding the `actor` and `scheduler` binaries (default: this binary's folder).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Stop after this training stage, before evaluation and the report (`clone`, `baseline`,
    /// `estimator`, `dr-marl`); a later run into the same folder goes on from there.
    #[arg(long, value_enum)]
    pub until: Option<Until>,
    /// Training seeds: the whole pipeline once per seed (`run.seed` set to each), into
    /// `OUT/seed-<s>/`, then `OUT/seeds.md` and `OUT/seeds.csv` over all of them.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub seeds: Vec<u64>,
}

/// The training stage `launcher pipeline --until` stops after.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Until {
    /// The max-pressure warm start (only with `baseline.init = "max-pressure"`).
    Clone,
    /// Baseline PPO.
    Baseline,
    /// The worst-case estimator.
    Estimator,
    /// DR-MARL fine-tuning (and its co-trained variant).
    DrMarl,
}

/// Options of `launcher report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// A pipeline's output folder (with its `pipeline.toml`, stages and evaluation records).
    #[arg(long)]
    pub out: PathBuf,
}

/// Rebuilds the report of a pipeline run from its files; returns the report's path. A folder
/// of `launcher pipeline --seeds` (no `pipeline.toml`, `seed-<s>/` folders): every seed's
/// report, then the report over seeds.
pub fn rebuild_report(args: ReportArgs) -> Result<PathBuf, PipelineError> {
    if !args.out.join("pipeline.toml").is_file() {
        let seeds = seeds::seeds_in(&args.out)?;
        if !seeds.is_empty() {
            for &seed in &seeds {
                rebuild_report(ReportArgs { out: seeds::seed_dir(&args.out, seed) })?;
            }
            return seeds::write(&args.out, &seeds);
        }
    }
    let config = PipelineConfig::load(&args.out.join("pipeline.toml"))?;
    let stages: Vec<StageDone> = ["clone", "baseline", "estimator", "dr-marl", "dr-marl-cotrain", "selection"]
        .iter()
        .map(|s| args.out.join(s))
        .filter(|d| d.join("done.json").is_file())
        .map(|d| read_done(&d))
        .collect::<Result<_, _>>()?;
    report::write(&args.out, &config, &stages)
}

/// Why the pipeline stopped.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("cannot start {name} ({program}): {source}")]
    Spawn { name: String, program: String, source: std::io::Error },
    #[error("{name}: {message}")]
    Child { name: String, message: String },
    #[error("timed out after {after:?} waiting for {what}")]
    Timeout { what: String, after: Duration },
    #[error("{path} line {line}: {message}")]
    Record { path: PathBuf, line: usize, message: String },
    #[error("the report: {0}")]
    Report(String),
    #[error("the sumo-gui snapshot of {label}: {message}")]
    Snapshot { label: String, message: String },
    #[error("{path}: {message}")]
    Policy { path: PathBuf, message: String },
    #[error("stopped on request; run the same command again to resume")]
    Stopped,
    #[error("{0}")]
    Benchmark(String),
}

impl PipelineError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        PipelineError::Io { path: path.to_path_buf(), source }
    }
}

/// What a finished stage leaves in `DIR/<stage>/done.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageDone {
    pub stage: String,
    /// Policy version (training stages) or estimator iterations (stage 2) reached.
    pub version: u64,
    /// Wall time of the stage's last run, seconds (a resumed stage: of the part after resuming).
    pub wall_s: f64,
    /// Simulated seconds the actors stepped in that run (warm-ups included).
    pub simulated_s: u64,
}

/// Runs the pipeline (with `--seeds`, once per training seed, then the report over seeds).
///
/// Returns the report's path, or with `--until` the folder of the last stage run (with
/// `--seeds`, the output folder).
pub fn run(args: PipelineArgs, stop: &AtomicBool) -> Result<PathBuf, PipelineError> {
    let text = std::fs::read_to_string(&args.config).map_err(|e| PipelineError::io(&args.config, e))?;
    if network::is_network(&text) {
        if args.until.is_some() || !args.seeds.is_empty() {
            let message = "a `[network]` pipeline takes neither --until nor --seeds (its stages resume \
                           by themselves; `run.seed` is its training seed)"
                .to_owned();
            return Err(PipelineError::Config { path: args.config.clone(), message });
        }
        let config = network::NetworkPipeline::load(&args.config)?;
        return network::run(&config, &args.config, &args.out, args.bin_dir.clone(), stop);
    }
    let config = PipelineConfig::load(&args.config)?;
    if config.baseline.init != BaselineInit::MaxPressure && args.until == Some(Until::Clone) {
        let message = "`--until clone` needs `baseline.init = \"max-pressure\"`".to_owned();
        return Err(PipelineError::Config { path: args.config.clone(), message });
    }
    let bin_dir = bin_dir(args.bin_dir.as_deref())?;
    if args.seeds.is_empty() {
        return run_one(config, args.out, bin_dir, args.until, stop);
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(seed) = args.seeds.iter().find(|s| !seen.insert(**s)) {
        let message = format!("--seeds lists {seed} twice");
        return Err(PipelineError::Config { path: args.config.clone(), message });
    }
    std::fs::create_dir_all(&args.out).map_err(|e| PipelineError::io(&args.out, e))?;
    for &seed in &args.seeds {
        let mut seeded = config.clone();
        seeded.run.seed = seed;
        let dir = seeds::seed_dir(&args.out, seed);
        if dir.join("report.md").is_file() {
            // A finished seed (its report written after every stage and job): not run again, so
            // that a committed seed folder needs none of its logs or trip files.
            eprintln!("[pipeline] training seed {seed}: done before ({}), skipped", dir.join("report.md").display());
            continue;
        }
        let resumed = dir.join("pipeline.toml").is_file();
        eprintln!("[pipeline] training seed {seed}: {}", dir.display());
        let started = Instant::now();
        run_one(seeded, dir, bin_dir.clone(), args.until, stop)?;
        if args.until.is_none() {
            let run = seeds::SeedRun { seed, wall_s: started.elapsed().as_secs_f64(), resumed };
            seeds::record_run(&args.out, &run)?;
        }
    }
    if args.until.is_some() {
        return Ok(args.out);
    }
    seeds::write(&args.out, &args.seeds)
}

/// One pipeline run into `out` (with `until`, up to that stage); see [`run`].
fn run_one(
    config: PipelineConfig,
    out: PathBuf,
    bin_dir: PathBuf,
    until: Option<Until>,
    stop: &AtomicBool,
) -> Result<PathBuf, PipelineError> {
    std::fs::create_dir_all(&out).map_err(|e| PipelineError::io(&out, e))?;
    let p = Pipeline { config, out, bin_dir, token: random_token()? };
    p.check_resolved()?;
    let cloning = p.config.baseline.init == BaselineInit::MaxPressure;
    let until = |stage: Until, name: &str| (until == Some(stage)).then(|| p.dir(name));
    let clone = if cloning { Some(p.stage("clone", stop, |p, stop| p.baseline(true, stop))?) } else { None };
    if let Some(dir) = until(Until::Clone, "clone") {
        return Ok(dir);
    }
    let baseline = p.stage("baseline", stop, |p, stop| p.baseline(false, stop))?;
    if let Some(dir) = until(Until::Baseline, "baseline") {
        return Ok(dir);
    }
    let estimator = p.stage("estimator", stop, |p, stop| p.estimator(stop))?;
    if let Some(dir) = until(Until::Estimator, "estimator") {
        return Ok(dir);
    }
    let dr = p.stage("dr-marl", stop, |p, stop| p.dr_marl(false, stop))?;
    let cotrain = if p.config.dr_marl.co_train {
        Some(p.stage("dr-marl-cotrain", stop, |p, stop| p.dr_marl(true, stop))?)
    } else {
        None
    };
    if let Some(dir) = until(Until::DrMarl, "dr-marl") {
        return Ok(dir);
    }
    let selection = if p.config.dr_marl.selection.is_some() {
        Some(p.stage("selection", stop, |p, stop| p.selection(stop))?)
    } else {
        None
    };
    p.evaluation(clone.is_some(), cotrain.is_some(), stop)?;
    let stages: Vec<StageDone> =
        [clone, Some(baseline), Some(estimator), Some(dr), cotrain, selection].into_iter().flatten().collect();
    report::write(&p.out, &p.config, &stages)
}

/// One `actor evaluate` run: a controller (a policy checkpoint, or none for a classical one)
/// on one group, its records into `path`.
struct Job {
    label: String,
    policy: Option<PathBuf>,
    group: u32,
    rollouts: u32,
    path: PathBuf,
}

#[derive(Clone)]
struct Pipeline {
    config: PipelineConfig,
    out: PathBuf,
    bin_dir: PathBuf,
    token: String,
}

/// The folder of the `actor` and `scheduler` binaries: `dir`, or this binary's own.
fn bin_dir(dir: Option<&Path>) -> Result<PathBuf, PipelineError> {
    match dir {
        Some(dir) => Ok(dir.to_path_buf()),
        None => std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)).ok_or_else(|| {
            PipelineError::Child { name: "learner".into(), message: "cannot find its own folder".into() }
        }),
    }
}

/// The actors' final `stopped` lines: simulated seconds stepped.
fn simulated_steps(events: &[Event]) -> u64 {
    events
        .iter()
        .map(|e| match &e.event {
            events::Event::Stopped(report) => report.steps,
            _ => 0,
        })
        .sum()
}

impl Pipeline {
    fn dir(&self, stage: &str) -> PathBuf {
        self.out.join(stage)
    }

    /// Writes the resolved configuration to `OUT/pipeline.toml`, or refuses when the folder was
    /// made with another one.
    fn check_resolved(&self) -> Result<(), PipelineError> {
        let resolved_path = self.out.join("pipeline.toml");
        let resolved = toml::to_string(&self.config)
            .map_err(|e| PipelineError::Config { path: resolved_path.clone(), message: e.to_string() })?;
        match std::fs::read_to_string(&resolved_path) {
            Ok(previous) if previous != resolved => Err(PipelineError::Config {
                path: resolved_path,
                message: format!("{} was made with another configuration; use a new --out", self.out.display()),
            }),
            Ok(_) => Ok(()),
            Err(_) => write_atomic(&resolved_path, resolved.as_bytes()),
        }
    }

    /// Runs `body` unless the stage is done; records its `done.json`.
    fn stage(
        &self,
        name: &str,
        stop: &AtomicBool,
        body: impl FnOnce(&Self, &AtomicBool) -> Result<(u64, u64), PipelineError>,
    ) -> Result<StageDone, PipelineError> {
        let done_path = self.dir(name).join("done.json");
        if let Ok(text) = std::fs::read_to_string(&done_path) {
            let done: StageDone = serde_json::from_str(&text).map_err(|e| PipelineError::Record {
                path: done_path.clone(),
                line: 1,
                message: e.to_string(),
            })?;
            eprintln!("[pipeline] {name}: done before (version {}), skipped", done.version);
            return Ok(done);
        }
        std::fs::create_dir_all(self.dir(name)).map_err(|e| PipelineError::io(&self.dir(name), e))?;
        eprintln!("[pipeline] {name}: starting");
        let started = Instant::now();
        let (version, simulated_s) = body(self, stop)?;
        let done = StageDone { stage: name.to_owned(), version, wall_s: started.elapsed().as_secs_f64(), simulated_s };
        let text = serde_json::to_string_pretty(&done).map_err(|e| PipelineError::Report(e.to_string()))?;
        write_atomic(&done_path, text.as_bytes())?;
        eprintln!("[pipeline] {name}: done in {:.0} s, {} simulated s, version {version}", done.wall_s, simulated_s);
        Ok(done)
    }

    fn command(&self, binary: &str) -> Command {
        let mut c = Command::new(self.bin_dir.join(binary));
        c.current_dir(std::env::current_dir().unwrap_or_else(|_| PathBuf::from(".")));
        c
    }

    /// Writes the learner's settings for a stage and returns the file.
    fn learner_config(
        &self,
        stage: &str,
        rollouts: usize,
        horizon: usize,
        fine_tune: bool,
    ) -> Result<PathBuf, PipelineError> {
        let mut learner = self.config.learner.clone();
        learner.model.obs_dim = self.config.actor.obs_dim();
        learner.model.action_count = self.config.actor.action_count();
        if matches!(stage, "clone" | "baseline") && self.config.baseline.init == BaselineInit::MaxPressure {
            let b = &self.config.baseline;
            learner.ppo.bc_coef = b.bc_coef;
            learner.ppo.bc_decay_from_update = b.demonstration_updates;
            learner.ppo.bc_decay_to_update = b.demonstration_updates + b.bc_decay_updates;
        }
        if fine_tune {
            learner.ppo.anneal_lr = false;
            learner.ppo.learning_rate = self.config.dr_marl.learning_rate.unwrap_or(learner.ppo.learning_rate);
            learner.ppo.anchor_coef = self.config.dr_marl.anchor_coef;
        }
        learner.service.rollouts_per_update = rollouts;
        learner.service.max_episode_steps = learner.service.max_episode_steps.max(horizon);
        // Long episodes: fewer buffered streams and queued episodes keep the bound small.
        let actors = self.config.run.actors.max(self.config.dr_marl.actors(&self.config.run));
        learner.service.max_streams = learner.service.max_streams.min(actors.max(1) * 2);
        learner.service.queue_episodes = learner.service.queue_episodes.min(rollouts.max(2));
        let text = toml::to_string(&learner).map_err(|e| PipelineError::Report(e.to_string()))?;
        let path = self.dir(stage).join("learner.toml");
        write_atomic(&path, text.as_bytes())?;
        Ok(path)
    }

    /// The stage's TensorBoard run folder, `OUT/tensorboard/<stage>`: the learner's and the
    /// scheduler's scalars (their tags apart).
    fn tensorboard(&self, stage: &str) -> PathBuf {
        self.out.join("tensorboard").join(stage)
    }

    /// Starts the learner (`serve-train` with `extra` arguments) and returns its URL.
    fn start_learner(
        &self,
        cluster: &mut Cluster,
        stop: &AtomicBool,
        stage: &str,
        until_version: u64,
        extra: &[&std::ffi::OsStr],
    ) -> Result<String, PipelineError> {
        let mut c = self.command("learner");
        c.args(["serve-train", "--listen", "127.0.0.1:0", "--until-version", &until_version.to_string()]).args(extra);
        c.arg("--tensorboard").arg(self.tensorboard(stage));
        cluster.spawn("learner", c)?;
        listening(cluster, "learner", stop)
    }

    /// Starts the scheduler (`serve` with `args`) and returns its URL.
    /// Writes `DIR/<stage>/scheduler.toml`, the `[estimator]` table of `estimator.settings`.
    fn estimator_settings(&self, stage: &str) -> Result<PathBuf, PipelineError> {
        let mut file = toml::Table::new();
        file.insert("estimator".into(), toml::Value::Table(self.config.estimator.settings.clone()));
        let text = toml::to_string(&file).map_err(|e| PipelineError::Report(e.to_string()))?;
        let path = self.dir(stage).join("scheduler.toml");
        write_atomic(&path, text.as_bytes())?;
        Ok(path)
    }

    fn start_scheduler(
        &self,
        cluster: &mut Cluster,
        stop: &AtomicBool,
        stage: &str,
        args: &[&std::ffi::OsStr],
    ) -> Result<String, PipelineError> {
        let mut c = self.command("scheduler");
        c.args(["serve", "--listen", "127.0.0.1:0"]).args(args);
        c.arg("--tensorboard").arg(self.tensorboard(stage));
        cluster.spawn("scheduler", c)?;
        listening(cluster, "scheduler", stop)
    }

    /// An `actor` command with the run's configuration file and settings.
    fn actor_command(&self) -> Command {
        let mut c = self.command("actor");
        c.arg("--config").arg(&self.config.run.actor_config).args(self.config.actor.overrides());
        c
    }

    /// Starts the stage's `actors` with `warmup_s` of warm-up before each episode; `extra` are
    /// the train-worker arguments of the stage.
    fn start_actors(
        &self,
        cluster: &mut Cluster,
        actors: usize,
        horizon: usize,
        warmup_s: usize,
        extra: &[&std::ffi::OsStr],
    ) -> Result<(), PipelineError> {
        let run = &self.config.run;
        for i in 0..actors {
            let name = format!("actor-{i}");
            let mut c = self.actor_command();
            c.args(["train-worker", "--actor-id", &name]);
            c.args(["--horizon", &horizon.to_string(), "--chunk-steps", &run.window_s.to_string()]);
            c.args(["--window-s", &run.window_s.to_string(), "--warmup-s", &warmup_s.to_string()]);
            c.args(["--seed", &(run.seed + i as u64).to_string()]).args(extra);
            cluster.spawn(&name, c)?;
        }
        Ok(())
    }

    /// Follows the learner's `update` lines until `target` versions, logging each to
    /// `DIR/<stage>/updates.jsonl`; returns the version reached.
    ///
    /// With `archive`, every checkpoint the learner announces is copied into `archive/` as it is
    /// written (the learner itself keeps only its newest two).
    fn train_until(
        &self,
        stage: &str,
        cluster: &mut Cluster,
        target: u64,
        archive: Option<&Path>,
        stop: &AtomicBool,
    ) -> Result<u64, PipelineError> {
        let path = self.dir(stage).join("updates.jsonl");
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| PipelineError::io(&path, e))?;
        let started = Instant::now();
        let mut archive_error = None;
        let reached = cluster.wait_for(None, stop, |e| {
            if e.from != "learner" {
                return None;
            }
            if let (events::Event::Checkpoint(c), Some(archive)) = (&e.event, archive) {
                if let Err(error) = archive_checkpoint(&c.path, archive) {
                    archive_error = Some(error);
                    return Some(0);
                }
                return None;
            }
            let events::Event::Update(update) = &e.event else { return None };
            use std::io::Write;
            let _ = writeln!(log, "{}", e.line);
            let stats = &update.stats;
            let version = stats.policy_version;
            let agreement = match stats.expert_agreement {
                Some(a) => format!(" | agrees with max-pressure {:.1} %", 100.0 * a),
                None => String::new(),
            };
            let anchor = match stats.anchor_kl {
                Some(kl) => format!(" | KL to the baseline {kl:.4}"),
                None => String::new(),
            };
            eprintln!(
                "[{stage}] {:>6.0} s | policy version {version}/{target} | {:.0} env steps/s | mean episode team reward {:.1} | can act {:.3}{agreement}{anchor}",
                started.elapsed().as_secs_f64(),
                update.env_steps_per_s,
                update.mean_episode_reward,
                stats.samples_can_act as f64 / stats.samples as f64,
            );
            (version >= target).then_some(version)
        });
        match archive_error {
            Some(error) => Err(error),
            None => reached,
        }
    }

    /// Stops the cluster and returns the simulated seconds its actors stepped.
    fn finish(cluster: &mut Cluster) -> u64 {
        let statuses = cluster.stop();
        for (name, status) in &statuses {
            if !status.is_some_and(|s| s.success()) {
                eprintln!("[pipeline] {name} did not stop cleanly ({status:?})");
            }
        }
        simulated_steps(&cluster.drain())
    }

    /// Stage 1, or with `init = "max-pressure"` its first part (`clone`: the demonstration
    /// updates, whose checkpoint the evaluation runs as `mp-clone`) when `clone` is set; the
    /// baseline then resumes from the clone's checkpoint.
    fn baseline(&self, clone: bool, stop: &AtomicBool) -> Result<(u64, u64), PipelineError> {
        let stage = if clone { "clone" } else { "baseline" };
        let b = &self.config.baseline;
        let checkpoints = self.dir(stage).join("checkpoints");
        let cloned = self.dir("clone").join("checkpoints");
        let mut cluster = Cluster::new(&self.dir(stage).join("logs"), &self.token)?;
        let config = self.learner_config(stage, b.rollouts, b.horizon_s, false)?;
        let mut args: Vec<&std::ffi::OsStr> = vec!["--checkpoint-dir".as_ref(), checkpoints.as_os_str()];
        if checkpoints.join("LATEST").is_file() {
            args.extend(["--resume".as_ref(), checkpoints.as_os_str()]);
        } else if !clone && cloned.join("LATEST").is_file() {
            args.extend(["--resume".as_ref(), cloned.as_os_str()]);
        } else {
            args.extend(["--config".as_ref(), config.as_os_str()]);
        }
        let target = if clone { b.demonstration_updates } else { b.updates };
        let learner = self.start_learner(&mut cluster, stop, stage, target, &args)?;
        let scheduler =
            self.start_scheduler(&mut cluster, stop, stage, &["--mode".as_ref(), "fixed".as_ref(), "--even".as_ref()])?;
        // The paper's baseline: the even demand from t = 0 (or after a warm-up under it).
        let demonstrate = b.demonstration_updates.to_string();
        let mut actor_args: Vec<&std::ffi::OsStr> = vec![
            "--learner".as_ref(),
            learner.as_ref(),
            "--scheduler".as_ref(),
            scheduler.as_ref(),
            "--warmup-demand".as_ref(),
            "baseline".as_ref(),
        ];
        if b.init == BaselineInit::MaxPressure {
            let expert: [&std::ffi::OsStr; 3] =
                ["--expert".as_ref(), "--demonstrate-until-version".as_ref(), demonstrate.as_ref()];
            actor_args.extend(expert);
        }
        self.start_actors(&mut cluster, self.config.run.actors, b.horizon_s, b.warmup_s, &actor_args)?;
        let reached = self.train_until(stage, &mut cluster, target, None, stop);
        let simulated = Self::finish(&mut cluster);
        Ok((reached?, simulated))
    }

    fn estimator(&self, stop: &AtomicBool) -> Result<(u64, u64), PipelineError> {
        let stage = "estimator";
        let e = &self.config.estimator;
        let checkpoints = self.dir(stage).join("checkpoints");
        let baseline = self.dir("baseline").join("checkpoints");
        let mut cluster = Cluster::new(&self.dir(stage).join("logs"), &self.token)?;
        let batch = (e.rollouts * self.config.estimator_windows()).to_string();
        let iterations = e.iterations.to_string();
        let seed = self.config.run.seed.to_string();
        let settings = self.estimator_settings(stage)?;
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "--config".as_ref(),
            settings.as_os_str(),
            "--mode".as_ref(),
            "training".as_ref(),
            "--checkpoint-dir".as_ref(),
            checkpoints.as_os_str(),
            "--iterations".as_ref(),
            iterations.as_ref(),
            "--batch-tuples".as_ref(),
            batch.as_ref(),
            "--seed".as_ref(),
            seed.as_ref(),
        ];
        if checkpoints.join("LATEST").is_file() {
            args.extend(["--estimator".as_ref(), checkpoints.as_os_str()]);
        }
        let scheduler = self.start_scheduler(&mut cluster, stop, stage, &args)?;
        self.start_actors(
            &mut cluster,
            self.config.run.actors,
            e.horizon_s,
            self.config.run.warmup_s,
            &["--frozen-policy".as_ref(), baseline.as_os_str(), "--scheduler".as_ref(), scheduler.as_ref()],
        )?;
        let started = Instant::now();
        let reached = cluster.wait_for(None, stop, |ev| {
            let events::Event::Iteration(it) = &ev.event else { return None };
            if ev.from != "scheduler" {
                return None;
            }
            let iteration = it.stats.iteration;
            eprintln!(
                "[estimator] {:>6.0} s | iteration {iteration}/{} | mean window reward {:.0} veh·s | mean weights {}",
                started.elapsed().as_secs_f64(),
                e.iterations,
                it.stats.mean_reward_s,
                it.stats.mean_weights_text(),
            );
            (iteration >= e.iterations).then_some(iteration)
        });
        let simulated = Self::finish(&mut cluster);
        Ok((reached?, simulated))
    }

    fn dr_marl(&self, co_train: bool, stop: &AtomicBool) -> Result<(u64, u64), PipelineError> {
        let stage = if co_train { "dr-marl-cotrain" } else { "dr-marl" };
        let d = &self.config.dr_marl;
        let checkpoints = self.dir(stage).join("checkpoints");
        let baseline = self.dir("baseline").join("checkpoints");
        let estimator = self.dir("estimator").join("checkpoints");
        let target = read_done(&self.dir("baseline"))?.version + d.updates;
        let mut cluster = Cluster::new(&self.dir(stage).join("logs"), &self.token)?;
        let config = self.learner_config(stage, d.rollouts, d.horizon_s, true)?;
        let mut args: Vec<&std::ffi::OsStr> = vec!["--checkpoint-dir".as_ref(), checkpoints.as_os_str()];
        if checkpoints.join("LATEST").is_file() {
            args.extend(["--resume".as_ref(), checkpoints.as_os_str()]);
        } else {
            args.extend(["--config".as_ref(), config.as_os_str(), "--init".as_ref(), baseline.as_os_str()]);
        }
        let learner = self.start_learner(&mut cluster, stop, stage, target, &args)?;
        let estimator_out = self.dir(stage).join("estimator");
        let batch = (self.config.estimator.rollouts * self.config.estimator_windows()).to_string();
        let seed = (self.config.run.seed + 100).to_string();
        let settings = self.estimator_settings(stage)?;
        let even_share = d.even_share.to_string();
        let mut scheduler_args: Vec<&std::ffi::OsStr> = if co_train {
            let from = if estimator_out.join("LATEST").is_file() { &estimator_out } else { &estimator };
            vec![
                "--config".as_ref(),
                settings.as_os_str(),
                "--mode".as_ref(),
                "training".as_ref(),
                "--continue".as_ref(),
                "--estimator".as_ref(),
                from.as_os_str(),
                "--checkpoint-dir".as_ref(),
                estimator_out.as_os_str(),
                "--iterations".as_ref(),
                "0".as_ref(),
                "--batch-tuples".as_ref(),
                batch.as_ref(),
                "--seed".as_ref(),
                seed.as_ref(),
            ]
        } else {
            vec![
                "--mode".as_ref(),
                "frozen".as_ref(),
                "--estimator".as_ref(),
                estimator.as_os_str(),
                "--seed".as_ref(),
                seed.as_ref(),
            ]
        };
        let even: [&std::ffi::OsStr; 2] = ["--even-share".as_ref(), even_share.as_ref()];
        scheduler_args.extend(even);
        let held_share = d.held_share.to_string();
        let held_temperature = d.held_temperature.map(|t| t.to_string());
        if d.held_share > 0.0 {
            let held: [&std::ffi::OsStr; 2] = ["--held-share".as_ref(), held_share.as_ref()];
            scheduler_args.extend(held);
            if let Some(t) = &held_temperature {
                let temperature: [&std::ffi::OsStr; 2] = ["--held-temperature".as_ref(), t.as_ref()];
                scheduler_args.extend(temperature);
            }
        }
        let scheduler = self.start_scheduler(&mut cluster, stop, stage, &scheduler_args)?;
        self.start_actors(
            &mut cluster,
            d.actors(&self.config.run),
            d.horizon_s,
            self.config.run.warmup_s,
            &["--learner".as_ref(), learner.as_ref(), "--scheduler".as_ref(), scheduler.as_ref()],
        )?;
        let trajectory = self.dir(stage).join("trajectory");
        let archive = ((d.selection.is_some() || d.average_last > 1) && !co_train).then_some(trajectory.as_path());
        if let Some(dir) = archive {
            std::fs::create_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
        }
        let reached = self.train_until(stage, &mut cluster, target, archive, stop);
        let simulated = Self::finish(&mut cluster);
        let reached = reached?;
        if let Some(dir) = archive {
            // The checkpoint written on stop (the last version) when no periodic one holds it.
            let last = policy::checkpoint::resolve(&checkpoints)
                .map_err(|e| PipelineError::Policy { path: checkpoints.clone(), message: e.to_string() })?;
            if last.file_name().is_some_and(|n| !dir.join(n).is_dir()) {
                archive_checkpoint(&last, dir)?;
            }
        }
        Ok((reached, simulated))
    }

    /// With `[dr_marl.selection]`: every checkpoint of the DR-MARL stage (`dr-marl/trajectory/`)
    /// and the blend run on the held-in groups with the validation seeds; the one with the
    /// lowest J_worst queue (ties: J_avg) is written to `selection/chosen.json` and evaluated as
    /// `dr-marl`. Returns (the chosen policy's version, simulated seconds of the validation).
    fn selection(&self, stop: &AtomicBool) -> Result<(u64, u64), PipelineError> {
        let Some(sel) = &self.config.dr_marl.selection else { return Ok((0, 0)) };
        let candidates = self.candidates(sel.candidates)?;
        let dir = self.dir("selection").join("validation");
        let mut jobs = Vec::new();
        for (label, policy) in &candidates {
            for &group in &sel.groups {
                let path = dir.join(format!("{label}-group-{group}.jsonl"));
                let (label, policy) = (label.clone(), Some(policy.clone()));
                jobs.push(Job { label, policy, group, rollouts: sel.rollouts, path });
            }
        }
        let rollouts = jobs.len() as u64 * u64::from(sel.rollouts);
        self.run_jobs("selection", &dir, jobs, sel.seed, None, stop)?;
        let records = report::load_records(&dir)?;
        let order: Vec<String> = candidates.iter().map(|c| c.0.clone()).collect();
        let (ranked, _) = report::rank_by_queue(&records, &order);
        let Some(best) = ranked.first() else {
            return Err(PipelineError::Report(format!(
                "no candidate was validated on every group in {}",
                dir.display()
            )));
        };
        let (_, path) = candidates.iter().find(|c| c.0 == best.controller).ok_or_else(|| {
            PipelineError::Report(format!("the chosen candidate {} is not a candidate", best.controller))
        })?;
        let version = records[&best.controller].values().flatten().find_map(|r| r.policy_version).unwrap_or(0);
        let chosen = Chosen {
            label: best.controller.clone(),
            policy: path.clone(),
            policy_version: version,
            j_worst: best.j_worst,
            worst_group: best.worst_group,
            j_avg: best.j_avg,
            groups: sel.groups.clone(),
            rollouts: sel.rollouts,
            seed: sel.seed,
            candidates: sel.candidates,
        };
        let text = serde_json::to_string_pretty(&chosen).map_err(|e| PipelineError::Report(e.to_string()))?;
        write_atomic(&self.dir("selection").join(CHOSEN_FILE), text.as_bytes())?;
        eprintln!(
            "[selection] chose {} (version {version}): J_worst {:.2} in group {}, J_avg {:.2} over {} candidates",
            chosen.label,
            chosen.j_worst,
            chosen.worst_group,
            chosen.j_avg,
            candidates.len()
        );
        Ok((version, rollouts * self.config.evaluation.seconds))
    }

    /// The selection's candidates: (label, policy folder). With `candidates = "checkpoints"`
    /// every checkpoint in `dr-marl/trajectory/` (labelled `update-<version>`) and the last
    /// one's blend (`blend-<weight>`) when `dr_marl.blend` is below 1; with `"blends"` every
    /// checkpoint's blend (`update-<version>-blend-<weight>`, written into
    /// `dr-marl/blends/update-<version>/`).
    fn candidates(&self, kind: Candidates) -> Result<Vec<(String, PathBuf)>, PipelineError> {
        let trajectory = self.dir("dr-marl").join("trajectory");
        let mut out: Vec<(String, PathBuf)> = std::fs::read_dir(&trajectory)
            .map_err(|e| PipelineError::io(&trajectory, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join(policy::checkpoint::LEARNER_FILE).is_file())
            .filter_map(|p| Some((p.file_name()?.to_str()?.to_owned(), p)))
            .collect();
        out.sort();
        if out.is_empty() {
            return Err(PipelineError::Report(format!("no checkpoint in {}", trajectory.display())));
        }
        let weight = self.config.dr_marl.blend;
        if kind == Candidates::Blends {
            let root = self.dir("dr-marl").join("blends");
            return out
                .into_iter()
                .map(|(label, checkpoint)| {
                    let blended = self.blend(&checkpoint, &root.join(&label))?;
                    Ok((format!("{label}-blend-{weight}"), blended))
                })
                .collect();
        }
        if weight < 1.0 {
            out.push((format!("blend-{weight}"), self.blended("dr-marl")?));
        }
        Ok(out)
    }

    /// Every (controller, group) job; each job's records land in
    /// `DIR/evaluation/<controller>-group-<k>.jsonl` once the job completed.
    fn evaluation(&self, clone: bool, co_train: bool, stop: &AtomicBool) -> Result<(), PipelineError> {
        let controllers = self.evaluated(clone, co_train)?;
        self.evaluate(&controllers, stop)?;
        if self.config.evaluation.snapshots.is_some() {
            self.snapshots(&controllers, stop)?;
        }
        Ok(())
    }

    /// Every evaluated controller: (label, policy checkpoint, or none for a classical one).
    /// With `dr_marl.blend` below 1, `dr-marl` (and `dr-marl-cotrain`) are the blended policies
    /// and the fine-tuned weights as they are run as `dr-marl-tuned`.
    fn evaluated(&self, clone: bool, co_train: bool) -> Result<Vec<(String, Option<PathBuf>)>, PipelineError> {
        let e = &self.config.evaluation;
        let mut controllers: Vec<(String, Option<PathBuf>)> = e.classical.iter().map(|c| (c.clone(), None)).collect();
        if clone {
            controllers.push(("mp-clone".into(), Some(self.dir("clone").join("checkpoints"))));
        }
        controllers.push(("marl".into(), Some(self.dir("baseline").join("checkpoints"))));
        let mut tuned = vec!["dr-marl"];
        if co_train {
            tuned.push("dr-marl-cotrain");
        }
        for stage in tuned {
            let checkpoints = self.dir(stage).join("checkpoints");
            if stage == "dr-marl" && self.config.dr_marl.selection.is_some() {
                let chosen = read_chosen(&self.dir("selection"))?;
                controllers.push((stage.into(), Some(chosen.policy)));
                controllers.push(("dr-marl-tuned".into(), Some(checkpoints)));
            } else if self.config.dr_marl.blend < 1.0 {
                controllers.push((stage.into(), Some(self.blended(stage)?)));
                if stage == "dr-marl" {
                    controllers.push(("dr-marl-tuned".into(), Some(self.fine_tuned(stage)?)));
                    if self.averaged(stage) {
                        controllers.push(("dr-marl-last".into(), Some(self.blend_last(stage)?)));
                    }
                }
            } else {
                controllers.push((stage.into(), Some(self.fine_tuned(stage)?)));
                if self.averaged(stage) {
                    controllers.push(("dr-marl-last".into(), Some(checkpoints)));
                }
            }
        }
        Ok(controllers)
    }

    /// The blend `θ_baseline + dr_marl.blend · (θ_stage − θ_baseline)` of the fine-tuned
    /// `stage`'s weights ([`Self::fine_tuned`]) and the baseline's, written once as a policy
    /// checkpoint into `DIR/<stage>/blend/` (with a `provenance.json`); its folder.
    fn blended(&self, stage: &str) -> Result<PathBuf, PipelineError> {
        self.blend_root(&self.fine_tuned(stage)?, &self.dir(stage).join("blend"))
    }

    /// With `dr_marl.average_last` above 1, the same blend of `stage`'s last checkpoint alone
    /// (the rule before), into `DIR/<stage>/blend-last/`: evaluated as `dr-marl-last`.
    fn blend_last(&self, stage: &str) -> Result<PathBuf, PipelineError> {
        self.blend_root(&self.dir(stage).join("checkpoints"), &self.dir(stage).join("blend-last"))
    }

    /// [`Self::blend`] of the checkpoint `tuned_root` resolves to.
    fn blend_root(&self, tuned_root: &Path, root: &Path) -> Result<PathBuf, PipelineError> {
        let tuned_dir = policy::checkpoint::resolve(tuned_root)
            .map_err(|e| PipelineError::Policy { path: tuned_root.to_path_buf(), message: e.to_string() })?;
        self.blend(&tuned_dir, root)
    }

    /// Whether `stage`'s fine-tuned weights are a tail average (`dr_marl.average_last` above 1;
    /// the DR-MARL stage only, whose checkpoints are archived in `trajectory/`).
    fn averaged(&self, stage: &str) -> bool {
        stage == "dr-marl" && self.config.dr_marl.average_last > 1 && self.config.dr_marl.selection.is_none()
    }

    /// The fine-tuned weights of `stage` as a policy folder: its last checkpoint (`checkpoints/`),
    /// or with `dr_marl.average_last = N` above 1 the parameter mean of the last N checkpoints
    /// of `trajectory/`, written once into `DIR/<stage>/average/`.
    fn fine_tuned(&self, stage: &str) -> Result<PathBuf, PipelineError> {
        if !self.averaged(stage) {
            return Ok(self.dir(stage).join("checkpoints"));
        }
        let n = self.config.dr_marl.average_last;
        average_policies(&self.dir(stage).join("trajectory"), n, &self.dir(stage).join("average"))
    }

    /// The blend `θ_baseline + dr_marl.blend · (θ_tuned − θ_baseline)` of the checkpoint folder
    /// `tuned_dir` and the baseline's last checkpoint, written once as a policy checkpoint into
    /// `root` (with a `provenance.json`); `root`.
    fn blend(&self, tuned_dir: &Path, root: &Path) -> Result<PathBuf, PipelineError> {
        blend_policies(&self.dir("baseline").join("checkpoints"), tuned_dir, self.config.dr_marl.blend, root)
    }

    /// sumo-gui screenshots (`actor watch --screenshot`) of the worst group under each of
    /// `evaluation.snapshots.controllers`, all at the same simulated second of rollout 0's seed,
    /// into `evaluation/snapshots/` ([`report::snapshot_file`]); under `xvfb-run` when no
    /// display is set. Snapshots already there are kept.
    fn snapshots(&self, controllers: &[(String, Option<PathBuf>)], stop: &AtomicBool) -> Result<(), PipelineError> {
        let e = &self.config.evaluation;
        let Some(snap) = &e.snapshots else { return Ok(()) };
        let records = report::load_records(&self.dir("evaluation"))?;
        let shown: Vec<&str> = snap.controllers.iter().map(String::as_str).collect();
        let Some(group) = report::worst_group_of(&records, &shown) else { return Ok(()) };
        let dir = self.dir("evaluation").join("snapshots");
        std::fs::create_dir_all(&dir).map_err(|err| PipelineError::io(&dir, err))?;
        let display = std::env::var_os("DISPLAY").is_some_and(|d| !d.is_empty());
        if !display && !on_path("xvfb-run") {
            // Snapshots are an extra of the report: a run of an hour does not fail for them.
            eprintln!(
                "[evaluation] no snapshots: no display (DISPLAY) and no xvfb-run on PATH; \
                 `make xvfb` installs Debian's xvfb"
            );
            return Ok(());
        }
        for label in &snap.controllers {
            if stop.load(Ordering::Relaxed) {
                return Err(PipelineError::Stopped);
            }
            let Some((_, policy)) = controllers.iter().find(|(l, _)| l == label) else { continue };
            let file = dir.join(report::snapshot_file(label, group, snap.at_s));
            if file.is_file() {
                continue;
            }
            let actor = self.actor_command();
            let mut c = if display {
                actor
            } else {
                let mut x = Command::new("xvfb-run");
                x.current_dir(actor.get_current_dir().unwrap_or(Path::new(".")));
                x.args(["-a", "-s", "-screen 0 1280x1024x24"]).arg(actor.get_program()).args(actor.get_args());
                x
            };
            c.arg("watch");
            match policy {
                Some(dir) => c.args(["--controller", "policy", "--label", label]).arg("--policy").arg(dir),
                None => c.args(["--controller", label]),
            };
            c.args(["--group", &group.to_string(), "--seconds", &snap.at_s.to_string()]);
            c.args(["--seed", &e.seed.to_string(), "--delay", "0", "--screenshot"]).arg(&file);
            let started = Instant::now();
            let out = c.output().map_err(|err| PipelineError::Snapshot {
                label: label.clone(),
                message: format!("cannot start {:?} (a virtual display needs Debian's xvfb): {err}", c.get_program()),
            })?;
            if !out.status.success() || !file.is_file() {
                let stderr = String::from_utf8_lossy(&out.stderr);
                let tail: String = stderr.chars().rev().take(1500).collect::<Vec<_>>().into_iter().rev().collect();
                return Err(PipelineError::Snapshot {
                    label: label.clone(),
                    message: format!("{}: {tail}", out.status),
                });
            }
            eprintln!(
                "[evaluation] snapshot of {label} on group {group} at {} s: {} ({:.0} s)",
                snap.at_s,
                file.display(),
                started.elapsed().as_secs_f64()
            );
        }
        Ok(())
    }

    /// Evaluates every (label, policy checkpoint or none for a classical controller) on every
    /// configured group, `evaluation.workers` jobs at once; finished jobs are kept.
    fn evaluate(&self, controllers: &[(String, Option<PathBuf>)], stop: &AtomicBool) -> Result<(), PipelineError> {
        let e = &self.config.evaluation;
        let dir = self.dir("evaluation");
        let trips = e.trips.then(|| dir.join("trips"));
        let mut jobs = Vec::new();
        for (label, policy) in controllers {
            for &group in &e.groups {
                let rollouts = e.rollouts_for(label, group);
                let path = dir.join(format!("{label}-group-{group}.jsonl"));
                jobs.push(Job { label: label.clone(), policy: policy.clone(), group, rollouts, path });
            }
        }
        self.run_jobs("evaluation", &dir, jobs, e.seed, trips.as_deref(), stop)
    }

    /// Runs the `actor evaluate` jobs whose records file is not there yet, `evaluation.workers`
    /// at once, rollout r of each with seed `seed + r`; `name` prefixes the progress lines.
    fn run_jobs(
        &self,
        name: &str,
        dir: &Path,
        jobs: Vec<Job>,
        seed: u64,
        trips: Option<&Path>,
        stop: &AtomicBool,
    ) -> Result<(), PipelineError> {
        let e = &self.config.evaluation;
        std::fs::create_dir_all(dir).map_err(|err| PipelineError::io(dir, err))?;
        let all = jobs.len();
        let jobs: Vec<Job> = jobs.into_iter().filter(|j| !j.path.is_file()).collect();
        eprintln!("[{name}] {} jobs to run ({} done before), {} at once", jobs.len(), all - jobs.len(), e.workers);
        let started = Instant::now();
        let total = jobs.len();
        let queue = std::sync::Mutex::new(jobs.into_iter());
        let finished = std::sync::atomic::AtomicUsize::new(0);
        let failure: std::sync::Mutex<Option<PipelineError>> = std::sync::Mutex::new(None);
        std::thread::scope(|scope| {
            for _ in 0..e.workers {
                scope.spawn(|| {
                    loop {
                        if stop.load(Ordering::Relaxed) || failure.lock().map(|f| f.is_some()).unwrap_or(true) {
                            return;
                        }
                        let Some(job) = queue.lock().ok().and_then(|mut q| q.next()) else { return };
                        match self.evaluate_job(&job, dir, seed, trips, stop) {
                            Ok(()) => {
                                let n = finished.fetch_add(1, Ordering::Relaxed) + 1;
                                eprintln!(
                                    "[{name}] {:>6.0} s | {n}/{total} | {} group {}",
                                    started.elapsed().as_secs_f64(),
                                    job.label,
                                    job.group
                                );
                            }
                            Err(error) => {
                                if let Ok(mut f) = failure.lock() {
                                    f.get_or_insert(error);
                                }
                                return;
                            }
                        }
                    }
                });
            }
        });
        if let Some(error) = failure.into_inner().ok().flatten() {
            return Err(error);
        }
        if stop.load(Ordering::Relaxed) {
            return Err(PipelineError::Stopped);
        }
        Ok(())
    }

    /// One `actor evaluate` job; its records land in `job.path` once all its rollouts came.
    fn evaluate_job(
        &self,
        job: &Job,
        dir: &Path,
        seed: u64,
        trips: Option<&Path>,
        stop: &AtomicBool,
    ) -> Result<(), PipelineError> {
        let e = &self.config.evaluation;
        let Job { label, group, rollouts, path, .. } = job;
        let mut c = self.actor_command();
        c.arg("evaluate");
        match &job.policy {
            Some(dir) => c.args(["--controller", "policy", "--label", label]).arg("--policy").arg(dir),
            None => c.args(["--controller", label]),
        };
        c.args([
            "--group",
            &group.to_string(),
            "--rollouts",
            &rollouts.to_string(),
            "--seconds",
            &e.seconds.to_string(),
        ]);
        c.args(["--seed", &seed.to_string(), "--series-every", &e.series_every_s.to_string()]);
        if let Some(trips) = trips {
            c.arg("--trips").arg(trips);
        }
        let logs = dir.join("logs");
        let name = format!("{label}-group-{group}");
        let mut cluster = Cluster::new(&logs, &self.token)?;
        cluster.spawn(&name, c)?;
        let mut records = Vec::new();
        let outcome = cluster.wait_for(None, stop, |ev| {
            if let Ok(record) = serde_json::from_str::<RolloutRecord>(&ev.line) {
                records.push(record);
            }
            (records.len() == *rollouts as usize).then_some(())
        });
        cluster.stop();
        outcome?;
        let mut text = String::new();
        for r in &records {
            text.push_str(&serde_json::to_string(r).map_err(|err| PipelineError::Report(err.to_string()))?);
            text.push('\n');
        }
        write_atomic(path, text.as_bytes())
    }
}

/// Copies the checkpoint folder `from` into `archive/<its name>` (through a temporary folder
/// renamed into place, so that a copy cut short is never taken for a checkpoint).
fn archive_checkpoint(from: &Path, archive: &Path) -> Result<(), PipelineError> {
    let Some(name) = from.file_name() else {
        return Err(PipelineError::Report(format!("checkpoint path {} has no folder name", from.display())));
    };
    let to = archive.join(name);
    let tmp = archive.join(format!(".{}.tmp", name.to_string_lossy()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| PipelineError::io(&tmp, e))?;
    for entry in std::fs::read_dir(from).map_err(|e| PipelineError::io(from, e))? {
        let entry = entry.map_err(|e| PipelineError::io(from, e))?;
        if entry.file_type().map_err(|e| PipelineError::io(&entry.path(), e))?.is_file() {
            let target = tmp.join(entry.file_name());
            std::fs::copy(entry.path(), &target).map_err(|e| PipelineError::io(&target, e))?;
        }
    }
    let _ = std::fs::remove_dir_all(&to);
    std::fs::rename(&tmp, &to).map_err(|e| PipelineError::io(&to, e))
}

/// Whether `program` is an executable file in a directory of `PATH`.
fn on_path(program: &str) -> bool {
    std::env::var_os("PATH").is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join(program).is_file()))
}

/// The blend `θ_base + weight · (θ_tuned − θ_base)`, parameter by parameter, of the checkpoint
/// folder `tuned_dir` and the last checkpoint under `base_root`, written once as a policy
/// checkpoint into `root` (with a `provenance.json`); `root`. DR-MARL's evaluated policy, on the
/// grid (`dr_marl.blend`) and on a RESCO scenario (`launcher benchmark`'s `dr-marl`).
pub fn blend_policies(base_root: &Path, tuned_dir: &Path, weight: f64, root: &Path) -> Result<PathBuf, PipelineError> {
    use policy::checkpoint::{CONFIG_FILE, LATEST, load_policy, read_string, resolve, save_policy};
    if root.join(LATEST).is_file() {
        return Ok(root.to_path_buf());
    }
    let failed = |path: &Path| {
        let path = path.to_path_buf();
        move |e: policy::error::PolicyError| PipelineError::Policy { path, message: e.to_string() }
    };
    let base_dir = resolve(base_root).map_err(|e| failed(base_root)(e.into()))?;
    let base = load_policy(&base_dir).map_err(failed(&base_dir))?;
    let tuned = load_policy(tuned_dir).map_err(failed(tuned_dir))?;
    if base.config() != tuned.config() {
        let message = format!("its model config differs from the baseline's ({})", base_dir.display());
        return Err(PipelineError::Policy { path: tuned_dir.to_path_buf(), message });
    }
    let model = policy::model::blend(base.model(), tuned.model(), weight as f32).map_err(failed(tuned_dir))?;
    let blended = policy::inference::Policy::new(model, tuned.config().clone(), tuned.version());
    let config_toml = read_string(&tuned_dir.join(CONFIG_FILE)).map_err(|e| failed(tuned_dir)(e.into()))?;
    let notes = serde_json::json!({
        "blend": weight,
        "formula": "baseline + blend * (tuned - baseline), parameter by parameter",
        "baseline": base_dir,
        "baseline_version": base.version(),
        "tuned": tuned_dir,
        "tuned_version": tuned.version(),
    });
    save_policy(root, "blend", &blended, &config_toml, &notes).map_err(failed(root))?;
    eprintln!(
        "[pipeline] blended {weight} of {} (version {}) into {} (version {}): {}",
        tuned_dir.display(),
        tuned.version(),
        base_dir.display(),
        base.version(),
        root.display()
    );
    Ok(root.to_path_buf())
}

/// The parameter mean (`policy::model::average`) of the last `n` checkpoints (by version) in
/// `trajectory`, written once as a policy checkpoint into `root` (with a `provenance.json` that
/// names them); `root`. Fewer than `n` checkpoints there is an error that says how many.
pub fn average_policies(trajectory: &Path, n: usize, root: &Path) -> Result<PathBuf, PipelineError> {
    use policy::checkpoint::{CONFIG_FILE, LATEST, LEARNER_FILE, load_policy, read_string, save_policy};
    if root.join(LATEST).is_file() {
        return Ok(root.to_path_buf());
    }
    let failed = |path: &Path| {
        let path = path.to_path_buf();
        move |e: policy::error::PolicyError| PipelineError::Policy { path, message: e.to_string() }
    };
    let mut checkpoints: Vec<(PathBuf, policy::inference::Policy)> = Vec::new();
    for entry in std::fs::read_dir(trajectory).map_err(|e| PipelineError::io(trajectory, e))? {
        let dir = entry.map_err(|e| PipelineError::io(trajectory, e))?.path();
        if dir.join(LEARNER_FILE).is_file() {
            let policy = load_policy(&dir).map_err(failed(&dir))?;
            checkpoints.push((dir, policy));
        }
    }
    if checkpoints.len() < n {
        let message =
            format!("`dr_marl.average_last` is {n}, but the fine-tuning wrote {} checkpoints here", checkpoints.len());
        return Err(PipelineError::Policy { path: trajectory.to_path_buf(), message });
    }
    checkpoints.sort_by_key(|(_, p)| p.version());
    let last = &checkpoints[checkpoints.len() - n..];
    let (first_dir, first) = &last[0];
    if let Some((dir, _)) = last.iter().find(|(_, p)| p.config() != first.config()) {
        let message = format!("its model config differs from that of {}", first_dir.display());
        return Err(PipelineError::Policy { path: dir.clone(), message });
    }
    let (newest_dir, newest) = &last[n - 1];
    let models: Vec<policy::model::ActorCritic> = last.iter().map(|(_, p)| p.model().clone()).collect();
    let model = policy::model::average(&models).map_err(failed(trajectory))?;
    let averaged = policy::inference::Policy::new(model, newest.config().clone(), newest.version());
    let config_toml = read_string(&newest_dir.join(CONFIG_FILE)).map_err(|e| failed(newest_dir)(e.into()))?;
    let versions: Vec<u64> = last.iter().map(|(_, p)| p.version()).collect();
    let notes = serde_json::json!({
        "average_of": last.iter().map(|(dir, _)| dir).collect::<Vec<_>>(),
        "versions": versions,
        "formula": "the mean of the checkpoints' parameters, parameter by parameter",
    });
    save_policy(root, "average", &averaged, &config_toml, &notes).map_err(failed(root))?;
    eprintln!("[pipeline] averaged the checkpoints {versions:?} of {} into {}", trajectory.display(), root.display());
    Ok(root.to_path_buf())
}

/// Waits for `name`'s `listening` line and returns its URL.
pub(crate) fn listening(cluster: &mut Cluster, name: &str, stop: &AtomicBool) -> Result<String, PipelineError> {
    cluster.wait_for(Some(Duration::from_secs(120)), stop, |e| match &e.event {
        events::Event::Listening(address) if e.from == name => Some(format!("http://{}", address.addr)),
        _ => None,
    })
}

/// The selection's choice, `DIR/selection/chosen.json`.
pub const CHOSEN_FILE: &str = "chosen.json";

/// What `[dr_marl.selection]` chose, and on what.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Chosen {
    /// The candidate's label (`update-<version>` or `blend-<weight>`).
    pub label: String,
    /// Its policy folder.
    pub policy: PathBuf,
    pub policy_version: u64,
    /// Its validation J_worst queue, the group, and J_avg.
    pub j_worst: f64,
    pub worst_group: u32,
    pub j_avg: f64,
    /// The validation's groups, rollouts per group and first seed.
    pub groups: Vec<u32>,
    pub rollouts: u32,
    pub seed: u64,
    /// What competed (absent in session 20's files: `checkpoints`).
    #[serde(default)]
    pub candidates: Candidates,
}

pub(crate) fn read_chosen(dir: &Path) -> Result<Chosen, PipelineError> {
    let path = dir.join(CHOSEN_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| PipelineError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| PipelineError::Record { path, line: 1, message: e.to_string() })
}

fn read_done(dir: &Path) -> Result<StageDone, PipelineError> {
    let path = dir.join("done.json");
    let text = std::fs::read_to_string(&path).map_err(|e| PipelineError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| PipelineError::Record { path, line: 1, message: e.to_string() })
}

/// Writes `bytes` to a temporary file beside `path`, then renames it into place.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PipelineError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| PipelineError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| PipelineError::io(path, e))
}

/// 32 hex characters from the kernel's random source.
fn random_token() -> Result<String, PipelineError> {
    plumbing::process::random_token().map_err(|e| PipelineError::io(Path::new("/dev/urandom"), e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::checkpoint::{CONFIG_FILE, load_policy, read_string, resolve, save_policy};
    use policy::model::parameter_values;

    /// Two checkpoints of one kept training run (docs/seeds-held, seed 1): the baseline and
    /// the fine-tuned DR-MARL, of the same network.
    fn kept_checkpoints() -> Vec<PathBuf> {
        let run = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/seeds-held/before/seed-1");
        ["baseline", "dr-marl"].iter().map(|stage| resolve(&run.join(stage).join("checkpoints")).unwrap()).collect()
    }

    #[test]
    fn a_tail_average_is_the_mean_of_the_newest_checkpoints() {
        let kept = kept_checkpoints();
        let (baseline, tuned) = (load_policy(&kept[0]).unwrap(), load_policy(&kept[1]).unwrap());
        let config_toml = read_string(&kept[1].join(CONFIG_FILE)).unwrap();
        // A trajectory of three checkpoints, in folders whose names do not follow the versions:
        // version 230 the tuned weights, 220 the baseline's, 210 the tuned ones again.
        let trajectory = tempfile::tempdir().unwrap();
        for (folder, source, version) in [("a", &tuned, 230), ("b", &baseline, 220), ("c", &tuned, 210)] {
            let policy = policy::inference::Policy::new(source.model().clone(), source.config().clone(), version);
            let dir =
                save_policy(&trajectory.path().join(folder), "update", &policy, &config_toml, &serde_json::json!({}))
                    .unwrap();
            std::fs::rename(dir, trajectory.path().join(format!("update-{folder}"))).unwrap();
        }
        let out = tempfile::tempdir().unwrap();
        let root = out.path().join("average");
        assert_eq!(average_policies(trajectory.path(), 2, &root).unwrap(), root);
        let averaged = load_policy(&resolve(&root).unwrap()).unwrap();
        assert_eq!(averaged.version(), 230, "the newest checkpoint's version");
        let (a, b) = (parameter_values(baseline.model()).concat(), parameter_values(tuned.model()).concat());
        assert_ne!(a, b, "the two kept checkpoints differ, so the test tells an average from either");
        let mean = parameter_values(averaged.model()).concat();
        assert_eq!(mean.len(), a.len());
        let off = mean.iter().zip(a.iter().zip(&b)).fold(0.0f32, |m, (z, (x, y))| m.max((z - (x + y) / 2.0).abs()));
        assert!(off <= 1e-6, "the average of versions 220 and 230 is off their mean by {off}");
        let provenance = std::fs::read_to_string(resolve(&root).unwrap().join("provenance.json")).unwrap();
        assert!(
            provenance.contains("220") && provenance.contains("230") && !provenance.contains("210"),
            "{provenance}"
        );
        // Written once: a second call keeps the first average.
        average_policies(trajectory.path(), 3, &root).unwrap();
        assert!(parameter_values(load_policy(&resolve(&root).unwrap()).unwrap().model()).concat() == mean);
        // More checkpoints asked for than written is an error that says how many there are.
        let error = average_policies(trajectory.path(), 4, &out.path().join("four")).unwrap_err().to_string();
        assert!(error.contains("`dr_marl.average_last` is 4, but the fine-tuning wrote 3 checkpoints"), "{error}");
    }
}
