//! The environment thread on a scenario from files ([`crate::netenv`]): episodes of the
//! scenario's whole window with the learner's policy, one trajectory step per decision.
//!
//! Every `decision_step_s` simulated seconds each controlled light observes
//! ([`NetEnv::observe`], in the layout of the policy's config), the policy picks a green phase
//! for all of them in one call, the lights that can act apply it, and the environment runs the
//! step's seconds; a step's reward per light is the mean over its seconds of
//! [`NetEnv::rewards`] (less the entry-backlog penalty when `reward.kappa_backlog` is set), the
//! team reward their sum. The window's end truncates the episode with its final observation.
//! Chunks are cut every `chunk_seconds` of simulated time. With `expert`, max-pressure decides
//! beside the policy and its phases travel as `expert_actions` (the clone); episodes that start
//! below `demonstrate_until_version` apply them.
//!
//! **With a scheduler** (`--groups DIR --scheduler URL`), SUMO loads only the demand groups'
//! vehicle types and the vehicles come from [`RouteGroups`]: the episode's window is cut into
//! `window_s` windows (600 s; both the decision step and the scenario's window must divide into
//! it). At the window's start, as on the grid, the report of the window that ended (its context:
//! each light's mean speed and density on its incoming lanes, [`NetEnv::context`]; the
//! vehicle-seconds halting anywhere in the net; the vehicle-seconds waiting to enter) goes to the
//! scheduler, and its mixture draws the next window's vehicles ([`RouteGroups::draw`], from the
//! actor seed, the episode and the window). The first report is the empty network at the
//! window's start (no warm-up: a scenario's window starts empty, as RESCO's do); the last one
//! (`episode_end`) closes the last decision. The scheduler's `baseline` is group 0 alone (the
//! scenario's own routes); unanswered, a window keeps the mixture it had under no decision.
//!
//! Shared memory is not available here yet: the worker refuses it before anything starts.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use plumbing::convert::{Chunk, ChunkHeader};
use policy::inference::{ActionMode, Policy};
use policy::layout::Layout;
use policy::rng::Rng;
use policy::rollout::{FinalObservation, Trajectory};
use tokio::sync::mpsc;

use crate::config::{RewardConfig, RewardSharing};
use crate::delay::{read_tripinfo, resco_delay};
use crate::netenv::{Controller, NetEnv, NetEnvError, NetWorld, check_layout};
use crate::rng::SplitMix64;
use crate::route_groups::RouteGroups;
use crate::worker::episode::{PolicyFeed, mix};
use crate::worker::mixtures::{Answer, Demand, MixtureClient, MixtureError, WindowAccumulator, WindowReport};
use crate::worker::{WorkerConfig, WorkerCounters, emit};

/// Stream of the actor seed that draws each window's vehicles from its mixture.
const DRAW_STREAM: u64 = 0x4D49_5854_5552; // "MIXTUR"

