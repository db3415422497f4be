//! The learned rows of `launcher benchmark`: the phase-competition policy trained by PPO on one
//! RESCO scenario through the real service (a learner and actors as children, stopped and
//! resumed as a pipeline stage is), from scratch (`marl`) or from a max-pressure warm start
//! (`marl-warm`: demonstration updates on max-pressure's phases first, then PPO with a decaying
//! cloning term).
//!
//! A training run lives in `DIR/train/<scenario>.<controller>/`: the learner's config and
//! checkpoints, the children's logs, `updates.jsonl` (the learner's update lines) and
//! `episodes.jsonl` (every training episode's line, with its RESCO delay: the learning curve,
//! delay per training episode, as RESCO's published curves are). `done.json` marks it finished;
//! without it the same command resumes from the latest checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use learner::service::config::ServeTrainConfig;
use plumbing::events;
use serde::{Deserialize, Serialize};

use super::BenchmarkError;
use crate::pipeline::PipelineError;
use crate::pipeline::cluster::Cluster;

/// The learned controllers: PPO from scratch, from the max-pressure warm start, one policy
/// trained on every scenario of the benchmark at once, and one trained on all but the
/// `--transfer-to` scenario (evaluated there only).
pub const LEARNED: [&str; 5] = ["marl", "marl-warm", "marl-all", "marl-transfer", super::robust::DR_MARL];

/// The learned controllers that train on one scenario each (`dr-marl`: fine-tuned from `marl`
/// under the scenario's CB-WCE, [`super::robust`]).
pub const PER_SCENARIO: [&str; 3] = ["marl", "marl-warm", super::robust::DR_MARL];

/// The training run a learned controller's rows on `scenario` come from: its folder's name and
/// the scenarios its actors run. None: `controller` is not evaluated on `scenario`.
pub fn run_of(controller: &str, scenario: &str, all: &[String], transfer_to: &str) -> Option<(String, Vec<String>)> {
    match controller {
        "marl-all" => Some(("all".to_owned(), all.to_vec())),
        "marl-transfer" if scenario == transfer_to => {
            Some((format!("except-{transfer_to}"), all.iter().filter(|s| s.as_str() != transfer_to).cloned().collect()))
        }
        "marl-transfer" => None,
        _ => Some((scenario.to_owned(), vec![scenario.to_owned()])),
    }
}

/// RESCO's longest episode in decisions (arterial4x4: 3600 s at a 5 s step).
const RESCO_MAX_DECISIONS: usize = 720;

/// How much a learned controller trains per scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Budget {
    /// 20 episodes of the scenario's window.
    Quick,
    /// 100 episodes: IDQN's and MPLight's budget in RESCO (IPPO and FMA2C had 1400).
    Full,
}

impl Budget {
    /// Training episodes (whole windows) per scenario and learned controller.
    pub fn episodes(self) -> u64 {
        match self {
            Self::Quick => 20,
            Self::Full => 100,
        }
    }
}

/// What every training run of one benchmark shares.
#[derive(Debug, Clone)]
pub struct Training {
    /// Where the `actor` and `learner` binaries are.
    pub bin_dir: PathBuf,
    /// The benchmark's folder.
    pub out: PathBuf,
    /// The learner's base configuration (a phase-competition model).
    pub learner_config: PathBuf,
    pub budget: Budget,
    /// The demand groups' spec for `dr-marl` (`actor network derive --spec`).
    pub groups_spec: PathBuf,
    /// CB-WCE iterations per scenario for `dr-marl`.
    pub estimator_iterations: u64,
    /// Training episodes per run: the budget's, or `--episodes`.
    pub episodes: u64,
    /// `dr-marl`'s fine-tuning episodes (after `marl`'s): `--fine-tune-episodes`, or `episodes`.
    pub fine_tune_episodes: u64,
    /// `dr-marl`'s constant learning rate (`None`: the base config's).
    pub fine_tune_learning_rate: Option<f64>,
    /// `dr-marl`'s KL anchor to `marl` (`None`: the base config's, 0).
    pub fine_tune_anchor: Option<f64>,
    /// `dr-marl`'s blend chosen on the training groups with this many seeds
    /// ([`super::select`]); `None`: the fixed [`super::robust::BLEND`].
    pub select_blend: Option<u64>,
    /// Actors, each with its own SUMO; one episode from each per update.
    pub actors: usize,
    /// κ_b of the training reward (`--kappa-backlog`; 0: the paper's). A run's folder keeps it
    /// in `reward.json`; resuming or reusing the run with another is refused.
    pub kappa_backlog: f64,
    /// `--clearance-extension` of every actor (0: RESCO's fixed clearance); the benchmark's
    /// folder keeps it (`timing.json`).
    pub clearance_extension: u32,
    /// The learner's seed and the first actor's.
    pub seed: u64,
    /// Where `marl-transfer` is evaluated (trained on the suite's others).
    pub transfer_to: String,
}

