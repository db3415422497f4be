//! The environment thread: owns one SUMO, runs episodes of `horizon` steps with the current
//! policy, and hands their chunks to the link. Everything here is synchronous.
//!
//! With a scheduler, every episode starts with a **warm-up**: `warmup_s` steps under a random
//! mixture (Dirichlet(1, …, 1), drawn from the actor seed and the episode number) with the
//! policy acting (sampled actions). The warm-up steps are **not part of the trajectory** (no
//! sample, no reward, no policy-version entry; the episode's time starts after them): they only
//! fill the empty network and give the context of the first report. Then window 0's report
//! (context over the warm-up, no waiting time, no decision) gets the first mixture, and at every
//! `window_s` boundary the next report carries the context and total waiting time of the window
//! that ended and the decision applied in it; the episode's last report (`episode_end`) closes
//! the last decision. The new demand applies from the next second on (`set_demand`).
//!
//! SUMO is started on this thread and stays on it (a TraCI child gets `PR_SET_PDEATHSIG` bound
//! to the thread that spawned it; libsumo holds one simulation per process).

use plumbing::events::{Event, PolicyEvent};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use plumbing::convert::{Chunk, ChunkHeader};
use policy::inference::{ActionMode, Policy, PolicySnapshot};
use policy::rng::Rng;
use policy::rollout::{FinalObservation, Trajectory};
use tokio::sync::{mpsc, watch};

use crate::controller::{Controller, MaxPressure};
use crate::demand::OdMatrix;
use crate::env::{EnvError, Environment, World};
use crate::rng::SplitMix64;
use crate::scenarios::{ScenarioSet, TRAINING_GROUPS};
use crate::signal::Phase;
use crate::worker::mixtures::{
    Answer, Demand, MixtureClient, MixtureError, WindowAccumulator, WindowReport, random_mixture,
};
use crate::worker::{WarmupDemand, WorkerConfig, WorkerCounters, emit};

/// Stream of the actor seed that draws the warm-up mixtures.
const WARMUP_STREAM: u64 = 0x5741_524D_5550; // "WARMUP"

/// Why an episode ended early.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// SUMO failed or died; the episode is abandoned and SUMO restarted.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The policy could not act (a snapshot that does not fit the environment).
    #[error(transparent)]
    Policy(#[from] policy::PolicyError),
    /// A stop was requested or the link is gone.
    #[error("stopped")]
    Stopped,
    /// The scheduler refused a report or sent weights that do not form a mixture.
    #[error("scheduler: {0}")]
    Scheduler(String),
}

impl From<MixtureError> for EpisodeError {
    fn from(error: MixtureError) -> Self {
        match error {
            MixtureError::Stopped => Self::Stopped,
            MixtureError::Refused(message) => Self::Scheduler(message),
        }
    }
}

/// Where each window's demand comes from.
pub enum DemandSource {
    /// The grid's even baseline demand for the whole episode, no warm-up (no scheduler).
    Baseline,
    /// The scheduler, with the mixture groups 0–7.
    Scheduler {
        /// The handle to the scheduler task.
        client: MixtureClient,
        /// The nine groups (0–7 are mixed).
        groups: Arc<ScenarioSet>,
    },
}

/// The learner's policies as they are published: the newest snapshot, decoded when asked for.
pub struct PolicyFeed {
    /// The newest policy snapshot from the learner.
    pub policies: watch::Receiver<Option<Arc<PolicySnapshot>>>,
    /// The run's id (for the policy lines).
    pub run_id: u64,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
    /// Shared counters (the version in use).
    pub counters: Arc<WorkerCounters>,
}

