//! The PPO update, in algorithm order: drop stale samples, bootstrap and GAE, flatten,
//! epochs × minibatches (policy loss, value loss, entropy, global gradient clipping, Adam step),
//! then diagnostics under stable names (see [`UpdateStats`]).

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::activation::log_softmax;

use crate::backprop::{
    self, BlockPool, Coefficients, Features, Minibatch, Net, Samples, Terms, Weights, advantage_normalisation,
};
use crate::config::{GradientEngine, PpoConfig};
use crate::error::LearnerError;
use crate::gae::{GaeSeries, compute_gae};
use crate::losses::{categorical_entropy, clipped_policy_loss, masked_mean, value_loss};
use plumbing::events::UpdateStats;
use policy::config::ModelConfig;
use policy::grad::clip_global_grad_norm;
use policy::inference::{Policy, PolicySnapshot};
use policy::model::{ActorCritic, critic_context, critic_inputs};
use policy::rng::Rng;
use policy::rollout::RolloutBatch;
use std::sync::Arc;

/// The learner's counters, saved in checkpoints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// Version of the current policy; incremented by every update.
    pub policy_version: u64,
    /// Updates completed.
    pub updates: u64,
    /// Samples trained on, over all updates.
    pub samples_trained: u64,
    /// Environment steps of the batches trained on (one per decision of an episode, all its
    /// agents together), over all updates: TensorBoard's x axis. Absent from checkpoints
    /// written before it existed (read as 0).
    #[serde(default)]
    pub env_steps_trained: u64,
}

/// The PPO learner: the network with autodiff, its Adam state, an RNG for minibatch shuffles,
/// the counters, and the frozen anchor policy when `ppo.anchor_coef` is set.
pub struct PpoLearner {
    ppo: PpoConfig,
    model_config: ModelConfig,
    device: Device,
    model: ActorCritic,
    optim: ModuleOptimizer,
    rng: Rng,
    counters: Counters,
    /// The weights the run started from, without autodiff (see `PpoConfig::anchor_coef`).
    anchor: Option<ActorCritic>,
    /// The threads of the manual gradients (`ppo.threads`).
    pool: BlockPool,
}

/// The flattened samples of one update (structure of arrays), in trajectory/step/agent order.
#[derive(Default)]
struct Flat {
    /// Observations and critic inputs, shared with the minibatches.
    features: Arc<Features>,
    /// Per-sample scalars, shared with the minibatches.
    samples: Arc<Samples>,
    can_act: Vec<bool>,
    /// The expert's action, when the sample carries one (whether or not it could act).
    expert_actions: Vec<Option<u32>>,
    /// The sample is a demonstration (the expert acted).
    demonstration: Vec<bool>,
}

impl Flat {
    fn len(&self) -> usize {
        self.samples.len()
    }
}

/// Running sums of per-minibatch diagnostics.
#[derive(Default)]
struct Sums {
    minibatches: usize,
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    grad_norm: f64,
    bc_loss: f64,
    anchor_kl: f64,
}

impl PpoLearner {
    /// A learner with a freshly initialised network, weights drawn from `seed`.
    pub fn new(model_config: ModelConfig, ppo: PpoConfig, seed: u64) -> Result<Self, LearnerError> {
        model_config.validate()?;
        ppo.validate_for(&model_config)?;
        let device = Device::flex().autodiff();
        let mut rng = Rng::seed_from_u64(seed);
        let model = model_config.init(&device, &mut rng);
        let optim = adam(&ppo);
        let pool = BlockPool::new(ppo.gradient_threads())?;
        Ok(Self { ppo, model_config, device, model, optim, rng, counters: Counters::default(), anchor: None, pool })
    }

    /// Rebuilds a learner from checkpointed parts (see [`crate::checkpoint`]), with its anchor
    /// policy when the checkpoint has one.
    pub(crate) fn from_parts(
        model_config: ModelConfig,
        ppo: PpoConfig,
        model_record: burn::store::ModuleRecord,
        optim_record: burn::optim::OptimizerRecord,
        anchor_record: Option<burn::store::ModuleRecord>,
        rng: Rng,
        counters: Counters,
    ) -> Result<Self, LearnerError> {
        model_config.validate()?;
        ppo.validate_for(&model_config)?;
        let device = Device::flex().autodiff();
        // The initial weights are overwritten by the record, so their RNG stream is throw-away.
        let from_record =
            |record, device: &Device| model_config.init(device, &mut Rng::seed_from_u64(0)).try_load_record(record);
        let model = from_record(model_record, &device)?;
        let anchor = anchor_record.map(|record| from_record(record, &Device::flex())).transpose()?;
        let optim = adam(&ppo).load_record(optim_record);
        let pool = BlockPool::new(ppo.gradient_threads())?;
        Ok(Self { ppo, model_config, device, model, optim, rng, counters, anchor, pool })
    }

    /// Freezes the current weights as the anchor policy (what `--init` does: the anchor is the
    /// checkpoint the run fine-tunes). With `ppo.anchor_coef` 0 its KL is only measured.
    pub fn anchor_to_current(&mut self) {
        self.anchor = Some(self.model.valid());
    }

