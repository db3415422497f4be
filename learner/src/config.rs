//! Every PPO hyperparameter, one field each with a doc line (the model's are in
//! [`policy::config`]).
//!
//! The struct is a plain serde type read from and written to TOML. [`PpoConfig::validate`] checks
//! ranges once, so the rest of the crate can rely on them.

use policy::config::invalid;
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
#[cfg(test)]
use policy::config::ModelConfig;

/// PPO hyperparameters. Defaults are CleanRL's `ppo.py` defaults; a TOML table may set any subset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam learning rate at the start of training.
    pub learning_rate: f64,
    /// Anneal the learning rate linearly from `learning_rate` to 0 over `anneal_over_updates`.
    pub anneal_lr: bool,
    /// Number of updates over which the learning rate is annealed to zero.
    pub anneal_over_updates: u64,
    /// Discount factor γ.
    pub gamma: f64,
    /// Factor applied to the team reward before GAE (the critic learns scaled returns; logged
    /// rewards stay unscaled). It does not change the optimal policy. CleanRL's default is 1; on
    /// traffic the team reward of 9 intersections lies in [−9, 9] per second, so returns reach
    /// hundreds, which a critic trained with Adam at PPO's learning rate cannot follow: the traffic
    /// configs use 0.01 (returns of a few units).
    pub reward_scale: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Passes (epochs) over the whole batch per update.
    pub update_epochs: usize,
    /// Minibatches the batch is split into per epoch.
    pub num_minibatches: usize,
    /// Normalise advantages per minibatch (over the samples whose agent could act).
    pub norm_adv: bool,
    /// PPO surrogate clipping coefficient ε.
    pub clip_coef: f64,
    /// Clip the value loss around the behaviour values with the same ε (CleanRL `clip_vloss`).
    pub clip_vloss: bool,
    /// Weight of the entropy bonus.
    pub ent_coef: f64,
    /// Weight of the value loss.
    pub vf_coef: f64,
    /// Global gradient-norm clipping threshold over all parameters together; none to disable.
    pub max_grad_norm: Option<f64>,
    /// Stop an update's remaining epochs once the approximate KL exceeds this; none to disable.
    pub target_kl: Option<f64>,
    /// Adam β1.
    pub adam_beta1: f64,
    /// Adam β2.
    pub adam_beta2: f64,
    /// Adam ε (CleanRL: 1e-5).
    pub adam_epsilon: f64,
    /// Samples produced by a policy more than this many versions older than the learner's are
    /// dropped (and counted in `dropped_stale`).
    pub max_policy_lag: u64,
    /// Behaviour cloning: weight of the cross-entropy `−log π(a_expert | o)` over the samples
    /// that carry an expert's action (the actor's `--expert`), added to the PPO loss of samples
    /// the policy chose; demonstration samples (the expert acted) are cloned with weight 1 and
    /// never enter the surrogate. 0: no cloning term.
    pub bc_coef: f64,
    /// The cloning weight stays `bc_coef` until this many updates are done, then decays
    /// linearly to 0 at `bc_decay_to_update`.
    pub bc_decay_from_update: u64,
    /// The update at which the cloning weight reaches 0 (at or after `bc_decay_from_update`).
    pub bc_decay_to_update: u64,
    /// Learning rate of an update whose batch is all demonstrations (the warm start's cloning
    /// updates, which have no surrogate to keep within a trust region), instead of the
    /// schedule's. None: the schedule's.
    pub demonstration_learning_rate: Option<f64>,
    /// Weight of the anchor term `KL(π_anchor(·|o) ‖ π(·|o))`, averaged over the samples that
    /// could act, where π_anchor is a frozen copy of the weights the run started from (`learner
    /// serve-train --init`: the baseline that DR-MARL fine-tunes; kept in the checkpoint as
    /// `anchor.bpk`). It holds the fine-tuned policy near the baseline on every state it visits,
    /// so that training on the estimator's mixtures does not trade away traffic no training step
    /// sees. 0: no anchor term (an `--init` run still reports its KL to the checkpoint it
    /// started from, as `anchor_kl`).
    pub anchor_coef: f64,
    /// How minibatch gradients are computed: `manual` (the network's backward pass written out,
    /// over blocks of rows on `threads` threads; `learner::backprop`) or `autodiff` (burn's
    /// autodiff on one thread, the reference). Both give the same loss to float rounding.
    pub gradients: GradientEngine,
    /// Threads for `manual` gradients; 0: one per core the process may use. The result does not
    /// depend on it (rows are summed in fixed blocks), so a resume may use another count.
    pub threads: usize,
}

