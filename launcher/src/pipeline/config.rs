//! The pipeline's configuration: one TOML file (`configs/paper.toml`, `configs/quick.toml`,
//! `configs/smoke.toml`), every table required so that a budget is always written down, every
//! field checked with an error that names it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use learner::service::config::ServeTrainConfig;

use super::PipelineError;

/// The whole pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub run: RunConfig,
    /// The learner of the training stages (`[learner.service]`, `[learner.model]`,
    /// `[learner.ppo]`, as `learner serve-train --config` reads them); the pipeline sets
    /// `rollouts_per_update` and `max_episode_steps` per stage.
    #[serde(default)]
    pub learner: ServeTrainConfig,
    /// What every actor of every stage and of the evaluation runs under, beside its
    /// configuration file: the one signal timing of all controllers and the policy's encodings.
    #[serde(default)]
    pub actor: ActorSettings,
    pub baseline: BaselineStage,
    pub estimator: EstimatorStage,
    pub dr_marl: DrMarlStage,
    pub evaluation: EvaluationStage,
}

/// What every stage shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Actor processes (one SUMO each) in every training stage.
    pub actors: usize,
    /// Actor i of a stage uses seed `seed + i` (evaluation has its own seed).
    pub seed: u64,
    /// The actors' configuration file.
    #[serde(default = "default_actor_config")]
    pub actor_config: PathBuf,
    /// Length of a scheduler window, simulated seconds (the paper: 600).
    pub window_s: usize,
    /// Warm-up before an episode's first window of the estimator and DR-MARL stages, under a
    /// random mixture, simulated seconds (not trained on; the baseline has its own).
    pub warmup_s: usize,
}

/// Settings passed to every actor as `--set` overrides of its configuration file; a field left
/// out keeps the file's value. The learner's `obs_dim` and `action_count` follow from them.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorSettings {
    /// `signal.min_green_s`: the one minimum green of every controller, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_green_s: Option<u32>,
    /// `signal.actions`: `phases` (the paper's 8) or `keep-or-phase` (a 9th action keeps the phase).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actions: Option<String>,
    /// `observation.phase_encoding`: `ordinal` (the paper's 79 features) or `one-hot` (86).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_encoding: Option<String>,
    /// `observation.pressure_features`: append each phase's max-pressure (8 more features).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pressure_features: Option<bool>,
    /// Any other field of the actors' configuration, as nested tables in its own layout
    /// (`[actor.set.reward] kappa_backlog = 0.5`). These must not change the observation's or the
    /// action's size, which follow from the fields above.
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub set: toml::Table,
}

impl ActorSettings {
    /// The `--set KEY=VALUE` arguments of an actor command line.
    pub fn overrides(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(g) = self.min_green_s {
            out.push(format!("signal.min_green_s={g}"));
        }
        if let Some(a) = &self.actions {
            out.push(format!("signal.actions={a}"));
        }
        if let Some(p) = &self.phase_encoding {
            out.push(format!("observation.phase_encoding={p}"));
        }
        if let Some(p) = self.pressure_features {
            out.push(format!("observation.pressure_features={p}"));
        }
        out.extend(self.set_overrides());
        out.into_iter().flat_map(|o| ["--set".to_owned(), o]).collect()
    }

    /// The `[actor.set]` fields as `KEY=VALUE` items, the value in TOML syntax.
    pub fn set_overrides(&self) -> Vec<String> {
        let mut leaves = Vec::new();
        leaves_of("", &self.set, &mut leaves);
        leaves.into_iter().map(|(key, value)| format!("{key}={value}")).collect()
    }

    /// The overrides that change how the signals may switch (the minimum green), which is all
    /// that a classical controller's decisions depend on.
    pub fn signal_overrides(&self) -> Vec<String> {
        let timing = ActorSettings { min_green_s: self.min_green_s, ..Default::default() };
        timing.overrides()
    }

    /// Features of an observation under these settings (the actor's `ObservationConfig::dim`).
    pub fn obs_dim(&self) -> usize {
        let base = if self.phase_encoding.as_deref() == Some("one-hot") { 86 } else { 79 };
        base + if self.pressure_features == Some(true) { 8 } else { 0 }
    }

    /// Actions of the policy under these settings (the actor's `ActionEncoding::count`).
    pub fn action_count(&self) -> usize {
        if self.actions.as_deref() == Some("keep-or-phase") { 9 } else { 8 }
    }

