//! CartPole-v1 in Rust and a vectorised PPO driver, to check the learner against CleanRL's
//! published curve (about 490 mean return after 500k steps).
//!
//! The dynamics are gym's `CartPoleEnv` exactly (Barto, Sutton and Anderson, 1983, Euler
//! integration). A "team" environment holds `agents_per_env` carts stepped together: each agent
//! sees only its own cart, the team reward is the sum of the carts' rewards (1 each per step) and
//! the episode terminates when any pole falls. With one agent it is CartPole-v1; with several it
//! is a small multi-agent task on which the centralised and local critics can be compared.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::config::PpoConfig;
use crate::error::{ConfigError, LearnerError};
use crate::ppo::PpoLearner;
use plumbing::events::UpdateStats;
use policy::config::{CriticInput, ModelConfig};
use policy::inference::ActionMode;
use policy::model::parameter_fingerprint;
use policy::rng::Rng;
use policy::rollout::{FinalObservation, RolloutBatch, Trajectory};

const GRAVITY: f64 = 9.8;
const MASS_CART: f64 = 1.0;
const MASS_POLE: f64 = 0.1;
const TOTAL_MASS: f64 = MASS_CART + MASS_POLE;
/// Half the pole's length.
const LENGTH: f64 = 0.5;
const POLE_MASS_LENGTH: f64 = MASS_POLE * LENGTH;
const FORCE_MAG: f64 = 10.0;
/// Seconds between state updates.
const TAU: f64 = 0.02;
/// 12 degrees, in radians.
const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
const X_THRESHOLD: f64 = 2.4;
/// Reset states are uniform in ±this.
const RESET_BOUND: f64 = 0.05;
/// Observation length: cart position, cart velocity, pole angle, pole angular velocity.
pub const OBS_DIM: usize = 4;
/// Actions: push left (0) or right (1).
pub const ACTIONS: usize = 2;

/// One cart-pole, state in f64 as gym keeps it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartPole {
    /// `[x, x_dot, theta, theta_dot]`.
    pub state: [f64; 4],
}

impl CartPole {
    /// A cart in a random start state, uniform in ±0.05.
    pub fn reset(rng: &mut Rng) -> Self {
        let mut state = [0.0; 4];
        for s in &mut state {
            *s = rng.uniform(-RESET_BOUND, RESET_BOUND);
        }
        Self { state }
    }

    /// The observation (gym returns float32).
    pub fn observation(&self) -> [f32; 4] {
        self.state.map(|s| s as f32)
    }

    /// Applies `action` for one step of `TAU`; returns whether the pole fell or the cart left.
    pub fn step(&mut self, action: u32) -> bool {
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action == 1 { FORCE_MAG } else { -FORCE_MAG };
        let (sintheta, costheta) = theta.sin_cos();
        let temp = (force + POLE_MASS_LENGTH * theta_dot * theta_dot * sintheta) / TOTAL_MASS;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * costheta * costheta / TOTAL_MASS));
        let xacc = temp - POLE_MASS_LENGTH * thetaacc * costheta / TOTAL_MASS;
        // Euler, in gym's order.
        let x = x + TAU * x_dot;
        let x_dot = x_dot + TAU * xacc;
        let theta = theta + TAU * theta_dot;
        let theta_dot = theta_dot + TAU * thetaacc;
        self.state = [x, x_dot, theta, theta_dot];
        !(-X_THRESHOLD..=X_THRESHOLD).contains(&x) || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta)
    }
}

/// What one team step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct TeamStep {
    /// Sum of the carts' rewards (1 per cart per step, including the step that fails).
    pub team_reward: f32,
    /// A pole fell or a cart left the track.
    pub terminated: bool,
    /// The time limit was reached without termination.
    pub truncated: bool,
}

/// `agents` carts stepped together, with a time limit.
#[derive(Debug, Clone, PartialEq)]
pub struct TeamCartPole {
    /// The carts, one per agent.
    pub carts: Vec<CartPole>,
    /// Steps taken in the current episode.
    pub steps: u32,
    /// Team return of the current episode so far.
    pub episode_return: f64,
}

