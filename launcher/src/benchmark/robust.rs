//! `launcher benchmark`'s `dr-marl` on a RESCO scenario: the paper's two robust stages on a
//! network from files (issue 29, Deliver 3), each through the real service and resumable.
//!
//! 1. **Groups** (`DIR/groups/<scenario>/`): `actor network derive` with the benchmark's
//!    `--groups-spec` (`configs/network/groups.toml`), written once.
//! 2. **CB-WCE** (`DIR/train/<scenario>.cb-wce/`): a training scheduler over the training groups
//!    (its context: speed and density at each controlled light), fed by actors that run the
//!    scenario's trained `marl` policy frozen (`--groups`, `--scheduler`). Each iteration takes
//!    4 episodes' windows; the settings are the grid's quick ones (reward `delay`: waiting in the
//!    net and to enter; the clipped update; the batch baseline; α ≤ 20; entropy 3e-4).
//!    `checkpoints/training.csv` is its log, `done.json` marks it finished.
//! 3. **DR-MARL** (`DIR/train/<scenario>.dr-marl/`, [`super::train::Training::train`]): PPO
//!    initialised from `marl` (`serve-train --init`) while the frozen CB-WCE picks every
//!    window's mixture, a quarter of the windows the scenario's own routes (the scheduler's
//!    even share, as on the grid); the benchmark's budget of episodes. Its evaluated policy is
//!    the grid's rule: the 0.5 blend of the fine-tuned weights with `marl`'s (`blend/`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use plumbing::events;
use serde::{Deserialize, Serialize};

use super::BenchmarkError;
use super::train::Training;
use crate::pipeline::PipelineError;
use crate::pipeline::cluster::Cluster;

/// The controller the robust stages make.
pub const DR_MARL: &str = "dr-marl";
/// The grid's rule for the evaluated DR-MARL: halfway from the baseline to the fine-tuned weights.
pub const BLEND: f64 = 0.5;
/// The share of fine-tuning windows on the scenario's own routes instead of the CB-WCE's mixture.
pub const EVEN_SHARE: f64 = 0.25;
/// Episodes whose windows make one CB-WCE iteration's batch.
const EPISODES_PER_ITERATION: u64 = 4;
/// The scheduler's window, s.
const WINDOW_S: u32 = 600;

/// What the CB-WCE stage left in `done.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EstimatorDone {
    pub scenario: String,
    pub iterations: u64,
    pub groups: usize,
    pub context_dim: usize,
    pub batch_tuples: u64,
    /// Wall time of the run that finished it.
    pub wall_s: f64,
}

/// What the fine-tuning starts from: `marl`'s checkpoints and version, the groups' folder and
/// the CB-WCE's checkpoints.
#[derive(Debug, Clone)]
pub struct FineTune {
    pub init: PathBuf,
    pub init_version: u64,
    pub groups: PathBuf,
    pub estimator: PathBuf,
}

/// A scenario's controlled lights and scheduler windows, from `actor network check`.
fn shape(bin_dir: &Path, scenario: &str) -> Result<(usize, u32), BenchmarkError> {
    let out = run(Command::new(bin_dir.join("actor")).args(["network", "check", "--resco", scenario]), scenario)?;
    let v: serde_json::Value = serde_json::from_str(out.trim()).map_err(|e| fail(scenario, format!("check: {e}")))?;
    let lights = v["lights"].as_array().map_or(0, Vec::len);
    let (begin, end) = (v["begin_s"].as_u64().unwrap_or(0), v["end_s"].as_u64().unwrap_or(0));
    let length = u32::try_from(end.saturating_sub(begin)).unwrap_or(0);
    if lights == 0 || length == 0 || !length.is_multiple_of(WINDOW_S) {
        return Err(fail(scenario, format!("{lights} lights and a window of {length} s: no {WINDOW_S} s windows")));
    }
    Ok((lights, length / WINDOW_S))
}