    fn validate(&self) -> Result<(), String> {
        if self.min_green_s == Some(0) {
            return Err("`actor.min_green_s` must be at least 1".to_owned());
        }
        if let Some(a) = self.actions.as_deref().filter(|a| !["phases", "keep-or-phase"].contains(a)) {
            return Err(format!("`actor.actions` is `{a}`; known: phases, keep-or-phase"));
        }
        if let Some(p) = self.phase_encoding.as_deref().filter(|p| !["ordinal", "one-hot"].contains(p)) {
            return Err(format!("`actor.phase_encoding` is `{p}`; known: ordinal, one-hot"));
        }
        let mut leaves = Vec::new();
        leaves_of("", &self.set, &mut leaves);
        for (key, _) in leaves {
            if SIZED.contains(&key.as_str()) {
                return Err(format!(
                    "`actor.set.{key}` changes the observation or action size: use its own `actor` field"
                ));
            }
        }
        Ok(())
    }
}

/// Actor fields with their own `ActorSettings` field, since the learner's sizes follow from them.
const SIZED: [&str; 4] =
    ["signal.min_green_s", "signal.actions", "observation.phase_encoding", "observation.pressure_features"];

/// `table`'s leaves with their dotted keys (`a.b.c`).
fn leaves_of<'a>(prefix: &str, table: &'a toml::Table, out: &mut Vec<(String, &'a toml::Value)>) {
    for (key, value) in table {
        let key = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
        match value {
            toml::Value::Table(t) => leaves_of(&key, t, out),
            v => out.push((key, v)),
        }
    }
}

/// How the baseline policy starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BaselineInit {
    /// From freshly initialised weights (the paper).
    #[default]
    Scratch,
    /// Cloned from max-pressure: demonstration episodes first (the actors run max-pressure and
    /// stream its decisions), then PPO with a cloning term on max-pressure's relabelled
    /// decisions whose weight decays to zero.
    MaxPressure,
}

fn default_actor_config() -> PathBuf {
    PathBuf::from("configs/actor.toml")
}

/// Stage 1: baseline PPO on the even demand.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineStage {
    /// Episode horizon H, simulated seconds (the paper: 900).
    pub horizon_s: usize,
    /// Rollouts per PPO iteration (the paper: 10).
    pub rollouts: usize,
    /// PPO iterations (the paper: 3000), demonstration updates included.
    pub updates: u64,
    /// Warm-up before each episode, under the even demand, simulated seconds (the paper: none).
    #[serde(default)]
    pub warmup_s: usize,
    /// `scratch` (the paper) or `max-pressure` (a warm start cloned from max-pressure).
    #[serde(default)]
    pub init: BaselineInit,
    /// With `max-pressure`: the first updates whose episodes are demonstrations (pure cloning of
    /// max-pressure's decisions and a critic fitted to its returns).
    #[serde(default)]
    pub demonstration_updates: u64,
    /// With `max-pressure`: weight of the cloning term on the policy's own episodes (each state
    /// relabelled with max-pressure's decision, as DAgger does) right after the demonstrations.
    #[serde(default)]
    pub bc_coef: f64,
    /// With `max-pressure`: updates over which that weight decays linearly to zero.
    #[serde(default)]
    pub bc_decay_updates: u64,
}

/// Stage 2: the CB-WCE trained against the frozen baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorStage {
    /// Episode horizon, simulated seconds (the paper: 9600 = 16 windows).
    pub horizon_s: usize,
    /// Rollouts per estimator iteration (the paper: 8).
    pub rollouts: usize,
    /// Estimator iterations (the paper: 50).
    pub iterations: u64,
    /// Fields of the scheduler's `[estimator]` table for this stage and the co-trained one
    /// (`reward`, `update`, `baseline`, `alpha_max`, `entropy_coef`, `epochs`, …; see
    /// `scheduler::config::EstimatorConfig`); empty: the paper's estimator. The scheduler checks
    /// them and names a bad field when the stage starts.
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub settings: toml::Table,
}

