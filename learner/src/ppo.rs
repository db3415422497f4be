//! The PPO update, in algorithm order: drop stale samples, bootstrap and GAE, flatten,
//! epochs × minibatches (policy loss, value loss, entropy, global gradient clipping, Adam step),
//! then diagnostics under stable names (see [`UpdateStats`]).

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::activation::log_softmax;

use crate::config::PpoConfig;
use crate::error::LearnerError;
use crate::gae::{GaeSeries, compute_gae};
use crate::losses::{categorical_entropy, clipped_policy_loss, masked_mean, value_loss};
use plumbing::events::UpdateStats;
use policy::config::ModelConfig;
use policy::grad::clip_global_grad_norm;
use policy::inference::{Policy, PolicySnapshot};
use policy::model::{ActorCritic, critic_inputs};
use policy::rng::Rng;
use policy::rollout::RolloutBatch;

/// The learner's counters, saved in checkpoints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// Version of the current policy; incremented by every update.
    pub policy_version: u64,
    /// Updates completed.
    pub updates: u64,
    /// Samples trained on, over all updates.
    pub samples_trained: u64,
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
}

/// The flattened samples of one update (structure of arrays), in trajectory/step/agent order.
#[derive(Default)]
struct Flat {
    observations: Vec<f32>,
    critic_inputs: Vec<f32>,
    actions: Vec<u32>,
    behaviour_log_probs: Vec<f32>,
    values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    can_act: Vec<bool>,
    /// The expert's action, when the sample carries one.
    expert_actions: Vec<Option<u32>>,
    /// The sample is a demonstration (the expert acted).
    demonstration: Vec<bool>,
}

