//! A grid checkpoint written before the policy learned to act on any network (commit a0969ca:
//! the paper's MLP over 79 features, trained 6 updates by that commit's `launcher`) still loads
//! and evaluates, on real SUMO, to the record that commit's `actor evaluate` wrote, field by
//! field (all but the wall time). `tests/fixtures/grid-checkpoint/README.md` says how the files
//! were made.

use std::process::Command;

use integration_tests::{binary, root};

/// A record line as JSON, without its wall time.
fn comparable(line: &str) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(line).expect("a JSON record");
    v.as_object_mut().expect("an object").remove("wall_s");
    v
}

#[test]
fn a_grid_checkpoint_from_before_the_any_network_policy_evaluates_to_the_same_record() {
    let fixture = root().join("tests/fixtures/grid-checkpoint");
    let expected = std::fs::read_to_string(fixture.join("record.jsonl")).expect("the recorded line");
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["evaluate", "--controller", "policy", "--policy"])
        .arg(fixture.join("checkpoint"))
        .args(["--label", "marl", "--group", "1", "--rollouts", "1", "--seconds", "600", "--seed", "7"])
        .output()
        .expect("actor evaluate starts");
    assert!(out.status.success(), "actor evaluate failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().find(|l| l.starts_with('{')).expect("a record line");
    assert_eq!(comparable(line), comparable(expected.lines().next().expect("one line")));
}