/// Stage 3: DR-MARL, PPO fine-tuning from the baseline under the frozen estimator's mixtures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrMarlStage {
    /// Episode horizon, simulated seconds (the paper: 9600).
    pub horizon_s: usize,
    /// Rollouts per PPO iteration (the paper: 2).
    pub rollouts: usize,
    /// PPO iterations after the baseline (the paper: 400).
    pub updates: u64,
    /// Learning rate of the fine-tuning, constant (default: `learner.ppo.learning_rate`); the
    /// baseline's annealed schedule has run out by the time fine-tuning starts.
    #[serde(default)]
    pub learning_rate: Option<f64>,
    /// Also train the co-trained variant, whose estimator keeps learning against the evolving
    /// policy (the paper's future work), for the same budget.
    #[serde(default)]
    pub co_train: bool,
    /// The share of fine-tuning windows that get the even baseline demand instead of the
    /// estimator's mixture (the scheduler's `even_share`): a guard against trading the traffic
    /// the baseline learned, and unseen traffic like group 8, for the worst case. 0: the paper.
    #[serde(default)]
    pub even_share: f64,
    /// The share of fine-tuning episodes held on one training group for every window (the
    /// scheduler's `held_share`), the group drawn by how hard its held windows were so far:
    /// the evaluation holds one group for an hour, the estimator chooses one window at a time
    /// (issue 32). 0: the paper.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub held_share: f64,
    /// The held draw's softmax temperature (the scheduler's `held_temperature`, default 0.1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_temperature: Option<f64>,
    /// Weight of the anchor term `KL(π_baseline ‖ π)` in the fine-tuning loss (the learner's
    /// `ppo.anchor_coef`, anchored to the baseline checkpoint): the second guard, which holds the
    /// policy near the baseline on every state it visits, not only on even-demand windows.
    /// 0: the paper (no anchor).
    #[serde(default)]
    pub anchor_coef: f64,
    /// The policy the evaluation runs as `dr-marl`: the weight-space blend
    /// `θ_baseline + blend · (θ_fine-tuned − θ_baseline)` (`policy::model::blend`, the WiSE-FT
    /// recipe), the third guard of the traffic fine-tuning never saw. 1: the fine-tuned weights
    /// as they are (the paper). Below 1 the fine-tuned weights are also evaluated, as
    /// `dr-marl-tuned`. Chosen before the evaluation and never from group 8.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub blend: f64,
    /// The fine-tuned weights `dr-marl` blends (and `dr-marl-tuned` runs): the parameter mean
    /// of the stage's last `average_last` checkpoints, one every `learner.service.checkpoint_every`
    /// updates (`policy::model::average`, tail averaging) instead of the last checkpoint alone
    /// (issue 32: which update ends the stage decided the worst group). Above 1 the blend of
    /// the last checkpoint alone, the rule before, is evaluated too, as `dr-marl-last`. 1: the
    /// last checkpoint (the paper).
    #[serde(default = "one_checkpoint", skip_serializing_if = "is_one_checkpoint")]
    pub average_last: usize,
    /// Actors of this stage (default: `run.actors`). With R rollouts per update and A actors
    /// the learner updates about A / R times while one actor runs an episode, so the paper's 2
    /// rollouts of 9600 s stay within `learner.ppo.max_policy_lag` only with few actors (see
    /// [`PipelineConfig::validate`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actors: Option<usize>,
    /// `[dr_marl.selection]`: the evaluated `dr-marl` is chosen among the stage's candidates
    /// (every checkpoint it wrote, and the blend) by their J_worst queue on held-in groups and
    /// validation seeds apart from the evaluation's. None: `dr-marl` is the blend (or the
    /// fine-tuned weights with `blend = 1`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<Selection>,
}

/// `[dr_marl.selection]`: how the evaluated DR-MARL policy is chosen among the fine-tuning's
/// checkpoints and the blend, on validation rollouts that no evaluation rollout shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Selection {
    /// Held-in groups the candidates are judged on (never the held-out group 8).
    #[serde(default = "held_in_groups")]
    pub groups: Vec<u32>,
    /// Validation rollouts per candidate and group.
    pub rollouts: u32,
    /// Validation rollout r uses seed `seed + r` (disjoint from the evaluation's seeds).
    pub seed: u64,
    /// Which policies compete (default `checkpoints`, session 20's rule).
    #[serde(default, skip_serializing_if = "Candidates::is_default")]
    pub candidates: Candidates,
}

/// `dr_marl.selection.candidates`: what the selection chooses among.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Candidates {
    /// Every checkpoint the fine-tuning wrote, as it is, and the last one's blend
    /// (`dr_marl.blend`).
    #[default]
    Checkpoints,
    /// Every checkpoint the fine-tuning wrote, each blended toward the baseline by
    /// `dr_marl.blend`: the selection looks at held-in traffic only, so every candidate keeps
    /// the blend, the guard of the traffic no step sees.
    Blends,
}

