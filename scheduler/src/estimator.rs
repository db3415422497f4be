//! The contextual-bandit worst-case estimator (CB-WCE, paper §3.2, Algorithm 1): the network
//! π_ψ(w | s) with its Adam state, the replay buffer D_w of tuples (s_τ, w_τ, r_τ), the reward
//! normaliser, and the two RNGs (mixture draws, minibatch shuffles), all saved in checkpoints.
//!
//! One training iteration ([`Estimator::iterate`]), once `batch_tuples` new tuples are in D_w:
//!
//! 1. The running reward statistics (Welford: count, mean μ, population variance σ²) take in the
//!    new tuples' rewards (each tuple once).
//! 2. Every tuple of D_w (the newest `replay_len` ones) gets the normalised reward
//!    A_τ = (r_τ − μ) / max(σ, reward_std_floor_s). Subtracting μ is the baseline (it leaves the
//!    expected gradient unchanged and cuts its variance); dividing by σ makes the step
//!    independent of the reward's unit and scale (a test checks that the gradient for r and for
//!    c·r + d is the same). With `baseline = "running"` (the default) μ and σ are the running
//!    statistics; with `"batch"` they are those of the rewards trained on now, so the baseline
//!    does not lag behind rewards that rise as the estimator improves.
//! 3. `epochs` passes over D_w in `minibatches` shuffled minibatches, each a step of Adam on
//!    L(ψ) = −(1/|B|) Σ_B A_τ log π_ψ(w_τ | s_τ) − entropy_coef · (1/|B|) Σ_B H(π_ψ(· | s_τ)),
//!    i.e. ascent on the paper's J_CB with the normalised reward in place of r_τ; the gradient
//!    is clipped to a global norm of `max_grad_norm`. The estimator *maximises* the waiting time.
//!    Every step after the first is off-policy for REINFORCE; with `update = "clipped"` the
//!    surrogate is PPO's −min(ρA, clip(ρ, 1 − ε, 1 + ε)A), ρ = π_ψ(w | s) / π_old(w | s), with
//!    π_old the network that answered before this iteration (for older replayed tuples an
//!    approximation), so that the later steps stay near it. `alpha_max` caps every α softly
//!    (see [`crate::model`]).
//! 4. The version (= iterations done) increases; the iteration's statistics are returned and
//!    kept for the status.

use plumbing::events::IterationStats;
use std::collections::VecDeque;

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use policy::grad::clip_global_grad_norm;
use policy::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{Action, EstimatorConfig, PolicyUpdate, RewardBaseline};
use crate::dirichlet::{self, Draw, entropy_tensor, log_density_tensor};
use crate::error::EstimatorError;
use crate::model::{EstimatorNet, normalise_contexts};

/// One closed decision: the context it was chosen in, the mixture, and the window's reward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tuple {
    /// s_τ, raw (m/s and veh/km/lane, interleaved per intersection), `context_dim` values.
    pub context: Vec<f32>,
    /// ln w_τ, `groups` values (finite even where w underflowed).
    pub log_weights: Vec<f32>,
    /// r_τ: total waiting time of the window the mixture was applied in, vehicle-seconds.
    pub reward_s: f64,
}

/// Running mean and population variance (Welford), f64.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    /// Values seen.
    pub count: u64,
    /// Their mean.
    pub mean: f64,
    /// Sum of squared deviations from the mean.
    pub m2: f64,
}

impl RunningStats {
    /// Takes in one value.
    pub fn push(&mut self, x: f64) {
        self.count += 1;
        let delta = x - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (x - self.mean);
    }

    /// Population standard deviation (0 before two values).
    pub fn std(&self) -> f64 {
        if self.count < 2 { 0.0 } else { (self.m2 / self.count as f64).sqrt() }
    }
}

/// Counters saved in checkpoints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Iterations done: the estimator's version.
    pub iterations: u64,
    /// Tuples taken in, over all iterations.
    pub tuples_seen: u64,
}