/// The file of a run's folder that names the reward it trains on.
const REWARD_FILE: &str = "reward.json";

/// `reward.json`: the training reward's option beyond the paper.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainingReward {
    kappa_backlog: f64,
}

/// `done.json` of a finished training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainingDone {
    pub scenario: String,
    pub controller: String,
    pub budget: Budget,
    /// The episodes it was to train for (the budget's, or `--episodes`).
    pub budget_episodes: u64,
    /// The policy version reached (PPO and demonstration updates).
    pub version: u64,
    /// The version it started from (`dr-marl`: `marl`'s; 0 from scratch).
    #[serde(default)]
    pub init_version: u64,
    /// Of them, demonstration updates (the warm start's cloning).
    pub demonstration_updates: u64,
    /// Training episodes the actors finished (every run of this folder).
    pub episodes: u64,
    /// Their simulated seconds.
    pub simulated_s: u64,
    /// Wall time of the run that finished it (a resumed run: the part after resuming).
    pub wall_s: f64,
    /// The checkpoint the evaluation loads (`checkpoints/LATEST`, written on stop: an update
    /// in flight when the budget was reached may have added one version).
    #[serde(default)]
    pub checkpoint: Option<String>,
}

/// One training episode's line, as the actor printed it.
#[derive(Debug, Clone, Deserialize)]
pub struct TrainingEpisode {
    pub scenario: String,
    pub policy_version: u64,
    pub simulated_s: u64,
    pub delay_s: Option<f64>,
    pub demonstration: bool,
}

impl Training {
    /// The folder of one run (`run`: its scenario, `all` or `except-<scenario>`).
    pub fn dir(&self, run: &str, controller: &str) -> PathBuf {
        self.out.join("train").join(format!("{run}.{controller}"))
    }

    /// The checkpoints of a finished run (what the evaluation loads; for `dr-marl` its blend
    /// with `marl`, [`super::robust`], or the blend chosen on the training groups,
    /// [`super::select`]).
    pub fn checkpoints(&self, run: &str, controller: &str) -> PathBuf {
        let sub = match controller {
            super::robust::DR_MARL if self.select_blend.is_some() => super::select::SELECTED,
            super::robust::DR_MARL => "blend",
            _ => "checkpoints",
        };
        self.dir(run, controller).join(sub)
    }

    /// Actors of a run over `scenarios`: at least one per scenario.
    fn actors_for(&self, scenarios: usize) -> usize {
        self.actors.max(scenarios)
    }

    /// The episodes per scenario `controller` trains for: the budget's (`dr-marl`: its own).
    pub fn episodes_for(&self, controller: &str) -> u64 {
        if controller == super::robust::DR_MARL { self.fine_tune_episodes } else { self.episodes }
    }

    /// Updates of a run of `controller` over `scenarios`: its episodes per scenario.
    fn updates(&self, controller: &str, scenarios: usize) -> u64 {
        (self.episodes_for(controller) * scenarios as u64).div_ceil(self.actors_for(scenarios) as u64).max(1)
    }

    /// The warm start's demonstration updates: a tenth of the budget, at least one.
    fn demonstration_updates(&self, controller: &str) -> u64 {
        if controller == "marl-warm" { (self.updates(controller, 1) / 10).max(1) } else { 0 }
    }

    /// The finished run's record, if it finished.
    pub fn done(&self, scenario: &str, controller: &str) -> Result<Option<TrainingDone>, BenchmarkError> {
        let dir = self.dir(scenario, controller);
        self.check_reward(&dir)?;
        read_done(&dir.join("done.json"))
    }

    /// The actors' timing options beyond RESCO's protocol.
    pub fn timing_args(&self, actor: &mut Command) {
        if self.clearance_extension > 0 {
            actor.args(["--clearance-extension", &self.clearance_extension.to_string()]);
        }
    }

    /// Refuses a run's folder that trained on another reward than `--kappa-backlog` asks for.
    /// A folder without `reward.json` (written before the option existed) trained on κ_b = 0.
    fn check_reward(&self, dir: &Path) -> Result<(), BenchmarkError> {
        let path = dir.join(REWARD_FILE);
        let recorded = match std::fs::read_to_string(&path) {
            Ok(text) => {
                let reward: TrainingReward = serde_json::from_str(&text).map_err(|e| BenchmarkError::Record {
                    path: path.clone(),
                    line: e.line(),
                    message: e.to_string(),
                })?;
                reward.kappa_backlog
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let started = dir.join("done.json").is_file() || dir.join("checkpoints").join("LATEST").is_file();
                if !started {
                    return Ok(());
                }
                0.0
            }
            Err(e) => return Err(BenchmarkError::Io { path, source: e }),
        };
        if recorded != self.kappa_backlog {
            return Err(BenchmarkError::Record {
                path,
                line: 1,
                message: format!(
                    "this run trained with kappa_backlog {recorded} and the command asks for {}: give the same \
                     --kappa-backlog, or another --out",
                    self.kappa_backlog
                ),
            });
        }
        Ok(())
    }

