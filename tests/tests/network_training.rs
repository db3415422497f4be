//! One phase-competition policy trained through the real service on networks of different
//! shapes at once, then acting live and evaluated, on real SUMO with real processes: a learner
//! (`configs/network/learner.toml`), and three `actor network train-worker`s, one on RESCO's
//! cologne1 (one light, four phases, 20 movements), one on a hand-built T-junction (three
//! phases) and one on a hand-built five-arm junction, all feeding the one learner. The
//! checkpoint is then evaluated by `actor network evaluate --policy` on a network it never
//! trained on (RESCO's ingolstadt1) and on the T.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::{Child, binary, cluster, hand_built, root};
use proto::v1::live_policy_client::LivePolicyClient;

const TOKEN: &str = "test-token-network";

/// `actor network describe` of `scenario`, written to `dir/<name>.describe.json`.
fn describe(dir: &Path, name: &str, scenario: &[String]) -> std::path::PathBuf {
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "describe"])
        .args(scenario)
        .output()
        .expect("actor network describe runs");
    assert!(out.status.success(), "describe: {}", String::from_utf8_lossy(&out.stderr));
    let path = dir.join(format!("{name}.describe.json"));
    std::fs::write(&path, &out.stdout).expect("written");
    path
}

fn start_learner(dir: &Path, descriptions: &[std::path::PathBuf]) -> (Child, String) {
    let config = dir.join("learner.toml");
    let base = std::fs::read_to_string(root().join("configs/network/learner.toml")).expect("the network config");
    std::fs::write(
        &config,
        format!("{base}\n[service]\nrollouts_per_update = 3\nqueue_episodes = 3\ncheckpoint_every = 1\n"),
    )
    .expect("config written");
    let mut command = Command::new(binary("learner"));
    command
        .args(["serve-train", "--listen", "127.0.0.1:0", "--config"])
        .arg(&config)
        .arg("--checkpoint-dir")
        .arg(dir.join("checkpoints"))
        .env("LEARNER_TOKEN", TOKEN);
    for path in descriptions {
        command.arg("--describe").arg(path);
    }
    let mut learner = Child::spawn(command);
    let addr = learner.wait_address("listening");
    (learner, format!("http://{addr}"))
}

fn start_actor(url: &str, name: &str, seed: u64, scenario: &[String]) -> (Child, u64) {
    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .args(["network", "train-worker"])
        .args(scenario)
        .args(["--learner", url, "--actor-id", name, "--seed", &seed.to_string(), "--expert"])
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    let run_id = actor.wait_started();
    (actor, run_id)
}

fn files(dir: &Path, name: &str) -> Vec<String> {
    let path = |ext: &str| dir.join(format!("{name}.{ext}")).display().to_string();
    ["--net", &path("net.xml"), "--routes", &path("rou.xml"), "--begin", "0", "--end", "900"].map(String::from).to_vec()
}

/// `actor network evaluate --policy` on `scenario` (and `more` options); its one record.
fn evaluate(policy: &Path, scenario: &[String], more: &[&str]) -> serde_json::Value {
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "evaluate", "--policy"])
        .arg(policy)
        .args(scenario)
        .args(more)
        .args(["--seeds", "1"])
        .output()
        .expect("actor network evaluate runs");
    assert!(out.status.success(), "evaluate: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().next().expect("one record")).expect("a JSON record")
}