impl TeamCartPole {
    /// A fresh episode.
    pub fn reset(agents: usize, rng: &mut Rng) -> Self {
        Self { carts: (0..agents).map(|_| CartPole::reset(rng)).collect(), steps: 0, episode_return: 0.0 }
    }

    /// Appends the agents' observations, `[agents, 4]`.
    pub fn observe(&self, out: &mut Vec<f32>) {
        for cart in &self.carts {
            out.extend_from_slice(&cart.observation());
        }
    }

    /// Steps every cart with its agent's action.
    pub fn step(&mut self, actions: &[u32], max_steps: u32) -> TeamStep {
        let mut terminated = false;
        for (cart, &action) in self.carts.iter_mut().zip(actions) {
            terminated |= cart.step(action);
        }
        self.steps += 1;
        let team_reward = self.carts.len() as f32;
        self.episode_return += f64::from(team_reward);
        TeamStep { team_reward, terminated, truncated: !terminated && self.steps >= max_steps }
    }
}

/// Settings of a CartPole training run (CleanRL's defaults for CartPole-v1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CartpoleConfig {
    /// Seed of the learner (weights, shuffles) and, offset, of the driver (resets, actions).
    pub seed: u64,
    /// Environment steps to train for (summed over environments).
    pub total_steps: u64,
    /// Environments stepped in lockstep.
    pub num_envs: usize,
    /// Steps per environment per rollout (the batch is `num_envs × num_steps × agents`).
    pub num_steps: usize,
    /// Carts (agents) per environment; 1 is CartPole-v1.
    pub agents_per_env: usize,
    /// Time limit of an episode, in steps (CartPole-v1: 500).
    pub max_episode_steps: u32,
    /// Write a checkpoint every this many updates (0: only at shutdown).
    pub checkpoint_every: u64,
    /// The network.
    pub model: ModelConfig,
    /// PPO.
    pub ppo: PpoConfig,
}

impl CartpoleConfig {
    /// CleanRL's CartPole-v1 settings for `total_steps` and `seed`, with `critic` as chosen.
    pub fn cleanrl(total_steps: u64, seed: u64, agents_per_env: usize, critic: CriticInput) -> Self {
        let mut config = Self {
            seed,
            total_steps,
            num_envs: 4,
            num_steps: 128,
            agents_per_env,
            max_episode_steps: 500,
            checkpoint_every: 0,
            model: ModelConfig {
                obs_dim: OBS_DIM,
                action_count: ACTIONS,
                critic,
                joint_agents: agents_per_env,
                ..ModelConfig::default()
            },
            ppo: PpoConfig::default(),
        };
        config.ppo.anneal_over_updates = config.num_updates().max(1);
        config
    }

    /// Updates the run performs: `total_steps / (num_envs × num_steps)`, as CleanRL.
    pub fn num_updates(&self) -> u64 {
        self.total_steps / (self.num_envs * self.num_steps) as u64
    }

    /// Checks the driver's own fields (the learner checks the model and PPO parts).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |field, reason: &str| ConfigError::Invalid { field, reason: reason.to_owned() };
        if self.num_envs == 0 {
            return Err(invalid("num_envs", "must be positive"));
        }
        if self.num_steps == 0 {
            return Err(invalid("num_steps", "must be positive"));
        }
        if self.agents_per_env == 0 {
            return Err(invalid("agents_per_env", "must be positive"));
        }
        if self.max_episode_steps == 0 {
            return Err(invalid("max_episode_steps", "must be positive"));
        }
        if self.model.obs_dim != OBS_DIM || self.model.action_count != ACTIONS {
            return Err(invalid("model", "CartPole needs obs_dim 4 and action_count 2"));
        }
        Ok(())
    }
}

/// The final line a run prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CartpoleReport {
    /// Environment steps taken (summed over environments).
    pub steps: u64,
    /// Updates completed.
    pub updates: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Mean team return of the last 100 finished episodes (NaN before the first one).
    pub mean_return_last100: f64,
    /// Mean length of the last 100 finished episodes.
    pub mean_length_last100: f64,
    /// Wall-clock seconds of this process's training loop.
    pub wall_s: f64,
    /// The run's seed.
    pub seed: u64,
    /// Critic input.
    pub critic: &'static str,
    /// Carts per environment.
    pub agents_per_env: usize,
    /// Policy version at the end.
    pub policy_version: u64,
    /// FNV-1a hash of all parameter bits, to compare runs.
    pub params_fingerprint: String,
}

