//! `launcher benchmark` on a RESCO city with real SUMO and real processes: the learned
//! controllers train through the learner service (from scratch and from the max-pressure warm
//! start), are evaluated beside max-pressure, and the report holds their rows, the training
//! table and the learning curve; the same command then resumes without training again.

use std::process::Command;

use integration_tests::{binary, root};

fn benchmark(out: &std::path::Path, controllers: &str) -> std::process::Output {
    Command::new(binary("launcher"))
        .current_dir(root())
        .args(["benchmark", "--scenarios", "cologne1", "--controllers", controllers])
        .args(["--episodes", "2", "--seeds", "2", "--jobs", "2", "--out"])
        .arg(out)
        .output()
        .expect("launcher benchmark starts")
}

#[test]
fn the_benchmark_trains_marl_from_scratch_and_warm_then_reports_them_beside_max_pressure() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let out = dir.path().join("resco");
    let first = benchmark(&out, "max-pressure,marl,marl-warm");
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "launcher benchmark failed:\n{stderr}");
    assert!(
        stderr.contains("training marl on cologne1") && stderr.contains("training marl-warm on cologne1"),
        "{stderr}"
    );

    // Every controller has its two evaluation seeds, the learned ones named as trained.
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("results.csv");
    for controller in ["max-pressure", "marl", "marl-warm"] {
        let rows: Vec<&str> = csv.lines().filter(|l| l.starts_with(&format!("cologne1,{controller},"))).collect();
        assert_eq!(rows.len(), 2, "{controller}:\n{csv}");
        for row in rows {
            let delay: f64 = row.split(',').nth(3).and_then(|d| d.parse().ok()).expect("a delay");
            assert!(delay.is_finite() && delay > 0.0, "{row}");
        }
    }

    // TensorBoard: each controller's evaluation run holds its mean delay (the CSV's), and each
    // training run its learner's curve, one reward per policy version.
    for controller in ["max-pressure", "marl", "marl-warm"] {
        let delays: Vec<f64> = csv
            .lines()
            .filter(|l| l.starts_with(&format!("cologne1,{controller},")))
            .map(|l| l.split(',').nth(3).unwrap().parse().unwrap())
            .collect();
        let run = out.join("tensorboard").join("evaluation").join(controller);
        let scalars = plumbing::tensorboard::read_scalars(&run).expect("the evaluation's event files");
        let mean = scalars.iter().find(|s| s.tag == "eval/cologne1/delay_mean_s").expect("the mean delay");
        let expected = delays.iter().sum::<f64>() / delays.len() as f64;
        assert!(
            (f64::from(mean.value) - expected).abs() < 1e-3 * expected,
            "{controller}: {mean:?} against {expected}"
        );
    }
    for controller in ["marl", "marl-warm"] {
        let run = out.join("tensorboard").join(format!("cologne1.{controller}"));
        let scalars = plumbing::tensorboard::read_scalars(&run).expect("the training's event files");
        let rewards = scalars.iter().filter(|s| s.tag == "train/mean_episode_reward").count();
        assert_eq!(rewards, 1, "{controller}: one update, one reward");
    }

    // Each training run stopped at its budget: one episode from each of 2 actors per update, the
    // warm start's first update a demonstration; each finished episode has its delay.
    for (controller, demonstrations) in [("marl", 0), ("marl-warm", 1)] {
        let run = out.join("train").join(format!("cologne1.{controller}"));
        let done: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("done.json")).expect("done.json")).expect("JSON");
        assert_eq!(done["version"], 1, "{done}");
        assert_eq!(done["demonstration_updates"], demonstrations, "{done}");
        assert!(done["episodes"].as_u64().is_some_and(|e| e >= 2), "{done}");
        let episodes = std::fs::read_to_string(run.join("episodes.jsonl")).expect("episodes.jsonl");
        for line in episodes.lines() {
            let v: serde_json::Value = serde_json::from_str(line).expect("JSON");
            assert_eq!(v["scenario"], "cologne1", "{line}");
            assert!(v["delay_s"].as_f64().is_some_and(|d| d > 0.0), "{line}");
        }
        assert!(run.join("checkpoints").join("LATEST").is_file());
    }

    let report = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    assert!(report.contains("## Training"), "{report}");
    assert!(
        report.contains("| cologne1 | marl | 1 (0) |") && report.contains("| cologne1 | marl-warm | 1 (1) |"),
        "{report}"
    );
    assert!(report.contains("![cologne1](curves/cologne1.png)"), "{report}");
    assert!(report.contains("### Goals, over the 1 scenarios"), "{report}");
    let png = std::fs::read(out.join("curves").join("cologne1.png")).expect("the learning curve");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // The same command resumes: nothing trains again, and the report is the same.
    let again = benchmark(&out, "max-pressure,marl,marl-warm");
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{stderr}");
    assert!(!stderr.contains("training marl"), "{stderr}");
    assert!(stderr.contains("0 rollouts (0 processes) to run"), "{stderr}");
    assert_eq!(std::fs::read_to_string(out.join("report.md")).expect("report.md"), report);

    // A controller the benchmark does not know is named.
    let bad = benchmark(&out, "marl,marl-cold");
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("marl-cold"), "{stderr}");
}