/// The estimator with everything its training needs.
pub struct Estimator {
    pub(crate) config: EstimatorConfig,
    pub(crate) device: Device,
    pub(crate) net: EstimatorNet,
    /// A copy of `net` without autodiff, refreshed after every iteration, for answering.
    pub(crate) inference: EstimatorNet,
    pub(crate) optim: ModuleOptimizer,
    pub(crate) train_rng: Rng,
    pub(crate) sample_rng: Rng,
    pub(crate) rewards: RunningStats,
    pub(crate) buffer: VecDeque<Tuple>,
    /// Tuples in `buffer` not yet taken in by an iteration (the newest ones).
    pub(crate) fresh: usize,
    pub(crate) counters: Counters,
    pub(crate) last: Option<IterationStats>,
}

impl Estimator {
    /// A fresh estimator: weights from `seed`, empty buffer, version 0.
    pub fn new(config: EstimatorConfig, seed: u64) -> Result<Self, EstimatorError> {
        config.validate()?;
        let device = Device::flex().autodiff();
        let mut rng = Rng::seed_from_u64(seed);
        let net = EstimatorNet::init(&config, &device, &mut rng);
        let train_rng = rng.fork();
        let sample_rng = rng.fork();
        let optim = adam(&config);
        Ok(Self::from_parts(config, device, net, optim, train_rng, sample_rng))
    }

    /// Assembles an estimator with an empty buffer and zero counters (checkpoints fill them).
    pub(crate) fn from_parts(
        config: EstimatorConfig,
        device: Device,
        net: EstimatorNet,
        optim: ModuleOptimizer,
        train_rng: Rng,
        sample_rng: Rng,
    ) -> Self {
        let inference = net.valid();
        Self {
            config,
            device,
            net,
            inference,
            optim,
            train_rng,
            sample_rng,
            rewards: RunningStats::default(),
            buffer: VecDeque::new(),
            fresh: 0,
            counters: Counters::default(),
            last: None,
        }
    }

