//! The scheduler's demand mixtures on a scenario from files (issue 29, Deliver 2), with real
//! processes on real SUMO: `actor network derive` writes cologne1's demand groups, a real
//! `scheduler` hands out mixtures over the training groups, and a real `actor network
//! train-worker --groups … --scheduler …` (a frozen phase-competition policy) draws each 600 s
//! window's vehicles from them. A one-hot mixture gives exactly that group's vehicles, window by
//! window; a training scheduler's CB-WCE runs its iterations on the city's window reports; a
//! scheduler without groups, or groups without a scheduler, are refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use integration_tests::{Child, binary, cluster, poll_until, root};

const TOKEN: &str = "test-token-mixtures";
/// cologne1's window (RESCO's) and the scheduler's.
const BEGIN: f64 = 25200.0;
const WINDOW: f64 = 600.0;
const WINDOWS: usize = 6;

fn derive(dir: &Path) -> PathBuf {
    let spec = dir.join("spec.toml");
    std::fs::write(
        &spec,
        "[[group]]\nname = \"g0\"\nset = \"training\"\n\
         [[group]]\nname = \"g1-thin\"\nset = \"training\"\nseed = 1\nsteps = [{ volume = { factor = 0.5 } }]\n\
         [[group]]\nname = \"g2-dense\"\nset = \"training\"\nseed = 2\nsteps = [{ volume = { factor = 1.5 } }]\n\
         [[group]]\nname = \"e0\"\nset = \"evaluation\"\nseed = 3\nsteps = [{ volume = { factor = 1.3 } }]\n",
    )
    .unwrap();
    let out = dir.join("groups");
    let run = integration_tests::derive_groups("cologne1", &spec, &out);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    out
}

/// Departures per scheduler window of a derived group's file.
fn per_window(file: &Path) -> Vec<usize> {
    let text = std::fs::read_to_string(file).unwrap();
    let mut counts = vec![0usize; WINDOWS];
    for part in text.split(" depart=\"").skip(1) {
        let depart: f64 = part[..part.find('"').unwrap()].parse().unwrap();
        let w = ((depart - BEGIN) / WINDOW).floor();
        if (0.0..WINDOWS as f64).contains(&w) {
            counts[w as usize] += 1;
        }
    }
    counts
}

/// A freshly initialised phase-competition policy for cologne1: a learner started with its
/// description and stopped at once writes `update-00000000`.
fn initial_policy(dir: &Path) -> PathBuf {
    let describe = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "describe", "--resco", "cologne1"])
        .output()
        .expect("actor network describe runs");
    assert!(describe.status.success(), "{}", String::from_utf8_lossy(&describe.stderr));
    let description = dir.join("cologne1.describe.json");
    std::fs::write(&description, &describe.stdout).unwrap();
    let checkpoints = dir.join("policy");
    let mut command = Command::new(binary("learner"));
    command
        .args(["serve-train", "--listen", "127.0.0.1:0", "--config"])
        .arg(root().join("configs/network/learner.toml"))
        .arg("--describe")
        .arg(&description)
        .arg("--checkpoint-dir")
        .arg(&checkpoints)
        .env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    learner.wait_address("listening");
    learner.signal(libc::SIGTERM);
    let exit = learner.wait_exit(Duration::from_secs(30)).expect("the learner stops");
    assert!(exit.success(), "{exit:?}");
    assert!(checkpoints.join("LATEST").is_file(), "the initial policy checkpoint");
    checkpoints
}

fn start_scheduler(config: &Path, args: &[&str]) -> (Child, String) {
    let mut command = Command::new(binary("scheduler"));
    command.args(["serve", "--listen", "127.0.0.1:0", "--config"]).arg(config).args(args).env("LEARNER_TOKEN", TOKEN);
    let mut scheduler = Child::spawn(command);
    let url = format!("http://{}", scheduler.wait_address("listening"));
    (scheduler, url)
}

/// One episode of cologne1 under `scheduler`'s mixtures (SUMO on `backend`); the actor's
/// episode line.
fn one_episode(groups: &Path, policy: &Path, scheduler: &str, seed: u64, backend: &str) -> serde_json::Value {
    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .args(["--backend", backend, "network", "train-worker", "--resco", "cologne1", "--groups"])
        .arg(groups)
        .args(["--scheduler", scheduler, "--frozen-policy"])
        .arg(policy)
        .args(["--actor-id", &format!("city-{seed}"), "--seed", &seed.to_string(), "--episodes", "1"])
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    let line = actor
        .wait_for_line("\"event\":\"episode\"", Duration::from_secs(300))
        .unwrap_or_else(|| panic!("no episode line; seen: {:?}", actor.seen));
    let exit = actor.wait_exit(Duration::from_secs(60)).expect("the actor stops after its episode");
    assert!(exit.success(), "actor: {exit:?}\n{}", actor.drain().join("\n"));
    serde_json::from_str(&line).unwrap()
}

fn counts(v: &serde_json::Value, key: &str) -> Vec<usize> {
    v[key].as_array().unwrap_or_else(|| panic!("{key} in {v}")).iter().map(|x| x.as_u64().unwrap() as usize).collect()
}

