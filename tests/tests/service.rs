//! The actor–learner service on loopback: real `learner` and `actor` processes on real SUMO,
//! and an in-process learner for the refusal paths.
//!
//! The process tests need the release binaries: `cargo build --release -p actor -p learner`
//! (`make test` builds them as part of `cargo test --release --workspace`). They run one at a
//! time (each starts a learner and two SUMO actors on a 2-core machine).

use std::collections::HashSet;
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{Child, binary, cluster, root};
use plumbing::auth::{Token, client_interceptor};
use plumbing::convert::{Chunk, ChunkHeader, chunk_to_wire};
use policy::rollout::{FinalObservation, Trajectory};
use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;
use proto::v1::trainer_client::TrainerClient;
use tonic::Code;

const TOKEN: &str = "test-token-6";
/// The process tests share the two cores: one at a time.
static PROCESSES: Mutex<()> = Mutex::new(());

/// A learner that updates after every `rollouts` complete episodes, with a short queue; `extra`
/// arguments follow (`--resume`, `--listen`).
fn start_learner_with(dir: &Path, rollouts: usize, checkpoint_every: u64, extra: &[&str]) -> (Child, String) {
    let config = dir.join("learner.toml");
    std::fs::write(
        &config,
        format!(
            "[service]\nrollouts_per_update = {rollouts}\nqueue_episodes = 2\ncheckpoint_every = {checkpoint_every}\n"
        ),
    )
    .expect("config written");
    let mut command = Command::new(binary("learner"));
    command.args(["serve-train", "--config"]).arg(&config).arg("--checkpoint-dir").arg(dir.join("checkpoints"));
    if !extra.contains(&"--listen") {
        command.args(["--listen", "127.0.0.1:0"]);
    }
    command.args(extra).env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    let addr = learner.wait_address("listening");
    (learner, format!("http://{addr}"))
}

fn start_learner(dir: &Path, rollouts: usize) -> (Child, String) {
    start_learner_with(dir, rollouts, 0, &[])
}

/// An actor process on the default (libsumo when built) backend; returns it and its run id.
fn start_actor(url: &str, name: &str, seed: u64, horizon: usize, chunk_steps: usize) -> (Child, u64) {
    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .arg("--config")
        .arg(root().join("configs/actor.toml"))
        .args(["train-worker", "--learner", url, "--actor-id", name])
        .args([
            "--seed",
            &seed.to_string(),
            "--horizon",
            &horizon.to_string(),
            "--chunk-steps",
            &chunk_steps.to_string(),
        ])
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    let run_id = actor.wait_started();
    (actor, run_id)
}

/// The learner's status (`integration_tests::cluster::status`); a learner that does not answer fails.
fn status(url: &str) -> v1::LearnerStatus {
    cluster::status(url).unwrap_or_else(|e| panic!("{e}"))
}

/// Polls the status until `done` holds, failing after `timeout`.
fn wait_status(
    url: &str,
    timeout: Duration,
    what: &str,
    done: impl Fn(&v1::LearnerStatus) -> bool,
) -> v1::LearnerStatus {
    cluster::wait_status(url, timeout, what, done).unwrap_or_else(|e| panic!("{e}"))
}

fn runs_in_batches(s: &v1::LearnerStatus) -> HashSet<u64> {
    s.recent_batches.iter().flat_map(|b| b.episodes.iter().map(|e| e.run_id)).collect()
}

/// The newest policy version an actor reported swapping in.
fn newest_version(actor: &mut Child) -> Option<u64> {
    actor
        .drain()
        .iter()
        .filter_map(|l| match plumbing::events::Event::parse(l) {
            Some(plumbing::events::Event::Policy(p)) => Some(p.version),
            _ => None,
        })
        .max()
}

