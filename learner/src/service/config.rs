//! The service's settings: one TOML file with `[service]`, `[model]` and `[ppo]` tables, every
//! field optional (defaults below), saved with each checkpoint so `--resume` rebuilds the run.

use serde::{Deserialize, Serialize};

use crate::config::PpoConfig;
use crate::error::ConfigError;
use policy::config::ModelConfig;

/// Settings of the gRPC learner itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Complete episodes (rollouts) per PPO update (the paper: 10).
    pub rollouts_per_update: usize,
    /// Capacity of the queue of complete episodes between the streams and the batcher; a stream
    /// whose episode finds the queue full waits (and so does its actor).
    pub queue_episodes: usize,
    /// Push streams open at once; more are refused with RESOURCE_EXHAUSTED.
    pub max_streams: usize,
    /// Longest episode accepted, in steps (sim-seconds); a longer one is discarded as it grows.
    pub max_episode_steps: usize,
    /// Write a checkpoint every this many updates (0: only on shutdown and on request).
    pub checkpoint_every: u64,
    /// Seed of the initial weights and of the minibatch shuffles.
    pub seed: u64,
    /// Most observations in one batched `Act` forward pass.
    pub act_max_batch: usize,
    /// How long the first `Act` request of a batch waits for others, µs (0: take only what is
    /// already waiting, so a lone caller never waits).
    pub act_batch_window_us: u64,
    /// Admit episodes (`AdmitEpisode`, `learner::service::admission`): actors wait before an
    /// episode while the admitted ones would not all be trained within `ppo.max_policy_lag`.
    /// false: every request is granted at once (the learner then only stops reading full
    /// streams, and late data is dropped as stale).
    pub admission: bool,
    /// Admitted episodes allowed at once; 0: `rollouts_per_update × (max_policy_lag − 2)`, at
    /// least `rollouts_per_update`.
    pub admission_episodes: usize,
    /// A ticket of a run that opened no stream closes this long after its grant, wall seconds.
    pub admission_timeout_s: f64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            rollouts_per_update: 10,
            queue_episodes: 10,
            max_streams: 32,
            max_episode_steps: 1800,
            checkpoint_every: 10,
            seed: 1,
            act_max_batch: 256,
            act_batch_window_us: 0,
            admission: true,
            admission_episodes: 0,
            admission_timeout_s: 120.0,
        }
    }
}

/// The whole configuration of `learner serve-train`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeTrainConfig {
    /// The service.
    pub service: ServiceConfig,
    /// The network.
    pub model: ModelConfig,
    /// PPO.
    pub ppo: PpoConfig,
}

impl ServeTrainConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let s = &self.service;
        for (field, value) in [
            ("service.rollouts_per_update", s.rollouts_per_update),
            ("service.queue_episodes", s.queue_episodes),
            ("service.max_streams", s.max_streams),
            ("service.max_episode_steps", s.max_episode_steps),
            ("service.act_max_batch", s.act_max_batch),
        ] {
            if value == 0 {
                return Err(ConfigError::Invalid { field, reason: "must be positive".to_owned() });
            }
        }
        if !(s.admission_timeout_s.is_finite() && s.admission_timeout_s > 0.0) {
            return Err(ConfigError::Invalid {
                field: "service.admission_timeout_s",
                reason: "must be a positive number of seconds".to_owned(),
            });
        }
        self.model.validate()?;
        self.ppo.validate_for(&self.model)
    }

    /// The admission budget in episodes: `admission_episodes`, or the default (see the field);
    /// unlimited without admission.
    pub fn admission_budget(&self) -> usize {
        let s = &self.service;
        match (s.admission, s.admission_episodes) {
            (false, _) => usize::MAX,
            (true, 0) => {
                let lag = usize::try_from(self.ppo.max_policy_lag).unwrap_or(usize::MAX);
                s.rollouts_per_update.saturating_mul(lag.saturating_sub(2).max(1))
            }
            (true, n) => n,
        }
    }

    /// Upper bound of the trajectory bytes the learner holds for `agents` agents per step:
    /// partial episodes of every open stream, the queue and the batch being filled, each at most
    /// `max_episode_steps` long (observations dominate; final observations are a few per episode).
    pub fn memory_bound_bytes(&self, agents: usize) -> usize {
        let s = &self.service;
        // Per step and agent: observation, action, log-prob, value, mask; per step: reward, flags, version.
        let per_step = agents * (self.model.obs_dim * 4 + 4 + 4 + 4 + 1) + 4 + 2 + 8;
        let episodes = s.max_streams + s.queue_episodes + s.rollouts_per_update;
        episodes * s.max_episode_steps * per_step
    }
}