/// Why an episode ended early.
#[derive(Debug, thiserror::Error)]
pub enum NetEpisodeError {
    /// SUMO failed or died; the episode is abandoned and SUMO restarted.
    #[error(transparent)]
    Env(#[from] NetEnvError),
    /// The policy cannot act on this scenario (not a phase-competition policy, or a layout too
    /// small for some light): the worker stops.
    #[error("{0}")]
    Unfit(String),
    /// The policy could not act.
    #[error(transparent)]
    Policy(#[from] policy::PolicyError),
    /// A stop was requested or the link is gone.
    #[error("stopped")]
    Stopped,
    /// The scheduler refused a report or sent weights that do not form a mixture of the groups.
    #[error("scheduler: {0}")]
    Scheduler(String),
}

impl From<MixtureError> for NetEpisodeError {
    fn from(error: MixtureError) -> Self {
        match error {
            MixtureError::Stopped => Self::Stopped,
            MixtureError::Refused(message) => Self::Scheduler(message),
        }
    }
}

/// Where an episode's vehicles come from.
pub enum NetDemand {
    /// The scenario's route files, inserted by SUMO.
    RouteFiles,
    /// The scheduler's mixture over the demand groups, window by window.
    Scheduler {
        /// The handle to the scheduler task.
        client: MixtureClient,
        /// The training groups, in the mixture's order.
        groups: Arc<RouteGroups>,
    },
}

/// What the environment thread needs.
pub struct NetEnvThread {
    /// The scenario.
    pub world: Arc<NetWorld>,
    /// The reward's weights (`sharing`: `team` or `local`).
    pub reward: RewardConfig,
    /// The worker's settings (`horizon`, `window_s` and the scheduler's are not read: an
    /// episode is the scenario's window).
    pub config: WorkerConfig,
    /// Simulated seconds per chunk.
    pub chunk_seconds: u32,
    /// The run's id.
    pub run_id: u64,
    /// The learner's policies.
    pub feed: PolicyFeed,
    /// Asks the learner before every episode; none with a frozen policy.
    pub admission: Option<crate::worker::link::AdmissionClient>,
    /// Chunks to the link; none with a frozen policy.
    pub chunks: Option<mpsc::Sender<Chunk>>,
    /// A fixed policy instead of the learner's.
    pub frozen: Option<Policy>,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
    /// Shared counters.
    pub counters: Arc<WorkerCounters>,
    /// Where each episode's tripinfo is written, read and removed.
    pub trips_dir: tempfile::TempDir,
    /// The route files, or the scheduler's mixtures over demand groups.
    pub demand: NetDemand,
}

/// The layout `policy` reads, checked against every light of `world`.
pub fn policy_layout(world: &NetWorld, policy: &Policy) -> Result<Layout, NetEpisodeError> {
    let layout = policy.config().layout().ok_or_else(|| {
        NetEpisodeError::Unfit(format!(
            "the policy is an MLP over {} features; a scenario from files needs model.architecture = \
             \"phase-competition\"",
            policy.config().obs_dim
        ))
    })?;
    check_layout(world, layout).map_err(|e| NetEpisodeError::Unfit(e.to_string()))?;
    Ok(layout)
}

impl NetEnvThread {
    /// Runs episodes until stopped. SUMO failures restart SUMO with a new episode; a policy that
    /// does not fit the scenario stops the thread.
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
            if let Some(admission) = &mut self.admission
                && !admission.admit(episode_id)
            {
                return;
            }
            let sumo_seed = mix(self.config.seed, episode_id) % (i32::MAX as u64);
            let started = Instant::now();
            // SUMO's tripinfo of the episode gives its RESCO delay (the benchmark's learning
            // curve is delay per training episode, as RESCO's published curves are).
            let tripinfo = self.trips_dir.path().join(format!("episode-{episode_id}.tripinfo.xml"));
            let mut env = match NetEnv::start(self.world.clone(), sumo_seed, true, Some(&tripinfo)) {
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
                    self.counters.episodes.fetch_add(1, Ordering::Relaxed);
                    let wall = started.elapsed().as_secs_f64();
                    let scheduled = env.scheduled();
                    let totals = env.close().ok();
                    let delay = read_tripinfo(&tripinfo)
                        .ok()
                        .map(|trips| resco_delay(&trips, &scheduled, f64::from(self.world.scenario.files.end_s)));
                    let _ = std::fs::remove_file(&tripinfo);
                    emit(&serde_json::json!({
                        "event": "episode", "run_id": self.run_id, "episode_id": episode_id,
                        "scenario": self.world.name, "policy_version": policy.version(),
                        "team_reward_sum": summary.reward_sum, "steps": summary.decisions,
                        "simulated_s": summary.seconds, "steps_per_s": summary.seconds as f64 / wall,
                        "demonstration": summary.demonstration,
                        "teleports": totals.as_ref().map(|t| t.teleports), "arrived": totals.as_ref().map(|t| t.arrived),
                        "backend": totals.as_ref().map(|t| t.backend.as_str()),
                        "waiting_to_enter_end": summary.waiting_to_enter_end,
                        "delay_s": delay.as_ref().map(|d| d.delay_s),
                        "never_inserted": delay.as_ref().map(|d| d.never_inserted),
                        "vehicles": delay.as_ref().map(|d| d.vehicles),
                        "demands": summary.demands, "window_vehicles": summary.window_vehicles,
                    }));
                }
                Err(NetEpisodeError::Stopped) => {
                    let _ = env.close();
                    let _ = std::fs::remove_file(&tripinfo);
                    return;
                }
                Err(NetEpisodeError::Unfit(message)) => {
                    tracing::error!(%message, "the policy cannot act on this scenario; stopping");
                    let _ = env.close();
                    return;
                }
                Err(NetEpisodeError::Scheduler(message)) => {
                    tracing::error!(%message, episode_id, "the scheduler refused the episode; stopping");
                    let _ = env.close();
                    return;
                }
                Err(error) => {
                    tracing::warn!(%error, episode_id, "episode abandoned; restarting SUMO");
                    self.counters.sumo_restarts.fetch_add(1, Ordering::Relaxed);
                    self.counters.partial_episodes.fetch_add(1, Ordering::Relaxed);
                    drop(env);
                    let _ = std::fs::remove_file(&tripinfo);
                }
            }
        }
    }

    /// One episode over the scenario's window.
    fn episode(
        &mut self,
        env: &mut NetEnv,
        episode_id: u64,
        policy: &mut Policy,
        rng: &mut Rng,
    ) -> Result<NetEpisodeSummary, NetEpisodeError> {
        let world = self.world.clone();
        let n = world.lights.len();
        let mut layout = policy_layout(&world, policy)?;
        let step_s = world.decision_step_s;
        let begin = world.scenario.files.begin_s;
        let demonstration = self.config.expert && policy.version() < self.config.demonstrate_until_version;
        let local = self.reward.sharing == RewardSharing::Local;
        let mut chunk = Trajectory::new(n, layout.obs_dim());
        chunk.demonstration = demonstration;
        let (mut window_index, mut chunk_start) = (0u32, 0u32);
        let mut observations = Vec::with_capacity(n * layout.obs_dim());
        let mut second_rewards = vec![0.0f32; n];
        let mut step_rewards = vec![0.0f32; n];
        let mut decisions: Vec<Option<usize>> = vec![None; n];
        let mut expert_decisions: Vec<Option<usize>> = vec![None; n];
        let mut expert_actions = vec![0u32; n];
        let mut summary = NetEpisodeSummary { demonstration, ..NetEpisodeSummary::default() };
        let mut windows = match &self.demand {
            NetDemand::RouteFiles => None,
            NetDemand::Scheduler { groups, .. } => Some(Windows::new(
                groups.clone(),
                u32::try_from(self.config.window_s).unwrap_or(u32::MAX),
                &world,
                SplitMix64::stream(mix(self.config.seed, episode_id), DRAW_STREAM),
            )?),
        };
        if let Some(w) = &mut windows {
            let mut context = Vec::new();
            env.context(&mut context);
            w.acc.add(&context, 0.0, 0);
            self.next_window(env, w, episode_id, 0, &mut summary)?;
        }
        observations.clear();
        env.observe(layout, &mut observations);
        while !env.done() {
            if self.stop.load(Ordering::Relaxed) {
                return Err(NetEpisodeError::Stopped);
            }
            if self.config.lockstep.is_none()
                && let Some(newer) = self.feed.take_new_policy()
            {
                let newer_layout = policy_layout(&world, &newer)?;
                if newer_layout != layout {
                    return Err(NetEpisodeError::Unfit(format!(
                        "policy version {} changed the layout from {layout:?} to {newer_layout:?} within a run",
                        newer.version()
                    )));
                }
                *policy = newer;
                layout = newer_layout;
            }
            let can_act = env.can_act();
            let mut d = policy.act(&observations, n, ActionMode::Stochastic, rng)?;
            if self.config.expert {
                Controller::MaxPressure.decide(env, &mut expert_decisions);
                for (j, slot) in expert_actions.iter_mut().enumerate() {
                    let current = env.signals()[j].phase();
                    *slot = expert_decisions[j].unwrap_or(current) as u32;
                }
                chunk.expert_actions.extend_from_slice(&expert_actions);
                if demonstration {
                    d.actions.copy_from_slice(&expert_actions);
                    d.log_probs.iter_mut().for_each(|lp| *lp = 0.0);
                }
            }
            for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                *slot = Some(a as usize);
            }
            // The decision applies in the step's first second; the step runs to the next one.
            step_rewards.iter_mut().for_each(|r| *r = 0.0);
            let mut seconds = 0u32;
            while seconds < step_s && !env.done() {
                env.step(&decisions)?;
                decisions.iter_mut().for_each(|d| *d = None);
                env.rewards(&self.reward, &mut second_rewards);
                let backlog = (self.reward.kappa_backlog * env.waiting_to_enter() as f64
                    / (self.reward.backlog_norm_vehicles * n as f64)) as f32;
                for (total, r) in step_rewards.iter_mut().zip(&second_rewards) {
                    *total += r - backlog;
                }
                if let Some(w) = &mut windows {
                    env.context(&mut w.context);
                    let waiting = u32::try_from(env.waiting_to_enter()).unwrap_or(u32::MAX);
                    w.acc.add(&w.context, env.halting() as f64, waiting);
                }
                seconds += 1;
            }
            self.counters.steps.fetch_add(u64::from(seconds), Ordering::Relaxed);
            summary.seconds += u64::from(seconds);
            step_rewards.iter_mut().for_each(|r| *r /= seconds.max(1) as f32);
            let team: f32 = step_rewards.iter().sum();
            let truncated = env.done();
            chunk.observations.extend_from_slice(&observations);
            chunk.actions.extend_from_slice(&d.actions);
            chunk.behaviour_log_probs.extend_from_slice(&d.log_probs);
            chunk.values.extend_from_slice(&d.values);
            chunk.can_act.extend_from_slice(&can_act);
            chunk.team_rewards.push(team);
            if local {
                chunk.agent_rewards.extend_from_slice(&step_rewards);
            }
            chunk.terminated.push(false);
            chunk.truncated.push(truncated);
            chunk.policy_versions.push(policy.version());
            summary.reward_sum += f64::from(team);
            summary.decisions += 1;
            observations.clear();
            env.observe(layout, &mut observations);
            if truncated {
                chunk
                    .final_observations
                    .push(FinalObservation { step: chunk.len() - 1, observations: observations.clone() });
            }
            let elapsed = (env.time() - f64::from(begin)).round() as u32;
            if let Some(w) = &mut windows
                && (truncated || elapsed.is_multiple_of(w.window_s))
            {
                let index = elapsed / w.window_s;
                if truncated {
                    let totals = w.acc.take();
                    let report = WindowReport {
                        total_waiting_time_s: totals.waiting_s,
                        entry_waiting_time_s: totals.entry_waiting_s,
                        decision_id: w.decision,
                        time_s: f64::from(elapsed),
                        episode_end: true,
                        ..self.report(episode_id, index, totals.context)
                    };
                    if let NetDemand::Scheduler { client, .. } = &self.demand {
                        client.ask(report)?;
                    }
                } else {
                    self.next_window(env, w, episode_id, index, &mut summary)?;
                }
            }
            if truncated || elapsed - chunk_start >= self.chunk_seconds {
                if !truncated {
                    chunk.next_observations = observations.clone();
                }
                let header = ChunkHeader {
                    actor_id: self.config.actor_id.clone(),
                    run_id: self.run_id,
                    episode_id,
                    window_index,
                    start_time_s: f64::from(chunk_start),
                    last_in_episode: truncated,
                };
                let mut next = Trajectory::new(n, layout.obs_dim());
                next.demonstration = demonstration;
                let full = std::mem::replace(&mut chunk, next);
                if let Some(chunks) = &self.chunks {
                    let waiting = Instant::now();
                    chunks.blocking_send(Chunk { header, trajectory: full }).map_err(|_| NetEpisodeError::Stopped)?;
                    self.counters.chunk_wait_ns.fetch_add(waiting.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    self.counters.chunks.fetch_add(1, Ordering::Relaxed);
                }
                window_index += 1;
                chunk_start = elapsed;
            }
        }
        summary.waiting_to_enter_end = env.waiting_to_enter();
        Ok(summary)
    }

    /// The report of window `index` of `episode_id` with `context`; the caller fills the rest.
    fn report(&self, episode_id: u64, index: u32, context: Vec<f32>) -> WindowReport {
        WindowReport::new(&self.config.actor_id, self.run_id, episode_id, index, context)
    }

    /// At the start of window `index`: reports the window that ended (window 0: the network as
    /// it starts), takes the scheduler's mixture (or keeps the one it had, unanswered) and
    /// hands SUMO the window's vehicles drawn from it.
    fn next_window(
        &self,
        env: &mut NetEnv,
        w: &mut Windows,
        episode_id: u64,
        index: u32,
        summary: &mut NetEpisodeSummary,
    ) -> Result<(), NetEpisodeError> {
        let NetDemand::Scheduler { client, .. } = &self.demand else { return Ok(()) };
        let totals = w.acc.take();
        let report = WindowReport {
            total_waiting_time_s: totals.waiting_s,
            entry_waiting_time_s: totals.entry_waiting_s,
            decision_id: w.decision,
            time_s: f64::from(index * w.window_s),
            ..self.report(episode_id, index, totals.context)
        };
        match client.ask(report)? {
            Answer::Unanswered => {
                w.decision = 0;
                summary.demands.push("kept");
            }
            Answer::Reply(reply) => {
                self.counters.scheduler_reports.fetch_add(1, Ordering::Relaxed);
                w.decision = reply.decision_id;
                match reply.demand {
                    Demand::Mixture(weights) => {
                        w.weights = weights;
                        summary.demands.push("mixture");
                    }
                    Demand::Baseline => {
                        w.weights = (0..w.groups.len()).map(|k| if k == 0 { 1.0 } else { 0.0 }).collect();
                        summary.demands.push("baseline");
                    }
                    Demand::None => summary.demands.push("kept"),
                }
            }
        }
        let from = f64::from(self.world.scenario.files.begin_s + index * w.window_s);
        let drawn = w
            .groups
            .draw(&w.weights, from, from + f64::from(w.window_s), &mut w.rng)
            .map_err(|e| NetEpisodeError::Scheduler(format!("window {index}: {e}")))?;
        summary.window_vehicles.push(drawn.len());
        env.schedule(&drawn);
        Ok(())
    }
}