    /// The frozen anchor policy, if any.
    pub fn anchor(&self) -> Option<&ActorCritic> {
        self.anchor.as_ref()
    }

    /// The PPO hyperparameters.
    pub fn ppo_config(&self) -> &PpoConfig {
        &self.ppo
    }

    /// The network's configuration.
    pub fn model_config(&self) -> &ModelConfig {
        &self.model_config
    }

    /// Policy version, update and sample counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The learner's RNG state (for checkpoints).
    pub fn rng(&self) -> &Rng {
        &self.rng
    }

    /// The network (with autodiff).
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// Adam's state.
    pub fn optimizer(&self) -> &ModuleOptimizer {
        &self.optim
    }

    /// The current policy for inference, without autodiff, tagged with the current version.
    pub fn policy(&self) -> Policy {
        Policy::new(self.model.valid(), self.model_config.clone(), self.counters.policy_version)
    }

    /// The current policy as versioned bytes for actors.
    pub fn snapshot(&self) -> Result<PolicySnapshot, LearnerError> {
        Ok(self.policy().snapshot()?)
    }

    /// One PPO update on `batch`; the policy version increments if any sample was trained on.
    pub fn update(&mut self, batch: &RolloutBatch) -> Result<UpdateStats, LearnerError> {
        for (i, trajectory) in batch.trajectories.iter().enumerate() {
            trajectory.validate(i, &self.model_config)?;
        }
        let version = self.counters.policy_version;
        let all_demonstrations = !batch.trajectories.is_empty() && batch.trajectories.iter().all(|t| t.demonstration);
        let learning_rate = match self.ppo.demonstration_learning_rate {
            Some(lr) if all_demonstrations => lr,
            _ => self.ppo.learning_rate_at(self.counters.updates),
        };
        let mut stats = UpdateStats {
            update: self.counters.updates + 1,
            policy_version: version,
            learning_rate,
            ..UpdateStats::default()
        };

        // 1–3. Bootstrap, GAE per agent, drop stale samples, flatten.
        stats.bc_coef = self.ppo.bc_coef_at(self.counters.updates);
        let (flat, lags) = self.flatten(batch, stats.bc_coef, &mut stats);
        if flat.len() == 0 {
            return Ok(stats);
        }
        stats.samples = flat.len();
        stats.samples_can_act = flat.can_act.iter().filter(|&&c| c).count();
        stats.samples_demonstration = flat.can_act.iter().zip(&flat.demonstration).filter(|&(&c, &d)| c && d).count();
        stats.policy_lag_max = lags.iter().copied().max().unwrap_or(0);
        stats.policy_lag_mean = lags.iter().map(|&l| l as f64).sum::<f64>() / lags.len() as f64;
        stats.explained_variance = explained_variance(&flat.samples.behaviour_values, &flat.samples.returns);
        stats.expert_agreement = self.expert_agreement(&flat)?;

        // An anchored run without a loaded anchor anchors to the weights it starts from.
        if self.ppo.anchor_coef > 0.0 && self.anchor.is_none() {
            self.anchor_to_current();
        }

        // 4. Epochs × minibatches.
        let lr = stats.learning_rate;
        // The manual backward pass reads the frozen anchor's actor once per update.
        let anchor = match (&self.anchor, self.ppo.gradients) {
            (Some(anchor), GradientEngine::Manual) => Some(Arc::new(Weights::of(anchor, &self.model_config)?.actor)),
            _ => None,
        };
        let samples = flat.len();
        let minibatch_size = samples.div_ceil(self.ppo.num_minibatches);
        let mut indices: Vec<usize> = (0..samples).collect();
        let mut sums = Sums::default();
        for _epoch in 0..self.ppo.update_epochs {
            stats.epochs += 1;
            self.rng.shuffle(&mut indices);
            let mut last_kl = 0.0;
            for chunk in indices.chunks(minibatch_size) {
                last_kl = self.minibatch_step(&flat, chunk, lr, anchor.as_ref(), &mut sums)?;
            }
            // 5. Optional KL early stop (CleanRL checks the last minibatch of each epoch).
            if let Some(target) = self.ppo.target_kl
                && last_kl > target
            {
                break;
            }
        }

        // 6. Diagnostics and counters.
        let n = sums.minibatches.max(1) as f64;
        stats.policy_loss = sums.policy_loss / n;
        stats.value_loss = sums.value_loss / n;
        stats.entropy = sums.entropy / n;
        stats.approx_kl = sums.approx_kl / n;
        stats.clip_fraction = sums.clip_fraction / n;
        stats.grad_norm = sums.grad_norm / n;
        stats.bc_loss = sums.bc_loss / n;
        stats.anchor_kl = self.anchor.is_some().then_some(sums.anchor_kl / n);
        self.counters.updates += 1;
        self.counters.policy_version += 1;
        self.counters.samples_trained += samples as u64;
        self.counters.env_steps_trained += batch.trajectories.iter().map(|t| t.len() as u64).sum::<u64>();
        stats.policy_version = self.counters.policy_version;
        Ok(stats)
    }

