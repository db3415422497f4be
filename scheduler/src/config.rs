//! The scheduler's settings: the estimator ([`EstimatorConfig`], saved with every checkpoint) and
//! the service ([`SchedulerConfig`]: mode, files, seed). Both can come from a TOML file
//! (`[scheduler]` and `[estimator]` tables, every field optional) and command-line overrides;
//! [`SchedulerConfig::validate`] names the offending field.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Number of training demand groups the mixture is over (groups 0–7).
pub const GROUPS: usize = 8;
/// Length of the window context: mean speed and density at each of 9 intersections.
pub const CONTEXT_DIM: usize = 18;

/// The contextual-bandit worst-case estimator: network and training hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// Context size (18: two values per intersection of the 3×3 grid).
    pub context_dim: usize,
    /// Mixture size K (8 training groups).
    pub groups: usize,
    /// Hidden layer widths of the MLP (tanh between layers).
    pub hidden: Vec<usize>,
    /// Lower bound of every concentration: α = softplus(head) + alpha_min. Keeps the log-density
    /// and its gradient finite and the Dirichlet from collapsing onto a vertex.
    pub alpha_min: f64,
    /// Concentration every group starts at (the head's bias is softplus⁻¹(alpha_init −
    /// alpha_min), its weights near zero): 1.0 makes the untrained estimator Dirichlet(1, …, 1),
    /// the `random` mode's distribution.
    pub alpha_init: f64,
    /// Orthogonal-init gain of the hidden layers.
    pub hidden_init_gain: f64,
    /// Orthogonal-init gain of the output head (small: the initial α is nearly constant).
    pub output_init_gain: f64,
    /// Speeds of the context are divided by this before entering the network, m/s (the grid's
    /// speed limit, 50 km/h).
    pub speed_scale_mps: f64,
    /// Densities of the context are divided by this, veh/km/lane (jam density at 7.5 m per
    /// vehicle: SUMO's default 5 m length plus 2.5 m gap).
    pub density_scale_veh_per_km: f64,
    /// Closed decisions (tuples) per training iteration: the paper's 8 rollouts × 16 windows.
    pub batch_tuples: usize,
    /// Training iterations of `training` mode (50 in the paper).
    pub iterations: u64,
    /// Newest tuples kept in the replay buffer D_w and trained on each iteration; none (the
    /// default) means `batch_tuples`: each iteration trains on its own fresh tuples only, which
    /// keeps the policy gradient on-policy.
    pub replay_capacity: Option<usize>,
    /// Passes over the replay buffer per iteration.
    pub epochs: usize,
    /// Minibatches per pass.
    pub minibatches: usize,
    /// Adam learning rate l_ψ.
    pub learning_rate: f64,
    /// Weight of the entropy bonus (0 disables it).
    pub entropy_coef: f64,
    /// Global gradient-norm clipping threshold; none to disable.
    pub max_grad_norm: Option<f64>,
    /// Adam β1, β2 and ε.
    pub adam_beta1: f64,
    /// Adam β2.
    pub adam_beta2: f64,
    /// Adam ε.
    pub adam_epsilon: f64,
    /// Rewards are normalised as (r − mean) / max(std, reward_std_floor_s) with the running
    /// statistics (or the batch's, see `baseline`); the floor (vehicle-seconds) only matters
    /// before the rewards vary.
    pub reward_std_floor_s: f64,
    /// What a window's reward r_τ counts: `waiting` (the paper: the waiting time of the vehicles
    /// in the network) or `delay` (that plus the time vehicles spent waiting to enter).
    pub reward: WindowReward,
    /// The policy-gradient step: `reinforce` (the paper's −A·log π on every minibatch) or
    /// `clipped` (PPO's clipped ratio against the distribution that chose, so that the
    /// `epochs` × `minibatches` steps after the first stay near it).
    pub update: PolicyUpdate,
    /// ε of the `clipped` update: the ratio π_ψ / π_old is clipped to [1 − ε, 1 + ε].
    pub clip_ratio: f64,
    /// The reward baseline: `running` (the mean and deviation of every reward so far) or `batch`
    /// (of the rewards trained on this iteration, so the baseline does not lag as they rise).
    pub baseline: RewardBaseline,
    /// Upper bound of every concentration (none: unbounded). With a bound, α is softly capped
    /// as α_max − softplus(α_max − α), so the Dirichlet cannot concentrate without limit on
    /// one vertex.
    pub alpha_max: Option<f64>,
}

