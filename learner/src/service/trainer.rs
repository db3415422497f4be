//! The training loop of the service: a dedicated thread that takes complete episodes from the
//! bounded queue, fills a batch of `rollouts_per_update`, runs the PPO update, publishes the new
//! policy, and checkpoints every `checkpoint_every` updates and when it stops.
//!
//! burn's update is synchronous CPU work, so it runs on its own thread; the thread waits on
//! the async channels through the runtime's handle, selecting on the stop signal every time.

use plumbing::events::{self, CheckpointEvent, UpdateEvent};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use serde::Serialize;
use tokio::sync::{mpsc, oneshot, watch};

use crate::checkpoint;
use crate::error::LearnerError;
use crate::ppo::PpoLearner;
use crate::service::admission::Admission;
use crate::service::config::ServeTrainConfig;
use crate::service::ingest::{BatchBook, Book, Episode, EpisodeRef};
use policy::inference::{Policy, PolicySnapshot};
use policy::rollout::RolloutBatch;

/// The policy everyone currently sees: the weights for actors and the network for `Act`.
#[derive(Debug)]
pub struct LivePolicy {
    /// Version and bytes, as sent to actors.
    pub snapshot: PolicySnapshot,
    /// The network, for live queries.
    pub policy: Policy,
}

impl LivePolicy {
    /// Wraps a policy, serialising it once.
    pub fn new(policy: Policy) -> Result<Self, LearnerError> {
        Ok(Self { snapshot: policy.snapshot()?, policy })
    }
}

/// A request to the trainer from a control RPC.
#[derive(Debug)]
pub enum Control {
    /// Write a checkpoint now; reply with its directory and version.
    Checkpoint(oneshot::Sender<Result<(PathBuf, u64), String>>),
}

/// What the trainer waits for, one at a time.
enum Event {
    Stop,
    Episode(Box<Episode>),
    Control(Control),
}

/// The trainer's state.
pub struct Trainer {
    /// The PPO learner.
    pub learner: PpoLearner,
    /// The configuration, saved with checkpoints.
    pub config: ServeTrainConfig,
    /// Where checkpoints go (none: never).
    pub checkpoint_dir: Option<PathBuf>,
    /// The shared status.
    pub book: Arc<Mutex<Book>>,
    /// Where new policies are published.
    pub publish: watch::Sender<Arc<LivePolicy>>,
    /// JSON event lines (one per update, one per checkpoint) for whoever prints them.
    pub events: Option<mpsc::UnboundedSender<String>>,
    /// Count and drop full batches instead of training (benchmarks the ingest).
    pub ingest_only: bool,
    /// Train no further than this policy version: later episodes are retired and dropped.
    pub until_version: Option<u64>,
    /// The admission whose ticket closes as each episode is taken.
    pub admission: Arc<Admission>,
    /// Each update's scalars, at its environment steps (see [`Trainer::scalars`]).
    pub tensorboard: Option<plumbing::tensorboard::EventWriter>,
}