impl Candidates {
    fn is_default(&self) -> bool {
        *self == Candidates::default()
    }

    /// What competes, in the report's words.
    pub fn described(self) -> &'static str {
        match self {
            Candidates::Checkpoints => "every checkpoint the fine-tuning wrote and the last one's blend",
            Candidates::Blends => "every checkpoint the fine-tuning wrote, each blended toward MARL's weights",
        }
    }
}

/// The group no training or selection step sees (Sioux Falls' demand on the grid).
pub const HELD_OUT_GROUP: u32 = 8;

fn held_in_groups() -> Vec<u32> {
    (0..HELD_OUT_GROUP).collect()
}

fn one() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

fn one_checkpoint() -> usize {
    1
}

fn is_one_checkpoint(n: &usize) -> bool {
    *n == 1
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl DrMarlStage {
    /// The actors of the stage.
    pub fn actors(&self, run: &RunConfig) -> usize {
        self.actors.unwrap_or(run.actors)
    }
}

/// Stage 4: evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationStage {
    /// Demand groups (the paper: 0–8).
    pub groups: Vec<u32>,
    /// Rollouts per controller and group (the paper: 10).
    pub rollouts: u32,
    /// Fewer (or more) rollouts for the controllers named here, e.g. `{ fixed-time = 2 }`: the
    /// controllers that gridlock run slowest and are far from the contest.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rollouts_of: BTreeMap<String, u32>,
    /// More (or fewer) rollouts on the groups named here, e.g. `{ 1 = 35 }`, for every
    /// controller not in `rollouts_of`: a group whose rollouts spread widely (some seeds
    /// gridlock) needs more seeds for its paired differences to resolve.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rollouts_of_group: BTreeMap<String, u32>,
    /// Horizon of a rollout, simulated seconds (the paper: 3600).
    pub seconds: u64,
    /// Rollout r uses seed `seed + r` under every controller.
    pub seed: u64,
    /// Classical controllers evaluated beside the learned ones.
    pub classical: Vec<String>,
    /// Evaluation processes at once.
    pub workers: usize,
    /// Seconds per point of the queue and speed series.
    #[serde(default = "default_series_every")]
    pub series_every_s: u64,
    /// α of the CVaR over groups (mean of the worst ⌈α·K⌉ groups).
    #[serde(default = "default_cvar_alpha")]
    pub cvar_alpha: f64,
    /// Write every rollout's trips (SUMO's tripinfo, `evaluation/trips/*.trips.csv`) for the
    /// report's travel-time and waiting figures. Default: on.
    #[serde(default = "default_trips")]
    pub trips: bool,
    /// sumo-gui snapshots of the worst group, one per controller at the same moment, in the
    /// report (under a virtual display when none is set). Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub snapshots: Option<Snapshots>,
}

/// `[evaluation.snapshots]`: what `actor watch --screenshot` shows for the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Snapshots {
    /// The simulated second every snapshot shows (of rollout 0's seed).
    pub at_s: u64,
    /// The controllers shown side by side (labels as evaluated).
    #[serde(default = "default_snapshot_controllers")]
    pub controllers: Vec<String>,
}

fn default_trips() -> bool {
    true
}

fn default_snapshot_controllers() -> Vec<String> {
    ["max-pressure", "marl", "dr-marl"].map(String::from).to_vec()
}

fn default_series_every() -> u64 {
    10
}

fn default_cvar_alpha() -> f64 {
    0.25
}

impl EvaluationStage {
    /// Rollouts of the controller (or policy) `label` per group.
    pub fn rollouts_for(&self, label: &str, group: u32) -> u32 {
        self.rollouts_of
            .get(label)
            .or_else(|| self.rollouts_of_group.get(&group.to_string()))
            .copied()
            .unwrap_or(self.rollouts)
    }
}

/// Classical controllers `actor evaluate` knows.
pub const CLASSICAL: [&str; 3] = ["fixed-time", "webster", "max-pressure"];