/// What a window's reward counts (see [`EstimatorConfig::reward`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WindowReward {
    /// Σ over the window's steps of the halting vehicles in the network (the paper).
    #[default]
    Waiting,
    /// `waiting` plus Σ over the window's steps of the vehicles waiting to enter: a window
    /// that blocks the entries keeps counting the vehicles it holds outside.
    Delay,
}

impl WindowReward {
    /// r_τ from a report's two waiting times, vehicle-seconds.
    pub fn of(self, waiting_s: f64, entry_waiting_s: f64) -> f64 {
        match self {
            Self::Waiting => waiting_s,
            Self::Delay => waiting_s + entry_waiting_s,
        }
    }
}

/// The estimator's gradient step (see [`EstimatorConfig::update`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyUpdate {
    /// −A·log π_ψ(w | s) (the paper's REINFORCE).
    #[default]
    Reinforce,
    /// −min(ρA, clip(ρ, 1 − ε, 1 + ε)A), ρ = π_ψ(w | s) / π_old(w | s).
    Clipped,
}

/// The reward baseline (see [`EstimatorConfig::baseline`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardBaseline {
    /// Running (Welford) mean and deviation over every reward taken in.
    #[default]
    Running,
    /// Mean and deviation of the rewards trained on in this iteration.
    Batch,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            context_dim: CONTEXT_DIM,
            groups: GROUPS,
            hidden: vec![64, 64],
            alpha_min: 0.1,
            alpha_init: 1.0,
            hidden_init_gain: std::f64::consts::SQRT_2,
            output_init_gain: 0.01,
            speed_scale_mps: 13.89,
            density_scale_veh_per_km: 133.3,
            batch_tuples: 128,
            iterations: 50,
            replay_capacity: None,
            epochs: 4,
            minibatches: 4,
            learning_rate: 3e-3,
            entropy_coef: 0.0,
            max_grad_norm: Some(1.0),
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_epsilon: 1e-8,
            reward_std_floor_s: 1e-6,
            reward: WindowReward::Waiting,
            update: PolicyUpdate::Reinforce,
            clip_ratio: 0.2,
            baseline: RewardBaseline::Running,
            alpha_max: None,
        }
    }
}

impl EstimatorConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive_usize = |field: &'static str, v: usize| {
            if v == 0 { Err(ConfigError::invalid(field, "must be positive")) } else { Ok(()) }
        };
        let positive = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::invalid(field, format!("must be a positive number, got {v}")))
            }
        };
        positive_usize("estimator.context_dim", self.context_dim)?;
        if self.groups < 2 {
            return Err(ConfigError::invalid("estimator.groups", "must be at least 2"));
        }
        if self.hidden.contains(&0) {
            return Err(ConfigError::invalid("estimator.hidden", "layer widths must be positive"));
        }
        positive("estimator.alpha_min", self.alpha_min)?;
        if !(self.alpha_init.is_finite() && self.alpha_init > self.alpha_min) {
            return Err(ConfigError::invalid("estimator.alpha_init", "must be greater than alpha_min"));
        }
        positive("estimator.hidden_init_gain", self.hidden_init_gain)?;
        positive("estimator.output_init_gain", self.output_init_gain)?;
        positive("estimator.speed_scale_mps", self.speed_scale_mps)?;
        positive("estimator.density_scale_veh_per_km", self.density_scale_veh_per_km)?;
        positive_usize("estimator.batch_tuples", self.batch_tuples)?;
        if self.replay_capacity.is_some_and(|c| c < self.batch_tuples) {
            return Err(ConfigError::invalid("estimator.replay_capacity", "must be at least batch_tuples"));
        }
        positive_usize("estimator.epochs", self.epochs)?;
        positive_usize("estimator.minibatches", self.minibatches)?;
        positive("estimator.learning_rate", self.learning_rate)?;
        if !(self.entropy_coef.is_finite() && self.entropy_coef >= 0.0) {
            return Err(ConfigError::invalid("estimator.entropy_coef", "must be a non-negative number"));
        }
        if let Some(norm) = self.max_grad_norm {
            positive("estimator.max_grad_norm", norm)?;
        }
        for (field, beta) in [("estimator.adam_beta1", self.adam_beta1), ("estimator.adam_beta2", self.adam_beta2)] {
            if !(0.0..1.0).contains(&beta) {
                return Err(ConfigError::invalid(field, "must be in [0, 1)"));
            }
        }
        positive("estimator.adam_epsilon", self.adam_epsilon)?;
        positive("estimator.reward_std_floor_s", self.reward_std_floor_s)?;
        if !(self.clip_ratio.is_finite() && self.clip_ratio > 0.0 && self.clip_ratio < 1.0) {
            return Err(ConfigError::invalid("estimator.clip_ratio", "must be in (0, 1)"));
        }
        if let Some(max) = self.alpha_max
            && !(max.is_finite() && max > self.alpha_init)
        {
            return Err(ConfigError::invalid("estimator.alpha_max", "must be greater than alpha_init"));
        }
        Ok(())
    }

    /// Tuples the replay buffer holds.
    pub fn replay_len(&self) -> usize {
        self.replay_capacity.unwrap_or(self.batch_tuples)
    }
}