/// The driver's state saved in `driver.json`. Floats are stored as their bit patterns, so the
/// round trip is exact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct DriverState {
    global_step: u64,
    episodes: u64,
    rng: [u64; 4],
    /// Per environment: per cart the four state words as f64 bits.
    env_states: Vec<Vec<[u64; 4]>>,
    env_steps: Vec<u32>,
    env_returns: Vec<u64>,
    /// Returns and lengths of the last 100 episodes, as f64 bits / steps.
    recent_returns: Vec<u64>,
    recent_lengths: Vec<u32>,
}

/// A training run: the learner, the environments and the driver's counters.
pub struct CartpoleRun {
    config: CartpoleConfig,
    learner: PpoLearner,
    envs: Vec<TeamCartPole>,
    rng: Rng,
    global_step: u64,
    episodes: u64,
    recent_returns: VecDeque<f64>,
    recent_lengths: VecDeque<u32>,
}

/// Episodes averaged in `mean_return_last100`.
const RECENT: usize = 100;
/// Offset between the learner's seed and the driver's, so the two streams differ.
const DRIVER_SEED_OFFSET: u64 = 0x5EED_CA27_901E;

impl CartpoleRun {
    /// A fresh run.
    pub fn new(config: CartpoleConfig) -> Result<Self, LearnerError> {
        config.validate()?;
        let learner = PpoLearner::new(config.model.clone(), config.ppo.clone(), config.seed)?;
        let mut rng = Rng::seed_from_u64(config.seed.wrapping_add(DRIVER_SEED_OFFSET));
        let envs = (0..config.num_envs).map(|_| TeamCartPole::reset(config.agents_per_env, &mut rng)).collect();
        Ok(Self {
            config,
            learner,
            envs,
            rng,
            global_step: 0,
            episodes: 0,
            recent_returns: VecDeque::new(),
            recent_lengths: VecDeque::new(),
        })
    }

    /// Continues the run checkpointed at `path` (a checkpoint root or directory).
    pub fn resume(path: &Path) -> Result<Self, LearnerError> {
        let files = checkpoint::read_files(path)?;
        let config: CartpoleConfig = toml::from_str(&files.config_toml)
            .map_err(|source| ConfigError::Parse { path: files.path.join("config.toml"), source })?;
        config.validate()?;
        let state: DriverState = serde_json::from_str(&files.driver_json).map_err(|e| {
            crate::error::CheckpointError::Format { path: files.path.join("driver.json"), message: e.to_string() }
        })?;
        let learner = checkpoint::load_learner(&files.path, config.model.clone(), config.ppo.clone())?;
        let envs = state
            .env_states
            .iter()
            .zip(&state.env_steps)
            .zip(&state.env_returns)
            .map(|((carts, &steps), &ret)| TeamCartPole {
                carts: carts.iter().map(|bits| CartPole { state: bits.map(f64::from_bits) }).collect(),
                steps,
                episode_return: f64::from_bits(ret),
            })
            .collect();
        Ok(Self {
            config,
            learner,
            envs,
            rng: Rng::from_state(state.rng),
            global_step: state.global_step,
            episodes: state.episodes,
            recent_returns: state.recent_returns.into_iter().map(f64::from_bits).collect(),
            recent_lengths: state.recent_lengths.into_iter().collect(),
        })
    }

    /// The resolved configuration.
    pub fn config(&self) -> &CartpoleConfig {
        &self.config
    }

    /// The learner.
    pub fn learner(&self) -> &PpoLearner {
        &self.learner
    }

    /// Whether every planned update has run.
    pub fn finished(&self) -> bool {
        self.learner.counters().updates >= self.config.num_updates()
    }

    /// Collects one rollout with the current policy and runs one PPO update on it.
    pub fn train_one_update(&mut self) -> Result<UpdateStats, LearnerError> {
        let batch = self.collect_rollout()?;
        self.learner.update(&batch)
    }