#[test]
fn two_actors_and_a_learner_train_three_policy_versions() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (mut learner, url) = start_learner(&dir, 2);
    let (mut a, run_a) = start_actor(&url, "actor-a", 1, 120, 50);
    let (mut b, run_b) = start_actor(&url, "actor-b", 2, 120, 50);
    assert_ne!(run_a, run_b);

    let s = wait_status(&url, Duration::from_secs(120), "3 versions with data from both actors", |s| {
        let runs = runs_in_batches(s);
        s.policy_version >= 3 && runs.contains(&run_a) && runs.contains(&run_b)
    });
    assert!(s.chunks_accepted >= 6 && s.chunks_rejected == 0, "{s:?}");
    // Both actors swapped in newer versions than the initial one.
    let deadline = Instant::now() + Duration::from_secs(30);
    while [&mut a, &mut b].into_iter().any(|x| newest_version(x).unwrap_or(0) < 2) {
        assert!(Instant::now() < deadline, "an actor did not pick up version 2: {:?} / {:?}", a.seen, b.seen);
        std::thread::sleep(Duration::from_millis(100));
    }

    // A clean stop writes the final checkpoint.
    learner.signal(libc::SIGTERM);
    let exit = learner.wait_exit(Duration::from_secs(30)).expect("the learner stops on SIGTERM");
    assert!(exit.success(), "learner exit: {exit:?}");
    assert!(learner.drain().iter().any(|l| l.contains("\"checkpoint\"")), "{:?}", learner.seen);
    assert!(dir.join("checkpoints/LATEST").is_file());
    for actor in [&mut a, &mut b] {
        actor.signal(libc::SIGTERM);
        let exit = actor.wait_exit(Duration::from_secs(20)).expect("the actor stops on SIGTERM");
        assert!(exit.success(), "actor exit: {exit:?}");
        assert!(actor.drain().iter().any(|l| l.contains("\"stopped\"")));
    }
    eprintln!("two_actors_and_a_learner_train_three_policy_versions: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_killed_actor_loses_only_its_partial_episode_and_the_rest_goes_on() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (mut learner, url) = start_learner(&dir, 2);
    // A's episodes are long (1 200 steps, about a second), so the kill lands inside one.
    let (mut a, run_a) = start_actor(&url, "actor-a", 3, 1200, 50);
    let (_b, run_b) = start_actor(&url, "actor-b", 4, 300, 50);

    // Kill actor A with SIGKILL while the learner holds part of one of its episodes, with at
    // least 600 of its steps still to come (a kill just after the status read must not find A
    // between two episodes).
    wait_status(&url, Duration::from_secs(120), "actor A mid-episode after an update", |s| {
        s.policy_version >= 1 && s.runs.iter().any(|r| r.run_id == run_a && (1..=600).contains(&r.pending_steps))
    });
    a.child.kill().expect("SIGKILL");
    a.child.wait().expect("reaped");

    let s = wait_status(&url, Duration::from_secs(30), "A's stream to close", |s| {
        s.runs.iter().any(|r| r.run_id == run_a && !r.connected)
    });
    let lost: Vec<u64> = s.discarded_partials.iter().filter(|e| e.run_id == run_a).map(|e| e.episode_id).collect();
    assert!(!lost.is_empty(), "A's partial episode was discarded: {s:?}");
    let version = s.policy_version;

    // The learner and actor B go on; no batch ever holds A's lost episode.
    let s = wait_status(&url, Duration::from_secs(120), "2 more versions from actor B", |s| {
        s.policy_version >= version + 2
    });
    assert!(learner.child.try_wait().expect("try_wait").is_none(), "the learner still runs");
    for batch in &s.recent_batches {
        for e in &batch.episodes {
            assert!(!(e.run_id == run_a && lost.contains(&e.episode_id)), "lost episode {e:?} in a batch");
        }
    }
    let after: Vec<_> = s.recent_batches.iter().filter(|b| b.policy_version > version).collect();
    assert!(after.iter().any(|b| b.episodes.iter().any(|e| e.run_id == run_b)), "B's episodes train after the kill");

    // A restarted actor joins as a new run.
    let (_a2, run_a2) = start_actor(&url, "actor-a", 3, 300, 50);
    assert_ne!(run_a2, run_a, "a restart draws a new run id");
    wait_status(&url, Duration::from_secs(60), "the restarted actor's episodes", |s| {
        s.runs.iter().any(|r| r.run_id == run_a2 && r.episodes >= 1)
    });
    eprintln!("a_killed_actor_loses_only_its_partial_episode: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_the_actors_reconnect() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (mut learner, url) = start_learner_with(&dir, 2, 1, &[]);
    let (_a, run_a) = start_actor(&url, "actor-a", 5, 120, 50);
    let (_b, run_b) = start_actor(&url, "actor-b", 6, 120, 50);
    wait_status(&url, Duration::from_secs(120), "2 versions", |s| s.policy_version >= 2);

    learner.child.kill().expect("SIGKILL");
    learner.child.wait().expect("reaped");
    let latest = std::fs::read_to_string(dir.join("checkpoints/LATEST")).expect("a checkpoint exists");
    let saved: u64 = latest.trim().trim_start_matches("update-").parse().expect("update-NNNNNNNN");
    assert!(saved >= 1, "checkpointed after each update: {latest}");

    // The same address, resumed: the actors find it again on their own, with their run ids.
    let addr = url.trim_start_matches("http://").to_owned();
    let checkpoints = dir.join("checkpoints");
    let resume = checkpoints.to_str().expect("a UTF-8 path");
    let (_learner, url2) = start_learner_with(&dir, 2, 1, &["--resume", resume, "--listen", &addr]);
    let first = status(&url2);
    assert!(first.policy_version >= saved, "resumed at version {} < checkpoint {saved}", first.policy_version);
    let s = wait_status(&url2, Duration::from_secs(60), "2 more versions from both reconnected actors", |s| {
        let runs = runs_in_batches(s);
        s.policy_version >= saved + 2 && runs.contains(&run_a) && runs.contains(&run_b)
    });
    assert!(s.recent_batches.iter().all(|b| b.policy_version > saved), "the new learner's batches continue the count");
    eprintln!("a_killed_learner_resumes_from_its_checkpoint: {:.1} s", started.elapsed().as_secs_f64());
}

/// A complete one-chunk episode of `steps` steps and 9 agents.
fn episode_chunk(steps: usize) -> Chunk {
    let (n, d) = (9, 79);
    let mut t = Trajectory::new(n, d);
    t.observations = vec![0.5; steps * n * d];
    t.actions = vec![2; steps * n];
    t.behaviour_log_probs = vec![-2.0; steps * n];
    t.values = vec![0.0; steps * n];
    t.team_rewards = vec![1.0; steps];
    t.terminated = vec![false; steps];
    t.truncated = (0..steps).map(|s| s + 1 == steps).collect();
    t.can_act = vec![true; steps * n];
    t.policy_versions = vec![0; steps];
    t.final_observations = vec![FinalObservation { step: steps - 1, observations: vec![0.5; n * d] }];
    Chunk {
        header: ChunkHeader { actor_id: "test".into(), run_id: 42, last_in_episode: true, ..Default::default() },
        trajectory: t,
    }
}

#[test]
fn unauthenticated_malformed_and_bad_act_requests_are_refused() {
    use learner::service::config::{ServeTrainConfig, ServiceConfig};
    use learner::service::{Endpoints, Mode, serve};
    use plumbing::shm::TransportChoice;
    let started = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let config = ServeTrainConfig {
            service: ServiceConfig { rollouts_per_update: 1, checkpoint_every: 0, ..ServiceConfig::default() },
            ..ServeTrainConfig::default()
        };
        let ppo_learner = learner::ppo::PpoLearner::new(config.model.clone(), config.ppo.clone(), 1).expect("learner");
        let token = Token::new(TOKEN).expect("token");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let mode = Mode::Train {
            learner: Box::new(ppo_learner),
            checkpoint_dir: None,
            ingest_only: false,
            until_version: None,
            tensorboard: None,
        };
        let endpoints = Endpoints {
            token: token.clone(),
            transport: TransportChoice::Grpc,
            tls: Default::default(),
            metrics: None,
            descriptions: Vec::new(),
        };
        let server = tokio::spawn(serve(listener, config, mode, endpoints, None, async {
            let _ = stopped.await;
        }));
        let channel = tonic::transport::Endpoint::from_shared(url).expect("url").connect().await.expect("connect");

        // Health and the two services are registered.
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let reply = health
            .check(tonic_health::pb::HealthCheckRequest { service: "traffic.v1.Trainer".into() })
            .await
            .expect("health check");
        assert_eq!(reply.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

        // No token, or a wrong one: UNAUTHENTICATED.
        let chunk = chunk_to_wire(&episode_chunk(20));
        let mut anonymous = TrainerClient::new(channel.clone());
        let err = anonymous.push_trajectories(tonic::codegen::tokio_stream::iter(vec![chunk.clone()])).await;
        assert_eq!(err.expect_err("no token").code(), Code::Unauthenticated);
        let mut wrong =
            TrainerClient::with_interceptor(channel.clone(), client_interceptor(Token::new("nope").expect("t")));
        let err = wrong.push_trajectories(tonic::codegen::tokio_stream::iter(vec![chunk.clone()])).await;
        assert_eq!(err.expect_err("wrong token").code(), Code::Unauthenticated);

        // A chunk with a short observation array: INVALID_ARGUMENT naming the field.
        let mut client = TrainerClient::with_interceptor(channel.clone(), client_interceptor(token));
        let mut bad = chunk.clone();
        // One float short (4 bytes of little-endian f32).
        bad.observations.truncate(bad.observations.len() - 4);
        let err = client.push_trajectories(tonic::codegen::tokio_stream::iter(vec![bad])).await.expect_err("malformed");
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains("observations"), "{}", err.message());
        let mut policy = LivePolicyClient::new(channel.clone());
        let s = policy.get_status(v1::StatusRequest {}).await.expect("status").into_inner();
        assert_eq!((s.chunks_rejected, s.chunks_accepted, s.episodes_received, s.updates), (1, 0, 0, 0));

        // The same chunk, well formed, is one rollout: an update follows (rollouts_per_update = 1).
        let summary = client.push_trajectories(tonic::codegen::tokio_stream::iter(vec![chunk])).await.expect("valid");
        assert_eq!(summary.into_inner().episodes, 1);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let s = policy.get_status(v1::StatusRequest {}).await.expect("status").into_inner();
            if s.policy_version == 1 {
                assert_eq!(s.recent_batches.len(), 1);
                assert_eq!(s.recent_batches[0].episodes.len(), 1, "only the valid chunk's episode trained");
                break;
            }
            assert!(Instant::now() < deadline, "no update: {s:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }

        // Act: wrong length, NaN, infinity and nothing are INVALID_ARGUMENT naming the problem.
        let act = |observations: Vec<f32>| {
            let mut policy = policy.clone();
            async move { policy.act(v1::ActRequest { observations }).await }
        };
        let err = act(vec![0.5; 80]).await.expect_err("length");
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains("not a multiple of the observation length 79"), "{}", err.message());
        let mut nan = vec![0.5; 158];
        nan[79 + 3] = f32::NAN;
        let err = act(nan).await.expect_err("NaN");
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains("observation 1, feature 3 is NaN"), "{}", err.message());
        let mut inf = vec![0.5; 79];
        inf[0] = f32::INFINITY;
        assert_eq!(act(inf).await.expect_err("inf").code(), Code::InvalidArgument);
        assert_eq!(act(Vec::new()).await.expect_err("empty").code(), Code::InvalidArgument);
        let reply = act(vec![0.5; 158]).await.expect("two observations").into_inner();
        assert_eq!(reply.phases.len(), 2);
        assert_eq!(reply.probabilities.len(), 16);
        assert_eq!(reply.policy_version, 1);
        let sum: f32 = reply.probabilities[..8].iter().sum();
        assert!((sum - 1.0).abs() < 1e-4, "probabilities sum to 1: {sum}");

        stop.send(()).expect("the server is running");
        server.await.expect("server task").expect("clean shutdown");
    });
    eprintln!("unauthenticated_malformed_and_bad_act_requests_are_refused: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_learner_told_until_version_2_trains_two_updates_and_drops_the_episodes_after_them() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (mut learner, url) = start_learner_with(&dir, 1, 0, &["--until-version", "2"]);
    let (mut actor, _) = start_actor(&url, "actor-a", 1, 60, 30);

    // Version 2, then four more episodes' chunks accepted while the version stays at 2.
    let at_target = wait_status(&url, Duration::from_secs(120), "version 2", |s| s.policy_version >= 2);
    let s = wait_status(&url, Duration::from_secs(120), "8 more chunks after version 2", |s| {
        s.chunks_accepted >= at_target.chunks_accepted + 8
    });
    assert_eq!(s.policy_version, 2, "{s:?}");

    learner.signal(libc::SIGTERM);
    let exit = learner.wait_exit(Duration::from_secs(30)).expect("the learner stops on SIGTERM");
    assert!(exit.success(), "learner exit: {exit:?}");
    let lines = learner.drain().to_vec();
    let updates: Vec<u64> = lines
        .iter()
        .filter_map(|l| match plumbing::events::Event::parse(l) {
            Some(plumbing::events::Event::Update(u)) => Some(u.stats.policy_version),
            _ => None,
        })
        .collect();
    assert_eq!(updates, [1, 2], "{:?}", learner.seen);
    let checkpoints: Vec<Option<u64>> = lines
        .iter()
        .filter_map(|l| match plumbing::events::Event::parse(l) {
            Some(plumbing::events::Event::Checkpoint(c)) => Some(c.policy_version),
            _ => None,
        })
        .collect();
    assert_eq!(checkpoints.last(), Some(&Some(2)), "the final checkpoint holds version 2: {:?}", learner.seen);
    actor.signal(libc::SIGTERM);
    actor.wait_exit(Duration::from_secs(20)).expect("the actor stops on SIGTERM");
}