/// How the scheduler chooses mixtures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ModeKind {
    /// One given group, one given mixture, or the even baseline demand, every window.
    Fixed,
    /// A fresh Dirichlet(1, …, 1) draw every window.
    Random,
    /// A trained estimator π_ψ*, not learning.
    Frozen,
    /// The estimator learning online from the reports (Algorithm 1).
    Training,
}

impl ModeKind {
    /// The name on the wire and in logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fixed => "fixed",
            Self::Random => "random",
            Self::Frozen => "frozen",
            Self::Training => "training",
        }
    }
}

/// How a trained estimator turns its distribution into one mixture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Action {
    /// Sample w ~ π_ψ(· | s) (the paper).
    Sample,
    /// The mean E[w] = α / Σα (deterministic).
    Mean,
}

/// The service: `[scheduler]` in the TOML file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SchedulerConfig {
    /// The mode.
    pub mode: ModeKind,
    /// `fixed`: this one group (0–7) every window.
    pub group: Option<usize>,
    /// `fixed`: this mixture (8 weights summing to 1) every window.
    pub mixture: Option<Vec<f64>>,
    /// `fixed`: the grid's even baseline demand (not a mixture of the groups).
    pub even: bool,
    /// `frozen`: the estimator checkpoint (root with LATEST, or a checkpoint directory) to
    /// serve; `training`: the checkpoint to start from (its weights, optimizer, RNGs and counters).
    pub estimator: Option<PathBuf>,
    /// `training`: where checkpoints and `training.csv` go.
    pub checkpoint_dir: Option<PathBuf>,
    /// `frozen` and `training` after `done`: sample or take the mean.
    pub action: Action,
    /// `training`: keep learning after `iterations` (the co-training variant).
    pub continue_training: bool,
    /// Seed of the estimator's initial weights and of every draw (random mode included).
    pub seed: u64,
    /// An open decision whose run sends nothing for this long (wall seconds) is dropped.
    pub decision_timeout_s: f64,
    /// `frozen` and `training`: the share of windows (drawn at random) that get the grid's even
    /// baseline demand instead of the estimator's mixture, so that fine-tuning keeps seeing the
    /// traffic the baseline was trained on (the paper's λ_mix view of the worst case as a
    /// mixture). Such windows are never training tuples. 0 (the paper) disables it.
    pub even_share: f64,
    /// `frozen` and `training`: the share of episodes (drawn at their first window) held on one
    /// training group for every window, the group drawn by how hard its held windows were so
    /// far (`service::held`: group DRO over whole episodes). The evaluation holds one group for
    /// an hour; the estimator chooses one window at a time. Held windows are never training
    /// tuples. 0 (the paper) disables it.
    pub held_share: f64,
    /// The held draw's softmax temperature, over each group's mean held-window reward relative
    /// to the mean over the groups (0.1: a group 10 % harder than the average is e times as
    /// likely).
    pub held_temperature: f64,
    /// The held draw's uniform share (every group keeps at least `held_floor / 8`).
    pub held_floor: f64,
    /// Serve Prometheus metrics over HTTP on this address (e.g. "127.0.0.1:9161"; port 0 picks
    /// one, printed as a `metrics` JSON line).
    pub metrics: Option<String>,
    /// Write TensorBoard scalars into this run folder: per estimator iteration its objective,
    /// loss, entropy and mean mixture weights; per closed window the windows served and the
    /// even ones.
    pub tensorboard: Option<PathBuf>,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            mode: ModeKind::Fixed,
            group: None,
            mixture: None,
            even: false,
            estimator: None,
            checkpoint_dir: None,
            action: Action::Sample,
            continue_training: false,
            seed: 1,
            decision_timeout_s: 600.0,
            even_share: 0.0,
            held_share: 0.0,
            held_temperature: 0.1,
            held_floor: 0.2,
            metrics: None,
            tensorboard: None,
        }
    }
}