    fn collect_rollout(&mut self) -> Result<RolloutBatch, LearnerError> {
        let policy = self.learner.policy();
        let version = policy.version();
        let agents = self.config.agents_per_env;
        let max_steps = self.config.max_episode_steps;
        let mut trajectories: Vec<Trajectory> =
            (0..self.config.num_envs).map(|_| Trajectory::new(agents, OBS_DIM)).collect();
        let mut obs = Vec::with_capacity(self.config.num_envs * agents * OBS_DIM);
        for _ in 0..self.config.num_steps {
            obs.clear();
            for env in &self.envs {
                env.observe(&mut obs);
            }
            let decisions = policy.act(&obs, agents, ActionMode::Stochastic, &mut self.rng)?;
            for (e, (env, trajectory)) in self.envs.iter_mut().zip(&mut trajectories).enumerate() {
                let span = e * agents..(e + 1) * agents;
                trajectory.observations.extend_from_slice(&obs[e * agents * OBS_DIM..(e + 1) * agents * OBS_DIM]);
                trajectory.actions.extend_from_slice(&decisions.actions[span.clone()]);
                trajectory.behaviour_log_probs.extend_from_slice(&decisions.log_probs[span.clone()]);
                trajectory.values.extend_from_slice(&decisions.values[span.clone()]);
                trajectory.can_act.extend(std::iter::repeat_n(true, agents));
                trajectory.policy_versions.push(version);
                let step = env.step(&decisions.actions[span], max_steps);
                trajectory.team_rewards.push(step.team_reward);
                trajectory.terminated.push(step.terminated);
                trajectory.truncated.push(step.truncated);
                if step.terminated || step.truncated {
                    if step.truncated {
                        let mut final_obs = Vec::with_capacity(agents * OBS_DIM);
                        env.observe(&mut final_obs);
                        trajectory.final_observations.push(FinalObservation {
                            step: trajectory.team_rewards.len() - 1,
                            observations: final_obs,
                        });
                    }
                    self.episodes += 1;
                    push_recent(&mut self.recent_returns, env.episode_return);
                    push_recent(&mut self.recent_lengths, env.steps);
                    *env = TeamCartPole::reset(agents, &mut self.rng);
                }
            }
            self.global_step += self.config.num_envs as u64;
        }
        for (env, trajectory) in self.envs.iter().zip(&mut trajectories) {
            env.observe(&mut trajectory.next_observations);
        }
        Ok(RolloutBatch { trajectories })
    }

    /// The figures of the run so far.
    pub fn report(&self, wall_s: f64) -> CartpoleReport {
        let mean = |xs: &mut dyn ExactSizeIterator<Item = f64>| {
            let n = xs.len();
            if n == 0 { f64::NAN } else { xs.sum::<f64>() / n as f64 }
        };
        CartpoleReport {
            steps: self.global_step,
            updates: self.learner.counters().updates,
            episodes: self.episodes,
            mean_return_last100: mean(&mut self.recent_returns.iter().copied()),
            mean_length_last100: mean(&mut self.recent_lengths.iter().map(|&l| f64::from(l))),
            wall_s,
            seed: self.config.seed,
            critic: self.config.model.critic.as_str(),
            agents_per_env: self.config.agents_per_env,
            policy_version: self.learner.counters().policy_version,
            params_fingerprint: format!("{:016x}", parameter_fingerprint(self.learner.model())),
        }
    }

    /// Writes a checkpoint under `root`.
    pub fn save_checkpoint(&self, root: &Path) -> Result<PathBuf, LearnerError> {
        let config_toml = toml::to_string(&self.config).map_err(ConfigError::from)?;
        let state = DriverState {
            global_step: self.global_step,
            episodes: self.episodes,
            rng: self.rng.state(),
            env_states: self
                .envs
                .iter()
                .map(|env| env.carts.iter().map(|c| c.state.map(f64::to_bits)).collect())
                .collect(),
            env_steps: self.envs.iter().map(|env| env.steps).collect(),
            env_returns: self.envs.iter().map(|env| env.episode_return.to_bits()).collect(),
            recent_returns: self.recent_returns.iter().map(|r| r.to_bits()).collect(),
            recent_lengths: self.recent_lengths.iter().copied().collect(),
        };
        let driver_json = serde_json::to_string(&state)
            .map_err(|e| crate::error::CheckpointError::Format { path: root.to_path_buf(), message: e.to_string() })?;
        checkpoint::save(root, &self.learner, &config_toml, &driver_json)
    }
}