#[test]
fn one_phase_competition_policy_trains_on_a_resco_city_a_t_and_a_five_arm_junction_then_acts_and_is_evaluated() {
    let started = Instant::now();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let tee = hand_built(&dir, "tee", &[180.0, 0.0, 270.0], "incoming");
    assert_eq!(tee.green_phases[0].len(), 3);
    let five = hand_built(&dir, "five", &[90.0, 162.0, 234.0, 306.0, 18.0], "opposites");
    assert!(five.green_phases[0].len() >= 4);

    let cologne = ["--resco", "cologne1", "--end", "26100"].map(String::from).to_vec();
    let descriptions = [
        describe(&dir, "cologne1", &cologne),
        describe(&dir, "tee", &files(&dir, "tee")),
        describe(&dir, "five", &files(&dir, "five")),
    ];
    let (mut learner, url) = start_learner(&dir, &descriptions);
    let (mut a, run_a) = start_actor(&url, "cologne1", 1, &cologne);
    let (mut b, run_b) = start_actor(&url, "tee", 2, &files(&dir, "tee"));
    let (mut c, run_c) = start_actor(&url, "five", 3, &files(&dir, "five"));

    // Three versions trained on batches that hold episodes of all three networks.
    let s = cluster::wait_status(&url, Duration::from_secs(240), "3 versions from the three networks", |s| {
        let runs: std::collections::HashSet<u64> =
            s.recent_batches.iter().flat_map(|b| b.episodes.iter().map(|e| e.run_id)).collect();
        s.policy_version >= 3 && [run_a, run_b, run_c].iter().all(|r| runs.contains(r))
    })
    .unwrap_or_else(|e| panic!("{e}; learner: {:?}", learner.drain()));
    assert_eq!(s.chunks_rejected, 0, "{s:?}");
    // Each actor's episode line names its scenario and counts one step per 10 s decision.
    for (actor, scenario, steps) in [(&mut a, "cologne1", 90), (&mut b, "tee", 90), (&mut c, "five", 90)] {
        let line = actor
            .wait_for_line("\"episode\"", Duration::from_secs(60))
            .unwrap_or_else(|| panic!("{scenario}: no episode line: {:?}", actor.seen));
        let v: serde_json::Value = serde_json::from_str(&line).expect("JSON");
        assert_eq!(v["scenario"], scenario, "{line}");
        assert_eq!(v["steps"], steps, "{line}");
        assert!(v["team_reward_sum"].as_f64().is_some_and(f64::is_finite), "{line}");
        // The training episode's RESCO delay (the benchmark's learning curve), over every
        // vehicle of the window's routes.
        assert!(v["delay_s"].as_f64().is_some_and(|d| d.is_finite() && d >= 0.0), "{line}");
        assert!(v["vehicles"].as_u64().is_some_and(|n| n > 0), "{line}");
    }

    // The live policy answers on the layout's length, never with a padded phase: a light with
    // two valid phases gets probability only on them.
    let layout = policy::layout::Layout { movements: 40, phases: 8 };
    let mut observation = vec![0.0f32; layout.obs_dim()];
    for m in 0..2 {
        observation[layout.movement(m)] = 1.0;
        observation[layout.movement(m) + 1] = 0.5 * (m + 1) as f32;
    }
    for p in 0..2 {
        observation[layout.phase(p)] = 1.0;
        observation[layout.phase(p) + policy::layout::PHASE_FEATURES + p] = 1.0;
    }
    let (reply, description) = integration_tests::runtime().block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let mut client = LivePolicyClient::new(channel);
        let reply = client.act(proto::v1::ActRequest { observations: observation }).await;
        (reply, client.describe(proto::v1::DescribeRequest {}).await)
    });
    let reply = reply.expect("Act answers").into_inner();
    // What a client that never built the actor learns from Describe: the length, every
    // feature's name, and each light's phases with the net's phase indices.
    let description = description.expect("Describe answers").into_inner();
    assert_eq!(description.architecture, "phase-competition");
    assert_eq!(
        (description.obs_dim as usize, description.action_count, description.movements),
        (layout.obs_dim(), 8, 40)
    );
    assert_eq!(description.feature_names.len(), layout.obs_dim());
    assert_eq!(description.feature_names[1], "m0.queue");
    let names: Vec<&str> = description.scenarios.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["cologne1", "tee", "five"]);
    let cologne_light = &description.scenarios[0].lights[0];
    assert_eq!(cologne_light.phases.len(), 4, "{cologne_light:?}");
    assert!(cologne_light.phases.iter().all(|p| p.net_phase_index >= 0 && !p.state.is_empty()));
    assert_eq!(description.scenarios[1].lights[0].phases.len(), 3, "the T's three phases");
    assert_eq!(description.scenarios[1].lights[0].movements.len(), 9);
    assert_eq!(reply.probabilities.len(), 8);
    assert!(reply.phases[0] < 2, "{reply:?}");
    let valid: f32 = reply.probabilities[..2].iter().sum();
    assert!((valid - 1.0).abs() < 1e-5 && reply.probabilities[2..].iter().all(|&p| p == 0.0), "{reply:?}");

    for actor in [&mut a, &mut b, &mut c] {
        actor.signal(libc::SIGTERM);
        let exit = actor.wait_exit(Duration::from_secs(30)).expect("the actor stops on SIGTERM");
        assert!(exit.success(), "actor exit: {exit:?}");
    }
    learner.signal(libc::SIGTERM);
    let exit = learner.wait_exit(Duration::from_secs(30)).expect("the learner stops on SIGTERM");
    assert!(exit.success(), "learner exit: {exit:?}");

    // The one checkpoint runs a network it never trained on, and the T it did.
    let checkpoints = dir.join("checkpoints");
    let unseen = evaluate(&checkpoints, &["--resco", "ingolstadt1", "--end", "58500"].map(String::from), &[]);
    assert_eq!(unseen["controller"], "marl", "{unseen}");
    assert_eq!(unseen["scenario"], "ingolstadt1", "{unseen}");
    assert!(unseen["trips"].as_u64().is_some_and(|t| t > 50), "{unseen}");
    assert!(unseen["delay_s"].as_f64().is_some_and(|d| d.is_finite() && d > 0.0), "{unseen}");
    let t = evaluate(&checkpoints, &files(&dir, "tee"), &[]);
    assert!(t["trips"].as_u64().is_some_and(|t| t > 50), "{t}");
    // Drawing each phase from the policy instead of taking its most probable one: a record of
    // its own name; and `--sample` without a policy is refused by name.
    let sampled = evaluate(&checkpoints, &files(&dir, "tee"), &["--sample"]);
    assert_eq!(sampled["controller"], "marl-sampled", "{sampled}");
    assert!(sampled["trips"].as_u64().is_some_and(|t| t > 50), "{sampled}");
    let refused = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "evaluate", "--controller", "max-pressure", "--sample"])
        .args(files(&dir, "tee"))
        .output()
        .expect("actor runs");
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("--sample") && stderr.contains("--policy"), "{stderr}");
    eprintln!("one_phase_competition_policy_trains…: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_grid_policy_or_a_layout_too_small_for_a_light_is_refused_by_name() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let tee = hand_built(dir.path(), "tee", &[180.0, 0.0, 270.0], "incoming");
    let install = actor::install::SumoInstall::locate(None).expect("SUMO");
    let world = actor::netenv::NetWorld::new(
        "tee",
        tee,
        install,
        integration_tests::config().sumo,
        integration_tests::config().signal,
        10,
        -1,
    )
    .expect("a world");
    let smallest = actor::netenv::smallest_layout(&world);
    assert_eq!((smallest.movements, smallest.phases), (9, 3));
    actor::netenv::check_layout(&world, smallest).expect("the smallest layout fits");
    let e = actor::netenv::check_layout(&world, policy::layout::Layout { movements: 8, phases: 8 }).unwrap_err();
    let message = e.to_string();
    assert!(message.contains("light C of tee has 9 movements") && message.contains("model.movements"), "{message}");

    // The grid's MLP on a scenario from files: refused with what to set.
    let grid_policy =
        learner::ppo::PpoLearner::new(policy::config::ModelConfig::default(), learner::config::PpoConfig::default(), 1)
            .expect("the grid's learner")
            .policy();
    let e = actor::worker::net_episode::policy_layout(&world, &grid_policy).unwrap_err().to_string();
    assert!(e.contains("phase-competition"), "{e}");
}