    /// Bootstraps, computes GAE for every agent of every trajectory, drops stale samples and
    /// flattens what is left, with cloning weight `bc_coef` on the labelled samples the policy
    /// chose. Returns the samples and their policy lags.
    ///
    /// GAE runs over the whole trajectory before stale steps are dropped, so fresher steps still
    /// see the rewards that follow them; stale steps only leave the loss.
    fn flatten(&self, batch: &RolloutBatch, bc_coef: f64, stats: &mut UpdateStats) -> (Flat, Vec<u64>) {
        let version = self.counters.policy_version;
        let oldest_allowed = version.saturating_sub(self.ppo.max_policy_lag);
        let config = &self.model_config;
        let obs_dim = config.obs_dim;
        let critic = self.model.valid();
        let gamma = self.ppo.gamma as f32;
        let lambda = self.ppo.gae_lambda as f32;
        // Room for every sample up front: grown by doubling, the observations (25 MB for the
        // paper's 81 000 samples) were copied again at every reallocation.
        let (rows, steps) =
            batch.trajectories.iter().fold((0, 0), |(r, s), t| (r + t.len() * t.num_agents, s + t.len()));
        let context_dim = config.critic_input_dim() - obs_dim;
        let mut flat = Flat {
            can_act: Vec::with_capacity(rows),
            expert_actions: Vec::with_capacity(rows),
            demonstration: Vec::with_capacity(rows),
            ..Flat::default()
        };
        let mut samples = Samples {
            actions: Vec::with_capacity(rows),
            expert_actions: Vec::with_capacity(rows),
            behaviour_log_probs: Vec::with_capacity(rows),
            behaviour_values: Vec::with_capacity(rows),
            advantages: Vec::with_capacity(rows),
            returns: Vec::with_capacity(rows),
            mask: Vec::with_capacity(rows),
            pg_mask: Vec::with_capacity(rows),
            bc_weight: Vec::with_capacity(rows),
        };
        let mut features = Features {
            obs_dim,
            context_dim,
            observations: Vec::with_capacity(rows * obs_dim),
            contexts: Vec::with_capacity(steps * context_dim),
            context_of: Vec::with_capacity(rows),
        };
        // Steps kept so far: the next step's row of `features.contexts`.
        let mut contexts_kept = 0u32;
        let mut lags = Vec::with_capacity(rows);

        for trajectory in &batch.trajectories {
            let steps = trajectory.len();
            let n = trajectory.num_agents;
            if trajectory.policy_versions.iter().all(|&v| v < oldest_allowed) {
                stats.dropped_stale += steps * n;
                continue;
            }
            // Values of the observations to bootstrap from, with the current critic: every
            // truncated step's final observations, then the observations after the last step.
            let mut boot_obs = Vec::new();
            let mut boot_steps = Vec::new();
            for fin in &trajectory.final_observations {
                if trajectory.truncated[fin.step] && !trajectory.terminated[fin.step] {
                    boot_obs.extend_from_slice(&fin.observations);
                    boot_steps.push(fin.step);
                }
            }
            let has_next = !trajectory.ends_episode();
            if has_next {
                boot_obs.extend_from_slice(&trajectory.next_observations);
            }
            let boot_values = if boot_obs.is_empty() {
                Vec::new()
            } else {
                values_of(&critic, config, &boot_obs, n, &Device::flex())
            };
            let mut truncation_values = vec![0.0f32; steps * n]; // [T, N]
            for (k, &step) in boot_steps.iter().enumerate() {
                truncation_values[step * n..(step + 1) * n].copy_from_slice(&boot_values[k * n..(k + 1) * n]);
            }
            let last_values: Vec<f32> =
                if has_next { boot_values[boot_steps.len() * n..].to_vec() } else { vec![0.0; n] };

            // GAE per agent over the (scaled) team reward, or over the agent's own reward when
            // the actor sends one per agent (local or neighbourhood sharing).
            let scale = self.ppo.reward_scale as f32;
            let scaled = |xs: &[f32]| -> Vec<f32> { xs.iter().map(|r| r * scale).collect() };
            let per_agent = !trajectory.agent_rewards.is_empty();
            let team_rewards = if per_agent { Vec::new() } else { scaled(&trajectory.team_rewards) };
            let mut advantages = vec![0.0f32; steps * n];
            let mut returns = vec![0.0f32; steps * n];
            for agent in 0..n {
                let column = |xs: &[f32]| -> Vec<f32> { (0..steps).map(|t| xs[t * n + agent]).collect() };
                let values = column(&trajectory.values);
                let trunc = column(&truncation_values);
                let agent_rewards: Vec<f32>;
                let rewards: &[f32] = if per_agent {
                    agent_rewards = scaled(&column(&trajectory.agent_rewards));
                    &agent_rewards
                } else {
                    &team_rewards
                };
                let out = compute_gae(
                    &GaeSeries {
                        rewards,
                        values: &values,
                        terminated: &trajectory.terminated,
                        truncated: &trajectory.truncated,
                        truncation_values: &trunc,
                        last_value: last_values[agent],
                    },
                    gamma,
                    lambda,
                );
                for t in 0..steps {
                    advantages[t * n + agent] = out.advantages[t];
                    returns[t * n + agent] = out.returns[t];
                }
            }

            for t in 0..steps {
                let sample_version = trajectory.policy_versions[t];
                if sample_version < oldest_allowed {
                    stats.dropped_stale += n;
                    continue;
                }
                // The step's observations, and its critic context once for its n agents.
                let group = &trajectory.observations[t * n * obs_dim..(t + 1) * n * obs_dim];
                features.observations.extend_from_slice(group);
                let context = contexts_kept;
                contexts_kept += 1;
                critic_context(config.critic, group, n, obs_dim, &mut features.contexts);
                for agent in 0..n {
                    let k = t * n + agent;
                    let (can_act, demonstration) = (trajectory.can_act[k], trajectory.demonstration);
                    let expert = trajectory.expert_actions.get(k).copied();
                    features.context_of.push(context);
                    samples.actions.push(trajectory.actions[k]);
                    samples.behaviour_log_probs.push(trajectory.behaviour_log_probs[k]);
                    samples.behaviour_values.push(trajectory.values[k]);
                    samples.advantages.push(advantages[k]);
                    samples.returns.push(returns[k]);
                    samples.mask.push(if can_act { 1.0 } else { 0.0 });
                    // The surrogate's mask: could act and chosen by the policy (not a demonstration).
                    samples.pg_mask.push(if can_act && !demonstration { 1.0 } else { 0.0 });
                    // The cloning term covers the samples that could act and carry an expert's
                    // action: weight 1 on demonstrations, `bc_coef` on the policy's own.
                    let labelled = expert.filter(|_| can_act);
                    samples.expert_actions.push(labelled);
                    samples.bc_weight.push(match labelled {
                        Some(_) if demonstration => 1.0,
                        Some(_) => bc_coef as f32,
                        None => 0.0,
                    });
                    flat.can_act.push(can_act);
                    flat.expert_actions.push(expert);
                    flat.demonstration.push(demonstration);
                    lags.push(version.saturating_sub(sample_version));
                }
            }
        }
        flat.features = Arc::new(features);
        flat.samples = Arc::new(samples);
        (flat, lags)
    }

