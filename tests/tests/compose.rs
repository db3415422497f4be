//! The compose file on the real Docker engine: the image is built from the workspace's release
//! binaries (`deploy/build-image.sh`), `deploy/compose.yaml` brings up a learner, the scheduler
//! (fixed even mixture) and 3 actors, an
//! actor container is killed twice (by `docker kill`, then as a crash) and training goes on, the
//! replacements rejoin as new runs, a stop leaves the learner's final checkpoint in the volume,
//! and the learner started again resumes from it.
//!
//! Needs a Docker engine and the compose tool. Where `docker info` does not answer, the test
//! prints plainly that it did not run and returns. Its JSON lines (prefixed `compose:`) say what
//! it saw: versions reached, the actors the learner saw, what each kill did.

use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::cluster::{self, chunks_of, random_token, summary, wait_status};
use integration_tests::docker::{build_image, engine, inspect, run, text};
use integration_tests::root;

/// `docker compose` (the plugin) or `docker-compose` (the standalone tool), whichever answers.
fn compose_tool() -> Option<Vec<String>> {
    let answers =
        |args: &[&str]| Command::new(args[0]).args(&args[1..]).output().map(|o| o.status.success()).unwrap_or(false);
    if answers(&["docker", "compose", "version"]) {
        return Some(vec!["docker".into(), "compose".into()]);
    }
    if answers(&["docker-compose", "version"]) {
        return Some(vec!["docker-compose".into()]);
    }
    None
}

/// One compose project of this test; `down -v` (containers, network, volume) and the test's
/// image tag are removed on drop, pass or fail.
struct Project {
    tool: Vec<String>,
    name: String,
    file: std::path::PathBuf,
    env: Vec<(&'static str, String)>,
    image: String,
}

impl Project {
    fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(&self.tool[0]);
        command.args(&self.tool[1..]).arg("-f").arg(&self.file).args(["-p", &self.name]).args(args);
        command.envs(self.env.iter().map(|(k, v)| (*k, v.as_str())));
        command
    }

    fn run(&self, args: &[&str]) -> String {
        text(&run(&mut self.command(args)))
    }

    /// The container ids of a service, in a stable order.
    fn containers(&self, service: &str) -> Vec<String> {
        let mut ids: Vec<String> = self.run(&["ps", "-q", service]).lines().map(str::to_owned).collect();
        ids.sort();
        ids
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        let _ = self.command(&["down", "-v", "--timeout", "30"]).output();
        let _ = Command::new("docker").args(["rmi", &self.image]).output();
    }
}

