//! The scheduler on loopback with real processes: a `scheduler` in training mode fed by two real
//! `actor train-worker --frozen-policy` processes on real SUMO, then frozen mode serving the
//! estimator it wrote (health and metrics included), the refusal paths, an actor that retries
//! until the scheduler is up, and a `kill -9` of an actor with an open decision; then a
//! `kill -9` of a training scheduler, which the actors run through and which resumes from its
//! checkpoint.
//!
//! Needs the release binaries: `cargo build --release -p actor -p learner -p scheduler`
//! (`make test` builds them as part of `cargo test --release --workspace`). The tests run one
//! at a time (two SUMO actors on a 2-core machine).

use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{Child, binary, cluster, poll_until, root, runtime, sample, scrape};
use plumbing::auth::{Token, client_interceptor};
use proto::v1;
use proto::v1::scheduler_client::SchedulerClient;
use tonic::Code;

const TOKEN: &str = "test-token-7";
/// The process tests share the two cores: one at a time.
static PROCESSES: Mutex<()> = Mutex::new(());

/// The address a child printed in its `listening` line.
fn listening(child: &mut Child, what: &str) -> String {
    eprintln!("waiting for the {what} to listen");
    format!("http://{}", child.wait_address("listening"))
}

/// A freshly initialised policy checkpoint: a learner started and stopped at once writes
/// `update-00000000` on SIGTERM.
fn initial_policy(dir: &Path) -> std::path::PathBuf {
    let root_dir = dir.join("policy");
    let mut command = Command::new(binary("learner"));
    command
        .args(["serve-train", "--listen", "127.0.0.1:0", "--checkpoint-dir"])
        .arg(&root_dir)
        .env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    listening(&mut learner, "the learner");
    learner.signal(libc::SIGTERM);
    let exit = learner.wait_exit(Duration::from_secs(30)).expect("the learner stops");
    assert!(exit.success(), "{exit:?}");
    assert!(root_dir.join("LATEST").is_file(), "the initial policy checkpoint");
    root_dir
}

fn start_scheduler(args: &[&str]) -> (Child, String) {
    start_scheduler_on("127.0.0.1:0", args)
}

fn start_scheduler_on(listen: &str, args: &[&str]) -> (Child, String) {
    let mut command = Command::new(binary("scheduler"));
    command.args(["serve", "--listen", listen]).args(args).env("LEARNER_TOKEN", TOKEN);
    let mut scheduler = Child::spawn(command);
    let url = listening(&mut scheduler, "the scheduler");
    (scheduler, url)
}

/// An actor with a frozen policy asking `scheduler` for its demand, 60 s windows.
fn start_actor(scheduler: &str, policy: &Path, name: &str, seed: u64, horizon: usize) -> Child {
    start_actor_with(scheduler, policy, name, seed, horizon, &[])
}

fn start_actor_with(scheduler: &str, policy: &Path, name: &str, seed: u64, horizon: usize, extra: &[&str]) -> Child {
    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .arg("--config")
        .arg(root().join("configs/actor.toml"))
        .args(["train-worker", "--scheduler", scheduler, "--actor-id", name, "--frozen-policy"])
        .arg(policy)
        .args(["--window-s", "60", "--warmup-s", "30", "--horizon", &horizon.to_string()])
        .args(["--chunk-steps", "60", "--seed", &seed.to_string()])
        .args(extra)
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    actor.wait_for_line("\"started\"", Duration::from_secs(60)).expect("the actor starts");
    actor
}

/// Stops `actor` with SIGTERM, checks it exits cleanly, and returns its stop report (the line
/// and its JSON).
fn stop_actor(actor: &mut Child) -> (String, serde_json::Value) {
    actor.signal(libc::SIGTERM);
    let exit = actor.wait_exit(Duration::from_secs(20)).expect("the actor stops on SIGTERM");
    assert!(exit.success(), "actor exit: {exit:?}");
    let stopped = actor.drain().iter().find(|l| l.contains("\"stopped\"")).cloned().expect("a stop report");
    let v = serde_json::from_str(&stopped).expect("JSON");
    (stopped, v)
}