    /// Replaces the training settings (not the network's) with those of `other`: batch_tuples,
    /// iterations, replay_capacity, epochs, minibatches, learning_rate, entropy_coef,
    /// max_grad_norm, reward_std_floor_s, reward, update, clip_ratio, baseline. Adam's β and ε
    /// stay (its state depends on them), and so does `alpha_max` (part of the network's output).
    pub fn set_training_settings(&mut self, other: &EstimatorConfig) -> Result<(), EstimatorError> {
        let mut config = self.config.clone();
        config.batch_tuples = other.batch_tuples;
        config.iterations = other.iterations;
        config.replay_capacity = other.replay_capacity;
        config.epochs = other.epochs;
        config.minibatches = other.minibatches;
        config.learning_rate = other.learning_rate;
        config.entropy_coef = other.entropy_coef;
        config.max_grad_norm = other.max_grad_norm;
        config.reward_std_floor_s = other.reward_std_floor_s;
        config.reward = other.reward;
        config.update = other.update;
        config.clip_ratio = other.clip_ratio;
        config.baseline = other.baseline;
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &EstimatorConfig {
        &self.config
    }

    /// Iterations done (the version of the answering network).
    pub fn version(&self) -> u64 {
        self.counters.iterations
    }

    /// Counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The running reward statistics (the normalisation baseline).
    pub fn reward_stats(&self) -> RunningStats {
        self.rewards
    }

    /// The last iteration's statistics.
    pub fn last_iteration(&self) -> Option<&IterationStats> {
        self.last.as_ref()
    }

    /// Tuples waiting for the next iteration.
    pub fn pending(&self) -> usize {
        self.fresh
    }

    /// The network with autodiff (for fingerprints and checkpoints).
    pub fn net(&self) -> &EstimatorNet {
        &self.net
    }

    /// Concentrations α(s) of one raw context.
    pub fn concentrations(&self, context: &[f32]) -> Result<Vec<f64>, EstimatorError> {
        let dim = self.config.context_dim;
        if context.len() != dim {
            return Err(EstimatorError::ContextShape { actual: context.len(), expected: dim });
        }
        let x = normalise_contexts(&self.config, context);
        let x = Tensor::<2>::from_data(TensorData::new(x, [1, dim]), &Device::flex());
        let alpha = self.inference.concentrations(x, self.config.alpha_min, self.config.alpha_max);
        let alpha = alpha.into_data().try_into_vec::<f32>().map_err(|e| EstimatorError::Tensor(format!("{e:?}")))?;
        Ok(alpha.into_iter().map(f64::from).collect())
    }

    /// A mixture for `context`: a draw from π_ψ(· | s) or its mean.
    pub fn choose(&mut self, context: &[f32], action: Action) -> Result<Draw, EstimatorError> {
        let alpha = self.concentrations(context)?;
        Ok(match action {
            Action::Sample => dirichlet::sample(&alpha, &mut self.sample_rng),
            Action::Mean => dirichlet::mean(&alpha),
        })
    }

    /// Adds a closed decision to D_w; true when an iteration is due.
    pub fn push(&mut self, tuple: Tuple) -> bool {
        self.buffer.push_back(tuple);
        self.fresh = (self.fresh + 1).min(self.buffer.len());
        let capacity = self.config.replay_len().max(self.fresh);
        while self.buffer.len() > capacity {
            self.buffer.pop_front();
        }
        self.ready()
    }

    /// Whether `batch_tuples` new tuples are waiting.
    pub fn ready(&self) -> bool {
        self.fresh >= self.config.batch_tuples
    }

    /// One training iteration on D_w (see the module doc). Call when [`Estimator::ready`].
    pub fn iterate(&mut self) -> Result<IterationStats, EstimatorError> {
        let iteration = self.counters.iterations + 1;
        let fresh_start = self.buffer.len() - self.fresh;
        let groups = self.config.groups;
        let mut mean_weights = vec![0.0; groups];
        let mut reward_sum = 0.0;
        for tuple in self.buffer.iter().skip(fresh_start) {
            self.rewards.push(tuple.reward_s);
            reward_sum += tuple.reward_s;
            for (m, &l) in mean_weights.iter_mut().zip(&tuple.log_weights) {
                *m += f64::from(l).exp();
            }
        }
        let fresh = self.fresh.max(1) as f64;
        mean_weights.iter_mut().for_each(|m| *m /= fresh);
        let advantages = match self.config.baseline {
            RewardBaseline::Running => self.advantages(self.buffer.iter().map(|t| t.reward_s)),
            RewardBaseline::Batch => batch_advantages(
                &self.buffer.iter().map(|t| t.reward_s).collect::<Vec<_>>(),
                self.config.reward_std_floor_s,
            ),
        };
        // The clipped update's π_old: the distribution before this iteration's first step.
        let behaviour = match self.config.update {
            PolicyUpdate::Reinforce => None,
            PolicyUpdate::Clipped => Some(self.behaviour_log_probs()?),
        };

        let n = self.buffer.len();
        let minibatch = n.div_ceil(self.config.minibatches);
        let mut indices: Vec<usize> = (0..n).collect();
        let (mut loss_sum, mut entropy_sum, mut norm_sum, mut steps) = (0.0, 0.0, 0.0, 0usize);
        for _ in 0..self.config.epochs {
            self.train_rng.shuffle(&mut indices);
            for chunk in indices.chunks(minibatch) {
                let (loss, entropy) = self.loss(chunk, &advantages, behaviour.as_deref());
                let loss_value = f64::from(loss.clone().into_scalar::<f32>());
                if !loss_value.is_finite() {
                    return Err(EstimatorError::NonFinite { iteration, what: "loss" });
                }
                let grads = GradientsParams::from_grads(loss.backward(), &self.net);
                let (grads, norm) = clip_global_grad_norm(grads, &self.net, self.config.max_grad_norm)?;
                if !norm.is_finite() {
                    return Err(EstimatorError::NonFinite { iteration, what: "gradient norm" });
                }
                self.net = self.optim.step(self.config.learning_rate, self.net.clone(), grads);
                loss_sum += loss_value;
                entropy_sum += entropy;
                norm_sum += norm;
                steps += 1;
            }
        }
        self.inference = self.net.valid();
        let steps_f = steps.max(1) as f64;
        let stats = IterationStats {
            iteration,
            tuples: self.fresh,
            trained_on: n,
            mean_reward_s: reward_sum / fresh,
            mean_weights,
            entropy: entropy_sum / steps_f,
            loss: loss_sum / steps_f,
            reward_mean_s: self.rewards.mean,
            reward_std_s: self.rewards.std(),
            grad_norm: norm_sum / steps_f,
        };
        self.counters.iterations = iteration;
        self.counters.tuples_seen += self.fresh as u64;
        self.fresh = 0;
        self.last = Some(stats.clone());
        Ok(stats)
    }

    /// A_τ = (r_τ − μ) / max(σ, floor) with the current running statistics.
    pub fn advantages(&self, rewards: impl Iterator<Item = f64>) -> Vec<f32> {
        let std = self.rewards.std().max(self.config.reward_std_floor_s);
        rewards.map(|r| ((r - self.rewards.mean) / std) as f32).collect()
    }

    /// log π_ψ(w_τ | s_τ) of every buffer tuple under the answering network (no autodiff).
    fn behaviour_log_probs(&self) -> Result<Vec<f32>, EstimatorError> {
        let (dim, groups, b) = (self.config.context_dim, self.config.groups, self.buffer.len());
        let contexts: Vec<f32> = self.buffer.iter().flat_map(|t| t.context.iter().copied()).collect();
        let log_weights: Vec<f32> = self.buffer.iter().flat_map(|t| t.log_weights.iter().copied()).collect();
        let device = Device::flex();
        let x = Tensor::<2>::from_data(TensorData::new(normalise_contexts(&self.config, &contexts), [b, dim]), &device);
        let log_w = Tensor::<2>::from_data(TensorData::new(log_weights, [b, groups]), &device);
        let alpha = self.inference.concentrations(x, self.config.alpha_min, self.config.alpha_max);
        log_density_tensor(alpha, log_w)
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| EstimatorError::Tensor(format!("{e:?}")))
    }

