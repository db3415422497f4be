//! Properties of the PPO update: stale data is dropped and counted, clearance-interval samples do
//! not move the policy, and the update is deterministic for a seed.

use burn::module::Module;
use learner::bench::{BenchSizes, synthetic_batch};
use learner::config::PpoConfig;
use learner::ppo::PpoLearner;
use policy::config::ModelConfig;
use policy::model::parameter_values;
use policy::rng::Rng;
use policy::rollout::RolloutBatch;

fn small() -> (ModelConfig, PpoConfig, BenchSizes) {
    let model = ModelConfig {
        obs_dim: 6,
        action_count: 3,
        actor_hidden: vec![16],
        critic_hidden: vec![16],
        ..ModelConfig::default()
    };
    let sizes = BenchSizes { rollouts: 3, steps: 20, agents: 4, updates: 1, inference_calls: 1 };
    (model, PpoConfig::default(), sizes)
}

fn with_version(mut batch: RolloutBatch, version: u64) -> RolloutBatch {
    for t in &mut batch.trajectories {
        t.policy_versions.iter_mut().for_each(|v| *v = version);
    }
    batch
}

#[test]
fn stale_samples_are_dropped_and_counted() {
    let (model, ppo, sizes) = small();
    let ppo = PpoConfig { max_policy_lag: 1, ..ppo };
    let mut learner = PpoLearner::new(model.clone(), ppo, 3).expect("valid config");
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(1));
    for _ in 0..3 {
        let version = learner.counters().policy_version;
        learner.update(&with_version(batch.clone(), version)).expect("update");
    }
    assert_eq!(learner.counters().policy_version, 3);
    // Trajectory 0 from version 0 (lag 3: dropped), 1 from version 2 (lag 1: kept), and 2 half
    // from version 1 (lag 2: dropped) and half from version 3 (lag 0: kept).
    let mut mixed = batch.clone();
    mixed.trajectories[0].policy_versions.iter_mut().for_each(|v| *v = 0);
    mixed.trajectories[1].policy_versions.iter_mut().for_each(|v| *v = 2);
    for (t, v) in mixed.trajectories[2].policy_versions.iter_mut().enumerate() {
        *v = if t < 10 { 1 } else { 3 };
    }
    let stats = learner.update(&mixed).expect("update");
    let per_step = sizes.agents;
    assert_eq!(stats.dropped_stale, 20 * per_step + 10 * per_step);
    assert_eq!(stats.samples, 20 * per_step + 10 * per_step);
    assert_eq!(stats.policy_lag_max, 1);
    assert!((stats.policy_lag_mean - 20.0 / 30.0).abs() < 1e-12);
    assert_eq!(stats.policy_version, 4);
}

#[test]
fn clearance_samples_do_not_move_the_policy() {
    let (model, ppo, sizes) = small();
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(2));
    // The same batch with the actions and behaviour log-probs of every masked sample changed.
    let mut altered = batch.clone();
    for t in &mut altered.trajectories {
        for k in 0..t.actions.len() {
            if !t.can_act[k] {
                t.actions[k] = (t.actions[k] + 1) % model.action_count as u32;
                t.behaviour_log_probs[k] -= 0.7;
            }
        }
    }
    assert_ne!(batch, altered);
    let mut a = PpoLearner::new(model.clone(), ppo.clone(), 5).expect("valid config");
    let mut b = PpoLearner::new(model, ppo, 5).expect("valid config");
    let sa = a.update(&batch).expect("update");
    let sb = b.update(&altered).expect("update");
    assert_eq!(parameter_values(a.model()), parameter_values(b.model()));
    assert_eq!(sa, sb);
    assert!(sa.samples_can_act < sa.samples);
}

#[test]
fn the_update_is_deterministic_for_a_seed() {
    let (model, ppo, sizes) = small();
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(4));
    let mut a = PpoLearner::new(model.clone(), ppo.clone(), 9).expect("valid config");
    let mut b = PpoLearner::new(model, ppo, 9).expect("valid config");
    let sa = a.update(&batch).expect("update");
    let sb = b.update(&batch).expect("update");
    assert_eq!(sa, sb);
    assert_eq!(parameter_values(a.model()), parameter_values(b.model()));
    for name in [sa.approx_kl, sa.clip_fraction, sa.entropy, sa.policy_loss, sa.value_loss, sa.grad_norm] {
        assert!(name.is_finite());
    }
}