    /// Writes the run's learner config from the base one: one episode per actor per update, the
    /// learning rate annealed over the budget, and for the warm start the cloning term.
    fn learner_config(&self, dir: &Path, controller: &str, scenarios: usize) -> Result<PathBuf, BenchmarkError> {
        let path = &self.learner_config;
        let text = std::fs::read_to_string(path).map_err(|e| BenchmarkError::Io { path: path.clone(), source: e })?;
        let mut config: ServeTrainConfig = toml::from_str(&text).map_err(|e| BenchmarkError::Record {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        let updates = self.updates(controller, scenarios);
        let actors = self.actors_for(scenarios);
        config.service.rollouts_per_update = actors;
        config.service.max_episode_steps = config.service.max_episode_steps.max(RESCO_MAX_DECISIONS);
        config.service.max_streams = config.service.max_streams.min(actors * 2);
        config.service.queue_episodes = config.service.queue_episodes.min(actors.max(2));
        config.service.seed = self.seed;
        // A fine-tuning's versions start at marl's: a constant learning rate, as the grid's
        // (`--fine-tune-learning-rate`, else the base config's), and the grid's anchor option.
        config.ppo.anneal_lr = controller != super::robust::DR_MARL;
        if controller == super::robust::DR_MARL {
            if let Some(lr) = self.fine_tune_learning_rate {
                config.ppo.learning_rate = lr;
            }
            if let Some(anchor) = self.fine_tune_anchor {
                config.ppo.anchor_coef = anchor;
            }
        }
        config.ppo.anneal_over_updates = updates;
        let demonstrations = self.demonstration_updates(controller);
        if demonstrations > 0 {
            config.ppo.bc_coef = 0.5;
            config.ppo.bc_decay_from_update = demonstrations;
            config.ppo.bc_decay_to_update = demonstrations + updates / 2;
            config.ppo.demonstration_learning_rate.get_or_insert(0.002);
        }
        config.validate().map_err(|e| BenchmarkError::Record {
            path: path.clone(),
            line: 0,
            message: format!("{e} (after the benchmark's settings)"),
        })?;
        let text = toml::to_string(&config).map_err(|e| BenchmarkError::Published(e.to_string()))?;
        let out = dir.join("learner.toml");
        std::fs::write(&out, text).map_err(|e| BenchmarkError::Io { path: out.clone(), source: e })?;
        Ok(out)
    }

    /// Trains `controller` in the folder of `run` on `scenarios` to the budget (resuming a cut
    /// run), then writes `done.json`. Over several scenarios, actor i runs scenario i mod n, in
    /// lockstep with the learner (`--lockstep 1`: each update takes one episode from every actor,
    /// so the short windows of small networks do not crowd out the long ones).
    pub fn train(
        &self,
        run: &str,
        scenarios: &[String],
        controller: &str,
        stop: &AtomicBool,
    ) -> Result<TrainingDone, BenchmarkError> {
        let scenario = run;
        let dir = self.dir(run, controller);
        let checkpoints = dir.join("checkpoints");
        self.check_reward(&dir)?;
        std::fs::create_dir_all(&checkpoints)
            .map_err(|e| BenchmarkError::Io { path: checkpoints.clone(), source: e })?;
        let reward = dir.join(REWARD_FILE);
        let text = serde_json::to_string(&TrainingReward { kappa_backlog: self.kappa_backlog })
            .map_err(|e| BenchmarkError::Published(e.to_string()))?;
        std::fs::write(&reward, text + "\n").map_err(|e| BenchmarkError::Io { path: reward.clone(), source: e })?;
        let pipeline = |e: PipelineError| match e {
            PipelineError::Stopped => BenchmarkError::Stopped,
            e => BenchmarkError::Training {
                scenario: scenario.to_owned(),
                controller: controller.to_owned(),
                message: e.to_string(),
            },
        };
        // DR-MARL fine-tunes `marl` under the scenario's CB-WCE (trained first when it is not).
        let fine_tune =
            if controller == super::robust::DR_MARL { Some(self.fine_tune_inputs(scenario, stop)?) } else { None };
        let config = self.learner_config(&dir, controller, scenarios.len())?;
        let mut descriptions = Vec::new();
        for name in scenarios {
            let describe = dir.join(if scenarios.len() == 1 {
                "describe.json".to_owned()
            } else {
                format!("describe-{name}.json")
            });
            let out = Command::new(self.bin_dir.join("actor"))
                .args(["network", "describe", "--resco", name])
                .output()
                .map_err(|e| BenchmarkError::Io { path: self.bin_dir.join("actor"), source: e })?;
            if !out.status.success() {
                return Err(BenchmarkError::Training {
                    scenario: name.clone(),
                    controller: controller.to_owned(),
                    message: format!("actor network describe: {}", String::from_utf8_lossy(&out.stderr)),
                });
            }
            std::fs::write(&describe, &out.stdout)
                .map_err(|e| BenchmarkError::Io { path: describe.clone(), source: e })?;
            descriptions.push(describe);
        }

        let token = plumbing::process::random_token()
            .map_err(|e| BenchmarkError::Io { path: "/dev/urandom".into(), source: e })?;
        let mut cluster = Cluster::new(&dir.join("logs"), &token).map_err(pipeline)?;
        let resumed = checkpoints.join("LATEST").is_file();
        // The fine-tuning's versions continue from `marl`'s; the learner trains no further.
        let target = self.updates(controller, scenarios.len()) + fine_tune.as_ref().map_or(0, |f| f.init_version);
        let mut learner = Command::new(self.bin_dir.join("learner"));
        learner.args(["serve-train", "--listen", "127.0.0.1:0", "--until-version", &target.to_string()]);
        learner.arg("--checkpoint-dir").arg(&checkpoints);
        // OUT/tensorboard/<scenario>.<controller>: `tensorboard --logdir OUT/tensorboard` lines
        // the runs up.
        learner.arg("--tensorboard").arg(self.out.join("tensorboard").join(format!("{run}.{controller}")));
        for describe in &descriptions {
            learner.arg("--describe").arg(describe);
        }
        if resumed {
            learner.arg("--resume").arg(&checkpoints);
        } else {
            learner.arg("--config").arg(&config);
            if let Some(f) = &fine_tune {
                learner.arg("--init").arg(&f.init);
            }
        }
        cluster.spawn("learner", learner).map_err(pipeline)?;
        let url = crate::pipeline::listening(&mut cluster, "learner", stop).map_err(pipeline)?;
        // The fine-tuning's demand: the frozen CB-WCE's mixtures over the groups.
        let scheduler = match &fine_tune {
            Some(f) => {
                let mut c = Command::new(self.bin_dir.join("scheduler"));
                c.args(["serve", "--listen", "127.0.0.1:0", "--mode", "frozen", "--estimator"]).arg(&f.estimator);
                c.args(["--seed", &(self.seed + 100).to_string()]);
                c.args(["--even-share", &super::robust::EVEN_SHARE.to_string()]);
                cluster.spawn("scheduler", c).map_err(pipeline)?;
                Some(crate::pipeline::listening(&mut cluster, "scheduler", stop).map_err(pipeline)?)
            }
            None => None,
        };

        // A resumed run's actors take seeds after every earlier run's: none replays an episode.
        let episodes_path = dir.join("episodes.jsonl");
        let earlier = read_episodes(&episodes_path)?;
        let demonstrations = self.demonstration_updates(controller);
        for i in 0..self.actors_for(scenarios.len()) {
            let name = format!("actor-{i}");
            let seed = self.seed + i as u64 + 1000 * earlier.len() as u64;
            let mut actor = Command::new(self.bin_dir.join("actor"));
            let on = &scenarios[i % scenarios.len()];
            actor.args(["network", "train-worker", "--resco", on, "--actor-id", &name]);
            actor.args(["--seed", &seed.to_string(), "--learner", &url]);
            actor.args(["--kappa-backlog", &self.kappa_backlog.to_string()]);
            self.timing_args(&mut actor);
            if scenarios.len() > 1 {
                actor.args(["--lockstep", "1"]);
            }
            if demonstrations > 0 {
                actor.args(["--expert", "--demonstrate-until-version", &demonstrations.to_string()]);
            }
            if let (Some(f), Some(url)) = (&fine_tune, &scheduler) {
                actor.arg("--groups").arg(&f.groups).args(["--scheduler", url]);
            }
            cluster.spawn(&name, actor).map_err(pipeline)?;
        }

        let open = |path: &Path| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|e| BenchmarkError::Io { path: path.to_owned(), source: e })
        };
        let mut updates_log = open(&dir.join("updates.jsonl"))?;
        let mut episodes_log = open(&episodes_path)?;
        let started = Instant::now();
        let mut recent: Vec<f64> = earlier.iter().filter_map(|e| e.delay_s).collect();
        let reached = cluster.wait_for(None, stop, |e| {
            if e.from.starts_with("actor-") && e.line.contains("\"event\":\"episode\"") {
                let _ = writeln!(episodes_log, "{}", e.line);
                if let Ok(episode) = serde_json::from_str::<TrainingEpisode>(&e.line)
                    && let Some(d) = episode.delay_s
                {
                    recent.push(d);
                }
                return None;
            }
            let events::Event::Update(update) = &e.event else { return None };
            if e.from != "learner" {
                return None;
            }
            let _ = writeln!(updates_log, "{}", e.line);
            let version = update.stats.policy_version;
            let last: Vec<f64> = recent.iter().rev().take(10).copied().collect();
            eprintln!(
                "[benchmark] {scenario} {controller} {:>5.0} s | version {version}/{target} | {:.0} env steps/s | \
                 delay of the last {} training episodes {:.2} s",
                started.elapsed().as_secs_f64(),
                update.env_steps_per_s,
                last.len(),
                last.iter().sum::<f64>() / last.len().max(1) as f64,
            );
            (version >= target).then_some(version)
        });
        let statuses = cluster.stop();
        let mut version = reached.map_err(pipeline)?;
        for (name, status) in &statuses {
            if !status.is_some_and(|s| s.success()) {
                eprintln!("[benchmark] {scenario} {controller}: {name} did not stop cleanly ({status:?})");
            }
        }
        // What arrived while the stage stopped: an update from a batch that filled meanwhile
        // (its version is in the final checkpoint) and the actors' last episodes.
        for e in cluster.drain() {
            if e.from.starts_with("actor-") && e.line.contains("\"event\":\"episode\"") {
                let _ = writeln!(episodes_log, "{}", e.line);
            } else if let (events::Event::Update(update), "learner") = (&e.event, e.from.as_str()) {
                let _ = writeln!(updates_log, "{}", e.line);
                version = version.max(update.stats.policy_version);
            }
        }
        drop(episodes_log);
        let episodes = read_episodes(&episodes_path)?;
        let done = TrainingDone {
            scenario: scenario.to_owned(),
            controller: controller.to_owned(),
            budget: self.budget,
            budget_episodes: self.episodes_for(controller),
            version,
            init_version: fine_tune.as_ref().map_or(0, |f| f.init_version),
            demonstration_updates: demonstrations,
            episodes: episodes.len() as u64,
            simulated_s: episodes.iter().map(|e| e.simulated_s).sum(),
            wall_s: started.elapsed().as_secs_f64(),
            checkpoint: std::fs::read_to_string(checkpoints.join("LATEST")).ok().map(|s| s.trim().to_owned()),
        };
        if fine_tune.is_some() {
            self.blend_dr_marl(scenario)?;
        }
        let path = dir.join("done.json");
        let text = serde_json::to_string_pretty(&done).map_err(|e| BenchmarkError::Published(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| BenchmarkError::Io { path, source: e })?;
        Ok(done)
    }
}

/// A finished stage's `done.json`; none when the stage has not finished.
pub(super) fn read_done<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>, BenchmarkError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| BenchmarkError::Record {
            path: path.to_owned(),
            line: 1,
            message: e.to_string(),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(BenchmarkError::Io { path: path.to_owned(), source: e }),
    }
}