    /// The minibatch loss (with autodiff) and its mean entropy, for the buffer rows `rows`;
    /// `behaviour` (the clipped update) holds every buffer row's log π_old.
    fn loss(&self, rows: &[usize], advantages: &[f32], behaviour: Option<&[f32]>) -> (Tensor<1>, f64) {
        let (dim, groups, b) = (self.config.context_dim, self.config.groups, rows.len());
        let mut contexts = Vec::with_capacity(b * dim);
        let mut log_weights = Vec::with_capacity(b * groups);
        let mut adv = Vec::with_capacity(b);
        for &i in rows {
            contexts.extend_from_slice(&self.buffer[i].context);
            log_weights.extend_from_slice(&self.buffer[i].log_weights);
            adv.push(advantages[i]);
        }
        let x = Tensor::<2>::from_data(
            TensorData::new(normalise_contexts(&self.config, &contexts), [b, dim]),
            &self.device,
        );
        let log_w = Tensor::<2>::from_data(TensorData::new(log_weights, [b, groups]), &self.device);
        let adv = Tensor::<1>::from_data(TensorData::new(adv, [b]), &self.device);
        let alpha = self.net.concentrations(x, self.config.alpha_min, self.config.alpha_max); // [b, K]
        let log_p = log_density_tensor(alpha.clone(), log_w); // [b]
        let entropy = entropy_tensor(alpha).mean(); // [1]
        let entropy_value = f64::from(entropy.clone().into_scalar::<f32>());
        let surrogate = match behaviour {
            None => adv * log_p, // [b]
            Some(old) => {
                let old: Vec<f32> = rows.iter().map(|&i| old[i]).collect();
                let old = Tensor::<1>::from_data(TensorData::new(old, [b]), &self.device);
                let eps = self.config.clip_ratio as f32;
                let ratio = (log_p - old).exp(); // [b]
                let clipped = ratio.clone().clamp(1.0 - eps, 1.0 + eps); // [b]
                (adv.clone() * ratio).min_pair(adv * clipped) // [b]
            }
        };
        let loss = surrogate.mean().neg() - entropy.mul_scalar(self.config.entropy_coef); // [1]
        (loss, entropy_value)
    }
}

