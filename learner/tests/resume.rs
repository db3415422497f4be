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
    let tmp = tempfile::tempdir().expect("a temporary directory");
    let (a, a2, b) = (tmp.path().join("a"), tmp.path().join("a2"), tmp.path().join("b"));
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
}

#[test]
fn sigterm_stops_training_with_a_checkpoint() {
    use std::io::BufRead;
    let tmp = tempfile::tempdir().expect("a temporary directory");
    let mut child = Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(["cartpole", "--steps", "5000000", "--seed", "1", "--log-every", "1"])
        .arg("--checkpoint-dir")
        .arg(tmp.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .env("NO_COLOR", "1")
        .spawn()
        .expect("the learner binary starts");
    // The signal goes out once the first update has been logged (stderr, `--log-every 1`).
    let stderr = child.stderr.take().expect("stderr is piped");
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut seen = Vec::new();
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            if without_ansi(&line).contains("update=1 ") {
                let _ = tx.send(());
            }
            seen.push(line);
        }
        seen
    });
    rx.recv_timeout(std::time::Duration::from_secs(120)).expect("the first update is logged within 120 s");
    assert!(plumbing::process::terminate(&child), "SIGTERM was delivered");
    let output = child.wait_with_output().expect("the learner exits");
    let seen = reader.join().expect("the stderr reader ends");
    assert!(output.status.success(), "{}", seen.join("\n"));
    let stdout = String::from_utf8(output.stdout).expect("JSON output is UTF-8");
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("a report line")).expect("JSON");
    let updates = report["updates"].as_u64().expect("updates is a number");
    assert!((1..9765).contains(&updates), "stopped early, after {updates} of 9765 updates (at least the logged one)");
    let run = CartpoleRun::resume(tmp.path()).expect("the shutdown checkpoint loads");
    assert_eq!(run.learner().counters().updates, updates);
}

/// `line` without ANSI colour sequences (`ESC [ … m`).
fn without_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}
