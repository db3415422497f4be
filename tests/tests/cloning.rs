//! The max-pressure warm start of the quick configuration, with real processes and real SUMO:
//! `launcher pipeline --until clone` on `configs/quick.toml` with 30 demonstration updates
//! instead of its 20 (the actors drive the signals with max-pressure and stream its decisions),
//! and the cloned policy's most probable action agrees with max-pressure's on at least 90 % of
//! held-out decisions. Each update line measures the agreement on its incoming batch before the
//! first gradient step, so every figure is on decisions the policy has not trained on. (Quick's
//! 20 updates end at about 0.90-0.91; from the 20th on the agreement sits at 0.91-0.93, so the
//! mean of the last five of 30 clears 0.90 by several standard errors of 2 400 decisions each.)

use integration_tests::{binary, root};
use plumbing::events::Event;
use std::process::Command;

/// Demonstration updates of the test's clone stage.
const UPDATES: usize = 30;

#[test]
fn the_quick_warm_start_agrees_with_max_pressure_on_nine_in_ten_held_out_decisions() {
    let out_guard = tempfile::tempdir().expect("a temporary directory");
    let out = &out_guard.path().join("run");
    let mut config: toml::Table =
        toml::from_str(&std::fs::read_to_string(root().join("configs/quick.toml")).unwrap()).unwrap();
    config["baseline"]["demonstration_updates"] = toml::Value::Integer(UPDATES as i64);
    let config_path = out_guard.path().join("clone.toml");
    std::fs::write(&config_path, toml::to_string(&config).unwrap()).unwrap();
    let run = Command::new(binary("launcher"))
        .current_dir(root())
        .args(["pipeline", "--until", "clone", "--config"])
        .arg(&config_path)
        .arg("--out")
        .arg(out)
        .output()
        .expect("launcher pipeline starts");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "the clone stage failed:\n{stderr}");
    assert!(!out.join("baseline").exists(), "--until clone ran the baseline too");
    assert!(!out.join("report.md").exists(), "--until clone wrote a report");

    let path = out.join("clone/updates.jsonl");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut agreement = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Event::Update(update) = Event::parse(line).unwrap_or_else(|| panic!("line {} is no event: {line}", i + 1))
        else {
            continue;
        };
        let s = &update.stats;
        assert_eq!(s.samples_demonstration, s.samples_can_act, "update {}: every decision is max-pressure's", s.update);
        assert!(s.samples_can_act > 1000, "update {}: {} decisions", s.update, s.samples_can_act);
        agreement.push(s.expert_agreement.expect("a demonstration batch has expert actions"));
    }
    eprintln!("held-out agreement per update: {agreement:.3?}");
    assert_eq!(agreement.len(), UPDATES, "one update line per demonstration update");
    assert!(agreement[0] < 0.4, "an untrained policy agrees by chance: {agreement:?}");
    let last = &agreement[agreement.len() - 5..];
    let mean = last.iter().sum::<f64>() / last.len() as f64;
    assert!(mean >= 0.90, "the last five updates agree on {mean:.3} of held-out decisions: {agreement:?}");
}