/// The training episodes of one run folder (none before it started).
pub fn read_episodes(path: &Path) -> Result<Vec<TrainingEpisode>, BenchmarkError> {
    super::read_jsonl(path)
}

/// RESCO's IDQN and MPLight budget, simulated seconds (100 episodes of 3600 s).
const RESCO_SHORT_BUDGET_S: f64 = 100.0 * 3600.0;

/// The mean of the last `n` of `values` (all of them when fewer).
fn tail_mean(values: &[f64], n: usize) -> Option<f64> {
    let tail = &values[values.len().saturating_sub(n)..];
    (!tail.is_empty()).then(|| tail.iter().sum::<f64>() / tail.len() as f64)
}

/// The report's training section: per scenario each learned controller's budget against
/// RESCO's, its learning curve (`DIR/curves/<scenario>.png`), and where it ended against its
/// teacher and the published agents; then the suite's goals.
pub fn training_markdown(
    training: &Training,
    scenarios: &[String],
    controllers: &[String],
    records: &[plumbing::events::NetRolloutRecord],
    published: &std::collections::BTreeMap<String, std::collections::BTreeMap<String, super::Published>>,
) -> Result<String, BenchmarkError> {
    use crate::pipeline::report::{Line, chart, register_font};
    let learned: Vec<&String> = controllers.iter().filter(|c| LEARNED.contains(&c.as_str())).collect();
    let suite: Vec<String> = super::RESCO.iter().map(|s| s.to_string()).collect();
    if learned.is_empty() {
        return Ok(String::new());
    }
    let figure = |e: PipelineError| BenchmarkError::Published(e.to_string());
    register_font().map_err(figure)?;
    let curves = training.out.join("curves");
    std::fs::create_dir_all(&curves).map_err(|e| BenchmarkError::Io { path: curves.clone(), source: e })?;
    let eval_mean = |scenario: &str, controller: &str| {
        let rs: Vec<f64> = records
            .iter()
            .filter(|r| r.scenario == scenario && r.controller == controller)
            .map(|r| r.delay_s)
            .collect();
        (!rs.is_empty()).then(|| rs.iter().sum::<f64>() / rs.len() as f64)
    };
    // The seeds of a controller on a scenario that left at least 1 % of the route file's
    // vehicles never inserted (gridlocked), of its evaluated seeds.
    let gridlocked = |scenario: &str, controller: &str| {
        let rs: Vec<&events::NetRolloutRecord> =
            records.iter().filter(|r| r.scenario == scenario && r.controller == controller).collect();
        let over = rs.iter().filter(|r| r.never_inserted as f64 >= GRIDLOCK_SHARE * r.vehicles as f64).count();
        (over, rs.len())
    };
    let mut md = String::from("## Training\n\n");
    md += &format!(
        "`marl` and `marl-warm` trained on their scenario alone, through the learner service and {} actors \
         (one episode of the whole window from each per update), {} episodes (the `{:?}` budget; RESCO's IDQN and \
         MPLight had 100 episodes of 3600 s, IPPO and FMA2C 1400). `marl` starts from random weights; `marl-warm` \
         first clones max-pressure (its demonstration updates) and then trains by PPO with a cloning term that \
         decays to 0 at half the budget. `marl-all` is one policy trained on all eight scenarios at once (one \
         actor per scenario, each update one episode from every actor), `marl-transfer` the same on the seven \
         others than the scenario it is evaluated on; their rows count this scenario's episodes of the run (the \
         wall time and updates are the whole run's). `dr-marl` is `marl` fine-tuned for {} episodes under the \
         scenario's CB-WCE; its row counts the fine-tuning's updates and episodes (after `marl`'s), and its \
         evaluation is the 0.5 blend with `marl`. A training episode's delay is RESCO's, of the stochastic policy that \
         drove it (as RESCO's published curves are of their training episodes); the table's evaluation is the \
         deterministic policy over the seeds above.\n\n",
        training.actors, training.episodes, training.budget, training.fine_tune_episodes
    );
    md += "| scenario | controller | updates (demonstration) | episodes | simulated s | × RESCO's 100 episodes | wall s | first 10 training episodes (s) | last 10 (s) | evaluated (s) |\n";
    md += "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n";
    let mut goals = Goals::default();
    let mut figures = String::new();
    for scenario in scenarios {
        let mut lines = Vec::new();
        // Where the curves end and our classical controllers are: published levels above twice
        // that are named below the figure instead of drawn (they would flatten the curves).
        let mut top: f64 = 0.0;
        for controller in &learned {
            let Some((run, _)) = run_of(controller, scenario, &suite, &training.transfer_to) else { continue };
            let Some(done) = training.done(&run, controller)? else { continue };
            // This scenario's training episodes (none for the transfer: it never trained here).
            let episodes: Vec<TrainingEpisode> = read_episodes(&training.dir(&run, controller).join("episodes.jsonl"))?
                .into_iter()
                .filter(|e| e.scenario == *scenario)
                .collect();
            let delays: Vec<f64> = episodes.iter().filter_map(|e| e.delay_s).collect();
            let first = delays.iter().take(10).copied().collect::<Vec<_>>();
            let cell = |v: Option<f64>| v.map_or_else(|| "–".to_owned(), |v| format!("{v:.2}"));
            md += &format!(
                "| {scenario} | {controller} | {} ({}) | {} | {} | {:.2} | {:.0} | {} | {} | {} |\n",
                done.version - done.init_version,
                done.demonstration_updates,
                episodes.len(),
                episodes.iter().map(|e| e.simulated_s).sum::<u64>(),
                episodes.iter().map(|e| e.simulated_s).sum::<u64>() as f64 / RESCO_SHORT_BUDGET_S,
                done.wall_s,
                cell(tail_mean(&first, 10)),
                cell(tail_mean(&delays, 10)),
                cell(eval_mean(scenario, controller)),
            );
            if delays.is_empty() {
                continue;
            }
            let rolling: Vec<(f64, f64)> =
                (0..delays.len()).map(|i| (i as f64 + 1.0, tail_mean(&delays[..=i], 10).unwrap_or(f64::NAN))).collect();
            top = rolling.last().map_or(top, |p| top.max(p.1));
            lines.push(Line {
                label: format!("{controller} (mean of the last 10 training episodes)"),
                points: rolling,
                band: None,
            });
        }
        if lines.is_empty() {
            continue;
        }
        let x1 = lines.iter().map(|l| l.points.len()).max().unwrap_or(1) as f64;
        let level = |label: String, y: f64| Line { label, points: vec![(1.0, y), (x1, y)], band: None };
        for classical in ["max-pressure", "greedy", "fixed-time"] {
            if let Some(m) = eval_mean(scenario, classical) {
                top = top.max(m);
                lines.push(level(format!("ours: {classical}"), m));
            }
        }
        let mut left_off = Vec::new();
        if let Some(agents) = published.get(scenario) {
            for (agent, p) in agents {
                if p.last10 <= 2.0 * top {
                    lines.push(level(format!("RESCO {agent} last-10"), p.last10));
                } else {
                    left_off.push(format!("{agent} {:.1} s", p.last10));
                }
            }
        }
        let path = curves.join(format!("{scenario}.png"));
        chart(&path, &format!("{scenario}: delay per training episode"), "training episode", "delay (s)", &lines)
            .map_err(figure)?;
        figures += &format!("![{scenario}](curves/{scenario}.png)\n\n");
        if !left_off.is_empty() {
            figures += &format!("Published last-10 levels above the plot: {}.\n\n", left_off.join(", "));
        }
        goals.count(scenario, &eval_mean, &gridlocked, published);
    }
    md += "\n";
    md += &figures;
    md += &goals.markdown();
    Ok(md)
}