/// The paper's three stages on cologne1, from `launcher pipeline` with the scenario in its
/// config (a `[network]` table): marl trains first, then the scenario's demand groups are
/// derived, its CB-WCE trains on the windows of marl run frozen, and marl is fine-tuned under the
/// frozen CB-WCE's mixtures. The evaluated blend is chosen on the training groups only (selection
/// seeds, no evaluation group), and the report has the CB-WCE's objective by quarter. Every
/// controller is then evaluated on every group, and the report judges them over the training
/// and the evaluation groups.
#[test]
fn dr_marl_derives_the_groups_trains_the_cb_wce_on_frozen_marl_then_fine_tunes_and_selects_its_blend() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let out = dir.path().join("resco");
    let config = dir.path().join("cologne1.toml");
    let text = "[network]\nscenario = \"cologne1\"\n\n[baseline]\nepisodes = 2\n\n[estimator]\niterations = 4\n\n\
                [dr_marl]\nepisodes = 2\nblend = \"select\"\nselect_seeds = 1\n\n\
                [evaluation]\nseeds = 2\njobs = 2\nclassical = [\"max-pressure\"]\n";
    std::fs::write(&config, text).expect("the config");
    let pipeline = |config: &std::path::Path| {
        Command::new(binary("launcher"))
            .current_dir(root())
            .args(["pipeline", "--config"])
            .arg(config)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("launcher pipeline starts")
    };
    let run = pipeline(&config);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "launcher pipeline failed:\n{stderr}");
    assert!(
        stderr.contains("training marl on cologne1") && stderr.contains("training dr-marl on cologne1"),
        "{stderr}"
    );

    // The groups: the spec's 12, of which 8 train the CB-WCE.
    let manifest = std::fs::read_to_string(out.join("groups/cologne1/groups.toml")).expect("the groups' manifest");
    assert_eq!(manifest.matches("set = \"training\"").count(), 8, "{manifest}");
    assert_eq!(manifest.matches("set = \"evaluation\"").count(), 4, "{manifest}");

    // The CB-WCE: 4 iterations over 8 groups, logged with a weight column per group.
    let cb = out.join("train/cologne1.cb-wce");
    let done: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cb.join("done.json")).expect("done.json")).expect("JSON");
    assert_eq!(
        (done["iterations"].as_u64(), done["groups"].as_u64(), done["context_dim"].as_u64()),
        (Some(4), Some(8), Some(2)),
        "{done}"
    );
    let log = plumbing::events::read_training_log(&cb.join("checkpoints/training.csv")).expect("training.csv");
    assert_eq!(log.len(), 4);
    assert!(log.iter().all(|r| r.weights().len() == 8 && r.mean_reward_s > 0.0), "{log:?}");

    // The fine-tuning continued marl's versions (one update of 2 episodes), its episodes ran
    // the scheduler's windows, and the selected blend is what the evaluation loaded.
    let marl: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("train/cologne1.marl/done.json")).expect("marl's done.json"),
    )
    .expect("JSON");
    let tuned = out.join("train/cologne1.dr-marl");
    let done: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("done.json")).expect("done.json")).expect("JSON");
    assert_eq!(done["version"].as_u64(), marl["version"].as_u64().map(|v| v + 1), "{done} after {marl}");
    let episodes = std::fs::read_to_string(tuned.join("episodes.jsonl")).expect("episodes.jsonl");
    for line in episodes.lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("JSON");
        let demands = v["demands"].as_array().expect("the windows' demands");
        assert_eq!(demands.len(), 6, "{line}");
        assert!(demands.iter().all(|d| d == "mixture" || d == "baseline" || d == "kept"), "{line}");
    }
    // The selection: five candidate weights, each on the 8 training groups with the one
    // selection seed 1001, none on an evaluation group; the chosen one has the lowest J_worst.
    let selection: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("selection.json")).expect("selection.json"))
            .expect("JSON");
    assert_eq!(selection["seeds"], serde_json::json!([1001]), "{selection}");
    assert_eq!(selection["groups"].as_array().map(Vec::len), Some(8), "{selection}");
    let candidates = selection["candidates"].as_array().expect("the candidates");
    let alphas: Vec<f64> = candidates.iter().filter_map(|c| c["alpha"].as_f64()).collect();
    assert_eq!(alphas, [0.0, 0.25, 0.5, 0.75, 1.0], "{selection}");
    let chosen = selection["alpha"].as_f64().expect("the chosen weight");
    let lowest = candidates.iter().filter_map(|c| c["j_worst_s"].as_f64()).fold(f64::MAX, f64::min);
    let chosen_worst = candidates.iter().find(|c| c["alpha"].as_f64() == Some(chosen)).expect("the chosen one");
    assert_eq!(chosen_worst["j_worst_s"].as_f64(), Some(lowest), "{selection}");
    let files: Vec<String> = std::fs::read_dir(tuned.join("selection"))
        .expect("the selection's runs")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|f| f.ends_with(".jsonl"))
        .collect();
    assert_eq!(files.len(), 5 * 8, "{files:?}");
    assert!(files.iter().all(|f| f.contains("@g")), "only training groups (g…), no evaluation group (e…): {files:?}");
    let provenance = std::fs::read_to_string(
        tuned
            .join("selected")
            .join(std::fs::read_to_string(tuned.join("selected/LATEST")).expect("the selected blend").trim())
            .join("provenance.json"),
    )
    .expect("the selected blend's provenance");
    let blend: serde_json::Value = serde_json::from_str(&provenance).expect("JSON");
    assert_eq!(blend["blend"].as_f64(), Some(chosen), "{provenance}");

    // Under shift: every controller on each of the 12 groups with both seeds, each row naming its
    // group and set as the manifest does.
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("results.csv");
    let header: Vec<&str> = csv.lines().next().expect("a header").split(',').collect();
    assert_eq!(header[..4], ["scenario", "controller", "seed", "delay_s"], "{csv}");
    assert_eq!(header[header.len() - 2..], ["group", "set"], "{csv}");
    let mut groups = Vec::new();
    let mut name = None;
    for line in manifest.lines() {
        if let Some(v) = line.strip_prefix("name = ") {
            name = Some(v.trim_matches('"').to_owned());
        }
        if let (Some(v), Some(n)) = (line.strip_prefix("set = "), &name) {
            groups.push((n.clone(), v.trim_matches('"').to_owned()));
        }
    }
    assert_eq!(groups.len(), 12, "{manifest}");
    for controller in ["max-pressure", "marl", "dr-marl"] {
        for (group, set) in &groups {
            let rows: Vec<&str> = csv
                .lines()
                .filter(|l| {
                    l.starts_with(&format!("cologne1,{controller},")) && l.ends_with(&format!(",{group},{set}"))
                })
                .collect();
            assert_eq!(rows.len(), 2, "{controller} on {group}:\n{csv}");
        }
    }
    // A derived group is other demand: its rollouts schedule other vehicle counts than group 0's.
    let vehicles = |group: &str| -> Vec<String> {
        csv.lines()
            .filter(|l| l.starts_with("cologne1,max-pressure,") && l.ends_with(&format!(",{group},training")))
            .map(|l| l.split(',').nth(4).expect("vehicles").to_owned())
            .collect()
    };
    assert_ne!(vehicles("g0-original"), vehicles("g2-volume-1.2"), "{csv}");
    let report = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    assert!(report.contains("## The CB-WCE per scenario") && report.contains("| cologne1 | 4 | 8 |"), "{report}");
    for section in
        ["## Under demand shift: the scenarios", "## cologne1 under demand shift", "| marl | ", "(best classical)"]
    {
        assert!(report.contains(section), "{section}: {report}");
    }
    assert!(report.contains("| e3-west-x2.5-reroute | evaluation |"), "{report}");
    assert!(out.join("shift/cologne1.png").is_file(), "the figure of delay per group");
    // The training table counts the fine-tuning's own update, after marl's.
    assert!(report.contains("| cologne1 | dr-marl | 1 (0) |"), "{report}");
    assert!(report.contains("## DR-MARL's blend, chosen on the training groups"), "{report}");
    assert_eq!(done["init_version"], marl["version"], "{done}");

    // The folder keeps its configuration: another one into it is refused, naming both.
    let other = dir.path().join("other.toml");
    std::fs::write(&other, text.replace("seeds = 2", "seeds = 3")).expect("the other config");
    let refused = pipeline(&other);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("other.toml") && stderr.contains("pipeline.toml"), "{stderr}");
}