impl PolicyFeed {
    /// Waits for the first policy; none when stopped first.
    pub fn wait_for_policy(&mut self) -> Option<Policy> {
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

    /// Lockstep: `policy`, or a newer one, once its version is at least `version`; none when
    /// stopped first.
    pub fn wait_for_version(&mut self, mut policy: Policy, version: u64) -> Option<Policy> {
        loop {
            if let Some(newer) = self.take_new_policy() {
                policy = newer;
            }
            if policy.version() >= version {
                return Some(policy);
            }
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// A newly published policy, decoded, if one arrived since the last call.
    pub fn take_new_policy(&mut self) -> Option<Policy> {
        if !self.policies.has_changed().unwrap_or(false) {
            return None;
        }
        let snapshot = self.policies.borrow_and_update().clone()?;
        match Policy::from_snapshot(&snapshot) {
            Ok(policy) => {
                self.counters.policy_version.store(policy.version(), Ordering::Relaxed);
                emit(&Event::Policy(PolicyEvent { run_id: self.run_id, version: policy.version(), frozen: false }));
                Some(policy)
            }
            Err(error) => {
                tracing::error!(%error, version = snapshot.version, "policy snapshot refused");
                None
            }
        }
    }
}

/// What the environment thread needs.
pub struct EnvThread {
    /// The shared world.
    pub world: Arc<World>,
    /// The worker's settings.
    pub config: WorkerConfig,
    /// The run's id.
    pub run_id: u64,
    /// The learner's policies.
    pub feed: PolicyFeed,
    /// Asks the learner before every episode; none with a frozen policy.
    pub admission: Option<crate::worker::link::AdmissionClient>,
    /// Chunks to the link (bounded: the thread waits when the learner is behind); none with a
    /// frozen policy (nothing is streamed).
    pub chunks: Option<mpsc::Sender<Chunk>>,
    /// A fixed policy instead of the learner's (`--frozen-policy`).
    pub frozen: Option<Policy>,
    /// Where the demand comes from.
    pub demand: DemandSource,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
    /// Shared counters.
    pub counters: Arc<WorkerCounters>,
}

impl EnvThread {
    /// Runs episodes until stopped. SUMO failures restart SUMO with a new episode.
    pub fn run(mut self) {
        let frozen = self.frozen.take();
        let Some(mut policy) = frozen.or_else(|| self.feed.wait_for_policy()) else { return };
        let mut rng = Rng::seed_from_u64(mix(self.config.seed, u64::MAX));
        for episode_id in 0u64.. {
            if self.stop.load(Ordering::Relaxed) {
                return;
            }
            if let Some(every) = self.config.lockstep {
                let Some(current) = self.feed.wait_for_version(policy, episode_id / every) else { return };
                policy = current;
            }
            // Nothing is simulated until the learner can train it in time.
            if let Some(admission) = &mut self.admission
                && !admission.admit(episode_id)
            {
                return;
            }
            let sumo_seed = mix(self.config.seed, episode_id) % (i32::MAX as u64);
            let started = Instant::now();
            let mut warmup_rng = Rng::seed_from_u64(mix(self.config.seed ^ WARMUP_STREAM, episode_id));
            let initial = match self.initial_demand(&mut warmup_rng) {
                Ok(matrix) => matrix,
                Err(error) => {
                    tracing::error!(%error, "no warm-up demand; stopping");
                    return;
                }
            };
            let mut env = match Environment::start(self.world.clone(), initial, sumo_seed) {
                Ok(env) => env,
                Err(error) => {
                    tracing::warn!(%error, episode_id, "SUMO did not start; retrying");
                    self.counters.sumo_restarts.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(Duration::from_millis(500));
                    continue;
                }
            };
            match self.episode(&mut env, episode_id, &mut policy, &mut rng) {
                Ok(summary) => {
                    let wall = started.elapsed().as_secs_f64();
                    self.counters.episodes.fetch_add(1, Ordering::Relaxed);
                    emit(&serde_json::json!({
                        "event": "episode", "run_id": self.run_id, "episode_id": episode_id,
                        "policy_version": policy.version(), "team_reward_sum": summary.reward_sum,
                        "steps": self.config.horizon, "steps_per_s": self.config.horizon as f64 / wall,
                        "warmup_s": if matches!(self.demand, DemandSource::Scheduler { .. }) { self.config.warmup_s } else { 0 },
                        "warmup_demand": summary.warmup_demand, "window_demands": summary.demands,
                        "demonstration": summary.demonstration, "clearance_share": summary.clearance_share,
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

    /// The demand SUMO starts with: the baseline, or the warm-up's random mixture.
    fn initial_demand(&self, rng: &mut Rng) -> Result<OdMatrix, EpisodeError> {
        match &self.demand {
            DemandSource::Baseline => Ok(self.world.baseline_demand()),
            DemandSource::Scheduler { .. } if self.config.warmup_demand == WarmupDemand::Baseline => {
                Ok(self.world.baseline_demand())
            }
            DemandSource::Scheduler { groups, .. } => groups
                .mix(&random_mixture(TRAINING_GROUPS, rng))
                .map_err(|e| EpisodeError::Scheduler(format!("warm-up mixture: {e}"))),
        }
    }

    /// The matrix of a scheduler's demand (None: keep the current one).
    fn matrix_for(&self, demand: &Demand) -> Result<Option<OdMatrix>, EpisodeError> {
        match (demand, &self.demand) {
            (Demand::Baseline, _) => Ok(Some(self.world.baseline_demand())),
            (Demand::Mixture(w), DemandSource::Scheduler { groups, .. }) => {
                groups.mix(w).map(Some).map_err(|e| EpisodeError::Scheduler(format!("mixture: {e}")))
            }
            _ => Ok(None),
        }
    }

    /// Asks the scheduler (when there is one) and applies its demand; returns the decision id
    /// and records the kind of demand in `demands`. Unanswered (the scheduler is down), the
    /// window keeps the demand it has under no decision (id 0), recorded as "kept".
    fn next_window(
        &self,
        env: &mut Environment,
        report: WindowReport,
        demands: &mut Vec<&'static str>,
    ) -> Result<u64, EpisodeError> {
        let DemandSource::Scheduler { client, .. } = &self.demand else { return Ok(0) };
        let window = report.window_index;
        let episode_end = report.episode_end;
        let reply = match client.ask(report)? {
            Answer::Reply(reply) => reply,
            Answer::Unanswered => {
                if !episode_end {
                    demands.push("kept");
                }
                return Ok(0);
            }
        };
        match reply.demand {
            Demand::Baseline => demands.push("baseline"),
            Demand::Mixture(_) => demands.push("mixture"),
            Demand::None => {}
        }
        if let Some(matrix) = self.matrix_for(&reply.demand)? {
            env.set_demand(matrix)?;
        }
        self.counters.scheduler_reports.fetch_add(1, Ordering::Relaxed);
        tracing::debug!(window, decision = reply.decision_id, version = reply.estimator_version, "window demand");
        Ok(reply.decision_id)
    }

    /// The warm-up: `warmup_s` steps of the policy under the initial (random) demand, not part of
    /// the trajectory; returns the context over them. Nothing happens without a scheduler.
    fn warm_up(&mut self, env: &mut Environment, policy: &mut Policy, rng: &mut Rng) -> Result<Vec<f32>, EpisodeError> {
        let n = env.world().intersections();
        let mut decisions: Vec<Option<Phase>> = vec![None; n];
        let mut window = WindowAccumulator::default();
        for _ in 0..self.config.warmup_s {
            if self.stop.load(Ordering::Relaxed) {
                return Err(EpisodeError::Stopped);
            }
            if let Some(newer) = self.feed.take_new_policy() {
                *policy = newer;
            }
            let observations = env.output().observations.clone();
            let d = policy.act(&observations, n, ActionMode::Stochastic, rng)?;
            for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                *slot = Phase::from_index(a as usize);
            }
            let out = env.step(&decisions)?;
            window.add(&out.metrics.intersections, out.metrics.waiting_s, out.metrics.pending);
        }
        if self.config.warmup_s == 0 {
            // No warm-up: the first report's context is the network as it starts.
            let world = env.world().clone();
            let mut now = Vec::new();
            crate::observation::context(&world.network, env.traffic(), world.config.network.speed_limit_mps, &mut now);
            window.add(&now, 0.0, 0);
        }
        Ok(window.take().context)
    }

    /// The report of window `window_index` of `episode_id` with the window's `context`; the
    /// caller fills in the waiting time, decision, time and end flag.
    fn report(&self, episode_id: u64, window_index: u32, context: Vec<f32>) -> WindowReport {
        WindowReport::new(&self.config.actor_id, self.run_id, episode_id, window_index, context)
    }

    /// One episode of `horizon` steps; returns the summed team reward.
    fn episode(
        &mut self,
        env: &mut Environment,
        episode_id: u64,
        policy: &mut Policy,
        rng: &mut Rng,
    ) -> Result<EpisodeSummary, EpisodeError> {
        let n = env.world().intersections();
        let obs_dim = env.world().observation_dim();
        let keep_action = env.world().action_count() > crate::signal::PHASE_COUNT;
        let horizon = self.config.horizon;
        // The expert (max-pressure) decides beside the policy; in a demonstration episode its
        // decisions are the ones applied. Which kind of episode is fixed at its start.
        let mut expert = self.config.expert.then(|| MaxPressure::new(env));
        let demonstration = expert.is_some() && policy.version() < self.config.demonstrate_until_version;
        let mut expert_decisions: Vec<Option<Phase>> = vec![None; n];
        let mut expert_actions: Vec<u32> = vec![0; n];
        let mut chunk = Trajectory::new(n, obs_dim);
        chunk.demonstration = demonstration;
        // The kind of demand of every window (and of the warm-up), for the episode's line.
        let mut demands: Vec<&'static str> = Vec::new();
        let mut clearance_seconds = 0u64;
        let warmup_demand = match (&self.demand, self.config.warmup_demand) {
            (DemandSource::Baseline, _) | (_, WarmupDemand::Baseline) => "baseline",
            (DemandSource::Scheduler { .. }, WarmupDemand::RandomMixture) => "mixture",
        };
        let (mut window_index, mut chunk_start) = (0u32, 0usize);
        let mut decisions: Vec<Option<Phase>> = vec![None; n];
        let mut reward_sum = 0.0f64;
        let scheduled = matches!(self.demand, DemandSource::Scheduler { .. });
        let window_s = self.config.window_s;
        let mut window = WindowAccumulator::default();
        let mut decision = 0u64;
        if scheduled {
            let context = self.warm_up(env, policy, rng)?;
            decision = self.next_window(env, self.report(episode_id, 0, context), &mut demands)?;
        }
        for t in 0..horizon {
            if scheduled && t > 0 && t % window_s == 0 {
                let totals = window.take();
                let report = WindowReport {
                    total_waiting_time_s: totals.waiting_s,
                    entry_waiting_time_s: totals.entry_waiting_s,
                    decision_id: decision,
                    time_s: t as f64,
                    ..self.report(episode_id, (t / window_s) as u32, totals.context)
                };
                decision = self.next_window(env, report, &mut demands)?;
            }
            if self.stop.load(Ordering::Relaxed) {
                return Err(EpisodeError::Stopped);
            }
            // New versions are swapped in between decisions (in lockstep, only between episodes).
            if self.config.lockstep.is_none()
                && let Some(newer) = self.feed.take_new_policy()
            {
                *policy = newer;
            }
            let before = env.output();
            let observations = before.observations.clone();
            let can_act = before.can_act.clone();
            let mut d = policy.act(&observations, n, ActionMode::Stochastic, rng)?;
            if let Some(expert) = &mut expert {
                expert.decide(env, &mut expert_decisions);
                for (j, slot) in expert_actions.iter_mut().enumerate() {
                    *slot = expert_action(expert_decisions[j], env.signals()[j].phase(), keep_action);
                }
                chunk.expert_actions.extend_from_slice(&expert_actions);
                if demonstration {
                    d.actions.copy_from_slice(&expert_actions);
                    d.log_probs.iter_mut().for_each(|lp| *lp = 0.0);
                }
            }
            for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                // Index 8 of the keep-or-phase encoding is no phase: the signal keeps its own.
                *slot = Phase::from_index(a as usize);
            }
            // Intersections in a clearance during the coming second (decided before the step).
            clearance_seconds += env.signals().iter().filter(|s| s.in_clearance()).count() as u64;
            let out = env.step(&decisions)?;
            window.add(&out.metrics.intersections, out.metrics.waiting_s, out.metrics.pending);
            let truncated = t + 1 == horizon;
            chunk.observations.extend_from_slice(&observations);
            chunk.actions.extend_from_slice(&d.actions);
            chunk.behaviour_log_probs.extend_from_slice(&d.log_probs);
            chunk.values.extend_from_slice(&d.values);
            chunk.can_act.extend_from_slice(&can_act);
            chunk.team_rewards.push(out.team_reward);
            chunk.agent_rewards.extend_from_slice(&out.agent_rewards);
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
                let mut next = Trajectory::new(n, obs_dim);
                next.demonstration = demonstration;
                let full = std::mem::replace(&mut chunk, next);
                // Blocks while the link (and so the learner) is behind: backpressure, no drop.
                if let Some(chunks) = &self.chunks {
                    let waiting = std::time::Instant::now();
                    chunks.blocking_send(Chunk { header, trajectory: full }).map_err(|_| EpisodeError::Stopped)?;
                    let waited = waiting.elapsed().as_nanos() as u64;
                    self.counters.chunk_wait_ns.fetch_add(waited, Ordering::Relaxed);
                    self.counters.chunks.fetch_add(1, Ordering::Relaxed);
                }
                window_index += 1;
                chunk_start = t + 1;
            }
        }
        if scheduled {
            let totals = window.take();
            let windows = horizon.div_ceil(window_s) as u32;
            let report = WindowReport {
                total_waiting_time_s: totals.waiting_s,
                entry_waiting_time_s: totals.entry_waiting_s,
                decision_id: decision,
                time_s: horizon as f64,
                episode_end: true,
                ..self.report(episode_id, windows, totals.context)
            };
            self.next_window(env, report, &mut demands)?;
        }
        let clearance_share = clearance_seconds as f64 / (horizon * n).max(1) as f64;
        Ok(EpisodeSummary { reward_sum, demonstration, warmup_demand, demands, clearance_share })
    }
}

/// What an episode's line reports beside its reward.
struct EpisodeSummary {
    reward_sum: f64,
    demonstration: bool,
    warmup_demand: &'static str,
    demands: Vec<&'static str>,
    /// Share of the episode's intersection-seconds spent in a clearance.
    clearance_share: f64,
}

/// The action index of the expert's decision: its phase, or with the keep action (index 8) that
/// one when it keeps the current phase or may not decide now.
pub fn expert_action(decision: Option<Phase>, current: Phase, keep_action: bool) -> u32 {
    match decision {
        Some(p) if !(keep_action && p == current) => p.index() as u32,
        _ if keep_action => crate::signal::PHASE_COUNT as u32,
        _ => current.index() as u32,
    }
}

/// A well-mixed seed for stream `stream` of `seed`.
pub fn mix(seed: u64, stream: u64) -> u64 {
    SplitMix64::stream(seed, stream).next_u64()
}