impl Trainer {
    /// Runs until `stop` is set or the queue closes, then writes the final checkpoint.
    pub fn run(
        mut self,
        runtime: tokio::runtime::Handle,
        mut episodes: mpsc::Receiver<Episode>,
        mut control: mpsc::Receiver<Control>,
        mut stop: watch::Receiver<bool>,
    ) -> Result<(), LearnerError> {
        let mut batch: Vec<Episode> = Vec::with_capacity(self.config.service.rollouts_per_update);
        loop {
            let event = runtime.block_on(async {
                tokio::select! {
                    biased;
                    _ = stop.wait_for(|s| *s) => Event::Stop,
                    Some(c) = control.recv() => Event::Control(c),
                    Some(e) = episodes.recv() => Event::Episode(Box::new(e)),
                    else => Event::Stop,
                }
            });
            match event {
                Event::Stop => break,
                Event::Control(Control::Checkpoint(reply)) => {
                    let result = self.checkpoint().map_err(|e| e.to_string());
                    let _ = reply.send(result.and_then(|p| p.ok_or_else(|| "no --checkpoint-dir set".to_owned())));
                }
                Event::Episode(episode) => {
                    // Taken, into the batch or as stale: either way it is no longer under way.
                    self.admission.retire(episode.run_id, episode.episode_id);
                    if let Some(until) = self.until_version
                        && self.learner.counters().policy_version >= until
                    {
                        tracing::info!(
                            run_id = episode.run_id,
                            episode_id = episode.episode_id,
                            until,
                            "episode dropped: --until-version is reached"
                        );
                        continue;
                    }
                    if self.is_stale(&episode) {
                        let samples = (episode.trajectory.len() * episode.trajectory.num_agents) as u64;
                        self.lock().dropped_stale_samples += samples;
                        tracing::info!(
                            run_id = episode.run_id,
                            episode_id = episode.episode_id,
                            "stale episode dropped"
                        );
                        continue;
                    }
                    batch.push(*episode);
                    if batch.len() >= self.config.service.rollouts_per_update {
                        let full = std::mem::take(&mut batch);
                        if self.ingest_only {
                            self.lock().batches_dropped += 1;
                        } else {
                            self.update(full)?;
                        }
                    }
                    self.lock().batch_fill = batch.len();
                }
            }
        }
        if let Some((path, version)) = self.checkpoint()? {
            self.event(&events::Event::Checkpoint(CheckpointEvent {
                path: path.clone(),
                policy_version: Some(version),
                estimator_version: None,
            }));
            tracing::info!(path = %path.display(), "final checkpoint written");
        }
        Ok(())
    }