/// How the PPO update computes its minibatch gradients (`ppo.gradients`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GradientEngine {
    /// The tanh MLPs' backward pass by hand, multi-threaded (`learner::backprop`).
    #[default]
    Manual,
    /// burn's autodiff, single-threaded.
    Autodiff,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 2.5e-4,
            anneal_lr: true,
            anneal_over_updates: 3000,
            gamma: 0.99,
            reward_scale: 1.0,
            gae_lambda: 0.95,
            update_epochs: 4,
            num_minibatches: 4,
            norm_adv: true,
            clip_coef: 0.2,
            clip_vloss: true,
            ent_coef: 0.01,
            vf_coef: 0.5,
            max_grad_norm: Some(0.5),
            target_kl: None,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_epsilon: 1e-5,
            max_policy_lag: 4,
            bc_coef: 0.0,
            bc_decay_from_update: 0,
            bc_decay_to_update: 0,
            demonstration_learning_rate: None,
            anchor_coef: 0.0,
            gradients: GradientEngine::Manual,
            threads: 0,
        }
    }
}

impl PpoConfig {
    /// [`PpoConfig::validate`], and that the gradient engine can train `model`: the manual
    /// backward pass is written for the MLP only, so a phase-competition model needs
    /// `ppo.gradients = "autodiff"`.
    pub fn validate_for(&self, model: &policy::config::ModelConfig) -> Result<(), ConfigError> {
        self.validate()?;
        if model.architecture != policy::config::Architecture::Mlp && self.gradients == GradientEngine::Manual {
            return Err(invalid(
                "ppo.gradients",
                "\"manual\" covers the MLP only; set it to \"autodiff\" for model.architecture = \"phase-competition\"",
            ));
        }
        Ok(())
    }

    /// Checks that every value is in range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("ppo.learning_rate", self.learning_rate)?;
        if self.anneal_lr && self.anneal_over_updates == 0 {
            return Err(invalid("ppo.anneal_over_updates", "must be positive when anneal_lr is set"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(invalid("ppo.gamma", "must be in (0, 1]"));
        }
        positive("ppo.reward_scale", self.reward_scale)?;
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err(invalid("ppo.gae_lambda", "must be in [0, 1]"));
        }
        if self.update_epochs == 0 {
            return Err(invalid("ppo.update_epochs", "must be positive"));
        }
        if self.num_minibatches == 0 {
            return Err(invalid("ppo.num_minibatches", "must be positive"));
        }
        positive("ppo.clip_coef", self.clip_coef)?;
        non_negative("ppo.ent_coef", self.ent_coef)?;
        non_negative("ppo.vf_coef", self.vf_coef)?;
        if let Some(norm) = self.max_grad_norm {
            positive("ppo.max_grad_norm", norm)?;
        }
        if let Some(kl) = self.target_kl {
            positive("ppo.target_kl", kl)?;
        }
        for (field, beta) in [("ppo.adam_beta1", self.adam_beta1), ("ppo.adam_beta2", self.adam_beta2)] {
            if !(0.0..1.0).contains(&beta) {
                return Err(invalid(field, "must be in [0, 1)"));
            }
        }
        positive("ppo.adam_epsilon", self.adam_epsilon)?;
        non_negative("ppo.bc_coef", self.bc_coef)?;
        non_negative("ppo.anchor_coef", self.anchor_coef)?;
        if let Some(lr) = self.demonstration_learning_rate {
            positive("ppo.demonstration_learning_rate", lr)?;
        }
        if self.bc_decay_to_update < self.bc_decay_from_update {
            return Err(invalid("ppo.bc_decay_to_update", "must be at or after bc_decay_from_update"));
        }
        Ok(())
    }

    /// The behaviour-cloning weight of samples the policy chose, for the update that follows
    /// `completed_updates` updates.
    pub fn bc_coef_at(&self, completed_updates: u64) -> f64 {
        if completed_updates < self.bc_decay_from_update {
            return self.bc_coef;
        }
        let span = self.bc_decay_to_update - self.bc_decay_from_update;
        if span == 0 {
            return if completed_updates < self.bc_decay_to_update { self.bc_coef } else { 0.0 };
        }
        let frac = 1.0 - (completed_updates - self.bc_decay_from_update) as f64 / span as f64;
        self.bc_coef * frac.max(0.0)
    }