impl Flat {
    fn len(&self) -> usize {
        self.actions.len()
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
        ppo.validate()?;
        let device = Device::flex().autodiff();
        let mut rng = Rng::seed_from_u64(seed);
        let model = model_config.init(&device, &mut rng);
        let optim = adam(&ppo);
        Ok(Self { ppo, model_config, device, model, optim, rng, counters: Counters::default(), anchor: None })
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
        ppo.validate()?;
        let device = Device::flex().autodiff();
        // The initial weights are overwritten by the record, so their RNG stream is throw-away.
        let from_record =
            |record, device: &Device| model_config.init(device, &mut Rng::seed_from_u64(0)).try_load_record(record);
        let model = from_record(model_record, &device)?;
        let anchor = anchor_record.map(|record| from_record(record, &Device::flex())).transpose()?;
        let optim = adam(&ppo).load_record(optim_record);
        Ok(Self { ppo, model_config, device, model, optim, rng, counters, anchor })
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
        let (flat, lags) = self.flatten(batch, &mut stats);
        if flat.len() == 0 {
            return Ok(stats);
        }
        stats.samples = flat.len();
        stats.samples_can_act = flat.can_act.iter().filter(|&&c| c).count();
        stats.samples_demonstration = flat.can_act.iter().zip(&flat.demonstration).filter(|&(&c, &d)| c && d).count();
        stats.bc_coef = self.ppo.bc_coef_at(self.counters.updates);
        stats.policy_lag_max = lags.iter().copied().max().unwrap_or(0);
        stats.policy_lag_mean = lags.iter().map(|&l| l as f64).sum::<f64>() / lags.len() as f64;
        stats.explained_variance = explained_variance(&flat.values, &flat.returns);
        stats.expert_agreement = self.expert_agreement(&flat)?;

        // An anchored run without a loaded anchor anchors to the weights it starts from.
        if self.ppo.anchor_coef > 0.0 && self.anchor.is_none() {
            self.anchor_to_current();
        }

        // 4. Epochs × minibatches.
        let lr = stats.learning_rate;
        let samples = flat.len();
        let minibatch_size = samples.div_ceil(self.ppo.num_minibatches);
        let mut indices: Vec<usize> = (0..samples).collect();
        let mut sums = Sums::default();
        for _epoch in 0..self.ppo.update_epochs {
            stats.epochs += 1;
            self.rng.shuffle(&mut indices);
            let mut last_kl = 0.0;
            for chunk in indices.chunks(minibatch_size) {
                last_kl = self.minibatch_step(&flat, chunk, lr, stats.bc_coef, &mut sums)?;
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
        stats.policy_version = self.counters.policy_version;
        Ok(stats)
    }

    /// Bootstraps, computes GAE for every agent of every trajectory, drops stale samples and
    /// flattens what is left. Returns the samples and their policy lags.
    ///
    /// GAE runs over the whole trajectory before stale steps are dropped, so fresher steps still
    /// see the rewards that follow them; stale steps only leave the loss.
    fn flatten(&self, batch: &RolloutBatch, stats: &mut UpdateStats) -> (Flat, Vec<u64>) {
        let version = self.counters.policy_version;
        let oldest_allowed = version.saturating_sub(self.ppo.max_policy_lag);
        let config = &self.model_config;
        let obs_dim = config.obs_dim;
        let critic = self.model.valid();
        let gamma = self.ppo.gamma as f32;
        let lambda = self.ppo.gae_lambda as f32;
        let mut flat = Flat::default();
        let mut lags = Vec::new();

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

            let trajectory_critic_inputs = critic_inputs(config.critic, &trajectory.observations, n, obs_dim);
            let critic_dim = config.critic_input_dim();
            for t in 0..steps {
                let sample_version = trajectory.policy_versions[t];
                if sample_version < oldest_allowed {
                    stats.dropped_stale += n;
                    continue;
                }
                for agent in 0..n {
                    let k = t * n + agent;
                    flat.observations.extend_from_slice(&trajectory.observations[k * obs_dim..(k + 1) * obs_dim]);
                    flat.critic_inputs
                        .extend_from_slice(&trajectory_critic_inputs[k * critic_dim..(k + 1) * critic_dim]);
                    flat.actions.push(trajectory.actions[k]);
                    flat.behaviour_log_probs.push(trajectory.behaviour_log_probs[k]);
                    flat.values.push(trajectory.values[k]);
                    flat.advantages.push(advantages[k]);
                    flat.returns.push(returns[k]);
                    flat.can_act.push(trajectory.can_act[k]);
                    flat.expert_actions.push(trajectory.expert_actions.get(k).copied());
                    flat.demonstration.push(trajectory.demonstration);
                    lags.push(version.saturating_sub(sample_version));
                }
            }
        }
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
        let mut obs = Vec::with_capacity(rows.len() * obs_dim);
        for &(i, _) in &rows {
            obs.extend_from_slice(&flat.observations[i * obs_dim..(i + 1) * obs_dim]);
        }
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

    /// One gradient step on the samples `idx` of `flat`, with cloning weight `bc_coef` on the
    /// samples the policy chose. Returns the minibatch's approximate KL.
    fn minibatch_step(
        &mut self,
        flat: &Flat,
        idx: &[usize],
        lr: f64,
        bc_coef: f64,
        sums: &mut Sums,
    ) -> Result<f64, LearnerError> {
        let config = &self.model_config;
        let (obs_dim, critic_dim, actions) = (config.obs_dim, config.critic_input_dim(), config.action_count);
        let b = idx.len();
        let device = &self.device;

        // Gather the minibatch.
        let mut obs = Vec::with_capacity(b * obs_dim);
        let mut critic_in = Vec::with_capacity(b * critic_dim);
        let mut one_hot = vec![0.0f32; b * actions];
        let mut mask = Vec::with_capacity(b);
        // The surrogate's mask: could act and chose by the policy (not a demonstration).
        let mut pg_mask = Vec::with_capacity(b);
        // Per-sample weight of the cloning term and the expert's action as a one-hot row.
        let mut bc_weight = Vec::with_capacity(b);
        let mut expert_one_hot = vec![0.0f32; b * actions];
        let mut expert_rows = Vec::with_capacity(b);
        let mut old_log_probs = Vec::with_capacity(b);
        let mut old_values = Vec::with_capacity(b);
        let mut advantages = Vec::with_capacity(b);
        let mut returns = Vec::with_capacity(b);
        for (row, &i) in idx.iter().enumerate() {
            obs.extend_from_slice(&flat.observations[i * obs_dim..(i + 1) * obs_dim]);
            critic_in.extend_from_slice(&flat.critic_inputs[i * critic_dim..(i + 1) * critic_dim]);
            one_hot[row * actions + flat.actions[i] as usize] = 1.0;
            mask.push(if flat.can_act[i] { 1.0f32 } else { 0.0 });
            pg_mask.push(if flat.can_act[i] && !flat.demonstration[i] { 1.0f32 } else { 0.0 });
            match flat.expert_actions[i] {
                Some(a) if flat.can_act[i] => {
                    expert_one_hot[row * actions + a as usize] = 1.0;
                    bc_weight.push(if flat.demonstration[i] { 1.0f32 } else { bc_coef as f32 });
                    expert_rows.push((row, a));
                }
                _ => bc_weight.push(0.0),
            }
            old_log_probs.push(flat.behaviour_log_probs[i]);
            old_values.push(flat.values[i]);
            advantages.push(flat.advantages[i]);
            returns.push(flat.returns[i]);
        }
        let mask_count: f32 = mask.iter().sum();
        let pg_count: f32 = pg_mask.iter().sum();
        if self.ppo.norm_adv {
            normalize_masked(&mut advantages, &pg_mask);
        }

        let anchor_log_probs = self.anchor_log_probs(&obs, b);
        let tensor1 = |xs: Vec<f32>| Tensor::<1>::from_data(TensorData::new(xs, [b]), device);
        let obs = Tensor::<2>::from_data(TensorData::new(obs, [b, obs_dim]), device); // [b, obs_dim]
        let critic_in = Tensor::<2>::from_data(TensorData::new(critic_in, [b, critic_dim]), device);
        let one_hot = Tensor::<2>::from_data(TensorData::new(one_hot, [b, actions]), device); // [b, A]
        let mask_t = tensor1(mask.clone());
        let pg_mask_t = tensor1(pg_mask.clone());
        let old_log_probs_t = tensor1(old_log_probs.clone());
        let expert_one_hot = Tensor::<2>::from_data(TensorData::new(expert_one_hot, [b, actions]), device);
        let bc_weight_t = tensor1(bc_weight.clone());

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
        let clip = self.ppo.clip_coef as f32;
        let pg_loss =
            clipped_policy_loss(new_log_probs.clone(), old_log_probs_t, tensor1(advantages), pg_mask_t, pg_count, clip);
        let v_loss = value_loss(new_values, tensor1(old_values), tensor1(returns), self.ppo.clip_vloss.then_some(clip));
        let entropy = masked_mean(categorical_entropy(log_probs.clone()), mask_t.clone(), mask_count);
        let bc_loss = masked_mean(expert_log_probs.clone().neg(), bc_weight_t, expert_rows.len() as f32);
        let mut loss = pg_loss.clone() - entropy.clone().mul_scalar(self.ppo.ent_coef)
            + v_loss.clone().mul_scalar(self.ppo.vf_coef)
            + bc_loss;
        // The anchor term: KL(π_anchor ‖ π) = Σ_a π_anchor(a) (log π_anchor(a) − log π(a)) per
        // sample that could act (forced clearance actions carry no choice to hold).
        let anchor_kl = anchor_log_probs.map(|anchor_lp| {
            let per_sample = (anchor_lp.clone().exp() * (anchor_lp - log_probs.clone())).sum_dim(1).squeeze_dim(1); // [b]
            masked_mean(per_sample, mask_t, mask_count)
        });
        if let Some(kl) = anchor_kl.as_ref().filter(|_| self.ppo.anchor_coef > 0.0) {
            loss = loss + kl.clone().mul_scalar(self.ppo.anchor_coef);
        }

        let loss_value = f64::from(loss.clone().into_scalar::<f32>());
        if !loss_value.is_finite() {
            return Err(LearnerError::NonFinite { update: self.counters.updates, what: "loss" });
        }

        // Backward, global gradient clipping, Adam.
        let grads = GradientsParams::from_grads(loss.backward(), &self.model);
        let (grads, grad_norm) = clip_global_grad_norm(grads, &self.model, self.ppo.max_grad_norm)?;
        if !grad_norm.is_finite() {
            return Err(LearnerError::NonFinite { update: self.counters.updates, what: "gradient norm" });
        }
        self.model = self.optim.step(lr, self.model.clone(), grads);

        // Diagnostics from the pre-step forward pass.
        let new_lp =
            new_log_probs.into_data().try_into_vec::<f32>().map_err(|e| LearnerError::Tensor(format!("{e:?}")))?;
        let (mut kl, mut clipped) = (0.0f64, 0.0f64);
        for ((&new, &old), &m) in new_lp.iter().zip(&old_log_probs).zip(&pg_mask) {
            if m > 0.0 {
                let log_ratio = f64::from(new) - f64::from(old);
                let ratio = log_ratio.exp();
                kl += (ratio - 1.0) - log_ratio;
                if (ratio - 1.0).abs() > self.ppo.clip_coef {
                    clipped += 1.0;
                }
            }
        }
        let count = f64::from(pg_count.max(1.0));
        let approx_kl = kl / count;
        if !expert_rows.is_empty() {
            let expert_lp = expert_log_probs
                .into_data()
                .try_into_vec::<f32>()
                .map_err(|e| LearnerError::Tensor(format!("{e:?}")))?;
            let ce: f64 = expert_rows.iter().map(|&(row, _)| -f64::from(expert_lp[row])).sum();
            sums.bc_loss += ce / expert_rows.len() as f64;
        }
        if let Some(kl) = anchor_kl {
            sums.anchor_kl += f64::from(kl.into_scalar::<f32>());
        }
        sums.minibatches += 1;
        sums.policy_loss += f64::from(pg_loss.into_scalar::<f32>());
        sums.value_loss += f64::from(v_loss.into_scalar::<f32>());
        sums.entropy += f64::from(entropy.into_scalar::<f32>());
        sums.approx_kl += approx_kl;
        sums.clip_fraction += clipped / count;
        sums.grad_norm += grad_norm;
        Ok(approx_kl)
    }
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

/// Subtracts the mean and divides by the (unbiased, as `torch.std`) standard deviation + 1e-8,
/// both taken over the masked samples only. Masked-out entries are normalised with the same
/// statistics (their policy loss is masked anyway).
fn normalize_masked(values: &mut [f32], mask: &[f32]) {
    let count: f64 = mask.iter().map(|&m| f64::from(m)).sum();
    if count < 2.0 {
        return;
    }
    let mean = values.iter().zip(mask).map(|(&v, &m)| f64::from(v) * f64::from(m)).sum::<f64>() / count;
    let var = values.iter().zip(mask).map(|(&v, &m)| f64::from(m) * (f64::from(v) - mean).powi(2)).sum::<f64>()
        / (count - 1.0);
    let std = var.sqrt() + 1e-8;
    for v in values.iter_mut() {
        *v = ((f64::from(*v) - mean) / std) as f32;
    }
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