    /// The share of `flat`'s decisions with an expert label on which the current policy's most
    /// probable action is the expert's.
    fn expert_agreement(&self, flat: &Flat) -> Result<Option<f64>, LearnerError> {
        let obs_dim = self.model_config.obs_dim;
        let actions = self.model_config.action_count;
        let rows: Vec<(usize, u32)> = (0..flat.len())
            .filter(|&i| flat.can_act[i])
            .filter_map(|i| flat.expert_actions[i].map(|a| (i, a)))
            .collect();
        if rows.is_empty() {
            return Ok(None);
        }
        let indices: Vec<usize> = rows.iter().map(|&(i, _)| i).collect();
        let obs = flat.features.gather_observations(&indices);
        let device = Device::flex();
        let obs = Tensor::<2>::from_data(TensorData::new(obs, [rows.len(), obs_dim]), &device);
        let logits = self.model.valid().logits(obs).into_data().try_into_vec::<f32>();
        let logits = logits.map_err(|e| LearnerError::Tensor(format!("{e:?}")))?;
        let agree = rows
            .iter()
            .enumerate()
            .filter(|&(r, &(_, a))| {
                let row = &logits[r * actions..(r + 1) * actions];
                let best = (0..actions).fold(0, |best, k| if row[k] > row[best] { k } else { best });
                best == a as usize
            })
            .count();
        Ok(Some(agree as f64 / rows.len() as f64))
    }

