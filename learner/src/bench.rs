//! Timings on a paper-sized batch: a full PPO update on 10 rollouts × 900 steps × 9 agents
//! (81 000 samples of 79 features) with the default config, per gradient engine, thread count
//! and minibatch count, and batch-9 inference latency.

use std::io::Write;
use std::time::Instant;

use serde::Serialize;

use crate::config::{GradientEngine, PpoConfig};
use crate::error::LearnerError;
use crate::ppo::PpoLearner;
use policy::config::ModelConfig;
use policy::inference::{ActionMode, Policy};
use policy::rng::Rng;
use policy::rollout::{FinalObservation, RolloutBatch, Trajectory};

/// Sizes of the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BenchSizes {
    /// Rollouts (trajectories) per update.
    pub rollouts: usize,
    /// Steps per rollout.
    pub steps: usize,
    /// Agents per step.
    pub agents: usize,
    /// PPO updates to time.
    pub updates: usize,
    /// Inference calls to time.
    pub inference_calls: usize,
}

impl Default for BenchSizes {
    fn default() -> Self {
        Self { rollouts: 10, steps: 900, agents: 9, updates: 2, inference_calls: 20_000 }
    }
}

#[derive(Serialize)]
struct UpdateLine {
    bench: &'static str,
    gradients: GradientEngine,
    threads: usize,
    update: usize,
    samples: usize,
    obs_dim: usize,
    epochs: usize,
    minibatches: usize,
    update_s: f64,
    samples_per_s_per_epoch: f64,
    approx_kl: f64,
}

#[derive(Serialize)]
struct InferenceLine {
    bench: &'static str,
    agents: usize,
    mode: &'static str,
    calls: usize,
    mean_us: f64,
    p50_us: f64,
    p99_us: f64,
}

/// A random batch of the given sizes; every rollout ends with a truncation (a time horizon).
pub fn synthetic_batch(config: &ModelConfig, sizes: &BenchSizes, rng: &mut Rng) -> RolloutBatch {
    let (n, d) = (sizes.agents, config.obs_dim);
    let uniform_log_prob = -(config.action_count as f32).ln();
    let trajectories = (0..sizes.rollouts)
        .map(|_| {
            let mut t = Trajectory::new(n, d);
            let samples = sizes.steps * n;
            t.observations = (0..samples * d).map(|_| rng.normal() as f32).collect();
            t.actions = (0..samples).map(|_| rng.below(config.action_count) as u32).collect();
            t.behaviour_log_probs = (0..samples).map(|_| uniform_log_prob + 0.1 * rng.normal() as f32).collect();
            t.values = (0..samples).map(|_| rng.normal() as f32).collect();
            t.team_rewards = (0..sizes.steps).map(|_| rng.normal() as f32).collect();
            t.terminated = vec![false; sizes.steps];
            t.truncated = vec![false; sizes.steps];
            t.truncated[sizes.steps - 1] = true;
            // About 1 in 5 decisions falls in a clearance interval.
            t.can_act = (0..samples).map(|_| rng.below(5) != 0).collect();
            t.policy_versions = vec![0; sizes.steps];
            t.final_observations = vec![FinalObservation {
                step: sizes.steps - 1,
                observations: (0..n * d).map(|_| rng.normal() as f32).collect(),
            }];
            t
        })
        .collect();
    RolloutBatch { trajectories }
}

/// What the update is timed with: every combination is one set of lines.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UpdateGrid {
    /// Gradient engines.
    pub gradients: Vec<GradientEngine>,
    /// Thread counts (used by the manual engine; autodiff is timed once, on one thread).
    pub threads: Vec<usize>,
    /// Minibatches per epoch.
    pub minibatches: Vec<usize>,
}