#[test]
fn global_gradient_clipping_bounds_the_norm_and_reports_the_raw_one() {
    use burn::optim::GradientsParams;
    use burn::prelude::*;
    use policy::grad::clip_global_grad_norm;

    let device = Device::flex().autodiff();
    let model = ModelConfig::default().init(&device, &mut Rng::seed_from_u64(1));
    let obs = Tensor::<2>::ones([5, 79], &device);
    let loss = model.logits(obs).sum().mul_scalar(100.0);
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let (grads, raw) = clip_global_grad_norm(grads, &model, None).expect("clip");
    assert!(raw > 1.0);
    let (grads, again) = clip_global_grad_norm(grads, &model, Some(0.5)).expect("clip");
    assert!((again - raw).abs() < 1e-6 * raw);
    let (_, clipped) = clip_global_grad_norm(grads, &model, None).expect("clip");
    assert!((clipped - 0.5).abs() < 1e-4, "norm after clipping is {clipped}");
}

#[test]
fn reward_scale_is_the_same_as_scaled_rewards() {
    let (model, ppo, sizes) = small();
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(4));
    let scale = 0.25f32;
    let mut scaled = batch.clone();
    for t in &mut scaled.trajectories {
        t.team_rewards.iter_mut().for_each(|r| *r *= scale);
    }
    let with_scale = PpoConfig { reward_scale: f64::from(scale), ..ppo.clone() };
    let mut a = PpoLearner::new(model.clone(), with_scale, 6).expect("valid config");
    let mut b = PpoLearner::new(model.clone(), ppo.clone(), 6).expect("valid config");
    let mut c = PpoLearner::new(model, ppo, 6).expect("valid config");
    a.update(&batch).expect("update");
    b.update(&scaled).expect("update");
    c.update(&batch).expect("update");
    assert_eq!(parameter_values(a.model()), parameter_values(b.model()));
    assert_ne!(parameter_values(a.model()), parameter_values(c.model()), "the scale has an effect");
}

#[test]
fn agent_rewards_replace_the_team_reward_in_each_agents_advantages() {
    let (model, ppo, sizes) = small();
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(5));
    // Every agent's own reward equal to the team reward: the same update as the team reward.
    let mut copied = batch.clone();
    for t in &mut copied.trajectories {
        t.agent_rewards = t.team_rewards.iter().flat_map(|&r| std::iter::repeat_n(r, t.num_agents)).collect();
    }
    // Agent 0 alone carries the reward: another update.
    let mut local = batch.clone();
    for t in &mut local.trajectories {
        let n = t.num_agents;
        t.agent_rewards =
            t.team_rewards.iter().flat_map(|&r| (0..n).map(move |i| if i == 0 { r } else { 0.0 })).collect();
    }
    let run = |b: &RolloutBatch| {
        let mut learner = PpoLearner::new(model.clone(), ppo.clone(), 7).expect("valid config");
        learner.update(b).expect("update");
        parameter_values(learner.model())
    };
    let team = run(&batch);
    assert_eq!(run(&copied), team);
    assert_ne!(run(&local), team, "per-agent rewards reach the advantages");
    // A column of the wrong length is refused with the field's name.
    let mut short = batch.clone();
    short.trajectories[0].agent_rewards = vec![0.0; 3];
    let mut learner = PpoLearner::new(model.clone(), ppo.clone(), 7).expect("valid config");
    let error = learner.update(&short).expect_err("a short agent_rewards is refused").to_string();
    assert!(error.contains("agent_rewards"), "{error}");
}

/// `batch` with the expert's action a rule of the observation (the largest of the first
/// `action_count` features), on every sample; as a demonstration, the actions are the expert's.
fn with_expert(mut batch: RolloutBatch, actions: usize, demonstration: bool) -> RolloutBatch {
    for t in &mut batch.trajectories {
        let d = t.obs_dim;
        t.expert_actions = t
            .observations
            .chunks(d)
            .map(|o| (0..actions).fold(0, |best, k| if o[k] > o[best] { k } else { best }) as u32)
            .collect();
        t.demonstration = demonstration;
        if demonstration {
            t.actions = t.expert_actions.clone();
            t.behaviour_log_probs.iter_mut().for_each(|lp| *lp = 0.0);
        }
    }
    batch
}