    /// The anchor policy's log-probabilities of the `b` observations `obs`, as a constant on the
    /// training device (`[b, A]`); None without an anchor.
    fn anchor_log_probs(&self, obs: &[f32], b: usize) -> Option<Tensor<2>> {
        let anchor = self.anchor.as_ref()?;
        let inner = Device::flex();
        let obs = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [b, self.model_config.obs_dim]), &inner);
        let log_probs = log_softmax(anchor.logits(obs), 1).into_data();
        Some(Tensor::<2>::from_data(log_probs, &self.device))
    }

    /// The minibatch of the samples `idx` of `flat`, with the statistics that normalise its
    /// advantages if the config says so. Nothing is copied but the row numbers: each block of the
    /// backward pass reads its own rows.
    fn gather(&self, flat: &Flat, idx: &[usize]) -> Minibatch {
        let samples = &flat.samples;
        let advantage_norm =
            if self.ppo.norm_adv { advantage_normalisation(&samples.advantages, &samples.pg_mask, idx) } else { None };
        Minibatch { features: flat.features.clone(), samples: samples.clone(), rows: idx.to_vec(), advantage_norm }
    }

    /// The loss's coefficients and `mb`'s counts.
    fn coefficients(&self, mb: &Minibatch) -> Coefficients {
        let clip = self.ppo.clip_coef as f32;
        Coefficients {
            clip,
            diagnostic_clip: self.ppo.clip_coef,
            value_clip: self.ppo.clip_vloss.then_some(clip),
            ent_coef: self.ppo.ent_coef as f32,
            vf_coef: self.ppo.vf_coef as f32,
            anchor_coef: self.ppo.anchor_coef as f32,
            pg_count: mb.rows.iter().map(|&k| mb.samples.pg_mask[k]).sum(),
            mask_count: mb.rows.iter().map(|&k| mb.samples.mask[k]).sum(),
            bc_count: mb.rows.iter().filter(|&&k| mb.samples.expert_actions[k].is_some()).count() as f32,
        }
    }

    /// One gradient step on the samples `idx` of `flat`. Returns the minibatch's approximate KL.
    fn minibatch_step(
        &mut self,
        flat: &Flat,
        idx: &[usize],
        lr: f64,
        anchor: Option<&Arc<Net>>,
        sums: &mut Sums,
    ) -> Result<f64, LearnerError> {
        let mb = Arc::new(self.gather(flat, idx));
        let coefficients = self.coefficients(&mb);
        let step = match self.ppo.gradients {
            GradientEngine::Manual => {
                let weights = Arc::new(Weights::of(&self.model, &self.model_config)?);
                let out = backprop::evaluate(&weights, anchor, &mb, &coefficients, &self.pool)?;
                let loss = out.terms.loss(&coefficients, self.anchor.is_some());
                // The gradients live on the inner (non-autodiff) device, as burn's own do.
                let grads = out.gradient.into_params(&self.model, &Device::flex())?;
                Step {
                    grads,
                    terms: out.terms,
                    loss,
                    log_probs: out.log_probs,
                    expert_log_probs: out.expert_log_probs,
                    ratio_diagnostics: out.ratio_diagnostics,
                }
            }
            GradientEngine::Autodiff => self.autodiff_gradients(&mb, &coefficients)?,
        };
        if !step.loss.is_finite() {
            return Err(LearnerError::NonFinite { update: self.counters.updates, what: "loss" });
        }

        // Global gradient clipping, Adam.
        let (grads, grad_norm) = clip_global_grad_norm(step.grads, &self.model, self.ppo.max_grad_norm)?;
        if !grad_norm.is_finite() {
            return Err(LearnerError::NonFinite { update: self.counters.updates, what: "gradient norm" });
        }
        self.model = self.optim.step(lr, self.model.clone(), grads);

        // Diagnostics from the pre-step forward pass, summed in row order.
        let (mut kl, mut clipped) = (0.0f64, 0.0f64);
        let samples = &*mb.samples;
        for (&(row_kl, outside), &k) in step.ratio_diagnostics.iter().zip(&mb.rows) {
            if samples.pg_mask[k] > 0.0 {
                kl += row_kl;
                if outside {
                    clipped += 1.0;
                }
            }
        }
        let count = f64::from(coefficients.pg_count.max(1.0));
        let approx_kl = kl / count;
        let labelled: Vec<f32> = mb
            .rows
            .iter()
            .zip(&step.expert_log_probs)
            .filter_map(|(&k, &lp)| samples.expert_actions[k].map(|_| lp))
            .collect();
        if !labelled.is_empty() {
            let ce: f64 = labelled.iter().map(|&lp| -f64::from(lp)).sum();
            sums.bc_loss += ce / labelled.len() as f64;
        }
        if self.anchor.is_some() {
            sums.anchor_kl += step.terms.anchor_kl;
        }
        sums.minibatches += 1;
        sums.policy_loss += step.terms.policy;
        sums.value_loss += step.terms.value;
        sums.entropy += step.terms.entropy;
        sums.approx_kl += approx_kl;
        sums.clip_fraction += clipped / count;
        sums.grad_norm += grad_norm;
        Ok(approx_kl)
    }

    /// The loss of `mb` and its gradient through burn's autodiff (`ppo.gradients =
    /// "autodiff"`, the reference the manual backward pass is tested against).
    fn autodiff_gradients(&self, mb: &Minibatch, c: &Coefficients) -> Result<Step, LearnerError> {
        let actions = self.model_config.action_count;
        let b = mb.len();
        let device = &self.device;
        let expert_actions = mb.column(|s| &s.expert_actions);
        let mut one_hot = vec![0.0f32; b * actions];
        let mut expert_one_hot = vec![0.0f32; b * actions];
        for (row, action) in mb.column(|s| &s.actions).into_iter().enumerate() {
            one_hot[row * actions + action as usize] = 1.0;
            if let Some(a) = expert_actions[row] {
                expert_one_hot[row * actions + a as usize] = 1.0;
            }
        }
        let observations = mb.features.gather_observations(&mb.rows);
        let anchor_log_probs = self.anchor_log_probs(&observations, b);
        let tensor1 = |xs: &[f32]| Tensor::<1>::from_data(TensorData::new(xs.to_vec(), [b]), device);
        let matrix = |xs: Vec<f32>, cols: usize| Tensor::<2>::from_data(TensorData::new(xs, [b, cols]), device);
        let obs = matrix(observations, self.model_config.obs_dim); // [b, obs_dim]
        let critic_in = matrix(mb.features.gather_critic_inputs(&mb.rows), self.model_config.critic_input_dim());
        let one_hot = matrix(one_hot, actions); // [b, A]
        let expert_one_hot = matrix(expert_one_hot, actions); // [b, A]
        let mask_t = tensor1(&mb.column(|s| &s.mask));

        // Forward.
        let log_probs = log_softmax(self.model.logits(obs), 1); // [b, A]
        let new_log_probs = (log_probs.clone() * one_hot).sum_dim(1).squeeze_dim(1); // [b]
        let new_values = self.model.values(critic_in); // [b]
        let expert_log_probs = (log_probs.clone() * expert_one_hot).sum_dim(1).squeeze_dim(1); // [b]

        // Losses. Samples whose agent could not act (clearance interval) are masked out of the
        // policy loss and the entropy: their action was forced, so its log-probability carries
        // no signal about the policy. They stay in the value loss, since the state still has a
        // value and the critic must predict it for the bootstrap of neighbouring steps.
        // Demonstration samples (the expert acted, not the policy) leave the surrogate too: their
        // actions were not drawn from π_behaviour. The cloning term −log π(a_expert | o) covers
        // every sample that could act and carries an expert action, with weight 1 on
        // demonstrations and `bc_coef` on the policy's own samples (DAgger-style relabelling).
        let pg_loss = clipped_policy_loss(
            new_log_probs.clone(),
            tensor1(&mb.column(|s| &s.behaviour_log_probs)),
            tensor1(&mb.advantages()),
            tensor1(&mb.column(|s| &s.pg_mask)),
            c.pg_count,
            c.clip,
        );
        let v_loss = value_loss(
            new_values,
            tensor1(&mb.column(|s| &s.behaviour_values)),
            tensor1(&mb.column(|s| &s.returns)),
            c.value_clip,
        );
        let entropy = masked_mean(categorical_entropy(log_probs.clone()), mask_t.clone(), c.mask_count);
        let bc_loss = masked_mean(expert_log_probs.clone().neg(), tensor1(&mb.column(|s| &s.bc_weight)), c.bc_count);
        let mut loss = pg_loss.clone() - entropy.clone().mul_scalar(self.ppo.ent_coef)
            + v_loss.clone().mul_scalar(self.ppo.vf_coef)
            + bc_loss.clone();
        // The anchor term: KL(π_anchor ‖ π) = Σ_a π_anchor(a) (log π_anchor(a) − log π(a)) per
        // sample that could act (forced clearance actions carry no choice to hold).
        let anchor_kl = anchor_log_probs.map(|anchor_lp| {
            let per_sample = (anchor_lp.clone().exp() * (anchor_lp - log_probs.clone())).sum_dim(1).squeeze_dim(1); // [b]
            masked_mean(per_sample, mask_t, c.mask_count)
        });
        if let Some(kl) = anchor_kl.as_ref().filter(|_| self.ppo.anchor_coef > 0.0) {
            loss = loss + kl.clone().mul_scalar(self.ppo.anchor_coef);
        }
        let loss_value = f64::from(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &self.model);
        let read =
            |t: Tensor<1>| t.into_data().try_into_vec::<f32>().map_err(|e| LearnerError::Tensor(format!("{e:?}")));
        let scalar = |t: Tensor<1>| f64::from(t.into_scalar::<f32>());
        let row_log_probs = read(new_log_probs)?;
        Ok(Step {
            grads,
            terms: Terms {
                policy: scalar(pg_loss),
                value: scalar(v_loss),
                entropy: scalar(entropy),
                cloning: scalar(bc_loss),
                anchor_kl: anchor_kl.map_or(0.0, scalar),
            },
            loss: loss_value,
            ratio_diagnostics: row_log_probs
                .iter()
                .zip(&mb.rows)
                .map(|(&new, &k)| match mb.samples.pg_mask[k] > 0.0 {
                    true => backprop::ratio_diagnostics(new, mb.samples.behaviour_log_probs[k], c.diagnostic_clip),
                    false => (0.0, false),
                })
                .collect(),
            log_probs: row_log_probs,
            expert_log_probs: read(expert_log_probs)?,
        })
    }
}

