//! The two trajectory transports with real `learner` and `actor` processes on real SUMO: the
//! same lockstep training run gives the same batches over forced gRPC and over forced iceoryx2
//! shared memory, and a `kill -9` of a process holding the shared-memory service leaves nothing
//! that stops a restart.
//!
//! Needs the release binaries: `cargo build --release -p actor -p learner`.

use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{Child, binary, poll_until, root, runtime};
use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;

const TOKEN: &str = "test-token-transport";
/// The process tests share the two cores: one at a time.
static PROCESSES: Mutex<()> = Mutex::new(());

fn start_learner(dir: &Path, transport: &str, listen: &str) -> (Child, String) {
    let config = dir.join("learner.toml");
    std::fs::write(
        &config,
        "[service]\nrollouts_per_update = 1\nqueue_episodes = 2\ncheckpoint_every = 0\nseed = 11\n",
    )
    .expect("config written");
    let mut command = Command::new(binary("learner"));
    command
        .args(["serve-train", "--config"])
        .arg(&config)
        .args(["--listen", listen, "--transport", transport])
        .env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    let addr = learner.wait_address("listening");
    (learner, format!("http://{addr}"))
}

fn start_actor(url: &str, transport: &str, seed: u64, extra: &[&str]) -> (Child, u64) {
    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .arg("--config")
        .arg(root().join("configs/actor.toml"))
        .args(["train-worker", "--learner", url, "--actor-id", "actor-t", "--transport", transport])
        .args(["--seed", &seed.to_string()])
        .args(extra)
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    let run_id = actor.wait_started();
    (actor, run_id)
}

fn status(rt: &tokio::runtime::Runtime, url: &str) -> Option<v1::LearnerStatus> {
    rt.block_on(async {
        let mut client = LivePolicyClient::connect(url.to_owned()).await.ok()?;
        client.get_status(v1::StatusRequest {}).await.ok().map(tonic::Response::into_inner)
    })
}

fn wait_status(
    rt: &tokio::runtime::Runtime,
    url: &str,
    timeout: Duration,
    what: &str,
    done: impl Fn(&v1::LearnerStatus) -> bool,
) -> v1::LearnerStatus {
    poll_until(timeout, what, || status(rt, url), done)
}

fn stop(child: &mut Child, name: &str) {
    child.signal(libc::SIGTERM);
    let exit = child.wait_exit(Duration::from_secs(30)).unwrap_or_else(|| panic!("{name} stops on SIGTERM"));
    assert!(exit.success(), "{name} exit: {exit:?}");
}

/// The learner's update lines without what depends on the wall clock.
/// The learner's update lines without their timings. Each batch entry's run id must be the
/// actor's `run_id` (a random number per run), and is then replaced by the word `run`, so that two
/// runs' lines compare equal when they trained the same episodes.
fn update_lines(learner: &mut Child, run_id: u64) -> Vec<serde_json::Value> {
    learner
        .drain()
        .iter()
        .filter(|l| l.contains("\"update\""))
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|mut v| {
            let map = v.as_object_mut().expect("an object");
            map.retain(|k, _| !k.contains("per_s") && !k.ends_with("_ms") && !k.ends_with("_s"));
            for entry in map.get_mut("batch").and_then(|b| b.as_array_mut()).into_iter().flatten() {
                let entry = entry.as_object_mut().expect("a batch entry is an object");
                assert_eq!(entry.get("run_id").and_then(|r| r.as_u64()), Some(run_id), "{entry:?}");
                entry.insert("run_id".into(), "run".into());
            }
            v
        })
        .collect()
}