#[test]
fn a_scheduler_mixes_a_citys_derived_groups_window_by_window_and_its_cb_wce_trains_on_them() {
    let dir_guard = tempfile::tempdir().unwrap();
    let dir = dir_guard.path();
    let groups = derive(dir);
    let policy = initial_policy(dir);
    let dense = per_window(&groups.join("g2-dense.rou.xml"));
    let thin = per_window(&groups.join("g1-thin.rou.xml"));
    let original = per_window(&groups.join("g0.rou.xml"));
    assert!(dense.iter().sum::<usize>() > original.iter().sum::<usize>(), "{dense:?} {original:?}");

    // 1. A one-hot mixture on the dense group: every window gets exactly its vehicles.
    let config = dir.join("scheduler.toml");
    std::fs::write(&config, "[scheduler]\nmode = \"fixed\"\ngroup = 2\n[estimator]\ncontext_dim = 2\ngroups = 3\n")
        .unwrap();
    let (mut scheduler, url) = start_scheduler(&config, &[]);
    let episode = one_episode(&groups, &policy, &url, 1, "auto");
    assert_eq!(episode["demands"], serde_json::json!(vec!["mixture"; WINDOWS]), "{episode}");
    assert_eq!(counts(&episode, "window_vehicles"), dense, "{episode}");
    // Over TraCI the vehicles are handed in by another path (ADD_FULL): the same episode.
    let traci = one_episode(&groups, &policy, &url, 1, "traci");
    for key in ["window_vehicles", "vehicles", "arrived", "teleports", "delay_s", "never_inserted", "team_reward_sum"] {
        assert_eq!(traci[key], episode[key], "{key}: TraCI {traci} against {episode}");
    }
    assert_eq!(
        episode["vehicles"].as_u64(),
        Some(dense.iter().sum::<usize>() as u64),
        "RESCO's delay counts each: {episode}"
    );
    assert!(
        episode["arrived"].as_u64().unwrap() > dense.iter().sum::<usize>() as u64 / 2,
        "the vehicles drive: {episode}"
    );
    assert!(episode["delay_s"].as_f64().unwrap() > 0.0, "{episode}");
    let s = cluster::scheduler_status(&url).unwrap();
    // Two episodes of six windows, each closed by the next report or the episode's end (an actor may open the
    // next episode's first window before it stops).
    assert_eq!(s.tuples, 2 * WINDOWS as u64, "a closed decision per window of the two episodes: {s:?}");
    assert!(s.reports > 2 * WINDOWS as u64 && s.reports_rejected == 0, "{s:?}");
    scheduler.signal(libc::SIGTERM);
    scheduler.wait_exit(Duration::from_secs(20)).expect("the scheduler stops");

    // 2. A training scheduler: its CB-WCE samples mixtures over the three groups, and trains on
    // the city's window reports (6 tuples per episode).
    let config = dir.join("training.toml");
    std::fs::write(&config, "[estimator]\ncontext_dim = 2\ngroups = 3\n").unwrap();
    let estimator = dir.join("estimator");
    let est = estimator.to_str().unwrap();
    let (mut scheduler, url) = start_scheduler(
        &config,
        &["--mode", "training", "--batch-tuples", "5", "--iterations", "1", "--checkpoint-dir", est],
    );
    let episode = one_episode(&groups, &policy, &url, 2, "auto");
    assert_eq!(episode["demands"], serde_json::json!(vec!["mixture"; WINDOWS]), "{episode}");
    let drawn = counts(&episode, "window_vehicles");
    for w in 0..WINDOWS {
        let most = original[w] + thin[w] + dense[w];
        assert!(drawn[w] <= most, "window {w}: {drawn:?} of at most {most}");
    }
    let s = poll_until(
        Duration::from_secs(60),
        "an estimator iteration",
        || cluster::scheduler_status(&url).ok(),
        |s| s.iterations >= 1,
    );
    assert!(s.tuples >= WINDOWS as u64 - 1, "{s:?}");
    assert_eq!(s.last_mean_weights.len(), 3, "{s:?}");
    assert!(s.last_mean_reward_s > 0.0, "the city's waiting time was reported: {s:?}");
    assert!(estimator.join("LATEST").is_file());
    scheduler.signal(libc::SIGTERM);
    scheduler.wait_exit(Duration::from_secs(30)).expect("the scheduler stops");

    // A group's file runs on RESCO's scenario in place of its routes (RESCO's net, window,
    // lights and timing): the evaluation under shift's rollout. It schedules the group's vehicles.
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "evaluate", "--resco", "cologne1", "--controller", "max-pressure"])
        .args(["--seeds", "1", "--routes"])
        .arg(groups.join("g2-dense.rou.xml"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let record: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().expect("a record")).unwrap();
    assert_eq!(record["vehicles"].as_u64(), Some(dense.iter().sum::<usize>() as u64), "{record}");

    // 3. Refusals, by name, before anything runs.
    let refused = |args: &[&str]| {
        let out = Command::new(binary("actor"))
            .current_dir(root())
            .args(["network", "train-worker", "--resco", "cologne1", "--frozen-policy"])
            .arg(&policy)
            .args(args)
            .env("LEARNER_TOKEN", TOKEN)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = refused(&["--scheduler", "http://127.0.0.1:1"]);
    assert!(e.contains("give --groups DIR"), "{e}");
    let e = refused(&["--groups", groups.to_str().unwrap()]);
    assert!(e.contains("give --scheduler URL"), "{e}");
    let e = refused(&["--groups", dir.to_str().unwrap(), "--scheduler", "http://127.0.0.1:1"]);
    assert!(e.contains("groups.toml"), "{e}");
}