/// A minibatch's gradient before clipping, its loss terms and the per-row log-probabilities.
struct Step {
    grads: GradientsParams,
    terms: Terms,
    loss: f64,
    /// log π(a) per row (the diagnostics read `ratio_diagnostics`; the tests compare the two
    /// engines on these).
    #[cfg_attr(not(test), allow(dead_code))]
    log_probs: Vec<f32>,
    expert_log_probs: Vec<f32>,
    /// Per row, `backprop::ratio_diagnostics` on the surrogate's rows.
    ratio_diagnostics: Vec<(f64, bool)>,
}

/// Adam as configured.
fn adam(ppo: &PpoConfig) -> ModuleOptimizer {
    AdamConfig::new()
        .with_beta_1(ppo.adam_beta1 as f32)
        .with_beta_2(ppo.adam_beta2 as f32)
        .with_epsilon(ppo.adam_epsilon as f32)
        .init()
}

/// Critic values of `observations` (`[groups, agents, obs_dim]`) with a model without autodiff.
fn values_of(
    model: &ActorCritic,
    config: &ModelConfig,
    observations: &[f32],
    agents: usize,
    device: &Device,
) -> Vec<f32> {
    let rows = observations.len() / config.obs_dim;
    let inputs = critic_inputs(config.critic, observations, agents, config.obs_dim);
    let inputs = Tensor::<2>::from_data(TensorData::new(inputs, [rows, config.critic_input_dim()]), device);
    let values = model.values(inputs).into_data();
    // A float tensor's data is f32 on this backend, so the conversion cannot fail; a failure would
    // be a burn bug, not a user error, and every caller would have to abort anyway.
    values.try_into_vec::<f32>().expect("critic values are f32")
}