fn fail(scenario: &str, message: String) -> BenchmarkError {
    BenchmarkError::Training { scenario: scenario.to_owned(), controller: DR_MARL.to_owned(), message }
}

/// Runs `command`; its stdout, or its last line of stderr as the error.
fn run(command: &mut Command, scenario: &str) -> Result<String, BenchmarkError> {
    let out = command.output().map_err(|e| fail(scenario, format!("cannot start {command:?}: {e}")))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr.lines().find(|l| l.starts_with("Error")).or(stderr.lines().last()).unwrap_or("(no output)");
        return Err(fail(scenario, format!("{:?} failed: {last}", command.get_args().collect::<Vec<_>>())));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

impl Training {
    /// The scenario's demand groups, derived once into `DIR/groups/<scenario>/`.
    /// A folder kept in git without its route files (they are written again byte for byte) is
    /// derived again; a manifest that then differs from the kept one is an error.
    pub fn groups(&self, scenario: &str) -> Result<PathBuf, BenchmarkError> {
        let dir = self.out.join("groups").join(scenario);
        let manifest = dir.join("groups.toml");
        let kept = match std::fs::read_to_string(&manifest) {
            Ok(text) => Some(text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(BenchmarkError::Io { path: manifest, source: e }),
        };
        let complete = kept.is_some()
            && super::shift::read_groups(&dir)?.iter().all(|g| g.routes.as_ref().is_none_or(|r| r.is_file()));
        if !complete {
            let mut c = Command::new(self.bin_dir.join("actor"));
            c.args(["network", "derive", "--resco", scenario, "--spec"]).arg(&self.groups_spec).arg("--out").arg(&dir);
            run(&mut c, scenario)?;
            eprintln!("[benchmark] {scenario}: demand groups derived into {}", dir.display());
            let derived = std::fs::read_to_string(&manifest)
                .map_err(|e| BenchmarkError::Io { path: manifest.clone(), source: e })?;
            if let Some(kept) = kept
                && kept != derived
            {
                std::fs::write(&manifest, &kept)
                    .map_err(|e| BenchmarkError::Io { path: manifest.clone(), source: e })?;
                return Err(fail(
                    scenario,
                    format!(
                        "{}'s route files were missing and deriving them again with {} gave another manifest \
                         (the kept one is restored); use the spec it was made with",
                        manifest.display(),
                        self.groups_spec.display()
                    ),
                ));
            }
        }
        Ok(dir)
    }

    /// The CB-WCE stage's record, if it finished.
    pub fn estimator_done(&self, scenario: &str) -> Result<Option<EstimatorDone>, BenchmarkError> {
        super::train::read_done(&self.dir(scenario, "cb-wce").join("done.json"))
    }

    /// Everything the fine-tuning of `scenario` starts from; trains the CB-WCE first when it
    /// has not finished. `marl` must have finished on the scenario.
    pub fn fine_tune_inputs(&self, scenario: &str, stop: &AtomicBool) -> Result<FineTune, BenchmarkError> {
        if self.done(scenario, "marl")?.is_none() {
            return Err(fail(scenario, "marl has not been trained on it (the fine-tuning starts from it)".into()));
        }
        let groups = self.groups(scenario)?;
        if self.estimator_done(scenario)?.is_none() {
            self.train_estimator(scenario, &groups, stop)?;
        }
        // The version of the checkpoint `--init` loads (a run from before `--until-version` may
        // have passed its done.json's by an update made while it stopped).
        let init = self.checkpoints(scenario, "marl");
        let init_version = policy::checkpoint::load_policy(&init)
            .map_err(|e| fail(scenario, format!("marl's checkpoint: {e}")))?
            .version();
        Ok(FineTune { init, init_version, groups, estimator: self.dir(scenario, "cb-wce").join("checkpoints") })
    }

    /// Stage 2: the CB-WCE trained on the windows of actors that run `marl` frozen.
    fn train_estimator(
        &self,
        scenario: &str,
        groups: &Path,
        stop: &AtomicBool,
    ) -> Result<EstimatorDone, BenchmarkError> {
        let dir = self.dir(scenario, "cb-wce");
        let checkpoints = dir.join("checkpoints");
        std::fs::create_dir_all(&checkpoints)
            .map_err(|e| BenchmarkError::Io { path: checkpoints.clone(), source: e })?;
        let (lights, windows) = shape(&self.bin_dir, scenario)?;
        let manifest = std::fs::read_to_string(groups.join("groups.toml"))
            .map_err(|e| BenchmarkError::Io { path: groups.join("groups.toml"), source: e })?;
        let training_groups = manifest.matches("set = \"training\"").count();
        let batch = EPISODES_PER_ITERATION * u64::from(windows);
        let config = dir.join("estimator.toml");
        let text = format!(
            "# The CB-WCE of {scenario}: {training_groups} training groups, 2 context values per light ({lights}).\n\
             [scheduler]\nseed = {seed}\n\n[estimator]\ncontext_dim = {context}\ngroups = {training_groups}\n\
             batch_tuples = {batch}\niterations = {iterations}\nreward = \"delay\"\nupdate = \"clipped\"\n\
             baseline = \"batch\"\nalpha_max = 20.0\nentropy_coef = 3e-4\n",
            seed = self.seed,
            context = 2 * lights,
            iterations = self.estimator_iterations,
        );
        std::fs::write(&config, text).map_err(|e| BenchmarkError::Io { path: config.clone(), source: e })?;
        let pipeline = |e: PipelineError| match e {
            PipelineError::Stopped => BenchmarkError::Stopped,
            e => fail(scenario, format!("CB-WCE: {e}")),
        };
        let token = plumbing::process::random_token()
            .map_err(|e| BenchmarkError::Io { path: "/dev/urandom".into(), source: e })?;
        let mut cluster = Cluster::new(&dir.join("logs"), &token).map_err(pipeline)?;
        let mut scheduler = Command::new(self.bin_dir.join("scheduler"));
        scheduler.args(["serve", "--listen", "127.0.0.1:0", "--config"]).arg(&config);
        scheduler.args(["--mode", "training", "--checkpoint-dir"]).arg(&checkpoints);
        scheduler.arg("--tensorboard").arg(self.out.join("tensorboard").join(format!("{scenario}.cb-wce")));
        if checkpoints.join("LATEST").is_file() {
            scheduler.arg("--estimator").arg(&checkpoints);
        }
        cluster.spawn("scheduler", scheduler).map_err(pipeline)?;
        let url = crate::pipeline::listening(&mut cluster, "scheduler", stop).map_err(pipeline)?;
        let marl = self.checkpoints(scenario, "marl");
        for i in 0..self.actors {
            let name = format!("actor-{i}");
            let mut actor = Command::new(self.bin_dir.join("actor"));
            actor.args(["network", "train-worker", "--resco", scenario, "--actor-id", &name]);
            actor.args(["--seed", &(self.seed + 500 + i as u64).to_string(), "--scheduler", &url, "--groups"]);
            actor.arg(groups).arg("--frozen-policy").arg(&marl);
            self.timing_args(&mut actor);
            cluster.spawn(&name, actor).map_err(pipeline)?;
        }
        let target = self.estimator_iterations;
        let started = Instant::now();
        let reached = cluster.wait_for(None, stop, |e| {
            let events::Event::Iteration(it) = &e.event else { return None };
            if e.from != "scheduler" {
                return None;
            }
            eprintln!(
                "[benchmark] {scenario} cb-wce {:>5.0} s | iteration {}/{target} | mean window reward {:.0} veh·s | mean weights {}",
                started.elapsed().as_secs_f64(),
                it.stats.iteration,
                it.stats.mean_reward_s,
                it.stats.mean_weights_text(),
            );
            (it.stats.iteration >= target).then_some(it.stats.iteration)
        });
        for (name, status) in cluster.stop() {
            if !status.is_some_and(|s| s.success()) {
                eprintln!("[benchmark] {scenario} cb-wce: {name} did not stop cleanly ({status:?})");
            }
        }
        let iterations = reached.map_err(pipeline)?;
        let done = EstimatorDone {
            scenario: scenario.to_owned(),
            iterations,
            groups: training_groups,
            context_dim: 2 * lights,
            batch_tuples: batch,
            wall_s: started.elapsed().as_secs_f64(),
        };
        let path = dir.join("done.json");
        let text = serde_json::to_string_pretty(&done).map_err(|e| BenchmarkError::Published(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| BenchmarkError::Io { path, source: e })?;
        Ok(done)
    }

    /// The evaluated DR-MARL: the [`BLEND`] of the fine-tuned run's last checkpoint with
    /// `marl`'s, written once into `DIR/train/<scenario>.dr-marl/blend/`.
    pub fn blend_dr_marl(&self, scenario: &str) -> Result<PathBuf, BenchmarkError> {
        let tuned_root = self.dir(scenario, DR_MARL).join("checkpoints");
        let tuned = policy::checkpoint::resolve(&tuned_root).map_err(|e| fail(scenario, format!("{e}")))?;
        crate::pipeline::blend_policies(
            &self.checkpoints(scenario, "marl"),
            &tuned,
            BLEND,
            &self.dir(scenario, DR_MARL).join("blend"),
        )
        .map_err(|e| fail(scenario, format!("blend: {e}")))
    }
}

/// The report's CB-WCE section: per scenario its iterations, the objective (mean window reward
/// of each iteration's new windows) by quarter of its iterations, the last quarter against the
/// best, and the final mean weights.
pub fn estimator_markdown(training: &Training, scenarios: &[String]) -> Result<String, BenchmarkError> {
    let mut rows = String::new();
    for scenario in scenarios {
        let Some(done) = training.estimator_done(scenario)? else { continue };
        let path = training.dir(scenario, "cb-wce").join("checkpoints").join("training.csv");
        let log = events::read_training_log(&path).map_err(|(line, message)| BenchmarkError::Record {
            path: path.clone(),
            line,
            message,
        })?;
        let objective: Vec<f64> = log.iter().map(|r| r.mean_reward_s).collect();
        let quarters = crate::pipeline::report::quarter_means(&objective);
        let cells = match quarters {
            Some(q) => {
                // The objective is the waiting the mixtures cause: higher is harder traffic.
                let best = q.iter().copied().fold(f64::MIN, f64::max);
                format!(
                    "{:.0} | {:.0} | {:.0} | {:.0} | {:+.1} %",
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    100.0 * (q[3] - best) / best.abs().max(1e-9)
                )
            }
            None => "– | – | – | – | –".to_owned(),
        };
        let weights = log
            .last()
            .map_or_else(String::new, |r| r.weights().iter().map(|w| format!("{w:.2}")).collect::<Vec<_>>().join(" "));
        rows += &format!("| {scenario} | {} | {} | {cells} | {weights} |\n", done.iterations, done.groups);
    }
    if rows.is_empty() {
        return Ok(String::new());
    }
    Ok(format!(
        "## The CB-WCE per scenario\n\n\
         Trained on the windows of `marl` run frozen, over the scenario's training groups (`groups/<scenario>/`). \
         Its objective is the mean window reward of each iteration's new windows (vehicle-seconds waiting in the net \
         and to enter); by quarter of its iterations, and the last quarter against the best (no collapse: within 5 %).\n\n\
         | scenario | iterations | groups | Q1 | Q2 | Q3 | Q4 | last vs best | final mean weights (g0 …) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---|\n{rows}\n"
    ))
}
