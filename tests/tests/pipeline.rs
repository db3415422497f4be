//! The smoke pipeline end to end with real processes and real SUMO: `launcher pipeline --config
//! configs/smoke.toml` runs the baseline, the CB-WCE, DR-MARL and its co-trained variant, the
//! evaluation of every controller on groups 0–8, and writes the report; the test reads every table
//! and figure back, reads the stages' TensorBoard curves with TensorBoard's own reader, then runs
//! the command again and checks that every stage is skipped.

use integration_tests::{binary, root};
use plumbing::events::RolloutRecord;
use std::process::Command;

fn pipeline(out: &std::path::Path) -> std::process::Output {
    Command::new(binary("launcher"))
        .current_dir(root())
        .args(["pipeline", "--config", "configs/smoke.toml", "--out"])
        .arg(out)
        .output()
        .expect("launcher pipeline starts")
}

/// A PNG: the signature, then an IHDR chunk with a non-empty size.
fn assert_png(path: &std::path::Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
    let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
    assert!(width >= 400 && height >= 300, "{}: {width}×{height}", path.display());
    assert!(bytes.len() > 10_000, "{} holds almost nothing ({} bytes)", path.display(), bytes.len());
}

#[test]
fn the_smoke_pipeline_runs_end_to_end_and_its_report_has_every_table_and_figure() {
    let out_guard = tempfile::tempdir().expect("a temporary directory");
    let out = out_guard.path().to_path_buf();
    let run = pipeline(&out);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "the pipeline failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("\"report\""), "no report line: {stdout}");

    // Every stage finished and recorded what it did.
    for stage in ["clone", "baseline", "estimator", "dr-marl", "dr-marl-cotrain"] {
        let done: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(stage).join("done.json")).unwrap()).unwrap();
        assert!(done["simulated_s"].as_u64().unwrap() > 0, "{stage}: {done}");
    }
    let baseline: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("baseline/done.json")).unwrap()).unwrap();
    let dr: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dr-marl/done.json")).unwrap()).unwrap();
    assert!(baseline["version"].as_u64().unwrap() >= 3);
    // DR-MARL continues the baseline's version count (initialised from it).
    assert!(dr["version"].as_u64().unwrap() >= baseline["version"].as_u64().unwrap() + 2, "{dr}");

    // Held episodes (smoke.toml: `dr_marl.held_share = 0.75`): the fine-tuning's scheduler held
    // some episodes on one training group for every window they had, and gave the others the
    // estimator's mixtures (the draws are the scheduler seed's, so which ones is fixed).
    let log = std::fs::read_to_string(out.join("dr-marl/logs/scheduler.log")).unwrap();
    let mut episodes: std::collections::BTreeMap<(String, u64, u64), Vec<plumbing::events::WindowEvent>> =
        std::collections::BTreeMap::new();
    for line in log.lines() {
        if let Some(plumbing::events::Event::Window(w)) = plumbing::events::Event::parse(line) {
            episodes.entry((w.actor_id.clone(), w.run_id, w.episode_id)).or_default().push(w);
        }
    }
    let mut held = 0;
    for (key, windows) in &episodes {
        let Some(group) = windows[0].held_group else {
            assert!(windows.iter().all(|w| w.held_group.is_none()), "{key:?}: {windows:?}");
            continue;
        };
        held += 1;
        for w in windows {
            assert_eq!(w.held_group, Some(group), "{key:?}: every window of a held episode holds its group");
            let one_hot: Vec<f32> = (0..8).map(|k| if k == group { 1.0 } else { 0.0 }).collect();
            assert_eq!(w.weights, one_hot, "{key:?}");
        }
    }
    assert!(held >= 1 && held < episodes.len(), "{held} of {} fine-tuning episodes held", episodes.len());

    // The baseline stage (and its clone part) ran the even demand only, from t = 0: every episode
    // line of its actors says so (no warm-up, every window the baseline), and the clone's update
    // trained on max-pressure's demonstrations (smoke.toml: `init = "max-pressure"`, one
    // demonstration update).
    let mut episodes = 0;
    let mut demonstrations = 0;
    for (stage, actor) in [("clone", "actor-0"), ("clone", "actor-1"), ("baseline", "actor-0"), ("baseline", "actor-1")]
    {
        let log = std::fs::read_to_string(out.join(format!("{stage}/logs/{actor}.log"))).unwrap();
        for line in log.lines().filter(|l| l.contains("\"event\":\"episode\"")) {
            let e: serde_json::Value = serde_json::from_str(line).unwrap();
            assert_eq!(e["warmup_s"], 0, "{line}");
            assert_eq!(e["warmup_demand"], "baseline", "{line}");
            let windows = e["window_demands"].as_array().unwrap();
            assert!(!windows.is_empty() && windows.iter().all(|w| w == "baseline"), "{line}");
            episodes += 1;
            demonstrations += usize::from(e["demonstration"] == true);
        }
    }
    assert!(episodes >= 6, "the baseline's actors reported {episodes} episodes");
    assert!(demonstrations >= 2 && demonstrations < episodes, "{demonstrations} of {episodes} were demonstrations");
    let updates = std::fs::read_to_string(out.join("clone/updates.jsonl")).unwrap();
    let first = updates.lines().next().unwrap();
    let Some(plumbing::events::Event::Update(update)) = plumbing::events::Event::parse(first) else {
        panic!("not an update line: {first}")
    };
    assert!(update.stats.samples_demonstration > 0, "{first}");
    assert!(update.stats.expert_agreement.is_some(), "{first}");

    // results.csv: one row per controller, group and rollout (8 controllers × 9 groups × 1; with
    // `dr_marl.blend` the fine-tuned weights run as `dr-marl-tuned`, the blends as `dr-marl` and
    // `dr-marl-cotrain`).
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 8 * 9, "{csv}");
    let controllers =
        ["fixed-time", "webster", "max-pressure", "mp-clone", "marl", "dr-marl-tuned", "dr-marl", "dr-marl-cotrain"];
    for controller in controllers {
        assert_eq!(rows.iter().filter(|r| r.starts_with(&format!("{controller},"))).count(), 9, "{controller}");
    }
    // The records are real rollouts: traffic moved and was measured.
    let text = std::fs::read_to_string(out.join("evaluation/marl-group-7.jsonl")).unwrap();
    let record: RolloutRecord = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!((record.group, record.seconds, record.queue_series.len()), (7, 120, 12));
    assert!(record.inserted > 50 && record.mean_speed > 0.5, "{record:?}");
    assert!(record.policy_version.unwrap() >= 3);
    // The blends name what they were made of, and act with the fine-tuned policy's version (for
    // `dr-marl`, chosen among blends, below).
    let stage = "dr-marl-cotrain";
    let text = std::fs::read_to_string(out.join(stage).join("blend/blend/provenance.json")).unwrap();
    let provenance: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(provenance["blend"], 0.5, "{text}");
    assert!(provenance["baseline"].as_str().unwrap().contains("baseline/checkpoints"), "{text}");
    assert!(provenance["tuned"].as_str().unwrap().contains(&format!("{stage}/checkpoints")), "{text}");
    let blended = std::fs::read_to_string(out.join(format!("evaluation/{stage}-group-7.jsonl"))).unwrap();
    let blended: RolloutRecord = serde_json::from_str(blended.lines().next().unwrap()).unwrap();
    assert_eq!(blended.policy_version, provenance["tuned_version"].as_u64(), "{text}");

    // The selection (smoke.toml: `[dr_marl] selection`, `candidates = "blends"`): every
    // checkpoint the fine-tuning wrote, blended toward the baseline, ran on the held-in groups
    // 0–7 only, with the validation seeds; the chosen one is the evaluated `dr-marl`.
    let chosen: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("selection/chosen.json")).unwrap()).unwrap();
    let validation = out.join("selection/validation");
    let mut candidates = std::collections::BTreeSet::new();
    for entry in std::fs::read_dir(&validation).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(stem) = name.strip_suffix(".jsonl") else { continue };
        let (candidate, group) = stem.rsplit_once("-group-").unwrap();
        assert!(group.parse::<u32>().unwrap() < 8, "{name}: the held-out group is never validated on");
        let record: RolloutRecord =
            serde_json::from_str(std::fs::read_to_string(entry.path()).unwrap().lines().next().unwrap()).unwrap();
        assert_eq!(record.seed, 2000, "{name}: validation seeds are not evaluation seeds");
        candidates.insert(candidate.to_owned());
    }
    let archived: Vec<String> = std::fs::read_dir(out.join("dr-marl/trajectory"))
        .unwrap()
        .flatten()
        .map(|e| format!("{}-blend-0.5", e.file_name().to_string_lossy()))
        .collect();
    assert!(!archived.is_empty() && archived.iter().all(|a| candidates.contains(a)), "{archived:?} {candidates:?}");
    assert_eq!(candidates.len(), archived.len(), "blends only: {candidates:?}");
    let label = chosen["label"].as_str().unwrap();
    assert!(candidates.contains(label), "{chosen}");
    assert_eq!(chosen["candidates"], "blends", "{chosen}");
    for group in 0..8 {
        assert!(validation.join(format!("{label}-group-{group}.jsonl")).is_file(), "{label} on group {group}");
    }
    // The chosen blend was made of its archived checkpoint and the baseline, and acts with the
    // checkpoint's version.
    let policy = std::path::PathBuf::from(chosen["policy"].as_str().unwrap());
    let text = std::fs::read_to_string(policy.join("blend/provenance.json")).unwrap();
    let provenance: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(provenance["blend"], 0.5, "{text}");
    assert!(provenance["baseline"].as_str().unwrap().contains("baseline/checkpoints"), "{text}");
    let update = label.strip_suffix("-blend-0.5").unwrap();
    assert!(provenance["tuned"].as_str().unwrap().ends_with(&format!("dr-marl/trajectory/{update}")), "{text}");
    assert_eq!(chosen["policy_version"].as_u64(), provenance["tuned_version"].as_u64(), "{text}");
    let evaluated = std::fs::read_to_string(out.join("evaluation/dr-marl-group-0.jsonl")).unwrap();
    let evaluated: RolloutRecord = serde_json::from_str(evaluated.lines().next().unwrap()).unwrap();
    assert_eq!(evaluated.policy_version, chosen["policy_version"].as_u64(), "{chosen}");

    // report.md: the paper's tables, the worst-case sentence, the full tables, the figures.
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "## Budget",
        "## Table 1",
        "## Table 2",
        "**Worst case.**",
        "## All controllers — queue",
        "## All controllers — speed",
        "## All controllers — travel time",
        "J_worst (group)",
        "CVaR",
        "## Paired differences over the same seeds",
        "### dr-marl − marl",
        "### dr-marl − dr-marl-tuned",
        "### dr-marl-tuned − marl",
        "DR-MARL as evaluated (`dr_marl.selection`)",
        "## Selection of the evaluated DR-MARL",
        "- J_worst queue: no bootstrap",
    ] {
        assert!(report.contains(needle), "report.md lacks `{needle}`:\n{report}");
    }
    let table1: Vec<&str> = report
        .split("## Table 1")
        .nth(1)
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("| ") && l.chars().nth(2).is_some_and(|c| c.is_ascii_digit()))
        .take_while(|l| !l.is_empty())
        .collect();
    assert!(table1.len() >= 9, "Table 1 has {} group rows", table1.len());
    let mut figures = 0;
    for line in report.lines().filter(|l| l.starts_with("![")) {
        let file = line.split('(').nth(1).unwrap().trim_end_matches(')');
        assert_png(&out.join(file));
        figures += 1;
    }
    // Queue and speed per controller (16), worst groups (2), estimator weights and objective,
    // training, travel time on the worst group and the even demand (one figure when they are the
    // same group), the per-intersection heat map, and the 3 sumo-gui snapshots.
    let worst_is_even = report.contains("### Group 0 (the worst group)");
    assert_eq!(figures, 8 * 2 + 2 + 2 + 1 + if worst_is_even { 1 } else { 2 } + 1 + 3, "{report}");
    for needle in [
        "## CB-WCE training",
        "## Trips",
        "waited > 120 s",
        "fig-travel-time-group-0.png",
        "fig-intersection-queue.png",
        "## Snapshots",
        "evaluation/snapshots/max-pressure-group-",
        "evaluation/snapshots/dr-marl-group-",
    ] {
        assert!(report.contains(needle), "report.md lacks `{needle}`:\n{report}");
    }
    // Every rollout left its trips beside its record, and the record its per-intersection queues.
    assert_eq!(record.intersection_queue.len(), 9, "{record:?}");
    let trips = std::fs::read_to_string(out.join("evaluation/trips/marl-group-7-r0.trips.csv")).unwrap();
    let mut rows = trips.lines();
    assert_eq!(rows.next(), Some("depart_s,travel_time_s,waiting_time_s,time_loss_s,arrived"));
    let arrived = rows.filter(|l| l.ends_with(",true")).count() as u64;
    assert_eq!(arrived, record.throughput, "the trips that arrived are the record's throughput");
    for f in launcher::pipeline::report::FIGURES {
        assert!(report.contains(f), "report.md does not show {f}");
    }

    tensorboard_curves(&out);

    // A second run finds every stage and job done and only rebuilds the report.
    let again = pipeline(&out);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{stderr}");
    assert_eq!(stderr.lines().filter(|l| l.ends_with("skipped")).count(), 6, "{stderr}");
    assert!(stderr.contains("0 jobs to run"), "{stderr}");
}