fn push_recent<T>(queue: &mut VecDeque<T>, value: T) {
    if queue.len() == RECENT {
        queue.pop_front();
    }
    queue.push_back(value);
}

/// How to drive a run: checkpoints, early stop and logging.
#[derive(Debug, Clone, Default)]
pub struct RunControl<'a> {
    /// Set (for example by a signal handler) to stop after the current update, with a checkpoint.
    pub stop: Option<&'a AtomicBool>,
    /// Where checkpoints go (none: no checkpoints).
    pub checkpoint_dir: Option<PathBuf>,
    /// Stop (with a checkpoint) once this many updates in total have completed.
    pub stop_after_updates: Option<u64>,
    /// Log diagnostics every this many updates (0: never).
    pub log_every: u64,
}

/// Trains `run` to the end (or to `control.stop_after_updates`, or until `control.stop` is set),
/// checkpointing every `checkpoint_every` updates and at the end, and returns the final report.
pub fn train(mut run: CartpoleRun, control: &RunControl<'_>) -> Result<CartpoleReport, LearnerError> {
    let start = Instant::now();
    let every = run.config.checkpoint_every;
    loop {
        let done_updates = run.learner.counters().updates;
        if run.finished() || control.stop_after_updates.is_some_and(|n| done_updates >= n) {
            break;
        }
        if control.stop.is_some_and(|stop| stop.load(Ordering::Relaxed)) {
            tracing::info!(updates = done_updates, "stop requested");
            break;
        }
        let stats = run.train_one_update()?;
        if control.log_every > 0 && stats.update % control.log_every == 0 {
            tracing::info!(
                update = stats.update,
                steps = run.global_step,
                mean_return_last100 = run.report(0.0).mean_return_last100,
                policy_loss = stats.policy_loss,
                value_loss = stats.value_loss,
                entropy = stats.entropy,
                approx_kl = stats.approx_kl,
                clip_fraction = stats.clip_fraction,
                explained_variance = stats.explained_variance,
                grad_norm = stats.grad_norm,
                policy_lag_mean = stats.policy_lag_mean,
                policy_lag_max = stats.policy_lag_max,
                dropped_stale = stats.dropped_stale,
                "update"
            );
        }
        if let Some(root) = &control.checkpoint_dir
            && every > 0
            && stats.update % every == 0
        {
            run.save_checkpoint(root)?;
        }
    }
    if let Some(root) = &control.checkpoint_dir {
        let dir = run.save_checkpoint(root)?;
        tracing::info!(path = %dir.display(), "final checkpoint written");
    }
    Ok(run.report(start.elapsed().as_secs_f64()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dynamics_match_gym_for_one_step() {
        // gym CartPole-v1 from state [0.01, 0.02, 0.03, 0.04], action 1, computed with gym's
        // formulas by hand: x' = x + τ·ẋ, θ' = θ + τ·θ̇.
        let mut cart = CartPole { state: [0.01, 0.02, 0.03, 0.04] };
        let fell = cart.step(1);
        assert!(!fell);
        assert!((cart.state[0] - 0.0104).abs() < 1e-12);
        assert!((cart.state[2] - 0.0308).abs() < 1e-12);
        // Pushing right accelerates the cart right and the pole left.
        assert!(cart.state[1] > 0.02);
        assert!(cart.state[3] < 0.04);
    }

    #[test]
    fn a_constant_action_fails_within_a_few_dozen_steps() {
        let mut rng = Rng::seed_from_u64(0);
        let mut env = TeamCartPole::reset(1, &mut rng);
        let mut steps = 0;
        loop {
            let step = env.step(&[1], 500);
            steps += 1;
            if step.terminated {
                break;
            }
            assert!(steps < 100, "a constant push must fail quickly");
        }
        assert!(steps > 5);
    }

    #[test]
    fn time_limit_truncates_not_terminates() {
        let mut rng = Rng::seed_from_u64(0);
        let mut env = TeamCartPole::reset(1, &mut rng);
        env.steps = 499;
        env.carts[0].state = [0.0; 4];
        let step = env.step(&[0], 500);
        assert!(step.truncated && !step.terminated);
    }
}