/// A rollout gridlocked: at least this share of the route file's vehicles never inserted.
const GRIDLOCK_SHARE: f64 = 0.01;

/// The goals, counted over the scenarios that have them.
#[derive(Debug, Default)]
struct Goals {
    scenarios: usize,
    below_published: Vec<String>,
    /// Per scenario, the better learned controller and its gridlocked seeds of its seeds.
    gridlocks: Vec<(String, String, usize, usize)>,
    below_max_pressure: Vec<String>,
    scratch_reaches_max_pressure: Vec<String>,
    warm_below_teacher: Vec<String>,
}

impl Goals {
    fn count(
        &mut self,
        scenario: &str,
        eval_mean: &dyn Fn(&str, &str) -> Option<f64>,
        gridlocked: &dyn Fn(&str, &str) -> (usize, usize),
        published: &std::collections::BTreeMap<String, std::collections::BTreeMap<String, super::Published>>,
    ) {
        let Some(mp) = eval_mean(scenario, "max-pressure") else { return };
        let Some((better, best)) =
            LEARNED.iter().filter_map(|c| eval_mean(scenario, c).map(|m| (*c, m))).min_by(|a, b| a.1.total_cmp(&b.1))
        else {
            return;
        };
        self.scenarios += 1;
        let (over, seeds) = gridlocked(scenario, better);
        self.gridlocks.push((scenario.to_owned(), better.to_owned(), over, seeds));
        let lowest = published.get(scenario).and_then(|a| a.values().map(|p| p.last10).min_by(f64::total_cmp));
        if lowest.is_some_and(|l| best <= l) {
            self.below_published.push(scenario.to_owned());
        }
        if best <= mp {
            self.below_max_pressure.push(scenario.to_owned());
        }
        if eval_mean(scenario, "marl").is_some_and(|m| m <= mp) {
            self.scratch_reaches_max_pressure.push(scenario.to_owned());
        }
        if eval_mean(scenario, "marl-warm").is_some_and(|m| m < mp) {
            self.warm_below_teacher.push(scenario.to_owned());
        }
    }

