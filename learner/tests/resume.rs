//! Checkpoint and resume in a fresh process continue exactly: parameters after update k+1 of a
//! resumed run equal, bit for bit, those of an uninterrupted run.

use std::path::Path;
use std::process::Command;

use learner::cartpole::CartpoleRun;
use policy::model::parameter_values;

const SEED: &str = "7";
const STEPS: &str = "20480"; // 40 updates of 512 steps, so the LR schedule is not trivial.

fn learner(args: &[&str]) -> serde_json::Value {
    let output = Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .args(["--log-every", "0"])
        .output()
        .expect("the learner binary runs");
    assert!(output.status.success(), "learner {args:?} failed: {}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8(output.stdout).expect("JSON output is UTF-8");
    let last = stdout.lines().last().expect("the learner prints a report line");
    serde_json::from_str(last).expect("the report line is JSON")
}

fn params(checkpoint: &Path) -> Vec<Vec<u32>> {
    let run = CartpoleRun::resume(checkpoint).expect("checkpoint loads");
    parameter_values(run.learner().model()).into_iter().map(|t| t.into_iter().map(f32::to_bits).collect()).collect()
}

#[test]
fn resumed_run_matches_uninterrupted_run_bit_for_bit() {
    let tmp = std::env::temp_dir().join(format!("learner-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (a, a2, b) = (tmp.join("a"), tmp.join("a2"), tmp.join("b"));
    let s = |p: &Path| p.to_str().expect("temp paths are UTF-8").to_owned();

    // k = 3 updates, checkpoint at shutdown; then resume in a new process for update 4.
    let first = learner(&[
        "cartpole",
        "--steps",
        STEPS,
        "--seed",
        SEED,
        "--checkpoint-dir",
        &s(&a),
        "--stop-after-updates",
        "3",
    ]);
    assert_eq!(first["updates"], 3);
    let resumed = learner(&["cartpole", "--resume", &s(&a), "--checkpoint-dir", &s(&a2), "--stop-after-updates", "4"]);
    assert_eq!(resumed["updates"], 4);
    // The uninterrupted run to update 4.
    let straight = learner(&[
        "cartpole",
        "--steps",
        STEPS,
        "--seed",
        SEED,
        "--checkpoint-dir",
        &s(&b),
        "--stop-after-updates",
        "4",
    ]);
    assert_eq!(straight["updates"], 4);

    assert_ne!(first["params_fingerprint"], straight["params_fingerprint"], "update 4 changes the parameters");
    assert_eq!(resumed["params_fingerprint"], straight["params_fingerprint"]);
    assert_eq!(resumed["steps"], straight["steps"]);
    assert_eq!(resumed["episodes"], straight["episodes"]);
    assert_eq!(params(&a2), params(&b), "parameters after update 4 are bit-identical");

    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn sigterm_stops_training_with_a_checkpoint() {
    let tmp = std::env::temp_dir().join(format!("learner-sigterm-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let child = Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(["cartpole", "--steps", "5000000", "--seed", "1", "--log-every", "0"])
        .args(["--checkpoint-dir", tmp.to_str().expect("temp paths are UTF-8")])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the learner binary starts");
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let pid = libc::pid_t::try_from(child.id()).expect("pids fit in pid_t");
    // SAFETY: sending a signal to our own child process, whose pid we just read.
    let sent = unsafe { libc::kill(pid, libc::SIGTERM) };
    assert_eq!(sent, 0, "SIGTERM was delivered");
    let output = child.wait_with_output().expect("the learner exits");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8(output.stdout).expect("JSON output is UTF-8");
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("a report line")).expect("JSON");
    let updates = report["updates"].as_u64().expect("updates is a number");
    // Under heavy load the signal may even arrive before the first update; any early stop counts.
    assert!(updates < 9765, "stopped early, after {updates} of 9765 updates");
    let run = CartpoleRun::resume(&tmp).expect("the shutdown checkpoint loads");
    assert_eq!(run.learner().counters().updates, updates);
    let _ = std::fs::remove_dir_all(&tmp);
}