/// The whole file: `[scheduler]` and `[estimator]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FileConfig {
    /// The service.
    pub scheduler: SchedulerConfig,
    /// The estimator.
    pub estimator: EstimatorConfig,
}

impl FileConfig {
    /// Parses a TOML file; unknown fields and wrong types are errors naming the field.
    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        toml::from_str(&text).map_err(|source| ConfigError::Parse { path: path.into(), source })
    }

    /// Checks the mode's required settings and the estimator's fields.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let s = &self.scheduler;
        self.estimator.validate()?;
        if !(s.decision_timeout_s.is_finite() && s.decision_timeout_s > 0.0) {
            return Err(ConfigError::invalid("scheduler.decision_timeout_s", "must be a positive number"));
        }
        if !(0.0..1.0).contains(&s.even_share) {
            return Err(ConfigError::invalid("scheduler.even_share", "must be in [0, 1)"));
        }
        if !(0.0..=1.0).contains(&s.held_share) {
            return Err(ConfigError::invalid("scheduler.held_share", "must be in [0, 1]"));
        }
        if !(s.held_temperature.is_finite() && s.held_temperature > 0.0) {
            return Err(ConfigError::invalid("scheduler.held_temperature", "must be a positive number"));
        }
        if !(0.0..=1.0).contains(&s.held_floor) {
            return Err(ConfigError::invalid("scheduler.held_floor", "must be in [0, 1]"));
        }
        match s.mode {
            ModeKind::Fixed => {
                let given = usize::from(s.group.is_some()) + usize::from(s.mixture.is_some()) + usize::from(s.even);
                if given != 1 {
                    return Err(ConfigError::invalid(
                        "scheduler.mode",
                        "fixed mode needs exactly one of group (--group), mixture (--mixture) or even (--even)",
                    ));
                }
                if let Some(k) = s.group
                    && k >= self.estimator.groups
                {
                    return Err(ConfigError::invalid(
                        "scheduler.group",
                        format!("group {k} is not a training group 0–{}", self.estimator.groups - 1),
                    ));
                }
                if let Some(w) = &s.mixture {
                    validate_mixture(w, self.estimator.groups)?;
                }
            }
            ModeKind::Random => {}
            ModeKind::Frozen => {
                if s.estimator.is_none() {
                    return Err(ConfigError::invalid("scheduler.estimator", "frozen mode needs --estimator DIR"));
                }
            }
            ModeKind::Training => {
                if s.checkpoint_dir.is_none() {
                    return Err(ConfigError::invalid(
                        "scheduler.checkpoint_dir",
                        "training mode needs --checkpoint-dir DIR",
                    ));
                }
            }
        }
        if s.mode != ModeKind::Fixed && (s.group.is_some() || s.mixture.is_some() || s.even) {
            return Err(ConfigError::invalid("scheduler.mode", "group, mixture and even belong to fixed mode"));
        }
        Ok(())
    }
}