    fn markdown(&self) -> String {
        let list = |v: &Vec<String>| if v.is_empty() { "none".to_owned() } else { v.join(", ") };
        let clear: Vec<String> = self.gridlocks.iter().filter(|g| g.2 == 0).map(|g| g.0.clone()).collect();
        let locked: Vec<String> = self
            .gridlocks
            .iter()
            .filter(|g| g.2 > 0)
            .map(|(scenario, controller, over, seeds)| format!("{scenario}: {controller} on {over} of {seeds} seeds"))
            .collect();
        let mut text = format!(
            "### Goals, over the {} scenarios with a learned controller and max-pressure evaluated\n\n\
             - Our better learned controller at or below the lowest published last-10 mean: {} of them ({}).\n\
             - At or below our max-pressure: {} ({}).\n\
             - PPO from scratch (`marl`) at or below our max-pressure: {} ({}).\n\
             - The warm start (`marl-warm`) below its teacher, max-pressure: {} ({}).\n",
            self.scenarios,
            self.below_published.len(),
            list(&self.below_published),
            self.below_max_pressure.len(),
            list(&self.below_max_pressure),
            self.scratch_reaches_max_pressure.len(),
            list(&self.scratch_reaches_max_pressure),
            self.warm_below_teacher.len(),
            list(&self.warm_below_teacher),
        );
        text += &format!(
            "- No evaluation seed of the better learned controller gridlocked (never-inserted vehicles at {} % or \
             more of the route file's): {} ({}); gridlocked: {}.\n\n",
            GRIDLOCK_SHARE * 100.0,
            clear.len(),
            list(&clear),
            list(&locked),
        );
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_learned_controller_has_its_run_and_the_transfer_only_its_held_out_scenario() {
        // DR-MARL trains per scenario.
        assert_eq!(run_of("dr-marl", "cologne8", &[], "cologne8"), Some(("cologne8".into(), vec!["cologne8".into()])));
        let suite: Vec<String> = super::super::RESCO.iter().map(|s| s.to_string()).collect();
        assert_eq!(run_of("marl", "cologne1", &suite, "cologne8"), Some(("cologne1".into(), vec!["cologne1".into()])));
        assert_eq!(run_of("marl-warm", "grid4x4", &suite, "cologne8").unwrap().0, "grid4x4");
        let (run, on) = run_of("marl-all", "cologne1", &suite, "cologne8").unwrap();
        assert_eq!((run.as_str(), on.len()), ("all", 8));
        assert_eq!(run_of("marl-transfer", "cologne1", &suite, "cologne8"), None);
        let (run, on) = run_of("marl-transfer", "cologne8", &suite, "cologne8").unwrap();
        assert_eq!(run, "except-cologne8");
        assert_eq!(on.len(), 7);
        assert!(!on.contains(&"cologne8".to_owned()));
    }

    #[test]
    fn the_goals_name_the_better_learned_controller_and_its_gridlocked_seeds() {
        let mean = |scenario: &str, controller: &str| match (scenario, controller) {
            (_, "max-pressure") => Some(100.0),
            ("a", "marl") => Some(80.0),
            ("a", "marl-warm") => Some(90.0),
            ("b", "marl") => Some(120.0),
            ("b", "marl-warm") => Some(110.0),
            _ => None,
        };
        // marl on a: no seed over 1 %; marl-warm on b: 2 of 10 (marl's 9 of 10 do not count).
        let locked = |scenario: &str, controller: &str| match (scenario, controller) {
            ("b", "marl-warm") => (2, 10),
            ("b", "marl") => (9, 10),
            _ => (0, 10),
        };
        let mut goals = Goals::default();
        goals.count("a", &mean, &locked, &Default::default());
        goals.count("b", &mean, &locked, &Default::default());
        let text = goals.markdown();
        assert!(text.contains("- At or below our max-pressure: 1 (a).\n- PPO"), "{text}");
        assert!(
            text.contains("gridlocked (never-inserted vehicles at 1 % or more of the route file's): 1 (a); gridlocked: b: marl-warm on 2 of 10 seeds.\n\n"),
            "{text}"
        );
    }

    /// The full budget's training into `out`, 2 actors, with `kappa_backlog`.
    fn full_budget(out: &Path, kappa_backlog: f64) -> Training {
        Training {
            bin_dir: PathBuf::new(),
            out: out.to_owned(),
            learner_config: PathBuf::new(),
            budget: Budget::Full,
            groups_spec: PathBuf::new(),
            estimator_iterations: 50,
            episodes: 100,
            fine_tune_episodes: 40,
            fine_tune_learning_rate: None,
            fine_tune_anchor: None,
            select_blend: None,
            actors: 2,
            kappa_backlog,
            clearance_extension: 0,
            seed: 1,
            transfer_to: "cologne8".into(),
        }
    }

    #[test]
    fn a_run_over_several_scenarios_has_an_actor_for_each_and_their_episodes_in_its_budget() {
        let training = full_budget(Path::new(""), 0.0);
        assert_eq!((training.actors_for(1), training.updates("marl", 1)), (2, 50));
        assert_eq!((training.actors_for(8), training.updates("marl-all", 8)), (8, 100));
        assert_eq!(training.updates("dr-marl", 1), 20, "the fine-tuning's own episodes");
        assert_eq!((training.demonstration_updates("marl-warm"), training.demonstration_updates("marl")), (5, 0));
    }

    #[test]
    fn a_run_folder_refuses_another_training_reward_and_an_old_folder_counts_as_the_papers() {
        let out = tempfile::tempdir().expect("tempdir");
        let (paper, backlog) = (full_budget(out.path(), 0.0), full_budget(out.path(), 1.0));
        let dir = paper.dir("cologne8", "marl");
        // Nothing trained yet: any reward may start.
        assert!(backlog.check_reward(&dir).is_ok());
        // A run finished before reward.json existed trained the paper's reward.
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        std::fs::write(dir.join("checkpoints").join("LATEST"), "update-00000050").unwrap();
        assert!(paper.check_reward(&dir).is_ok());
        let refused = backlog.done("cologne8", "marl").expect_err("another reward").to_string();
        assert!(
            refused.contains("reward.json") && refused.contains("kappa_backlog 0 and the command asks for 1"),
            "{refused}"
        );
        // A recorded reward is kept to: the paper's is refused where 1 trained.
        std::fs::write(dir.join(REWARD_FILE), "{\"kappa_backlog\":1.0}\n").unwrap();
        assert!(backlog.check_reward(&dir).is_ok());
        let refused = paper.check_reward(&dir).expect_err("another reward").to_string();
        assert!(refused.contains("kappa_backlog 1 and the command asks for 0"), "{refused}");
        // A broken record names its file.
        std::fs::write(dir.join(REWARD_FILE), "{\"kappa\":1}").unwrap();
        let broken = backlog.check_reward(&dir).expect_err("broken").to_string();
        assert!(broken.contains("reward.json, line 1") && broken.contains("kappa_backlog"), "{broken}");
    }
}