#[test]
fn demonstrations_are_cloned_and_held_out_agreement_rises() {
    let (model, ppo, sizes) = small();
    let ppo = PpoConfig { num_minibatches: 4, update_epochs: 8, learning_rate: 3e-3, anneal_lr: false, ..ppo };
    let mut learner = PpoLearner::new(model.clone(), ppo, 9).expect("valid config");
    let mut rng = Rng::seed_from_u64(4);
    let mut agreement = Vec::new();
    for _ in 0..8 {
        // A fresh batch every update: the agreement is measured before the update trains on it.
        let batch = with_expert(synthetic_batch(&model, &sizes, &mut rng), model.action_count, true);
        let version = learner.counters().policy_version;
        let stats = learner.update(&with_version(batch, version)).expect("update");
        assert_eq!(stats.samples_demonstration, stats.samples_can_act);
        assert!(stats.bc_loss.is_finite() && stats.bc_loss > 0.0);
        // Demonstrations never enter the surrogate: no ratio, so no KL and no clipping.
        assert_eq!((stats.approx_kl, stats.clip_fraction, stats.policy_loss), (0.0, 0.0, 0.0));
        agreement.push(stats.expert_agreement.expect("the batch has expert actions"));
    }
    let (first, last) = (agreement[0], *agreement.last().unwrap());
    assert!(first < 0.6, "an untrained policy agrees by chance only: {agreement:?}");
    assert!(last > 0.85, "cloning a simple rule should agree on most fresh decisions: {agreement:?}");
}

#[test]
fn the_cloning_term_on_the_policys_own_samples_follows_its_weight() {
    let (model, ppo, sizes) = small();
    let batch = with_expert(synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(6)), model.action_count, false);
    // Weight 0: expert labels change nothing; the update is plain PPO.
    let mut plain = PpoLearner::new(model.clone(), ppo.clone(), 5).expect("valid config");
    let mut zero = PpoLearner::new(model.clone(), ppo.clone(), 5).expect("valid config");
    let mut unlabelled = batch.clone();
    for t in &mut unlabelled.trajectories {
        t.expert_actions.clear();
    }
    plain.update(&unlabelled).expect("update");
    let stats = zero.update(&batch).expect("update");
    assert_eq!(parameter_values(plain.model()), parameter_values(zero.model()));
    assert_eq!(stats.bc_coef, 0.0);
    // A positive weight moves the policy towards the expert.
    let ppo = PpoConfig { bc_coef: 1.0, bc_decay_from_update: 1, bc_decay_to_update: 2, ..ppo };
    let mut cloning = PpoLearner::new(model, ppo, 5).expect("valid config");
    let stats = cloning.update(&batch).expect("update");
    assert_eq!(stats.bc_coef, 1.0);
    assert!(stats.policy_loss != 0.0, "the policy's own samples stay in the surrogate");
    assert_ne!(parameter_values(plain.model()), parameter_values(cloning.model()));
}

#[test]
fn a_batch_of_demonstrations_takes_the_demonstration_learning_rate() {
    let (model, ppo, sizes) = small();
    let ppo = PpoConfig { demonstration_learning_rate: Some(1e-3), ..ppo };
    let scheduled = ppo.learning_rate_at(0);
    let mut learner = PpoLearner::new(model.clone(), ppo, 5).expect("valid config");
    let demonstration = with_expert(synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(6)), 3, true);
    assert_eq!(learner.update(&demonstration).expect("update").learning_rate, 1e-3);
    let own = with_expert(synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(7)), 3, false);
    let own = with_version(own, learner.counters().policy_version);
    let stats = learner.update(&own).expect("update");
    assert!(
        stats.learning_rate < scheduled && stats.learning_rate > 0.0,
        "the schedule again: {}",
        stats.learning_rate
    );
}

