//! The environment thread: owns one SUMO, runs episodes of `horizon` steps with the current
//! policy, and hands their chunks to the link. Everything here is synchronous.
//!
//! SUMO is started on this thread and stays on it (a TraCI child gets `PR_SET_PDEATHSIG` bound
//! to the thread that spawned it; libsumo holds one simulation per process).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use learner::inference::{ActionMode, Policy, PolicySnapshot};
use learner::rng::Rng;
use learner::rollout::{FinalObservation, Trajectory};
use learner::service::convert::{Chunk, ChunkHeader};
use tokio::sync::{mpsc, watch};

use crate::env::{EnvError, Environment, World};
use crate::observation::OBSERVATION_DIM;
use crate::rng::SplitMix64;
use crate::signal::Phase;
use crate::worker::{WorkerConfig, WorkerCounters, emit};

/// Why an episode ended early.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// SUMO failed or died; the episode is abandoned and SUMO restarted.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The policy could not act (a snapshot that does not fit the environment).
    #[error(transparent)]
    Policy(#[from] learner::LearnerError),
    /// A stop was requested or the link is gone.
    #[error("stopped")]
    Stopped,
}

/// What the environment thread needs.
pub struct EnvThread {
    /// The shared world.
    pub world: Arc<World>,
    /// The worker's settings.
    pub config: WorkerConfig,
    /// The run's id.
    pub run_id: u64,
    /// The newest policy snapshot from the learner.
    pub policies: watch::Receiver<Option<Arc<PolicySnapshot>>>,
    /// Chunks to the link (bounded: the thread waits when the learner is behind).
    pub chunks: mpsc::Sender<Chunk>,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
    /// Shared counters.
    pub counters: Arc<WorkerCounters>,
}

impl EnvThread {
    /// Runs episodes until stopped. SUMO failures restart SUMO with a new episode.
    pub fn run(mut self) {
        let Some(mut policy) = self.wait_for_policy() else { return };
        let mut rng = Rng::seed_from_u64(mix(self.config.seed, u64::MAX));
        for episode_id in 0u64.. {
            if self.stop.load(Ordering::Relaxed) {
                return;
            }
            let sumo_seed = mix(self.config.seed, episode_id) % (i32::MAX as u64);
            let started = Instant::now();
            let mut env = match Environment::start(self.world.clone(), self.world.baseline_demand(), sumo_seed) {
                Ok(env) => env,
                Err(error) => {
                    tracing::warn!(%error, episode_id, "SUMO did not start; retrying");
                    self.counters.sumo_restarts.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(Duration::from_millis(500));
                    continue;
                }
            };
            match self.episode(&mut env, episode_id, &mut policy, &mut rng) {
                Ok(reward) => {
                    let wall = started.elapsed().as_secs_f64();
                    self.counters.episodes.fetch_add(1, Ordering::Relaxed);
                    emit(&serde_json::json!({
                        "event": "episode", "run_id": self.run_id, "episode_id": episode_id,
                        "policy_version": policy.version(), "team_reward_sum": reward,
                        "steps": self.config.horizon, "steps_per_s": self.config.horizon as f64 / wall,
                    }));
                    if let Err(error) = env.close() {
                        tracing::warn!(%error, "SUMO did not close cleanly");
                    }
                }
                Err(EpisodeError::Stopped) => {
                    let _ = env.close();
                    return;
                }
                Err(error) => {
                    // The learner discards the partial episode when the next one starts at window 0.
                    tracing::warn!(%error, episode_id, "episode abandoned; restarting SUMO");
                    self.counters.sumo_restarts.fetch_add(1, Ordering::Relaxed);
                    self.counters.partial_episodes.fetch_add(1, Ordering::Relaxed);
                    drop(env);
                }
            }
        }
    }

    /// Waits for the first policy; none when stopped first.
    fn wait_for_policy(&mut self) -> Option<Policy> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            if let Some(policy) = self.take_new_policy() {
                return Some(policy);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A newly published policy, decoded, if one arrived since the last call.
    fn take_new_policy(&mut self) -> Option<Policy> {
        if !self.policies.has_changed().unwrap_or(false) {
            return None;
        }
        let snapshot = self.policies.borrow_and_update().clone()?;
        match Policy::from_snapshot(&snapshot) {
            Ok(policy) => {
                self.counters.policy_version.store(policy.version(), Ordering::Relaxed);
                emit(&serde_json::json!({"event": "policy", "run_id": self.run_id, "version": policy.version()}));
                Some(policy)
            }
            Err(error) => {
                tracing::error!(%error, version = snapshot.version, "policy snapshot refused");
                None
            }
        }
    }

    /// One episode of `horizon` steps; returns the summed team reward.
    fn episode(
        &mut self,
        env: &mut Environment,
        episode_id: u64,
        policy: &mut Policy,
        rng: &mut Rng,
    ) -> Result<f64, EpisodeError> {
        let n = env.world().intersections();
        let horizon = self.config.horizon;
        let mut chunk = Trajectory::new(n, OBSERVATION_DIM);
        let (mut window_index, mut chunk_start) = (0u32, 0usize);
        let mut decisions: Vec<Option<Phase>> = vec![None; n];
        let mut reward_sum = 0.0f64;
        for t in 0..horizon {
            if self.stop.load(Ordering::Relaxed) {
                return Err(EpisodeError::Stopped);
            }
            // New versions are swapped in between decisions.
            if let Some(newer) = self.take_new_policy() {
                *policy = newer;
            }
            let before = env.output();
            let observations = before.observations.clone();
            let can_act = before.can_act.clone();
            let d = policy.act(&observations, n, ActionMode::Stochastic, rng)?;
            for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                *slot = Phase::from_index(a as usize);
            }
            let out = env.step(&decisions)?;
            let truncated = t + 1 == horizon;
            chunk.observations.extend_from_slice(&observations);
            chunk.actions.extend_from_slice(&d.actions);
            chunk.behaviour_log_probs.extend_from_slice(&d.log_probs);
            chunk.values.extend_from_slice(&d.values);
            chunk.can_act.extend_from_slice(&can_act);
            chunk.team_rewards.push(out.team_reward);
            chunk.terminated.push(false);
            chunk.truncated.push(truncated);
            chunk.policy_versions.push(policy.version());
            reward_sum += f64::from(out.team_reward);
            self.counters.steps.fetch_add(1, Ordering::Relaxed);
            if truncated {
                chunk
                    .final_observations
                    .push(FinalObservation { step: chunk.len() - 1, observations: out.observations.clone() });
            }
            if truncated || chunk.len() == self.config.chunk_steps {
                if !truncated {
                    chunk.next_observations = out.observations.clone();
                }
                let header = ChunkHeader {
                    actor_id: self.config.actor_id.clone(),
                    run_id: self.run_id,
                    episode_id,
                    window_index,
                    start_time_s: chunk_start as f64,
                    last_in_episode: truncated,
                };
                let full = std::mem::replace(&mut chunk, Trajectory::new(n, OBSERVATION_DIM));
                // Blocks while the link (and so the learner) is behind: backpressure, no drop.
                self.chunks.blocking_send(Chunk { header, trajectory: full }).map_err(|_| EpisodeError::Stopped)?;
                self.counters.chunks.fetch_add(1, Ordering::Relaxed);
                window_index += 1;
                chunk_start = t + 1;
            }
        }
        Ok(reward_sum)
    }
}

/// A well-mixed seed for stream `stream` of `seed`.
pub fn mix(seed: u64, stream: u64) -> u64 {
    SplitMix64::stream(seed, stream).next_u64()
}