impl PipelineConfig {
    /// Reads and checks a pipeline file.
    pub fn load(path: &Path) -> Result<Self, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
        let config: PipelineConfig = toml::from_str(&text)
            .map_err(|e| PipelineError::Config { path: path.to_path_buf(), message: e.to_string() })?;
        config.validate().map_err(|message| PipelineError::Config { path: path.to_path_buf(), message })?;
        Ok(config)
    }

    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("run.actors", self.run.actors as u64),
            ("run.window_s", self.run.window_s as u64),
            ("baseline.horizon_s", self.baseline.horizon_s as u64),
            ("baseline.rollouts", self.baseline.rollouts as u64),
            ("baseline.updates", self.baseline.updates),
            ("estimator.horizon_s", self.estimator.horizon_s as u64),
            ("estimator.rollouts", self.estimator.rollouts as u64),
            ("estimator.iterations", self.estimator.iterations),
            ("dr_marl.horizon_s", self.dr_marl.horizon_s as u64),
            ("dr_marl.rollouts", self.dr_marl.rollouts as u64),
            ("dr_marl.updates", self.dr_marl.updates),
            ("evaluation.rollouts", u64::from(self.evaluation.rollouts)),
            ("evaluation.seconds", self.evaluation.seconds),
            ("evaluation.workers", self.evaluation.workers as u64),
            ("evaluation.series_every_s", self.evaluation.series_every_s),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(format!("`{field}` must be positive"));
            }
        }
        for (field, horizon) in
            [("estimator.horizon_s", self.estimator.horizon_s), ("dr_marl.horizon_s", self.dr_marl.horizon_s)]
        {
            if horizon % self.run.window_s != 0 {
                return Err(format!(
                    "`{field}` ({horizon}) must be a whole number of windows of `run.window_s` ({})",
                    self.run.window_s
                ));
            }
        }
        if self.evaluation.groups.is_empty() {
            return Err("`evaluation.groups` is empty".to_owned());
        }
        if let Some(g) = self.evaluation.groups.iter().find(|&&g| g > 8) {
            return Err(format!("`evaluation.groups` holds {g}; groups are 0–8"));
        }
        if let Some(c) = self.evaluation.classical.iter().find(|c| !CLASSICAL.contains(&c.as_str())) {
            return Err(format!("`evaluation.classical` holds `{c}`; known: {}", CLASSICAL.join(", ")));
        }
        if self.dr_marl.actors == Some(0) {
            return Err("`dr_marl.actors` must be positive".to_owned());
        }
        let lag = self.learner.ppo.max_policy_lag;
        for (stage, actors, rollouts) in [
            ("baseline", self.run.actors, self.baseline.rollouts),
            ("dr_marl", self.dr_marl.actors(&self.run), self.dr_marl.rollouts),
        ] {
            stale_by_design(stage, actors, rollouts, lag)?;
        }
        if !(self.dr_marl.anchor_coef.is_finite() && self.dr_marl.anchor_coef >= 0.0) {
            return Err("`dr_marl.anchor_coef` must be a finite number, 0 or more".to_owned());
        }
        if !(0.0..1.0).contains(&self.dr_marl.even_share) {
            return Err("`dr_marl.even_share` must be in [0, 1)".to_owned());
        }
        if !(0.0..=1.0).contains(&self.dr_marl.held_share) {
            return Err("`dr_marl.held_share` must be in [0, 1]".to_owned());
        }
        if let Some(t) = self.dr_marl.held_temperature
            && !(t.is_finite() && t > 0.0)
        {
            return Err(format!("`dr_marl.held_temperature` is {t}; it must be a positive number"));
        }
        if !(self.dr_marl.blend > 0.0 && self.dr_marl.blend <= 1.0) {
            return Err(format!("`dr_marl.blend` is {}; it must be in (0, 1]", self.dr_marl.blend));
        }
        let (average, every) = (self.dr_marl.average_last, self.learner.service.checkpoint_every);
        if average == 0 {
            return Err("`dr_marl.average_last` is 0; it counts checkpoints, at least 1".to_owned());
        }
        if average > 1 {
            if self.dr_marl.selection.is_some() {
                return Err("`dr_marl.average_last` above 1 and `[dr_marl.selection]` both choose the \
                            fine-tuned weights; keep one"
                    .to_owned());
            }
            let span = every.saturating_mul(average as u64 - 1);
            if every == 0 || span >= self.dr_marl.updates {
                return Err(format!(
                    "`dr_marl.average_last = {average}` needs {average} checkpoints of the fine-tuning: \
                     `learner.service.checkpoint_every` ({every}) times {} must be below `dr_marl.updates` ({})",
                    average - 1,
                    self.dr_marl.updates
                ));
            }
        }
        if let Some(sel) = &self.dr_marl.selection {
            if sel.groups.is_empty() || sel.rollouts == 0 {
                return Err("`dr_marl.selection` needs groups and a positive `rollouts`".to_owned());
            }
            if sel.candidates == Candidates::Blends && self.dr_marl.blend >= 1.0 {
                return Err(
                    "`dr_marl.selection.candidates = \"blends\"` needs `dr_marl.blend` below 1 (at 1 the blends are \
                     the checkpoints)"
                        .to_owned(),
                );
            }
            if let Some(g) = sel.groups.iter().find(|&&g| g >= HELD_OUT_GROUP) {
                return Err(format!(
                    "`dr_marl.selection.groups` holds {g}; selection uses the held-in groups 0–{} only",
                    HELD_OUT_GROUP - 1
                ));
            }
            let e = &self.evaluation;
            // The most rollouts any evaluation job runs: its seeds lie in seed..seed + most.
            let most = e.rollouts_of.values().chain(e.rollouts_of_group.values()).fold(e.rollouts, |a, &b| a.max(b));
            let (a, b) = (sel.seed, sel.seed + u64::from(sel.rollouts));
            let (c, d) = (e.seed, e.seed + u64::from(most));
            if a < d && c < b {
                return Err(format!(
                    "`dr_marl.selection.seed` {a}..{b} overlaps the evaluation's seeds {c}..{d}: validation \
                     rollouts must be apart from the evaluated ones"
                ));
            }
        }
        if let Some(snap) = &self.evaluation.snapshots {
            if !(1..=self.evaluation.seconds).contains(&snap.at_s) {
                return Err(format!(
                    "`evaluation.snapshots.at_s` ({}) must be within the rollout's 1..={} s",
                    snap.at_s, self.evaluation.seconds
                ));
            }
            if snap.controllers.is_empty() {
                return Err("`evaluation.snapshots.controllers` is empty".to_owned());
            }
        }
        if let Some((c, _)) = self.evaluation.rollouts_of.iter().find(|(_, n)| **n == 0) {
            return Err(format!("`evaluation.rollouts_of.{c}` must be positive"));
        }
        for (g, &n) in &self.evaluation.rollouts_of_group {
            if !g.parse::<u32>().is_ok_and(|g| self.evaluation.groups.contains(&g)) {
                return Err(format!("`evaluation.rollouts_of_group.{g}` names no evaluated group"));
            }
            if n == 0 {
                return Err(format!("`evaluation.rollouts_of_group.{g}` must be positive"));
            }
        }
        self.actor.validate()?;
        if self.baseline.init == BaselineInit::MaxPressure {
            if self.baseline.demonstration_updates == 0 {
                return Err(
                    "`baseline.demonstration_updates` must be positive with `init = \"max-pressure\"`".to_owned()
                );
            }
            if self.baseline.demonstration_updates >= self.baseline.updates {
                return Err(format!(
                    "`baseline.demonstration_updates` ({}) leaves no PPO update of `baseline.updates` ({})",
                    self.baseline.demonstration_updates, self.baseline.updates
                ));
            }
        }
        if !(self.baseline.bc_coef.is_finite() && self.baseline.bc_coef >= 0.0) {
            return Err("`baseline.bc_coef` must be a finite number, 0 or more".to_owned());
        }
        if !(self.evaluation.cvar_alpha > 0.0 && self.evaluation.cvar_alpha <= 1.0) {
            return Err(format!("`evaluation.cvar_alpha` ({}) must be in (0, 1]", self.evaluation.cvar_alpha));
        }
        self.learner.validate().map_err(|e| format!("learner: {e}"))
    }

    /// Windows per episode of the estimator stage.
    pub fn estimator_windows(&self) -> usize {
        self.estimator.horizon_s / self.run.window_s
    }
}