/// Mean KL(p ‖ q) over the observations of `batch`, of two networks' action distributions.
fn mean_kl(
    p: &policy::model::ActorCritic,
    q: &policy::model::ActorCritic,
    batch: &RolloutBatch,
    obs_dim: usize,
) -> f64 {
    use burn::prelude::*;
    use burn::tensor::activation::log_softmax;
    let obs: Vec<f32> = batch.trajectories.iter().flat_map(|t| t.observations.iter().copied()).collect();
    let rows = obs.len() / obs_dim;
    let device = Device::flex();
    let log_probs = |m: &policy::model::ActorCritic| -> Vec<f32> {
        let x = Tensor::<2>::from_data(TensorData::new(obs.clone(), [rows, obs_dim]), &device);
        log_softmax(m.logits(x), 1).into_data().try_into_vec::<f32>().expect("f32 logits")
    };
    let (lp, lq) = (log_probs(p), log_probs(q));
    let kl: f64 = lp.iter().zip(&lq).map(|(&a, &b)| f64::from(a).exp() * f64::from(a - b)).sum();
    kl / rows as f64
}

#[test]
fn the_anchor_holds_the_policy_near_the_weights_it_started_from() {
    let (model, ppo, sizes) = small();
    let ppo = PpoConfig { learning_rate: 3e-3, anneal_lr: false, update_epochs: 8, ..ppo };
    let batch = synthetic_batch(&model, &sizes, &mut Rng::seed_from_u64(8));
    let train = |anchor_coef: f64, measure: bool| {
        let mut learner = PpoLearner::new(model.clone(), PpoConfig { anchor_coef, ..ppo.clone() }, 5).expect("valid");
        if measure {
            learner.anchor_to_current();
        }
        let start = learner.model().valid();
        let mut reported = Vec::new();
        for _ in 0..6 {
            let version = learner.counters().policy_version;
            reported.push(learner.update(&with_version(batch.clone(), version)).expect("update").anchor_kl);
        }
        let drift = mean_kl(&start, &learner.model().valid(), &batch, model.obs_dim);
        (learner, drift, reported)
    };
    let (free_learner, free, reported) = train(0.0, false);
    assert!(reported.iter().all(Option::is_none), "no anchor, no anchor KL: {reported:?}");
    // An anchor with weight 0 (what `--init` sets up) only measures: the same weights as without.
    let (measured, _, measured_kl) = train(0.0, true);
    assert_eq!(parameter_values(measured.model()), parameter_values(free_learner.model()));
    let last = measured_kl[5].expect("a measuring anchor reports its KL");
    assert!((last - free).abs() < 0.5 * free, "the reported KL tracks the drift: {last} vs {free}");
    let (anchored, held, reported) = train(5.0, false);
    let reported: Vec<f64> = reported.into_iter().map(|kl| kl.expect("an anchored update reports its KL")).collect();
    // The first minibatch of the first update starts at the anchor (KL 0); later ones have moved.
    assert!(reported.iter().all(|kl| kl.is_finite() && *kl >= 0.0), "{reported:?}");
    assert!(reported[5] > 0.0, "the policy moves away from the anchor at all: {reported:?}");
    assert!(free > 0.01, "six updates at a high learning rate move a free policy: KL {free}");
    assert!(held < 0.5 * free, "the anchor holds the policy: KL {held} anchored vs {free} free");

    // The anchor survives a checkpoint: the reloaded learner keeps the weights it started from,
    // not its current ones.
    let tmp = tempfile::tempdir().expect("a temporary directory");
    let dir = learner::checkpoint::save(tmp.path(), &anchored, "", "{}").expect("checkpoint");
    let anchored_ppo = PpoConfig { anchor_coef: 5.0, ..ppo };
    let reloaded = learner::checkpoint::load_learner(&dir, model.clone(), anchored_ppo).expect("reload");
    let original = anchored.anchor().expect("anchored");
    assert_eq!(parameter_values(reloaded.anchor().expect("the anchor is reloaded")), parameter_values(original));
    assert_ne!(parameter_values(original), parameter_values(&reloaded.model().valid()));
    let fresh = PpoLearner::new(model, PpoConfig::default(), 5).expect("valid");
    assert_eq!(parameter_values(original), parameter_values(&fresh.model().valid()), "the anchor is the start");
}
