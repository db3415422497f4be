//! A checkpoint the trainer writes loads for acting through `policy::checkpoint::load_policy`,
//! which reads only the model's config and weights: renaming a PPO field in the checkpoint's
//! `config.toml` (as a later trainer version might) breaks the trainer's full config, not the
//! policy.

use learner::checkpoint;
use learner::config::PpoConfig;
use learner::ppo::PpoLearner;
use learner::service::config::ServeTrainConfig;
use policy::checkpoint::load_policy;
use policy::config::ModelConfig;
use policy::inference::ActionMode;
use policy::model::parameter_fingerprint;
use policy::rng::Rng;

#[test]
fn an_old_checkpoint_loads_as_a_policy_after_a_trainer_field_is_renamed() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let model = ModelConfig { obs_dim: 86, action_count: 9, ..ModelConfig::default() };
    let config = ServeTrainConfig { model: model.clone(), ppo: PpoConfig::default(), ..ServeTrainConfig::default() };
    let learner = PpoLearner::new(model.clone(), config.ppo.clone(), 11).expect("a learner");
    let config_toml = toml::to_string(&config).expect("the config serialises");
    assert!(config_toml.contains("clip_coef"), "{config_toml}");
    let saved = checkpoint::save(dir.path(), &learner, &config_toml, "{}").expect("the checkpoint is written");

    // A later trainer renames `ppo.clip_coef` and adds a service field.
    let renamed = config_toml.replace("clip_coef", "clip_epsilon").replace("[service]", "[service]\nnew_knob = 3");
    std::fs::write(saved.join("config.toml"), &renamed).expect("config.toml is rewritten");
    let full = learner::service::run::load_checkpoint_policy(dir.path());
    let refused = full.expect_err("the trainer's config refuses the renamed field").to_string();
    assert!(refused.contains("clip_epsilon") || refused.contains("new_knob"), "{refused}");

    let policy = load_policy(dir.path()).expect("the policy loads from the root (LATEST)");
    assert_eq!(policy.config(), &model);
    assert_eq!(policy.version(), learner.counters().policy_version);
    assert_eq!(parameter_fingerprint(policy.model()), parameter_fingerprint(&learner.policy().model().clone()));
    let same_dir = load_policy(&saved).expect("the policy loads from the checkpoint directory");
    assert_eq!(parameter_fingerprint(same_dir.model()), parameter_fingerprint(policy.model()));

    // It acts as the trainer's own policy does.
    let observations: Vec<f32> = (0..9 * 86).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let mine = policy.act(&observations, 9, ActionMode::Deterministic, &mut Rng::seed_from_u64(1)).expect("acts");
    let theirs =
        learner.policy().act(&observations, 9, ActionMode::Deterministic, &mut Rng::seed_from_u64(1)).expect("acts");
    assert_eq!(mine, theirs);
}

#[test]
fn a_checkpoint_without_weights_or_with_a_bad_model_table_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let model = ModelConfig::default();
    let learner = PpoLearner::new(model, PpoConfig::default(), 3).expect("a learner");
    let config_toml = toml::to_string(&ServeTrainConfig::default()).expect("the config serialises");
    let saved = checkpoint::save(dir.path(), &learner, &config_toml, "{}").expect("the checkpoint is written");

    std::fs::write(saved.join("config.toml"), "[model]\nobs_dimension = 79\n").expect("rewritten");
    let error = load_policy(&saved).expect_err("an unknown model field is refused").to_string();
    assert!(error.contains("config.toml") && error.contains("obs_dimension"), "{error}");

    std::fs::write(saved.join("config.toml"), &config_toml).expect("rewritten");
    std::fs::remove_file(saved.join("model.bpk")).expect("the weights are removed");
    let error = load_policy(&saved).expect_err("missing weights are an error").to_string();
    assert!(error.contains("model.bpk"), "{error}");
}

#[test]
fn a_blended_policy_checkpoint_loads_for_acting_and_is_refused_for_training() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let model = ModelConfig::default();
    let config = ServeTrainConfig { model: model.clone(), ppo: PpoConfig::default(), ..ServeTrainConfig::default() };
    let config_toml = toml::to_string(&config).expect("the config serialises");
    let base = PpoLearner::new(model.clone(), config.ppo.clone(), 1).expect("a learner").policy();
    let tuned = PpoLearner::new(model.clone(), config.ppo.clone(), 2).expect("a learner").policy();
    let blended = policy::model::blend(base.model(), tuned.model(), 0.25).expect("same shapes");
    let blended = policy::inference::Policy::new(blended, model.clone(), 7);
    let notes = serde_json::json!({ "blend": 0.25 });
    let root = dir.path().join("blend");
    let saved = policy::checkpoint::save_policy(&root, "blend", &blended, &config_toml, &notes).expect("written");
    assert!(saved.join("provenance.json").is_file());

    let loaded = load_policy(&root).expect("the blend loads from its root (LATEST)");
    assert_eq!(loaded.version(), 7);
    assert_eq!(loaded.config(), &model);
    let (a, b, got) = (
        policy::model::parameter_values(base.model()),
        policy::model::parameter_values(tuned.model()),
        policy::model::parameter_values(loaded.model()),
    );
    for ((x, y), z) in a.iter().flatten().zip(b.iter().flatten()).zip(got.iter().flatten()) {
        assert_eq!(*z, x + 0.25 * (y - x));
    }
    // It holds no optimizer state: a training resume from it is an error that names a file.
    let refused = checkpoint::load_learner(&saved, model, PpoConfig::default()).err().expect("refused").to_string();
    assert!(refused.contains("learner.json") || refused.contains("optimizer.bpk"), "{refused}");
}