/// Refuses a training stage whose actors and rollouts per update make the learner drop part of
/// every episode as stale even when it keeps up. A actors run their episodes side by side and the
/// learner updates once per R finished episodes, so it updates about A / R times while one
/// episode runs: the steps an actor simulated more than `max_policy_lag` updates before its
/// episode reached the learner (the first 1 − lag·R/A of it) would be simulated for nothing.
fn stale_by_design(stage: &str, actors: usize, rollouts: usize, lag: u64) -> Result<(), String> {
    let updates_per_episode = actors as f64 / rollouts.max(1) as f64;
    if updates_per_episode <= lag as f64 {
        return Ok(());
    }
    let actors_field = if stage == "baseline" { "run.actors".to_owned() } else { format!("{stage}.actors") };
    Err(format!(
        "`{actors_field}` ({actors}) with `{stage}.rollouts` ({rollouts}): the learner updates about {updates_per_episode:.1} \
         times while one actor runs an episode, so about {:.0} % of every episode would be older than \
         `learner.ppo.max_policy_lag` ({lag}) when it arrives and be dropped; use at most {} actors, more rollouts \
         per update, or a larger lag",
        100.0 * (1.0 - lag as f64 / updates_per_episode),
        lag as usize * rollouts
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
    }

    #[test]
    fn the_shipped_configs_load_and_the_paper_budget_is_the_papers() {
        for name in ["paper", "quick", "smoke"] {
            PipelineConfig::load(&root().join(format!("configs/{name}.toml"))).unwrap();
        }
        let paper = PipelineConfig::load(&root().join("configs/paper.toml")).unwrap();
        assert_eq!((paper.baseline.horizon_s, paper.baseline.rollouts, paper.baseline.updates), (900, 10, 3000));
        assert_eq!((paper.estimator.horizon_s, paper.estimator.rollouts, paper.estimator.iterations), (9600, 8, 50));
        assert_eq!((paper.dr_marl.horizon_s, paper.dr_marl.rollouts, paper.dr_marl.updates), (9600, 2, 400));
        assert_eq!((paper.evaluation.rollouts, paper.evaluation.seconds, paper.evaluation.groups.len()), (10, 3600, 9));
        assert_eq!(paper.run.window_s, 600);
        // The paper's encodings and baseline protocol: 79 features, 8 phase actions, scratch, no
        // warm-up before the even demand.
        assert_eq!((paper.actor.obs_dim(), paper.actor.action_count()), (79, 8));
        assert_eq!((paper.baseline.init, paper.baseline.warmup_s), (BaselineInit::Scratch, 0));
        assert_eq!(paper.actor.min_green_s, Some(10));
    }

    #[test]
    fn a_stage_that_drops_part_of_every_episode_as_stale_is_refused() {
        let mut c = PipelineConfig::load(&root().join("configs/paper.toml")).unwrap();
        c.dr_marl.actors = None; // the paper's 10 actors, 2 rollouts per update, lag 4
        let error = c.validate().unwrap_err();
        assert!(error.contains("`dr_marl.actors` (10)") && error.contains("`dr_marl.rollouts` (2)"), "{error}");
        assert!(error.contains("about 5.0 times") && error.contains("about 20 %"), "{error}");
        assert!(error.contains("at most 8 actors"), "{error}");
        c.dr_marl.actors = Some(8);
        c.validate().unwrap();
        c.learner.ppo.max_policy_lag = 3;
        assert!(c.validate().unwrap_err().contains("max_policy_lag` (3)"));
        let mut c = PipelineConfig::load(&root().join("configs/paper.toml")).unwrap();
        c.baseline.rollouts = 2;
        assert!(c.validate().unwrap_err().contains("`run.actors` (10) with `baseline.rollouts` (2)"));
    }

    #[test]
    fn errors_name_the_field() {
        let mut c = PipelineConfig::load(&root().join("configs/smoke.toml")).unwrap();
        c.dr_marl.horizon_s = c.run.window_s + 1;
        assert!(c.validate().unwrap_err().contains("dr_marl.horizon_s"));
        let mut c = PipelineConfig::load(&root().join("configs/smoke.toml")).unwrap();
        c.evaluation.classical.push("sotl".into());
        assert!(c.validate().unwrap_err().contains("evaluation.classical"));
        let text = std::fs::read_to_string(root().join("configs/smoke.toml"))
            .unwrap()
            .replace("[baseline]", "[baseline]\nhorizon = 3");
        let error = toml::from_str::<PipelineConfig>(&text).unwrap_err().to_string();
        assert!(error.contains("horizon"), "{error}");
        let mut c = PipelineConfig::load(&root().join("configs/smoke.toml")).unwrap();
        c.evaluation.rollouts_of.insert("webster".into(), 0);
        assert!(c.validate().unwrap_err().contains("evaluation.rollouts_of.webster"));
    }

    #[test]
    fn selection_refuses_the_held_out_group_and_the_evaluations_seeds() {
        let mut c = PipelineConfig::load(&root().join("configs/quick.toml")).unwrap();
        let text = "rollouts = 10\nseed = 5000\n";
        c.dr_marl.selection = Some(toml::from_str(text).unwrap());
        assert_eq!(c.dr_marl.selection.as_ref().unwrap().groups, (0..8).collect::<Vec<u32>>(), "held-in by default");
        c.validate().unwrap();
        assert_eq!(c.dr_marl.selection.as_ref().unwrap().candidates, Candidates::Checkpoints, "session 20's rule");
        let blends: Selection = toml::from_str("rollouts = 10\nseed = 5000\ncandidates = \"blends\"\n").unwrap();
        assert_eq!(blends.candidates, Candidates::Blends);
        let mut b = c.clone();
        b.dr_marl.selection = Some(blends);
        b.validate().unwrap();
        b.dr_marl.blend = 1.0;
        let error = b.validate().unwrap_err();
        assert!(error.contains("`dr_marl.selection.candidates = \"blends\"` needs `dr_marl.blend` below 1"), "{error}");
        let error = toml::from_str::<Selection>("rollouts = 1\nseed = 5000\ncandidates = \"blend\"\n").unwrap_err();
        assert!(error.to_string().contains("candidates"), "{error}");
        let sel = c.dr_marl.selection.as_mut().unwrap();
        sel.groups.push(8);
        let error = c.validate().unwrap_err();
        assert!(error.contains("`dr_marl.selection.groups` holds 8"), "{error}");
        let sel = c.dr_marl.selection.as_mut().unwrap();
        sel.groups.pop();
        // Group 1's 35 evaluation rollouts use seeds 1000..1035.
        sel.seed = 1030;
        let error = c.validate().unwrap_err();
        assert!(error.contains("1030..1040 overlaps the evaluation's seeds 1000..1035"), "{error}");
        c.dr_marl.selection.as_mut().unwrap().seed = 1035;
        c.validate().unwrap();
    }

    #[test]
    fn averaging_needs_its_checkpoints_within_the_fine_tuning() {
        let mut c = PipelineConfig::load(&root().join("configs/quick.toml")).unwrap();
        assert_eq!(c.dr_marl.average_last, 1, "the last checkpoint by default");
        c.dr_marl.average_last = 4;
        c.learner.service.checkpoint_every = 20;
        // 60 fine-tuning updates hold the checkpoints 200 + 60, 40, 20 and 0: the baseline's.
        let error = c.validate().unwrap_err();
        assert!(
            error.contains("`learner.service.checkpoint_every` (20) times 3 must be below `dr_marl.updates` (60)"),
            "{error}"
        );
        c.learner.service.checkpoint_every = 10;
        c.validate().unwrap();
        c.dr_marl.selection = Some(toml::from_str("rollouts = 10\nseed = 5000\n").unwrap());
        assert!(c.validate().unwrap_err().contains("keep one"));
        c.dr_marl.selection = None;
        c.dr_marl.average_last = 0;
        assert!(c.validate().unwrap_err().contains("`dr_marl.average_last` is 0"));
    }

    #[test]
    fn actor_set_becomes_overrides_and_refuses_the_sized_fields() {
        let text = "min_green_s = 10\n[set.reward]\nsharing = \"local\"\nkappa_backlog = 0.5\n";
        let actor: ActorSettings = toml::from_str(text).unwrap();
        assert_eq!(
            actor.overrides(),
            [
                "--set",
                "signal.min_green_s=10",
                "--set",
                "reward.kappa_backlog=0.5",
                "--set",
                "reward.sharing=\"local\""
            ]
        );
        assert_eq!(actor.signal_overrides(), ["--set", "signal.min_green_s=10"]);
        assert!(actor.validate().is_ok());
        let sized: ActorSettings = toml::from_str("[set.observation]\nphase_encoding = \"one-hot\"\n").unwrap();
        let error = sized.validate().unwrap_err();
        assert!(error.contains("actor.set.observation.phase_encoding"), "{error}");
        let mut quick = PipelineConfig::load(&root().join("configs/quick.toml")).unwrap();
        assert_eq!(quick.evaluation.rollouts_for("webster", 1), 2);
        assert_eq!(quick.evaluation.rollouts_for("marl", 0), quick.evaluation.rollouts);
        quick.evaluation.rollouts_of_group.insert("1".into(), 35);
        assert_eq!(quick.evaluation.rollouts_for("marl", 1), 35);
        assert_eq!(quick.evaluation.rollouts_for("webster", 1), 2, "a controller's own count comes first");
        quick.evaluation.rollouts_of.clear();
        assert_eq!(quick.evaluation.rollouts_for("webster", 0), quick.evaluation.rollouts);
        quick.evaluation.rollouts_of_group.insert("9".into(), 5);
        assert!(quick.validate().unwrap_err().contains("evaluation.rollouts_of_group.9"));
    }
}