    /// Whether every step of `episode` is older than `max_policy_lag` allows.
    fn is_stale(&self, episode: &Episode) -> bool {
        let oldest = self.learner.counters().policy_version.saturating_sub(self.learner.ppo_config().max_policy_lag);
        episode.trajectory.policy_versions.iter().all(|&v| v < oldest)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Book> {
        // A panic while holding the lock would already have failed the service.
        self.book.lock().expect("status lock poisoned")
    }

    fn update(&mut self, episodes: Vec<Episode>) -> Result<(), LearnerError> {
        let refs: Vec<EpisodeRef> = episodes
            .iter()
            .map(|e| EpisodeRef { run_id: e.run_id, episode_id: e.episode_id, steps: e.trajectory.len() })
            .collect();
        let mean_episode_reward =
            episodes.iter().map(|e| e.trajectory.team_rewards.iter().map(|&r| f64::from(r)).sum::<f64>()).sum::<f64>()
                / episodes.len() as f64;
        let mean_episode_steps =
            episodes.iter().map(|e| e.trajectory.len() as f64).sum::<f64>() / episodes.len() as f64;
        let batch = RolloutBatch { trajectories: episodes.into_iter().map(|e| e.trajectory).collect() };
        let digest = batch.digest();
        let acting_version = self.learner.counters().policy_version;
        let started = std::time::Instant::now();
        let stats = self.learner.update(&batch)?;
        let update_s = started.elapsed().as_secs_f64();
        let live = Arc::new(LivePolicy::new(self.learner.policy())?);
        self.publish.send_replace(live);
        let env_steps_per_s = {
            let mut book = self.lock();
            book.policy_version = stats.policy_version;
            book.updates = self.learner.counters().updates;
            book.dropped_stale_samples += stats.dropped_stale as u64;
            book.update_seconds.observe(update_s);
            for trajectory in &batch.trajectories {
                for &v in &trajectory.policy_versions {
                    let lag = acting_version.saturating_sub(v);
                    book.policy_lag.observe_n(lag as f64, trajectory.num_agents as u64);
                }
            }
            book.batch(BatchBook {
                policy_version: stats.policy_version,
                episodes: refs.clone(),
                dropped_stale: stats.dropped_stale as u64,
                mean_episode_reward,
                digest,
            });
            book.steps_received as f64 / book.started.elapsed().as_secs_f64()
        };
        self.scalars(&stats, mean_episode_reward, mean_episode_steps, env_steps_per_s, update_s);
        self.event(&events::Event::Update(UpdateEvent {
            episodes: refs.len(),
            mean_episode_reward,
            mean_episode_steps,
            env_steps_per_s,
            update_s,
            batch_digest: format!("{digest:016x}"),
            batch: refs
                .iter()
                .map(|r| events::BatchEpisode { run_id: r.run_id, episode_id: r.episode_id, steps: r.steps })
                .collect(),
            stats,
        }));
        let every = self.config.service.checkpoint_every;
        if every > 0
            && self.learner.counters().updates.is_multiple_of(every)
            && let Some((path, version)) = self.checkpoint()?
        {
            self.event(&events::Event::Checkpoint(CheckpointEvent {
                path,
                policy_version: Some(version),
                estimator_version: None,
            }));
        }
        Ok(())
    }

    /// One TensorBoard record per update, at the environment steps trained so far. A writer
    /// that fails is reported once and dropped: training goes on.
    fn scalars(&mut self, stats: &events::UpdateStats, reward: f64, steps: f64, env_steps_per_s: f64, update_s: f64) {
        let Some(writer) = &mut self.tensorboard else { return };
        let waited_s = self.admission.waited_ns.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e9;
        let values = update_scalars(stats, [reward, steps, env_steps_per_s, update_s, waited_s]);
        let step = self.learner.counters().env_steps_trained as i64;
        if let Err(error) = writer.scalars(step, &values) {
            tracing::error!(%error, "TensorBoard scalars stop here");
            self.tensorboard = None;
        }
    }

    /// Hands one JSON line to the printer (the thread that owns stdout).
    fn event<T: Serialize>(&self, value: &T) {
        if let (Some(events), Ok(text)) = (&self.events, serde_json::to_string(value)) {
            // The printer is gone only when the process is ending.
            let _ = events.send(text);
        }
    }

    fn checkpoint(&self) -> Result<Option<(PathBuf, u64)>, LearnerError> {
        let Some(root) = &self.checkpoint_dir else { return Ok(None) };
        let config_toml = toml::to_string(&self.config).map_err(crate::error::ConfigError::from)?;
        let driver = serde_json::json!({"kind": "serve-train"}).to_string();
        let dir = checkpoint::save(root, &self.learner, &config_toml, &driver)?;
        Ok(Some((dir, self.learner.counters().policy_version)))
    }
}

/// The TensorBoard scalars of one update: its diagnostics and `[mean episode team reward,
/// mean episode steps, env steps/s, update time s, admission wait s so far]`.
pub fn update_scalars(
    stats: &events::UpdateStats,
    [reward, steps, env_steps_per_s, update_s, waited_s]: [f64; 5],
) -> [(&'static str, f64); 19] {
    let share = |part: usize, whole: usize| if whole == 0 { f64::NAN } else { part as f64 / whole as f64 };
    [
        ("train/mean_episode_reward", reward),
        ("train/mean_episode_steps", steps),
        ("train/env_steps_per_s", env_steps_per_s),
        ("train/update_s", update_s),
        ("train/policy_version", stats.policy_version as f64),
        ("train/can_act_share", share(stats.samples_can_act, stats.samples)),
        ("train/stale_samples", stats.dropped_stale as f64),
        ("train/admission_wait_s_total", waited_s),
        ("ppo/approx_kl", stats.approx_kl),
        ("ppo/clip_fraction", stats.clip_fraction),
        ("ppo/entropy", stats.entropy),
        ("ppo/value_loss", stats.value_loss),
        ("ppo/policy_loss", stats.policy_loss),
        ("ppo/explained_variance", stats.explained_variance),
        ("ppo/learning_rate", stats.learning_rate),
        ("ppo/policy_lag_mean", stats.policy_lag_mean),
        ("clone/expert_agreement", stats.expert_agreement.unwrap_or(f64::NAN)),
        ("clone/bc_coef", stats.bc_coef),
        ("anchor/kl", stats.anchor_kl.unwrap_or(f64::NAN)),
    ]
}