/// `1 − Var(returns − values) / Var(returns)`; NaN when the returns have no variance (as CleanRL).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |xs: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = xs.collect();
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
    };
    let var_returns = var(&mut returns.iter().map(|&r| f64::from(r)));
    if var_returns == 0.0 {
        return f64::NAN;
    }
    let var_residual = var(&mut values.iter().zip(returns).map(|(&v, &r)| f64::from(r) - f64::from(v)));
    1.0 - var_residual / var_returns
}

#[cfg(test)]
mod tests {
    //! The manual backward pass against burn's autodiff, on the same minibatch.

    use super::*;
    use crate::bench::{BenchSizes, synthetic_batch};
    use burn::module::{ModuleVisitor, Param};
    use policy::config::CriticInput;

    /// Every parameter's gradient in the model's visiting order.
    fn gradient_values(grads: &GradientsParams, model: &ActorCritic) -> Vec<Vec<f32>> {
        struct Read<'a>(&'a GradientsParams, Vec<Vec<f32>>);
        impl ModuleVisitor for Read<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let values = self.0.get::<D>(param.id).map(|g| g.into_data().try_into_vec::<f32>().expect("f32"));
                self.1.push(values.expect("every parameter has a gradient"));
            }
        }
        let mut read = Read(grads, Vec::new());
        model.visit(&mut read);
        read.1
    }

    struct Case {
        name: &'static str,
        critic: CriticInput,
        clip_vloss: bool,
        anchor_coef: f64,
        bc_coef: f64,
    }

    /// A learner one autodiff update away from its initial weights (so an anchor to the initial
    /// weights has a KL to pull on), a batch, and its flattened samples.
    fn setup(case: &Case) -> (PpoLearner, Flat) {
        let model_config = ModelConfig { critic: case.critic, joint_agents: 3, ..ModelConfig::default() };
        let ppo = PpoConfig {
            clip_vloss: case.clip_vloss,
            anchor_coef: case.anchor_coef,
            bc_coef: case.bc_coef,
            gradients: GradientEngine::Autodiff,
            learning_rate: 3e-3,
            num_minibatches: 2,
            ..PpoConfig::default()
        };
        let mut learner = PpoLearner::new(model_config.clone(), ppo, 11).expect("valid config");
        let sizes = BenchSizes { rollouts: 2, steps: 120, agents: 3, updates: 1, inference_calls: 1 };
        let mut batch = synthetic_batch(&model_config, &sizes, &mut Rng::seed_from_u64(4));
        if case.bc_coef > 0.0 {
            for (k, t) in batch.trajectories.iter_mut().enumerate() {
                t.expert_actions = t.actions.iter().map(|&a| (a + 1) % 8).collect();
                t.demonstration = k == 1;
            }
        }
        learner.update(&batch).expect("update");
        for t in &mut batch.trajectories {
            t.policy_versions.iter_mut().for_each(|v| *v = 1);
        }
        let (flat, _) = learner.flatten(&batch, case.bc_coef, &mut UpdateStats::default());
        (learner, flat)
    }

    #[test]
    fn the_manual_gradient_is_burns_autodiff_gradient() {
        let cases = [
            Case {
                name: "centralized, clipped value",
                critic: CriticInput::Centralized,
                clip_vloss: true,
                anchor_coef: 0.0,
                bc_coef: 0.0,
            },
            Case {
                name: "local, plain value",
                critic: CriticInput::Local,
                clip_vloss: false,
                anchor_coef: 0.0,
                bc_coef: 0.0,
            },
            Case {
                name: "joint, anchor, cloning",
                critic: CriticInput::Joint,
                clip_vloss: true,
                anchor_coef: 0.7,
                bc_coef: 0.3,
            },
        ];
        for case in &cases {
            let (learner, flat) = setup(case);
            // 600 rows: two full blocks and a partial one, in shuffled order.
            let mut idx: Vec<usize> = (0..flat.len()).collect();
            Rng::seed_from_u64(9).shuffle(&mut idx);
            let mb = learner.gather(&flat, &idx[..600]);
            let c = learner.coefficients(&mb);
            let reference = learner.autodiff_gradients(&mb, &c).expect("autodiff");
            let expected = gradient_values(&reference.grads, &learner.model);
            let anchor =
                learner.anchor().map(|a| Arc::new(Weights::of(a, learner.model_config()).expect("weights").actor));
            assert_eq!(anchor.is_some(), case.anchor_coef > 0.0, "{}", case.name);
            let weights = Arc::new(Weights::of(&learner.model, learner.model_config()).expect("weights"));
            let mb = Arc::new(mb);
            let mut first: Option<Vec<Vec<f32>>> = None;
            for threads in [1, 2, 3] {
                let pool = BlockPool::new(threads).expect("threads start");
                let out = backprop::evaluate(&weights, anchor.as_ref(), &mb, &c, &pool).expect("evaluated");
                let loss = out.terms.loss(&c, anchor.is_some());
                assert!(
                    (loss - reference.loss).abs() <= 1e-5 * (1.0 + reference.loss.abs()),
                    "{}: loss {loss} vs {}",
                    case.name,
                    reference.loss
                );
                let pairs = [
                    ("policy", out.terms.policy, reference.terms.policy),
                    ("value", out.terms.value, reference.terms.value),
                    ("entropy", out.terms.entropy, reference.terms.entropy),
                    ("cloning", out.terms.cloning, reference.terms.cloning),
                    ("anchor_kl", out.terms.anchor_kl, reference.terms.anchor_kl),
                ];
                for (what, got, want) in pairs {
                    assert!((got - want).abs() <= 1e-5 * (1.0 + want.abs()), "{}: {what} {got} vs {want}", case.name);
                }
                for (got, want) in out.log_probs.iter().zip(&reference.log_probs) {
                    assert!((got - want).abs() <= 1e-5, "{}: log-prob {got} vs {want}", case.name);
                }
                let got = gradient_values(
                    &out.gradient.into_params(&learner.model, &Device::flex()).expect("ids"),
                    &learner.model,
                );
                for (k, (g, e)) in got.iter().zip(&expected).enumerate() {
                    let scale = e.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                    assert!(scale > 0.0, "{}: parameter {k} has no gradient to compare", case.name);
                    let worst = g.iter().zip(e).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                    assert!(
                        worst <= 2e-4 * scale + 1e-7,
                        "{}: parameter {k}: off by {worst} at scale {scale}",
                        case.name
                    );
                }
                // Blocks are summed in a fixed order: any thread count gives the same bits.
                match &first {
                    None => first = Some(got),
                    Some(first) => assert_eq!(first, &got, "{}: {threads} threads", case.name),
                }
            }
        }
    }

    #[test]
    fn a_manual_update_matches_an_autodiff_update_and_ignores_the_thread_count() {
        let model_config = ModelConfig::default();
        let sizes = BenchSizes { rollouts: 2, steps: 100, agents: 3, updates: 1, inference_calls: 1 };
        let batch = synthetic_batch(&model_config, &sizes, &mut Rng::seed_from_u64(2));
        let run = |gradients, threads| {
            let ppo = PpoConfig { gradients, threads, num_minibatches: 2, ..PpoConfig::default() };
            let mut learner = PpoLearner::new(model_config.clone(), ppo, 5).expect("valid config");
            let stats = learner.update(&batch).expect("update");
            (
                stats,
                policy::model::parameter_fingerprint(learner.model()),
                policy::model::parameter_values(learner.model()),
            )
        };
        let (one, fingerprint_one, weights_one) = run(GradientEngine::Manual, 1);
        let (two, fingerprint_two, _) = run(GradientEngine::Manual, 2);
        assert_eq!(fingerprint_one, fingerprint_two, "the thread count changed the weights");
        assert_eq!(one.policy_loss.to_bits(), two.policy_loss.to_bits());
        let (reference, _, weights_reference) = run(GradientEngine::Autodiff, 1);
        for (what, got, want) in [
            ("policy_loss", one.policy_loss, reference.policy_loss),
            ("value_loss", one.value_loss, reference.value_loss),
            ("entropy", one.entropy, reference.entropy),
            ("grad_norm", one.grad_norm, reference.grad_norm),
        ] {
            assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "{what}: {got} vs {want}");
        }
        // Adam moves a weight by up to lr (2.5e-4) per step, 2e-3 over these 8 steps; the engines
        // agree within 1e-4 (a gradient near 0 next to Adam's ε amplifies rounding).
        let worst = weights_one
            .iter()
            .flatten()
            .zip(weights_reference.iter().flatten())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst < 1e-4, "weights differ by {worst} after one update");
    }
}
