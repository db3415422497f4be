//! The launcher without a subcommand (what `make train` and the soak run): a learner and actors
//! as its children on real SUMO, its progress lines, `--updates`, and `--restart` bringing back a
//! `kill -9`ed actor as a new run whose episodes the learner trains on.

use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::{binary, root};
use serde_json::Value;

fn lines(path: &std::path::Path) -> Vec<Value> {
    std::fs::read_to_string(path).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

#[test]
fn the_launcher_trains_to_its_budget_and_restarts_a_killed_actor_as_a_new_run() {
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path();
    let logs = dir.join("logs");
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port").local_addr().expect("addr").port();
    let mut command = Command::new(binary("launcher"));
    command
        .current_dir(root())
        .args(["--actors", "1", "--horizon", "120", "--chunk-steps", "60", "--rollouts", "1", "--updates", "6"])
        .args(["--restart", "--checkpoint-every", "1", "--listen", &format!("127.0.0.1:{port}")])
        .arg("--log-dir")
        .arg(&logs)
        .arg("--checkpoint-dir")
        .arg(dir.join("checkpoints"))
        .stderr(std::fs::File::create(dir.join("stderr")).expect("a file"));
    // Killed when dropped: a launcher that never reaches its budget fails the test, not hangs it.
    let mut launcher = integration_tests::Child::spawn(command);

    // Kill the actor's train worker once its first episode was trained on.
    let started = Instant::now();
    let killed = loop {
        assert!(started.elapsed() < Duration::from_secs(120), "no update within 120 s");
        let updates = lines(&logs.join("learner.jsonl")).into_iter().filter(|v| v["event"] == "update").count();
        let worker = lines(&logs.join("actor-0.jsonl")).into_iter().find(|v| v["event"] == "started");
        if updates >= 1
            && let Some(worker) = worker
        {
            let pid = worker["pid"].as_i64().expect("a pid") as libc::pid_t;
            // SAFETY: kill(2) of the actor the launcher started a moment ago, which is alive (it
            // has not been restarted yet: this is its first `started` line).
            assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill -9 of the actor");
            break worker["run_id"].as_u64().expect("a run id");
        }
        std::thread::sleep(Duration::from_millis(100));
    };

    let status = launcher.wait_exit(Duration::from_secs(180));
    let stderr = std::fs::read_to_string(dir.join("stderr")).unwrap_or_default();
    // The rest of its stdout, up to the end of the pipe.
    while let Ok(line) = launcher.lines.recv_timeout(Duration::from_secs(5)) {
        launcher.seen.push(line);
    }
    let stdout = launcher.seen.join("\n");
    assert!(status.is_some_and(|s| s.success()), "the launcher stops cleanly at its budget ({status:?}):\n{stderr}");
    assert!(stderr.contains("update budget reached"), "{stderr}");
    assert!(stderr.contains("actor-0 exited on its own"), "the kill was seen:\n{stderr}");
    // Every child's lines reach the launcher's stdout (they were stuck behind a held stdout lock).
    assert!(stdout.contains("[learner] {\"event\":\"update\""), "update lines forwarded:\n{stdout}");
    assert!(stderr.matches("[progress]").count() >= 6, "a progress line per version:\n{stderr}");

    let runs: Vec<u64> = lines(&logs.join("actor-0.jsonl"))
        .iter()
        .filter(|v| v["event"] == "started")
        .filter_map(|v| v["run_id"].as_u64())
        .collect();
    assert_eq!(runs.len(), 2, "one restart: {runs:?}");
    assert_eq!(runs[0], killed);
    assert_ne!(runs[1], killed, "the restarted actor is a new run");
    // The batches list their episodes; the new run's are trained, the killed run's only whole.
    let finished: Vec<(u64, u64)> = lines(&logs.join("actor-0.jsonl"))
        .iter()
        .filter(|v| v["event"] == "episode")
        .filter_map(|v| Some((v["run_id"].as_u64()?, v["episode_id"].as_u64()?)))
        .collect();
    let updates: Vec<Value> =
        lines(&logs.join("learner.jsonl")).into_iter().filter(|v| v["event"] == "update").collect();
    assert!(updates.len() >= 6, "{} updates", updates.len());
    let mut new_run_trained = false;
    for update in &updates {
        let batch = update["batch"].as_array().expect("the batch's episodes");
        assert_eq!(batch.len(), 1, "one rollout per update: {update}");
        for episode in batch {
            let key = (episode["run_id"].as_u64().unwrap(), episode["episode_id"].as_u64().unwrap());
            assert!(finished.contains(&key), "{key:?} was trained but its actor never finished it");
            assert_eq!(episode["steps"], 120, "whole episodes only: {episode}");
            new_run_trained |= key.0 == runs[1];
        }
    }
    assert!(new_run_trained, "the restarted actor's episodes are trained on");
    // Periodic checkpoints print their line (`--checkpoint-every 1`).
    let checkpoints = lines(&logs.join("learner.jsonl")).into_iter().filter(|v| v["event"] == "checkpoint").count();
    assert!(checkpoints >= 6, "{checkpoints} checkpoint lines");
    println!(
        "{}",
        serde_json::json!({"launcher": "restarted", "runs": runs, "updates": updates.len(), "checkpoints": checkpoints,
            "wall_s": started.elapsed().as_secs_f64()})
    );
}