/// An episode's windows under the scheduler.
struct Windows {
    groups: Arc<RouteGroups>,
    window_s: u32,
    /// The mixture in force (even until the first reply).
    weights: Vec<f64>,
    /// The decision applied in the window that runs (0: none).
    decision: u64,
    rng: SplitMix64,
    acc: WindowAccumulator,
    /// Scratch for each second's context.
    context: Vec<[f64; 2]>,
}

impl Windows {
    fn new(
        groups: Arc<RouteGroups>,
        window_s: u32,
        world: &NetWorld,
        rng: SplitMix64,
    ) -> Result<Self, NetEpisodeError> {
        let files = &world.scenario.files;
        let length = files.end_s - files.begin_s;
        if window_s == 0 || !window_s.is_multiple_of(world.decision_step_s) || !length.is_multiple_of(window_s) {
            return Err(NetEpisodeError::Unfit(format!(
                "the scheduler's window of {window_s} s must be a multiple of the decision step ({} s) and                  divide the scenario's window {}–{} s ({length} s)",
                world.decision_step_s, files.begin_s, files.end_s
            )));
        }
        let k = groups.len();
        Ok(Self {
            groups,
            window_s,
            weights: vec![1.0 / k as f64; k],
            decision: 0,
            rng,
            acc: WindowAccumulator::default(),
            context: Vec::new(),
        })
    }
}

/// What an episode's line reports.
#[derive(Debug, Default)]
struct NetEpisodeSummary {
    reward_sum: f64,
    decisions: u64,
    seconds: u64,
    demonstration: bool,
    waiting_to_enter_end: u64,
    /// With a scheduler: each window's kind of demand and the vehicles drawn for it.
    demands: Vec<&'static str>,
    window_vehicles: Vec<usize>,
}