#[test]
fn forced_grpc_and_forced_shared_memory_train_on_the_same_batches() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    const UPDATES: usize = 3;
    let rt = runtime();
    let mut runs = Vec::new();
    for transport in ["grpc", "shm"] {
        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        let (mut learner, url) = start_learner(&dir, transport, "127.0.0.1:0");
        // Lockstep: episode e runs wholly with policy version e, so the run is reproducible.
        let (mut actor, run_id) = start_actor(
            &url,
            transport,
            3,
            &["--horizon", "60", "--chunk-steps", "25", "--lockstep", "1", "--episodes", &UPDATES.to_string()],
        );
        let s = wait_status(&rt, &url, Duration::from_secs(180), "3 updates", |s| s.updates >= UPDATES as u64);
        let run = s.runs.iter().find(|r| r.run_id == run_id).expect("the actor's run");
        assert_eq!(run.transport, transport, "{s:?}");
        let (over_grpc, over_shm) = (s.chunks_grpc, s.chunks_shm);
        match transport {
            "grpc" => assert!(over_grpc >= 9 && over_shm == 0, "{s:?}"),
            _ => assert!(over_shm >= 9 && over_grpc == 0, "{s:?}"),
        }
        assert_eq!(s.chunks_rejected + s.orphan_chunks, 0, "{s:?}");
        let batches: Vec<(u64, u64, Vec<u32>)> = s
            .recent_batches
            .iter()
            .take(UPDATES)
            .map(|b| (b.policy_version, b.digest, b.episodes.iter().map(|e| e.steps).collect()))
            .collect();
        assert_eq!(batches.len(), UPDATES);
        let exit = actor.wait_exit(Duration::from_secs(60)).expect("the actor stops after its episodes");
        assert!(exit.success(), "actor exit: {exit:?}");
        stop(&mut learner, "the learner");
        // The actor stops within 100 ms of its third episode, so a fourth may have completed and
        // trained too: compare the first UPDATES updates, which used the batches above.
        let mut updates = update_lines(&mut learner, run_id);
        assert!(updates.len() >= UPDATES, "{updates:?}");
        updates.truncate(UPDATES);
        runs.push((batches, updates));
    }
    let (grpc, shm) = (&runs[0], &runs[1]);
    assert!(grpc.0.iter().all(|(_, digest, steps)| *digest != 0 && steps == &vec![60]), "{:?}", grpc.0);
    assert_eq!(grpc.0, shm.0, "the batches differ between gRPC and shared memory");
    // Same batches, same seed: the updates themselves agree too.
    assert_eq!(grpc.1, shm.1, "the update statistics differ");
    eprintln!(
        "forced_grpc_and_forced_shared_memory_train_on_the_same_batches: {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

#[test]
fn a_kill_9_of_a_process_holding_the_shared_memory_service_leaves_nothing_that_stops_a_restart() {
    let _one_at_a_time = PROCESSES.lock().unwrap_or_else(|e| e.into_inner());
    let started = Instant::now();
    let rt = runtime();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (mut learner, url) = start_learner(&dir, "shm", "127.0.0.1:0");
    let addr = url.trim_start_matches("http://").to_owned();
    let long = ["--horizon", "300", "--chunk-steps", "50"];

    // An actor that publishes over shared memory, killed with SIGKILL mid-episode.
    let (mut a, run_a) = start_actor(&url, "shm", 5, &long);
    wait_status(&rt, &url, Duration::from_secs(120), "A mid-episode over shm", |s| {
        s.runs.iter().any(|r| r.run_id == run_a && r.transport == "shm" && r.pending_steps > 0)
    });
    a.child.kill().expect("SIGKILL");
    a.child.wait().expect("reaped");
    // The learner notices the dead publisher and discards the partial episode.
    let s = wait_status(&rt, &url, Duration::from_secs(30), "A's run to end", |s| {
        s.runs.iter().any(|r| r.run_id == run_a && !r.connected)
    });
    assert!(s.discarded_partials.iter().any(|e| e.run_id == run_a), "{s:?}");

    // A new actor joins over shared memory despite A's stale resources.
    let (mut b, run_b) = start_actor(&url, "shm", 6, &long);
    wait_status(&rt, &url, Duration::from_secs(120), "B's chunks over shm", |s| {
        s.runs.iter().any(|r| r.run_id == run_b && r.transport == "shm" && r.chunks >= 2)
    });

    // The learner, which created the service, is killed with SIGKILL; a new one on the same port
    // cleans up, offers the service again, and B publishes to it without being restarted.
    learner.child.kill().expect("SIGKILL");
    learner.child.wait().expect("reaped");
    let (mut learner2, url2) = start_learner(&dir, "shm", &addr);
    let s = wait_status(&rt, &url2, Duration::from_secs(120), "B's episodes reach the new learner over shm", |s| {
        s.runs.iter().any(|r| r.run_id == run_b && r.transport == "shm" && r.connected && r.episodes >= 1)
            && s.updates >= 1
    });
    assert!(s.shm_service.contains(&addr.rsplit(':').next().expect("a port").to_string()), "{s:?}");
    stop(&mut b, "actor B");
    let report = b.drain().iter().find(|l| l.contains("\"stopped\"")).cloned().expect("B's report");
    let report: serde_json::Value = serde_json::from_str(&report).expect("JSON");
    assert!(report["reconnects"].as_u64().unwrap_or(0) >= 1, "B saw the learner restart: {report}");
    // B's clean stop ends its run at once (an end-of-run frame).
    wait_status(&rt, &url2, Duration::from_secs(10), "B's run to end", |s| {
        s.runs.iter().any(|r| r.run_id == run_b && !r.connected)
    });
    stop(&mut learner2, "the new learner");
    eprintln!("a_kill_9_of_a_process_holding_the_shared_memory_service: {:.1} s", started.elapsed().as_secs_f64());
}