/// A_τ = (r_τ − mean) / max(std, floor) with the mean and population deviation of `rewards`.
pub fn batch_advantages(rewards: &[f64], floor: f64) -> Vec<f32> {
    let n = rewards.len().max(1) as f64;
    let mean = rewards.iter().sum::<f64>() / n;
    let std = (rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt().max(floor);
    rewards.iter().map(|r| ((r - mean) / std) as f32).collect()
}

/// Adam as configured.
pub(crate) fn adam(config: &EstimatorConfig) -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(config.adam_beta1 as f32)
        .with_beta_2(config.adam_beta2 as f32)
        .with_epsilon(config.adam_epsilon as f32)
        .init()
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleVisitor, Param};

    use super::*;
    use crate::config::CONTEXT_DIM;

    /// A raw context whose density at intersection 0 is `density0`; the rest is noise.
    fn context(rng: &mut Rng, density0: f32) -> Vec<f32> {
        let mut c: Vec<f32> =
            (0..CONTEXT_DIM).map(|i| if i % 2 == 0 { 13.0 } else { 120.0 } * rng.next_f64() as f32).collect();
        c[1] = density0;
        c
    }

    /// The synthetic bandit's worst group: 3 in congested contexts, 6 in free-flowing ones.
    fn worst_group(context: &[f32]) -> usize {
        if context[1] > 66.0 { 3 } else { 6 }
    }

    fn random_context(rng: &mut Rng) -> Vec<f32> {
        let congested = rng.next_f64() < 0.5;
        let d = if congested { 70.0 + 60.0 * rng.next_f64() } else { 60.0 * rng.next_f64() };
        context(rng, d as f32)
    }

    /// Runs `iterations` iterations of the bandit reward = 1000 s · (w_g(s) + 0.1), plus noise.
    fn train_bandit(estimator: &mut Estimator, data: &mut Rng, iterations: usize) -> Vec<IterationStats> {
        let mut stats = Vec::new();
        for _ in 0..iterations {
            loop {
                let s = random_context(data);
                let draw = estimator.choose(&s, Action::Sample).expect("choose");
                let reward = 1000.0 * (draw.weights[worst_group(&s)] + 0.1) + 20.0 * data.normal();
                let tuple = Tuple {
                    context: s,
                    log_weights: draw.log_weights.iter().map(|&l| l as f32).collect(),
                    reward_s: reward,
                };
                if estimator.push(tuple) {
                    break;
                }
            }
            stats.push(estimator.iterate().expect("iterate"));
        }
        stats
    }

    fn mean_weight_on_worst(estimator: &Estimator, congested: bool) -> f64 {
        let mut rng = Rng::seed_from_u64(if congested { 100 } else { 200 });
        let mut sum = 0.0;
        for _ in 0..200 {
            let d = if congested { 70.0 + 60.0 * rng.next_f64() } else { 60.0 * rng.next_f64() };
            let s = context(&mut rng, d as f32);
            let alpha = estimator.concentrations(&s).expect("alpha");
            sum += alpha[worst_group(&s)] / alpha.iter().sum::<f64>();
        }
        sum / 200.0
    }

    fn bandit_config() -> EstimatorConfig {
        EstimatorConfig { batch_tuples: 64, iterations: 60, ..EstimatorConfig::default() }
    }

    #[test]
    fn the_estimator_learns_the_context_dependent_worst_group() {
        let mut estimator = Estimator::new(bandit_config(), 7).expect("estimator");
        let before = (mean_weight_on_worst(&estimator, true), mean_weight_on_worst(&estimator, false));
        assert!((before.0 - 0.125).abs() < 0.02 && (before.1 - 0.125).abs() < 0.02, "{before:?}");
        let stats = train_bandit(&mut estimator, &mut Rng::seed_from_u64(8), 60);
        let after = (mean_weight_on_worst(&estimator, true), mean_weight_on_worst(&estimator, false));
        eprintln!("mean weight on the worst group (congested, free): before {before:?}, after {after:?}");
        eprintln!("mean reward: first {:.1} s, last {:.1} s", stats[0].mean_reward_s, stats[59].mean_reward_s);
        assert!(after.0 > BANDIT_THRESHOLD && after.1 > BANDIT_THRESHOLD, "{after:?}");
        assert!(stats[59].mean_reward_s > stats[0].mean_reward_s + 100.0);
        // The other context's worst group is not what it learned here: the choice depends on s.
        let mut rng = Rng::seed_from_u64(5);
        let congested = context(&mut rng, 120.0);
        let alpha = estimator.concentrations(&congested).expect("alpha");
        assert!(alpha[3] > 2.0 * alpha[6], "{alpha:?}");
    }

    /// Measured: 0.94 (congested) and 0.86 (free-flowing) after 60 iterations of 64 tuples,
    /// from 0.125 before; the threshold leaves a wide margin below that.
    const BANDIT_THRESHOLD: f64 = 0.6;

    /// The robust estimator of issue 15: a clipped-ratio update (4 × 4 steps that stay near the
    /// distribution that chose), the batch's own baseline, an entropy bonus and a cap on α.
    /// Measured over the seeds 7, 17, 27, 37, 47, 57 of this bandit: the paper's settings reach
    /// 0.86–0.96 on both worst groups but stay stuck near 0.5 on seed 37; these never stall
    /// (every run's mean reward passes 950 s) but reach 0.64–0.96 in the weaker context.
    fn robust_config() -> EstimatorConfig {
        EstimatorConfig {
            update: PolicyUpdate::Clipped,
            baseline: RewardBaseline::Batch,
            entropy_coef: ROBUST_ENTROPY,
            alpha_max: Some(ROBUST_ALPHA_MAX),
            ..bandit_config()
        }
    }

    /// The entropy coefficient and the concentration cap `robust_config` uses (and documents).
    const ROBUST_ENTROPY: f64 = 3e-4;
    const ROBUST_ALPHA_MAX: f64 = 20.0;

    /// Mean of `xs[range]` of the iterations' mean rewards.
    fn mean_reward(stats: &[IterationStats], range: std::ops::Range<usize>) -> f64 {
        let n = range.len() as f64;
        stats[range].iter().map(|s| s.mean_reward_s).sum::<f64>() / n
    }

    #[test]
    fn the_robust_update_learns_both_cases_and_does_not_collapse() {
        let mut estimator = Estimator::new(robust_config(), 7).expect("estimator");
        let stats = train_bandit(&mut estimator, &mut Rng::seed_from_u64(8), 60);
        let after = (mean_weight_on_worst(&estimator, true), mean_weight_on_worst(&estimator, false));
        let quarters: Vec<f64> = (0..4).map(|q| mean_reward(&stats, 15 * q..15 * (q + 1))).collect();
        eprintln!(
            "robust: mean weight on the worst group (congested, free) {after:?}; mean reward per quarter {quarters:.1?}"
        );
        assert!(after.0 >= 0.85 && after.1 >= 0.85, "{after:?}");
        // The objective of the last quarter is within 5 % of the best quarter's.
        let best = quarters.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(quarters[3] >= 0.95 * best, "{quarters:?}");
        // Where the paper's update gets stuck (this seed: 0.48 and 0.50 on the worst groups, the
        // mean reward flat at 586 s from the second quarter on), the robust one keeps climbing.
        let mut paper = Estimator::new(bandit_config(), 37).expect("estimator");
        let stuck = train_bandit(&mut paper, &mut Rng::seed_from_u64(38), 60);
        let mut robust = Estimator::new(robust_config(), 37).expect("estimator");
        let climbing = train_bandit(&mut robust, &mut Rng::seed_from_u64(38), 60);
        let (p, r) = (mean_reward(&stuck, 45..60), mean_reward(&climbing, 45..60));
        eprintln!("seed 37, last quarter's mean reward: paper {p:.1} s, robust {r:.1} s");
        assert!(r > p + 200.0, "paper {p}, robust {r}");
        // The cap holds: no concentration above it.
        let mut rng = Rng::seed_from_u64(5);
        for d in [10.0, 120.0] {
            let alpha = estimator.concentrations(&context(&mut rng, d)).expect("alpha");
            assert!(alpha.iter().all(|&a| a <= ROBUST_ALPHA_MAX), "{alpha:?}");
        }
    }

    #[test]
    fn the_clipped_update_starts_as_reinforce_and_the_batch_baseline_centres_the_batch() {
        // At the first step π_ψ = π_old, so the clipped surrogate's gradient is REINFORCE's.
        let mut data = Rng::seed_from_u64(3);
        let config = EstimatorConfig { batch_tuples: 32, ..EstimatorConfig::default() };
        let mut e = Estimator::new(config, 1).expect("estimator");
        for _ in 0..32 {
            let s = random_context(&mut data);
            let draw = e.choose(&s, Action::Sample).expect("choose");
            let log_weights = draw.log_weights.iter().map(|&l| l as f32).collect();
            e.push(Tuple { context: s, log_weights, reward_s: 3000.0 * data.next_f64() });
        }
        let rewards: Vec<f64> = e.buffer.iter().map(|t| t.reward_s).collect();
        let advantages = batch_advantages(&rewards, 1e-6);
        let mean = advantages.iter().map(|&a| f64::from(a)).sum::<f64>() / 32.0;
        let var = advantages.iter().map(|&a| (f64::from(a) - mean).powi(2)).sum::<f64>() / 32.0;
        assert!(mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-4, "mean {mean}, variance {var}");
        let reinforce = gradient(&e, &advantages);
        let behaviour = e.behaviour_log_probs().expect("log-probs");
        let clipped = gradient_with(&e, &advantages, Some(&behaviour));
        let diff: Vec<f32> = reinforce.iter().zip(&clipped).map(|(a, b)| a - b).collect();
        assert!(norm(&diff) < 1e-3 * norm(&reinforce), "{} against {}", norm(&diff), norm(&reinforce));
    }

    /// Every gradient value of the REINFORCE loss over the whole buffer, in parameter order.
    fn gradient(estimator: &Estimator, advantages: &[f32]) -> Vec<f32> {
        gradient_with(estimator, advantages, None)
    }

    /// The same for the loss with `behaviour` log-probs (the clipped update) when given.
    fn gradient_with(estimator: &Estimator, advantages: &[f32], behaviour: Option<&[f32]>) -> Vec<f32> {
        struct Collect<'a>(&'a GradientsParams, Vec<f32>);
        impl ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let g = self.0.get::<D>(param.id).expect("every parameter has a gradient");
                self.1.extend(g.into_data().try_into_vec::<f32>().expect("f32"));
            }
        }
        let rows: Vec<usize> = (0..estimator.buffer.len()).collect();
        let (loss, _) = estimator.loss(&rows, advantages, behaviour);
        let grads = GradientsParams::from_grads(loss.backward(), &estimator.net);
        let mut collect = Collect(&grads, Vec::new());
        estimator.net.visit(&mut collect);
        collect.1
    }

    fn norm(xs: &[f32]) -> f64 {
        xs.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt()
    }

    #[test]
    fn normalisation_makes_the_gradient_invariant_to_the_reward_scale() {
        let config = EstimatorConfig { batch_tuples: 32, ..EstimatorConfig::default() };
        let mut data = Rng::seed_from_u64(3);
        let mut tuples = Vec::new();
        let mut sampler = Estimator::new(config.clone(), 1).expect("estimator");
        for _ in 0..32 {
            let s = random_context(&mut data);
            let draw = sampler.choose(&s, Action::Sample).expect("choose");
            let log_weights = draw.log_weights.iter().map(|&l| l as f32).collect();
            tuples.push(Tuple { context: s, log_weights, reward_s: 3000.0 * data.next_f64() });
        }
        let gradient_for = |scale: f64, shift: f64, normalise: bool| {
            let mut e = Estimator::new(config.clone(), 1).expect("estimator");
            for t in &tuples {
                let reward_s = scale * t.reward_s + shift;
                e.rewards.push(reward_s);
                e.push(Tuple { reward_s, ..t.clone() });
            }
            let rewards = e.buffer.iter().map(|t| t.reward_s);
            let advantages: Vec<f32> =
                if normalise { e.advantages(rewards) } else { rewards.map(|r| r as f32).collect() };
            gradient(&e, &advantages)
        };
        let base = gradient_for(1.0, 0.0, true);
        let scaled = gradient_for(1000.0, 5e4, true);
        assert!(norm(&base) > 1e-3, "a gradient to compare");
        let diff: Vec<f32> = base.iter().zip(&scaled).map(|(a, b)| a - b).collect();
        assert!(norm(&diff) < 1e-4 * norm(&base), "normalised gradients differ by {}", norm(&diff));
        // Without the normalisation the same change of units scales the gradient by ~1000.
        let raw = gradient_for(1.0, 0.0, false);
        let raw_scaled = gradient_for(1000.0, 0.0, false);
        let ratio = norm(&raw_scaled) / norm(&raw);
        assert!((ratio - 1000.0).abs() < 1.0, "raw gradient ratio {ratio}");
    }

    #[test]
    fn a_checkpoint_resumes_exactly() {
        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        let config = EstimatorConfig { batch_tuples: 16, replay_capacity: Some(24), ..EstimatorConfig::default() };
        let mut a = Estimator::new(config, 11).expect("estimator");
        let mut data = Rng::seed_from_u64(12);
        train_bandit(&mut a, &mut data, 3);
        // A half-filled buffer is part of the state too.
        for _ in 0..5 {
            let s = random_context(&mut data);
            let draw = a.choose(&s, Action::Sample).expect("choose");
            a.push(Tuple {
                context: s,
                log_weights: draw.log_weights.iter().map(|&l| l as f32).collect(),
                reward_s: 1.0,
            });
        }
        let saved = crate::checkpoint::save(&dir, &a).expect("save");
        assert!(saved.ends_with("iteration-00000003"));
        let (mut b, loaded) = crate::checkpoint::load(&dir).expect("load");
        assert_eq!(loaded, saved);
        assert_eq!(b.counters(), a.counters());
        assert_eq!(b.pending(), 5);
        let mut data_b = data.clone();
        let sa = train_bandit(&mut a, &mut data, 2);
        let sb = train_bandit(&mut b, &mut data_b, 2);
        assert_eq!(sa, sb);
        let fa = policy::model::parameter_fingerprint(a.net());
        assert_eq!(fa, policy::model::parameter_fingerprint(b.net()));
        // And a fresh estimator with another seed is different, so the fingerprint can tell.
        let other = Estimator::new(EstimatorConfig::default(), 99).expect("estimator");
        assert_ne!(fa, policy::model::parameter_fingerprint(other.net()));
    }
}