#[test]
fn compose_trains_survives_actor_kills_and_checkpoints_on_down() {
    let started = Instant::now();
    let server = match engine() {
        Ok(server) => server,
        Err(why) => {
            integration_tests::unavailable("compose", &why);
            return;
        }
    };
    let Some(tool) = compose_tool() else {
        integration_tests::unavailable(
            "compose",
            &format!("Docker {server} answers, but neither `docker compose` nor `docker-compose` does"),
        );
        return;
    };
    println!("{}", serde_json::json!({"compose": "engine", "server": server, "tool": tool.join(" ")}));

    // The image, from the release binaries this test run was built with.
    let image = format!("dr-marl-traffic:compose-test-{}", std::process::id());
    println!("compose: {}", build_image(&image));

    let project = Project {
        tool,
        name: format!("drmarl-test-{}", std::process::id()),
        file: root().join("deploy/compose.yaml"),
        env: vec![
            ("LEARNER_TOKEN", random_token()),
            ("TRAFFIC_IMAGE", image.clone()),
            // A free loopback port: the test reads the learner's status through it.
            ("LEARNER_PUBLISH", "127.0.0.1:".into()),
            ("LEARNER_ROLLOUTS", "2".into()),
            ("LEARNER_CHECKPOINT_EVERY", "0".into()),
            ("ACTOR_HORIZON", "120".into()),
            ("ACTOR_CHUNK_STEPS", "60".into()),
            ("ACTOR_WINDOW_S", "60".into()),
            ("ACTOR_WARMUP_S", "30".into()),
            ("SCHEDULER_PUBLISH", "127.0.0.1:".into()),
        ],
        image: image.clone(),
    };
    project.run(&["up", "-d", "--scale", "actor=3"]);
    let published = project.run(&["port", "learner", "50051"]);
    let url = format!("http://{published}");
    let scheduler_url = format!("http://{}", project.run(&["port", "scheduler", "50061"]));
    let actors = project.containers("actor");
    assert_eq!(actors.len(), 3, "three actor containers: {actors:?}");
    // An actor's id is `<host name>-<pid>`, and a container's host name is its short id.
    let short = |id: &str| id[..12].to_owned();

    let s = wait_status(&url, Duration::from_secs(240), "3 policy versions with all 3 actors", |s| {
        s.policy_version >= 3 && actors.iter().all(|a| chunks_of(s, &short(a)).iter().any(|&(_, c, _)| c > 0))
    })
    .unwrap_or_else(|e| panic!("{e}\nlearner logs:\n{}", project.run(&["logs", "--tail", "30", "learner"])));
    let sched = cluster::scheduler_status(&scheduler_url).unwrap_or_else(|e| panic!("{e}"));
    assert!(sched.reports >= 3 && sched.reports_rejected == 0, "every actor reports its windows: {sched:?}");
    println!(
        "{}",
        serde_json::json!({"compose": "trained", "after_s": started.elapsed().as_secs(), "status": summary(&s),
            "scheduler": cluster::scheduler_summary(&sched)})
    );

    // 1. `docker kill` (SIGKILL through the engine): Docker does not restart a container killed
    //    through its API, so the training must go on with two, and scaling back up replaces it.
    let killed = short(&actors[0]);
    let old_runs: Vec<u64> = chunks_of(&s, &killed).iter().map(|r| r.0).collect();
    run(Command::new("docker").args(["kill", &actors[0]]));
    let deadline = Instant::now() + Duration::from_secs(10);
    let exit = loop {
        let state = inspect(&actors[0], "{{.State.Status}} {{.State.ExitCode}}");
        if state != "running 0" || Instant::now() > deadline {
            break state;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(exit, "exited 137", "the killed container's state (SIGKILL: 128 + 9)");
    let at_kill = s.policy_version;
    let s = wait_status(&url, Duration::from_secs(120), "2 more versions after the kill", |s| {
        s.policy_version >= at_kill + 2 && chunks_of(s, &killed).iter().all(|&(_, _, connected)| !connected)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{}",
        serde_json::json!({"compose": "docker kill", "container": killed, "state": exit,
            "version_at_kill": at_kill, "version_after": s.policy_version, "status": summary(&s)})
    );
    project.run(&["up", "-d", "--no-recreate", "--scale", "actor=3"]);
    let s = wait_status(&url, Duration::from_secs(120), "the replaced actor's chunks as a new run", |s| {
        chunks_of(s, &killed).iter().any(|&(run, chunks, _)| !old_runs.contains(&run) && chunks > 0)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{}",
        serde_json::json!({"compose": "rejoined after scale-up", "container": killed,
            "runs": chunks_of(&s, &killed), "policy_version": s.policy_version})
    );

    // 2. A crash (SIGKILL to the actor's process from outside the engine): `restart: on-failure`
    //    brings the same container back by itself.
    let crashed = short(&actors[1]);
    let old_runs: Vec<u64> = chunks_of(&s, &crashed).iter().map(|r| r.0).collect();
    let pid: i32 = inspect(&actors[1], "{{.State.Pid}}").parse().expect("a pid");
    // SAFETY: kill(2) on the pid Docker reports for the actor container's first process.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "SIGKILL to pid {pid}");
    let at_crash = s.policy_version;
    let s = wait_status(&url, Duration::from_secs(120), "the crashed actor back as a new run", |s| {
        chunks_of(s, &crashed).iter().any(|&(run, chunks, _)| !old_runs.contains(&run) && chunks > 0)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    let restarts = inspect(&actors[1], "{{.RestartCount}}");
    assert_eq!(restarts, "1", "restart: on-failure restarted the crashed container once");
    println!(
        "{}",
        serde_json::json!({"compose": "crash", "container": crashed, "restart_count": restarts,
            "version_at_crash": at_crash, "policy_version": s.policy_version, "runs": chunks_of(&s, &crashed)})
    );
    let s =
        wait_status(&url, Duration::from_secs(120), "2 more versions", |t| t.policy_version >= s.policy_version + 2)
            .unwrap_or_else(|e| panic!("{e}"));
    let seen: std::collections::BTreeSet<&str> = s.runs.iter().map(|r| r.actor_id.as_str()).collect();
    let sched_after = cluster::scheduler_status(&scheduler_url).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        sched_after.reports > sched.reports && sched_after.tuples > 0,
        "the scheduler still hears: {sched_after:?}"
    );
    println!(
        "{}",
        serde_json::json!({"compose": "training went on", "policy_version": s.policy_version,
            "actor_ids_seen": seen, "runs_seen": s.runs.len(), "env_steps_per_s": s.env_steps_per_s,
            "scheduler": cluster::scheduler_summary(&sched_after)})
    );

    // 3. A stop (what `down` does first): SIGTERM, and the learner writes its final checkpoint.
    let learner = project.containers("learner");
    let stopping = Instant::now();
    project.run(&["stop", "--timeout", "60"]);
    let stop_s = stopping.elapsed().as_secs_f64();
    let exit = inspect(&learner[0], "{{.State.ExitCode}}");
    assert_eq!(exit, "0", "the learner exits cleanly on SIGTERM");
    let logs = project.run(&["logs", "--no-color", "learner"]);
    let checkpoint = logs
        .lines()
        .filter_map(|l| l.split_once('{').map(|(_, rest)| format!("{{{rest}")))
        .filter_map(|l| match plumbing::events::Event::parse(&l) {
            Some(plumbing::events::Event::Checkpoint(checkpoint)) => Some(checkpoint),
            _ => None,
        })
        .next_back()
        .unwrap_or_else(|| panic!("no checkpoint line in the learner's logs:\n{logs}"));
    assert!(checkpoint.policy_version >= Some(s.policy_version), "{checkpoint:?}");
    // The checkpoint is in the volume: copied out of the stopped learner, LATEST names it.
    // `docker cp` into a path that does not exist yet creates it as the copy of the folder.
    let copy_guard = tempfile::tempdir().expect("a temporary directory");
    let copy = copy_guard.path().join("checkpoints");
    run(Command::new("docker").args(["cp", &format!("{}:/data/checkpoints", learner[0])]).arg(&copy));
    let latest = std::fs::read_to_string(copy.join("LATEST")).expect("LATEST in the volume");
    let path = checkpoint.path.to_string_lossy().into_owned();
    assert!(path.ends_with(latest.trim()), "LATEST {latest:?} names the final checkpoint {path}");
    assert!(copy.join(latest.trim()).join("model.bpk").is_file(), "the model is in the volume");
    println!(
        "{}",
        serde_json::json!({"compose": "stopped", "stop_s": stop_s, "learner_exit": exit, "checkpoint": path})
    );

    // 4. Started again (`--resume-latest`), the learner continues from that checkpoint.
    project.run(&["start", "learner"]);
    let url = format!("http://{}", project.run(&["port", "learner", "50051"]));
    let saved = checkpoint.policy_version.expect("the learner's checkpoint line has a version");
    let s =
        wait_status(&url, Duration::from_secs(60), "the restarted learner", |_| true).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.policy_version, saved, "the restarted learner resumes at the checkpoint's version");
    println!(
        "{}",
        serde_json::json!({"compose": "restarted learner resumed", "policy_version": s.policy_version,
            "wall_s": started.elapsed().as_secs()})
    );
    drop(project);
}