    /// The number of threads `manual` gradients use: `threads`, or the cores available.
    pub fn gradient_threads(&self) -> usize {
        if self.threads > 0 { self.threads } else { std::thread::available_parallelism().map_or(1, usize::from) }
    }

    /// The learning rate for the update that follows `completed_updates` updates.
    ///
    /// With annealing this is CleanRL's `(1 − (iteration − 1) / num_iterations) · lr`, floored
    /// at zero once the annealing horizon is passed.
    pub fn learning_rate_at(&self, completed_updates: u64) -> f64 {
        if !self.anneal_lr {
            return self.learning_rate;
        }
        let frac = 1.0 - completed_updates as f64 / self.anneal_over_updates as f64;
        self.learning_rate * frac.max(0.0)
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 { Ok(()) } else { Err(invalid(field, "must be a positive finite number")) }
}

fn non_negative(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 { Ok(()) } else { Err(invalid(field, "must be a non-negative finite number")) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let model = ModelConfig::default();
        let ppo = PpoConfig::default();
        model.validate().expect("default model config is valid");
        ppo.validate().expect("default PPO config is valid");
        let text = toml::to_string(&ppo).expect("PPO config serialises");
        let back: PpoConfig = toml::from_str(&text).expect("PPO config parses back");
        assert_eq!(back, ppo);
        let text = toml::to_string(&model).expect("model config serialises");
        let back: ModelConfig = toml::from_str(&text).expect("model config parses back");
        assert_eq!(back, model);
    }

    #[test]
    fn learning_rate_anneals_like_cleanrl() {
        let ppo = PpoConfig { anneal_over_updates: 4, ..PpoConfig::default() };
        assert_eq!(ppo.learning_rate_at(0), ppo.learning_rate);
        assert!((ppo.learning_rate_at(2) - ppo.learning_rate * 0.5).abs() < 1e-15);
        assert_eq!(ppo.learning_rate_at(9), 0.0);
    }

    #[test]
    fn the_cloning_weight_holds_then_decays_to_zero() {
        let ppo = PpoConfig { bc_coef: 0.8, bc_decay_from_update: 10, bc_decay_to_update: 20, ..PpoConfig::default() };
        assert_eq!(ppo.bc_coef_at(0), 0.8);
        assert_eq!(ppo.bc_coef_at(9), 0.8);
        assert!((ppo.bc_coef_at(15) - 0.4).abs() < 1e-12);
        assert_eq!(ppo.bc_coef_at(20), 0.0);
        assert_eq!(ppo.bc_coef_at(99), 0.0);
        let model = ModelConfig { action_count: 9, initial_last_action_prob: Some(0.9), ..ModelConfig::default() };
        let b = f64::from(model.last_action_bias().unwrap());
        assert!((b.exp() / (b.exp() + 8.0) - 0.9).abs() < 1e-6);
    }

    #[test]
    fn invalid_values_are_refused() {
        let ppo = PpoConfig { gamma: 1.5, ..PpoConfig::default() };
        assert!(matches!(ppo.validate(), Err(ConfigError::Invalid { field: "ppo.gamma", .. })));
        let ppo = PpoConfig { reward_scale: 0.0, ..PpoConfig::default() };
        assert!(matches!(ppo.validate(), Err(ConfigError::Invalid { field: "ppo.reward_scale", .. })));
        // The manual backward pass is the MLP's: a phase-competition model needs autodiff.
        let competition = ModelConfig::phase_competition(10, 4);
        let manual = PpoConfig::default();
        assert!(matches!(manual.validate_for(&competition), Err(ConfigError::Invalid { field: "ppo.gradients", .. })));
        let autodiff = PpoConfig { gradients: GradientEngine::Autodiff, ..PpoConfig::default() };
        autodiff.validate_for(&competition).expect("autodiff trains any architecture");
        manual.validate_for(&ModelConfig::default()).expect("manual trains the MLP");
    }

    #[test]
    fn the_network_config_file_is_a_valid_phase_competition_learner() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/network/learner.toml");
        let text = std::fs::read_to_string(path).expect("configs/network/learner.toml");
        let config: crate::service::config::ServeTrainConfig = toml::from_str(&text).expect("parses");
        config.validate().expect("valid");
        assert_eq!(config.model.layout(), Some(policy::layout::Layout { movements: 40, phases: 8 }));
    }
}