/// `weights`: `groups` finite non-negative entries summing to 1 within 1e-6.
pub fn validate_mixture(weights: &[f64], groups: usize) -> Result<(), ConfigError> {
    if weights.len() != groups {
        return Err(ConfigError::invalid(
            "scheduler.mixture",
            format!("needs {groups} weights, got {}", weights.len()),
        ));
    }
    if let Some((k, w)) = weights.iter().enumerate().find(|(_, w)| !(w.is_finite() && **w >= 0.0)) {
        return Err(ConfigError::invalid("scheduler.mixture", format!("w[{k}] = {w} is not a non-negative number")));
    }
    let sum: f64 = weights.iter().sum();
    if (sum - 1.0).abs() > 1e-6 {
        return Err(ConfigError::invalid("scheduler.mixture", format!("weights sum to {sum}, not 1")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_fields_are_named() {
        EstimatorConfig::default().validate().expect("defaults");
        let mut c = EstimatorConfig { alpha_min: 0.0, ..EstimatorConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("estimator.alpha_min"));
        c = EstimatorConfig { replay_capacity: Some(3), ..EstimatorConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("estimator.replay_capacity"));
        let file = FileConfig::default();
        assert!(file.validate().unwrap_err().to_string().contains("scheduler.mode"));
        let mut file = FileConfig::default();
        file.scheduler.mixture = Some(vec![0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1]);
        assert!(file.validate().unwrap_err().to_string().contains("sum to 1.1"));
        file.scheduler.mixture = None;
        file.scheduler.group = Some(8);
        assert!(file.validate().unwrap_err().to_string().contains("scheduler.group"));
        file.scheduler.group = Some(7);
        file.validate().expect("group 7 is a training group");
        file.scheduler.even_share = 1.0;
        assert!(file.validate().unwrap_err().to_string().contains("scheduler.even_share"));
        file.scheduler.even_share = 0.25;
        for (field, set) in [
            ("scheduler.held_share", (1.5, 0.1, 0.2)),
            ("scheduler.held_temperature", (0.5, 0.0, 0.2)),
            ("scheduler.held_floor", (0.5, 0.1, -0.1)),
        ] {
            (file.scheduler.held_share, file.scheduler.held_temperature, file.scheduler.held_floor) = set;
            assert!(file.validate().unwrap_err().to_string().contains(field), "{field}");
        }
        (file.scheduler.held_share, file.scheduler.held_temperature, file.scheduler.held_floor) = (1.0, 0.1, 0.2);
        file.validate().expect("every episode held is allowed");
        c = EstimatorConfig { clip_ratio: 1.5, ..EstimatorConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("estimator.clip_ratio"));
        c = EstimatorConfig { alpha_max: Some(0.5), ..EstimatorConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("estimator.alpha_max"));
    }

    #[test]
    fn the_robust_options_parse_and_the_delay_counts_the_entries() {
        let text = "[estimator]\nreward = \"delay\"\nupdate = \"clipped\"\nbaseline = \"batch\"\nalpha_max = 20.0\n";
        let file: FileConfig = toml::from_str(text).expect("valid file");
        let e = &file.estimator;
        assert_eq!(
            (e.reward, e.update, e.baseline, e.alpha_max),
            (WindowReward::Delay, PolicyUpdate::Clipped, RewardBaseline::Batch, Some(20.0))
        );
        assert_eq!(WindowReward::Delay.of(100.0, 40.0), 140.0);
        assert_eq!(WindowReward::Waiting.of(100.0, 40.0), 100.0);
        // The paper's choices are the defaults.
        let paper = EstimatorConfig::default();
        assert_eq!(
            (paper.reward, paper.update, paper.baseline, paper.alpha_max),
            (WindowReward::Waiting, PolicyUpdate::Reinforce, RewardBaseline::Running, None)
        );
        assert!(
            toml::from_str::<FileConfig>("[estimator]\nupdate = \"ppo\"\n").unwrap_err().to_string().contains("update")
        );
    }

    #[test]
    fn toml_errors_name_the_field() {
        let err = toml::from_str::<FileConfig>("[estimator]\nbatch_tuple = 3\n").unwrap_err().to_string();
        assert!(err.contains("batch_tuple"), "{err}");
        let err = toml::from_str::<FileConfig>("[scheduler]\nmode = \"often\"\n").unwrap_err().to_string();
        assert!(err.contains("mode"), "{err}");
        let ok: FileConfig =
            toml::from_str("[scheduler]\nmode = \"random\"\n[estimator]\nbatch_tuples = 4\n").expect("valid file");
        assert_eq!(ok.estimator.batch_tuples, 4);
        assert_eq!(ok.scheduler.mode, ModeKind::Random);
    }
}