/// TensorBoard's own reader (`tests/python/tensorboard_read.py`, TensorBoard pinned in `.venv` by
/// `make deploy-tools`) on `OUT/tensorboard`: {run: {tag: [[step, value], …]}}.
fn read_with_tensorboard(logdir: &std::path::Path) -> serde_json::Value {
    let python = root().join(".venv/bin/python");
    let out = Command::new(&python)
        .arg(root().join("tests/python/tensorboard_read.py"))
        .arg(logdir)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "TensorBoard's reader failed (is tensorboard in .venv? `make deploy-tools`): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader prints JSON")
}

/// Every training stage wrote its learner's scalars, one value per policy version at increasing
/// environment steps, equal to its update lines; the CB-WCE its objective per iteration; the
/// schedulers their windows; the evaluation J_avg and J_worst per controller.
fn tensorboard_curves(out: &std::path::Path) {
    let runs = read_with_tensorboard(&out.join("tensorboard"));
    let series = |run: &str, tag: &str| -> Vec<(i64, f64)> {
        runs[run][tag]
            .as_array()
            .unwrap_or_else(|| panic!("run {run} has no tag {tag}: {}", runs[run]))
            .iter()
            .map(|p| (p[0].as_i64().unwrap(), p[1].as_f64().unwrap()))
            .collect()
    };
    for stage in ["clone", "baseline", "dr-marl", "dr-marl-cotrain"] {
        let updates: Vec<plumbing::events::UpdateEvent> =
            std::fs::read_to_string(out.join(stage).join("updates.jsonl"))
                .unwrap()
                .lines()
                .filter_map(|l| match plumbing::events::Event::parse(l) {
                    Some(plumbing::events::Event::Update(u)) => Some(u),
                    _ => None,
                })
                .collect();
        let reward = series(stage, "train/mean_episode_reward");
        assert_eq!(reward.len(), updates.len(), "{stage}: one reward per policy version");
        assert!(
            reward.windows(2).all(|w| w[0].0 < w[1].0) && reward[0].0 > 0,
            "{stage}: env steps increase: {reward:?}"
        );
        for ((_, value), update) in reward.iter().zip(&updates) {
            assert!((value - update.mean_episode_reward).abs() <= 1e-3 * update.mean_episode_reward.abs().max(1.0));
        }
        let versions: Vec<f64> = series(stage, "train/policy_version").iter().map(|p| p.1).collect();
        let expected: Vec<f64> = updates.iter().map(|u| u.stats.policy_version as f64).collect();
        assert_eq!(versions, expected, "{stage}");
        for tag in ["train/can_act_share", "train/env_steps_per_s", "train/update_s", "ppo/approx_kl", "ppo/entropy"] {
            assert_eq!(series(stage, tag).len(), updates.len(), "{stage}: {tag}");
        }
        assert!(!series(stage, "scheduler/windows_served").is_empty(), "{stage}: its scheduler's windows");
    }
    assert!(!series("clone", "clone/expert_agreement").is_empty(), "the clone's agreement with max-pressure");
    let objective = series("estimator", "estimator/objective_s");
    let steps: Vec<i64> = objective.iter().map(|p| p.0).collect();
    assert_eq!(steps, (1..=steps.len() as i64).collect::<Vec<_>>(), "one objective per CB-WCE iteration");
    assert_eq!(series("estimator", "estimator/mean_weight_group_7").len(), steps.len());
    for controller in ["max-pressure", "marl", "dr-marl"] {
        let run = format!("evaluation/{controller}");
        let groups: Vec<i64> = series(&run, "eval/queue_group_mean").iter().map(|p| p.0).collect();
        assert_eq!(groups, (0..9).collect::<Vec<_>>(), "{run}");
        let worst = series(&run, "eval/j_worst_queue");
        let means: Vec<f64> = series(&run, "eval/queue_group_mean").iter().map(|p| p.1).collect();
        assert_eq!(worst.len(), 1);
        assert!((worst[0].1 - means.iter().copied().fold(f64::MIN, f64::max)).abs() < 1e-3, "{run}: {worst:?}");
    }
}