/// The scheduler's status (`integration_tests::cluster::scheduler_status`, no token).
fn status(url: &str) -> v1::SchedulerStatus {
    cluster::scheduler_status(url).unwrap_or_else(|e| panic!("{e}"))
}

fn wait_status(
    url: &str,
    timeout: Duration,
    what: &str,
    done: impl Fn(&v1::SchedulerStatus) -> bool,
) -> v1::SchedulerStatus {
    poll_until(timeout, what, || cluster::scheduler_status(url).ok(), done)
}

fn report(context_len: usize, decision_id: u64) -> v1::WindowReport {
    v1::WindowReport {
        actor_id: "probe".into(),
        run_id: 99,
        episode_id: 0,
        window_index: u32::from(decision_id != 0),
        context: (0..context_len).map(|i| if i % 2 == 0 { 9.0 } else { 25.0 }).collect(),
        total_waiting_time_s: 0.0,
        entry_waiting_time_s: 0.0,
        decision_id,
        time_s: 0.0,
        episode_end: false,
    }
}

/// ReportWindow with the token.
fn ask(rt: &tokio::runtime::Runtime, url: &str, request: v1::WindowReport) -> Result<v1::MixtureReply, tonic::Status> {
    rt.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(url.to_owned()).expect("url").connect().await.expect("connect");
        let token = Token::new(TOKEN).expect("token");
        let mut client = SchedulerClient::with_interceptor(channel, client_interceptor(token));
        client.report_window(request).await.map(tonic::Response::into_inner)
    })
}

/// The whole response to `GET /metrics` on `addr`.
fn http_get(addr: &str) -> String {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).expect("the metrics endpoint accepts");
    stream.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").expect("request sent");
    let mut response = String::new();
    stream.read_to_string(&mut response).expect("a response");
    response
}