/// Runs the benchmark and writes one JSON line per measurement to `out`: `sizes.updates` timed
/// updates for each engine × thread count × minibatch count of `grid` (a fresh learner each),
/// then the inference timings.
pub fn run(sizes: &BenchSizes, grid: &UpdateGrid, out: &mut impl Write) -> Result<(), LearnerError> {
    let model = ModelConfig::default();
    let mut rng = Rng::seed_from_u64(1);
    let batch = synthetic_batch(&model, sizes, &mut rng);
    for &gradients in &grid.gradients {
        let threads: &[usize] = if gradients == GradientEngine::Autodiff { &[1] } else { &grid.threads };
        for &threads in threads {
            for &num_minibatches in &grid.minibatches {
                // `new` validates the count (`ppo.num_minibatches` must be positive).
                let ppo = PpoConfig { num_minibatches, gradients, threads, ..PpoConfig::default() };
                let mut learner = PpoLearner::new(model.clone(), ppo, 1)?;
                time_updates(&mut learner, &batch, sizes.updates, out)?;
            }
        }
    }

    // Inference costs the same for any weights of the network.
    let policy: Policy = PpoLearner::new(model.clone(), PpoConfig::default(), 1)?.policy();
    let obs: Vec<f32> = (0..sizes.agents * model.obs_dim).map(|_| rng.normal() as f32).collect();
    for (mode, name) in [(ActionMode::Deterministic, "deterministic"), (ActionMode::Stochastic, "stochastic")] {
        // Warm-up calls are not timed.
        for _ in 0..100 {
            policy.act(&obs, sizes.agents, mode, &mut rng)?;
        }
        let calls = sizes.inference_calls.max(1);
        let mut times = Vec::with_capacity(calls);
        for _ in 0..calls {
            let start = Instant::now();
            let decisions = policy.act(&obs, sizes.agents, mode, &mut rng)?;
            times.push(start.elapsed().as_secs_f64() * 1e6);
            std::hint::black_box(decisions);
        }
        times.sort_by(f64::total_cmp);
        let line = InferenceLine {
            bench: "inference",
            agents: sizes.agents,
            mode: name,
            calls: times.len(),
            mean_us: times.iter().sum::<f64>() / times.len() as f64,
            p50_us: times[times.len() / 2],
            p99_us: times[times.len() * 99 / 100],
        };
        writeln!(out, "{}", serde_json::to_string(&line).map_err(std::io::Error::other)?)?;
    }
    tensorboard_record(sizes.inference_calls.max(1), out)?;
    Ok(())
}

/// Times the learner's TensorBoard record of one update (19 scalars, encoded, framed, written
/// to a file), to set beside an update's time: what `--tensorboard` adds per update.
fn tensorboard_record(calls: usize, out: &mut impl Write) -> Result<(), LearnerError> {
    let dir = std::env::temp_dir().join(format!("learner-bench-tensorboard-{}", std::process::id()));
    let mut writer = plumbing::tensorboard::EventWriter::open(&dir).map_err(std::io::Error::other)?;
    let stats =
        plumbing::events::UpdateStats { expert_agreement: Some(0.9), anchor_kl: Some(0.01), ..Default::default() };
    let mut times = Vec::with_capacity(calls);
    for k in 0..calls {
        let start = Instant::now();
        let values = crate::service::trainer::update_scalars(&stats, [1.0, 90.0, 1000.0, 1.0, k as f64]);
        writer.scalars(k as i64 + 1, &values).map_err(std::io::Error::other)?;
        times.push(start.elapsed().as_secs_f64() * 1e6);
    }
    drop(writer);
    let bytes: u64 = std::fs::read_dir(&dir)?.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum();
    let _ = std::fs::remove_dir_all(&dir);
    times.sort_by(f64::total_cmp);
    let line = serde_json::json!({
        "bench": "tensorboard_record",
        "scalars": 19,
        "calls": times.len(),
        "mean_us": times.iter().sum::<f64>() / times.len() as f64,
        "p50_us": times[times.len() / 2],
        "p99_us": times[times.len() * 99 / 100],
        "bytes_per_record": bytes as f64 / times.len() as f64,
    });
    writeln!(out, "{line}")?;
    Ok(())
}

/// Times `updates` updates of `learner` on `batch` and writes a line per update.
fn time_updates(
    learner: &mut PpoLearner,
    batch: &RolloutBatch,
    updates: usize,
    out: &mut impl Write,
) -> Result<(), LearnerError> {
    for update in 0..updates {
        // The synthetic batch is from version 0; later updates would see it as stale, so every
        // update uses a copy tagged with the learner's current version (made before the clock
        // starts: the learner never copies its input).
        let mut fresh = batch.clone();
        let version = learner.counters().policy_version;
        for t in &mut fresh.trajectories {
            t.policy_versions.iter_mut().for_each(|v| *v = version);
        }
        let start = Instant::now();
        let stats = learner.update(&fresh)?;
        let update_s = start.elapsed().as_secs_f64();
        let ppo = learner.ppo_config();
        let line = UpdateLine {
            bench: "ppo_update",
            gradients: ppo.gradients,
            threads: if ppo.gradients == GradientEngine::Manual { ppo.gradient_threads() } else { 1 },
            update: update + 1,
            samples: stats.samples,
            obs_dim: learner.model_config().obs_dim,
            epochs: stats.epochs,
            minibatches: learner.ppo_config().num_minibatches,
            update_s,
            samples_per_s_per_epoch: stats.samples as f64 * stats.epochs as f64 / update_s,
            approx_kl: stats.approx_kl,
        };
        writeln!(out, "{}", serde_json::to_string(&line).map_err(std::io::Error::other)?)?;
    }

    Ok(())
}