#[test]
fn training_from_two_actors_then_frozen_serving_refusals_and_a_killed_actor() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let rt = runtime();
    let policy = initial_policy(&dir);
    let estimator_dir = dir.join("estimator");

    // 1. Training mode: 6 tuples per iteration, 2 iterations; two actors of 4 windows each.
    let est = estimator_dir.to_str().expect("utf-8 path");
    let (mut scheduler, url) = start_scheduler(&[
        "--mode",
        "training",
        "--batch-tuples",
        "6",
        "--iterations",
        "2",
        "--checkpoint-dir",
        est,
        "--decision-timeout-s",
        "3",
    ]);
    let mut a = start_actor(&url, &policy, "actor-a", 1, 240);
    let mut b = start_actor(&url, &policy, "actor-b", 2, 240);
    let s = wait_status(&url, Duration::from_secs(90), "2 iterations with tuples from both actors", |s| {
        s.done && s.iterations >= 2 && s.tuples_by_actor.len() == 2
    });
    assert_eq!(s.mode, "training");
    assert!(s.tuples >= 12, "{s:?}");
    assert!(s.tuples_by_actor.values().all(|&n| n >= 1), "{s:?}");
    assert_eq!(s.estimator_version, s.iterations);
    assert_eq!(s.last_mean_weights.len(), 8);
    assert!((s.last_mean_weights.iter().sum::<f32>() - 1.0).abs() < 1e-3, "{s:?}");
    assert!(s.last_mean_reward_s > 0.0 && s.reward_std_s > 0.0, "waiting time was reported: {s:?}");
    assert!(estimator_dir.join("LATEST").is_file());
    let log = std::fs::read_to_string(estimator_dir.join("training.csv")).expect("training.csv");
    assert!(log.starts_with("iteration,tuples,trained_on,mean_reward_s,w0,"), "{log}");
    assert!(log.lines().count() >= 3, "a header and two iterations: {log}");
    // Between two episodes (SUMO's restart and the warm-up) an actor holds no decision; CI once
    // stopped both actors in that gap. Stop them while each holds one (decisions keep opening
    // after `done`).
    wait_status(&url, Duration::from_secs(60), "both actors to hold a decision", |s| {
        ["actor-a", "actor-b"].iter().all(|name| s.open_by_actor.get(*name).copied().unwrap_or(0) >= 1)
    });
    for actor in [&mut a, &mut b] {
        let (stopped, v) = stop_actor(actor);
        assert!(v["scheduler_reports"].as_u64().unwrap_or(0) >= 5, "{stopped}");
        assert_eq!(v["chunks"].as_u64(), Some(0), "a frozen-policy actor streams nothing: {stopped}");
    }

    // Stopped mid-episode, their last decisions stay open until their runs are silent for the
    // decision timeout (3 s), then they are dropped.
    let s = wait_status(&url, Duration::from_secs(20), "the stopped actors' decisions to drop", |s| {
        s.open_by_actor.is_empty()
    });
    assert!(s.tuples_dropped >= 1, "{s:?}");

    // 2. kill -9 of an actor that holds an open decision: the decision is dropped and counted.
    let dropped_before = s.tuples_dropped;
    let mut victim = start_actor(&url, &policy, "victim", 3, 6000);
    wait_status(&url, Duration::from_secs(60), "the victim to hold a decision", |s| {
        s.open_by_actor.get("victim").copied().unwrap_or(0) >= 1 && s.tuples_by_actor.contains_key("victim")
    });
    victim.child.kill().expect("SIGKILL");
    victim.child.wait().expect("reaped");
    let s = wait_status(&url, Duration::from_secs(20), "the victim's decision to be dropped", |s| {
        !s.open_by_actor.contains_key("victim")
    });
    assert_eq!(s.tuples_dropped, dropped_before + 1, "{s:?}");

    // 3. Refusals: no token → UNAUTHENTICATED; a wrong context length → INVALID_ARGUMENT.
    let no_token = rt.block_on(async {
        let mut client = SchedulerClient::connect(url.clone()).await.expect("connect");
        client.report_window(report(18, 0)).await
    });
    assert_eq!(no_token.expect_err("no token").code(), Code::Unauthenticated);
    let short = ask(&rt, &url, report(17, 0)).expect_err("17 values");
    assert_eq!(short.code(), Code::InvalidArgument);
    assert!(short.message().contains("context"), "{}", short.message());
    let rejected = status(&url).reports_rejected;
    assert!(rejected >= 1);

    // A clean stop writes the final checkpoint.
    scheduler.signal(libc::SIGTERM);
    let exit = scheduler.wait_exit(Duration::from_secs(20)).expect("the scheduler stops on SIGTERM");
    assert!(exit.success(), "scheduler exit: {exit:?}");
    assert!(scheduler.drain().iter().any(|l| l.contains("\"checkpoint\"")));

    // 4. Frozen mode serves the checkpoint's estimator. An actor started before it retries its
    // first report until the scheduler is up (its windows run on meanwhile).
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port").local_addr().expect("addr").port();
    let listen = format!("127.0.0.1:{port}");
    let mut late =
        start_actor_with(&format!("http://{listen}"), &policy, "late", 4, 240, &["--metrics", "127.0.0.1:0"]);
    let line = late.wait_for_line("\"metrics\"", Duration::from_secs(10)).expect("the late actor's metrics line");
    let page: serde_json::Value = serde_json::from_str(&line).expect("a JSON line");
    let page = page["addr"].as_str().expect("an address").to_owned();
    poll_until(
        Duration::from_secs(30),
        "the late actor retries its first report",
        || Some(sample(&scrape(&page), "actor_scheduler_retries_total")),
        |&retries| retries >= 1.0,
    );
    let (mut frozen, url) =
        start_scheduler_on(&listen, &["--mode", "frozen", "--estimator", est, "--metrics", "127.0.0.1:0"]);
    let serving = rt.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let request = tonic_health::pb::HealthCheckRequest { service: "traffic.v1.Scheduler".into() };
        health.check(request).await.expect("health").into_inner().status
    });
    assert_eq!(serving, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    wait_status(&url, Duration::from_secs(30), "the late actor's windows", |s| {
        s.tuples_by_actor.get("late").copied().unwrap_or(0) >= 2
    });
    let (stopped, v) = stop_actor(&mut late);
    assert!(v["scheduler_retries"].as_u64().unwrap_or(0) >= 1, "{stopped}");
    let tuples_before = status(&url).tuples;
    let s = status(&url);
    assert_eq!((s.mode.as_str(), s.iterations, s.done), ("frozen", 2, false));
    let reply = ask(&rt, &url, report(18, 0)).expect("a mixture");
    assert_eq!(reply.mode, "frozen");
    assert_eq!(reply.estimator_version, 2);
    assert_eq!(reply.weights.len(), 8);
    assert!(reply.weights.iter().all(|w| *w >= 0.0) && (reply.weights.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    assert!(reply.decision_id != 0 && !reply.baseline);
    let next = ask(&rt, &url, v1::WindowReport { total_waiting_time_s: 500.0, ..report(18, reply.decision_id) })
        .expect("the decision closes");
    assert_ne!(next.decision_id, reply.decision_id);
    let s = status(&url);
    assert_eq!((s.tuples, s.iterations), (tuples_before + 1, 2), "frozen mode counts tuples, does not train: {s:?}");
    let line = frozen.wait_for_line("\"metrics\"", Duration::from_secs(5)).expect("a metrics address");
    let value: serde_json::Value = serde_json::from_str(&line).expect("JSON");
    let metrics = http_get(value["addr"].as_str().expect("an address"));
    assert!(metrics.starts_with("HTTP/1.1 200"), "{metrics}");
    assert!(metrics.contains(&format!("scheduler_tuples_total {}\n", s.tuples)), "{metrics}");
    assert!(metrics.contains("scheduler_estimator_iterations 2\n"), "{metrics}");
    frozen.signal(libc::SIGTERM);
    assert!(frozen.wait_exit(Duration::from_secs(20)).expect("stops").success());
    eprintln!("scheduler process test: {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_killed_scheduler_does_not_stop_the_actors_and_training_resumes_from_its_checkpoint() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let policy = initial_policy(&dir);
    let est = dir.join("estimator");
    let est = est.to_str().expect("utf-8 path");
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port").local_addr().expect("addr").port();
    let listen = format!("127.0.0.1:{port}");
    // Windows of 60 s pass in well under a second of wall time: a budget no test run reaches.
    let training = ["--mode", "training", "--batch-tuples", "4", "--iterations", "100000", "--checkpoint-dir", est];
    let (mut scheduler, url) = start_scheduler_on(&listen, &training);
    // One long episode (100 windows of 60 s) per actor, so the kill lands inside an episode.
    let extra = ["--metrics", "127.0.0.1:0", "--scheduler-patience-s", "1"];
    let mut actors: Vec<(Child, String)> = ["steady-a", "steady-b"]
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let mut actor = start_actor_with(&url, &policy, name, 10 + i as u64, 6000, &extra);
            let line = actor.wait_for_line("\"metrics\"", Duration::from_secs(10)).expect("a metrics line");
            let v: serde_json::Value = serde_json::from_str(&line).expect("a JSON line");
            let page = v["addr"].as_str().expect("an address").to_owned();
            (actor, page)
        })
        .collect();
    let before = wait_status(&url, Duration::from_secs(90), "2 checkpointed iterations from both actors", |s| {
        s.iterations >= 2 && s.tuples_by_actor.len() == 2
    });

    // kill -9 mid-window: no clean stop, no final checkpoint.
    scheduler.child.kill().expect("SIGKILL");
    scheduler.child.wait().expect("reaped");
    let killed_at = Instant::now();
    let steps = |page: &str| sample(&scrape(page), "actor_env_steps_total");
    let steps_at_kill: Vec<f64> = actors.iter().map(|(_, page)| steps(page)).collect();
    for ((actor, page), at_kill) in actors.iter_mut().zip(&steps_at_kill) {
        // The environment runs on: windows keep their demand, the report stays in flight.
        poll_until(
            Duration::from_secs(60),
            "the actor to step on through 3 windows the scheduler did not answer",
            || Some((steps(page), sample(&scrape(page), "actor_scheduler_unanswered_total"))),
            |&(now, unanswered)| now >= at_kill + 180.0 && unanswered >= 3.0,
        );
        assert!(actor.child.try_wait().expect("status").is_none(), "the actor is still running");
    }
    let down_for = killed_at.elapsed();

    // Back on the same address, training resumes from the newest checkpoint.
    let (mut scheduler, url) = start_scheduler_on(&listen, &[&training[..], &["--estimator", est]].concat());
    let resumed = status(&url);
    assert_eq!(resumed.mode, "training");
    // Every iteration is checkpointed before its status shows it.
    assert!(resumed.iterations >= before.iterations, "{resumed:?} after {before:?}");
    assert_eq!(resumed.estimator_version, resumed.iterations, "{resumed:?}");
    let after = wait_status(&url, Duration::from_secs(90), "both actors' tuples and a new iteration", |s| {
        s.iterations > resumed.iterations
            && ["steady-a", "steady-b"].iter().all(|a| s.tuples_by_actor.get(*a).copied().unwrap_or(0) >= 1)
    });
    assert!(after.estimator_version > resumed.estimator_version, "{after:?}");
    for (actor, _) in &mut actors {
        let (stopped, v) = stop_actor(actor);
        assert!(v["scheduler_unanswered"].as_u64().unwrap_or(0) >= 3, "{stopped}");
        assert!(v["scheduler_retries"].as_u64().unwrap_or(0) >= 1, "{stopped}");
        assert_eq!(v["partial_episodes"].as_u64(), Some(0), "no episode was abandoned: {stopped}");
        assert_eq!(v["sumo_restarts"].as_u64(), Some(0), "{stopped}");
    }
    scheduler.signal(libc::SIGTERM);
    assert!(scheduler.wait_exit(Duration::from_secs(20)).expect("stops").success());
    eprintln!(
        "scheduler down for {:.1} s; iterations {} before the kill, {} resumed, {} at the end",
        down_for.as_secs_f64(),
        before.iterations,
        resumed.iterations,
        after.iterations
    );
}

/// A client that did not build the project learns the services from reflection: the scheduler
/// answers both versions of the protocol (Python's grpcio-reflection 1.86 asks v1alpha only).
#[test]
fn reflection_lists_the_services_in_both_protocol_versions() {
    use tonic_reflection::pb::{v1 as r1, v1alpha as ra};
    let (mut scheduler, url) = start_scheduler(&["--mode", "fixed", "--group", "0"]);
    let rt = runtime();
    let (v1_names, v1alpha_names) = rt.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let request = r1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(r1::server_reflection_request::MessageRequest::ListServices(String::new())),
        };
        let mut client = r1::server_reflection_client::ServerReflectionClient::new(channel.clone());
        let mut replies =
            client.server_reflection_info(tokio_stream::iter([request])).await.expect("v1 reflection").into_inner();
        let v1 = match replies.message().await.expect("a v1 reply").and_then(|r| r.message_response) {
            Some(r1::server_reflection_response::MessageResponse::ListServicesResponse(list)) => {
                list.service.into_iter().map(|s| s.name).collect::<Vec<_>>()
            }
            other => panic!("v1: {other:?}"),
        };
        let request = ra::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(ra::server_reflection_request::MessageRequest::ListServices(String::new())),
        };
        let mut client = ra::server_reflection_client::ServerReflectionClient::new(channel);
        let mut replies = client
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .expect("v1alpha reflection")
            .into_inner();
        let alpha = match replies.message().await.expect("a v1alpha reply").and_then(|r| r.message_response) {
            Some(ra::server_reflection_response::MessageResponse::ListServicesResponse(list)) => {
                list.service.into_iter().map(|s| s.name).collect::<Vec<_>>()
            }
            other => panic!("v1alpha: {other:?}"),
        };
        (v1, alpha)
    });
    for names in [&v1_names, &v1alpha_names] {
        for service in ["traffic.v1.Scheduler", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == service), "{service} in {names:?}");
        }
    }
    scheduler.signal(libc::SIGTERM);
    assert!(scheduler.wait_exit(Duration::from_secs(30)).expect("the scheduler stops").success());
}
