//! The compose file on a real orchestrator: a single-node Docker Swarm on this machine's engine.
//! `docker swarm init`, `docker stack deploy` of `deploy/compose.yaml` with the image built from
//! this run's release binaries, the actor service scaled from 1 to 3 and training reaching new
//! versions with 3 run ids, one actor task's container killed (`docker kill`) and rescheduled by
//! Swarm as a new task that the learner sees as a new run, then `docker stack rm` and
//! `docker swarm leave --force`, so the engine is left as found (an engine that was already in a
//! swarm keeps it; only the stack is removed).
//!
//! Service discovery: Swarm's virtual IPs and its routing mesh need the kernel's IPVS. On a
//! kernel without it (`/proc/net/ip_vs` absent, as on this project's Firecracker machines) a
//! connection to `learner:50051` or to a published port times out, while the overlay network
//! itself works; the test then points the actors at `tasks.learner` and `tasks.scheduler` (DNS
//! round robin to the task's own address, `LEARNER_URL` and `SCHEDULER_URL` in the compose
//! file) and reads the learner's status at its container's address on `docker_gwbridge`.
//!
//! Needs a Docker engine; where none answers the test fails, unless SKIP_UNAVAILABLE_TESTS=1.
//! Its JSON lines (prefixed `swarm:`) say what it saw.

use std::collections::BTreeSet;
use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::cluster::{chunks_of, random_token, summary, wait_status};
use integration_tests::docker::{build_image, docker, engine, inspect, run, text};
use integration_tests::root;
use proto::v1;

/// Removes the stack, its volume and the test's image, and leaves the swarm if the test made
/// it, pass or fail.
struct Swarm {
    stack: String,
    image: String,
    leave: bool,
}

impl Drop for Swarm {
    fn drop(&mut self) {
        let _ = Command::new("docker").args(["stack", "rm", &self.stack]).output();
        // `stack rm` returns before the containers are gone; the volume goes after them.
        let label = format!("label=com.docker.stack.namespace={}", self.stack);
        let deadline = Instant::now() + Duration::from_secs(90);
        while Instant::now() < deadline {
            let left = Command::new("docker").args(["ps", "-aq", "--filter", &label]).output();
            if left.map(|o| o.stdout.iter().all(u8::is_ascii_whitespace)).unwrap_or(true) {
                break;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        let _ = Command::new("docker").args(["volume", "rm", &format!("{}_state", self.stack)]).output();
        if self.leave {
            let _ = Command::new("docker").args(["swarm", "leave", "--force"]).output();
        }
        let _ = Command::new("docker").args(["rmi", &self.image]).output();
    }
}

/// A port that was free on loopback a moment ago.
fn free_port() -> u16 {
    let socket = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    socket.local_addr().expect("its address").port()
}

/// The learner task's address on `docker_gwbridge` (every task's link to the host), once the
/// task runs.
fn gateway_url(stack: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Some(container) = tasks(stack, "learner").first() {
            let format = "{{range $id, $c := .Containers}}{{$id}} {{$c.IPv4Address}}\n{{end}}";
            let members = docker(&["network", "inspect", "docker_gwbridge", "--format", format]);
            let address = members
                .lines()
                .find(|line| line.starts_with(container.as_str()))
                .and_then(|line| line.split_whitespace().nth(1))
                .and_then(|cidr| cidr.split('/').next());
            if let Some(ip) = address {
                return format!("http://{ip}:50051");
            }
        }
        assert!(Instant::now() < deadline, "the learner task never showed up on docker_gwbridge");
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// The runs that are connected and have sent chunks, by actor id.
fn streaming(s: &v1::LearnerStatus) -> BTreeSet<(String, u64)> {
    s.runs.iter().filter(|r| r.connected && r.chunks > 0).map(|r| (r.actor_id.clone(), r.run_id)).collect()
}

/// The running containers of a stack's service.
fn tasks(stack: &str, service: &str) -> Vec<String> {
    let filter = format!("label=com.docker.swarm.service.name={stack}_{service}");
    let mut ids: Vec<String> = docker(&["ps", "-q", "--filter", &filter]).lines().map(str::to_owned).collect();
    ids.sort();
    ids
}

#[test]
fn swarm_deploys_the_stack_scales_actors_and_reschedules_a_killed_one() {
    let started = Instant::now();
    let server = match engine() {
        Ok(server) => server,
        Err(why) => {
            integration_tests::unavailable("swarm", &why);
            return;
        }
    };
    let state = docker(&["info", "--format", "{{.Swarm.LocalNodeState}}"]);
    if state != "inactive" && state != "active" {
        integration_tests::unavailable("swarm", &format!("the engine's swarm state is {state:?}"));
        return;
    }
    let stack = format!("drmarl-swarm-{}", std::process::id());
    let image = format!("dr-marl-traffic:swarm-test-{}", std::process::id());
    let swarm = Swarm { stack: stack.clone(), image: image.clone(), leave: state == "inactive" };
    if swarm.leave {
        docker(&["swarm", "init", "--advertise-addr", "127.0.0.1"]);
    }
    println!("{}", serde_json::json!({"swarm": "engine", "server": server, "state_before": state}));
    println!("swarm: {}", build_image(&image));

    // The routing mesh publishes the ports on every interface; the test reads them on loopback.
    let (learner_port, scheduler_port) = (free_port(), free_port());
    let ipvs = std::path::Path::new("/proc/net/ip_vs").exists();
    let (learner_url, scheduler_url) = if ipvs {
        ("http://learner:50051", "http://scheduler:50061")
    } else {
        ("http://tasks.learner:50051", "http://tasks.scheduler:50061")
    };
    let env = [
        ("LEARNER_URL", learner_url.to_owned()),
        ("SCHEDULER_URL", scheduler_url.to_owned()),
        ("LEARNER_TOKEN", random_token()),
        ("TRAFFIC_IMAGE", image.clone()),
        ("LEARNER_PUBLISH", learner_port.to_string()),
        ("SCHEDULER_PUBLISH", scheduler_port.to_string()),
        ("ACTORS", "1".to_owned()),
        ("LEARNER_ROLLOUTS", "2".to_owned()),
        ("LEARNER_CHECKPOINT_EVERY", "0".to_owned()),
        ("ACTOR_HORIZON", "120".to_owned()),
        ("ACTOR_CHUNK_STEPS", "60".to_owned()),
        ("ACTOR_WINDOW_S", "60".to_owned()),
        ("ACTOR_WARMUP_S", "30".to_owned()),
    ];
    let deployed = run(Command::new("docker")
        .args(["stack", "deploy", "--resolve-image", "never", "-c"])
        .arg(root().join("deploy/compose.yaml"))
        .arg(&stack)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str()))));
    println!(
        "{}",
        serde_json::json!({"swarm": "deployed", "stack": stack, "ipvs": ipvs, "actors_dial": learner_url,
            "output": text(&deployed)})
    );
    let url = if ipvs { format!("http://127.0.0.1:{learner_port}") } else { gateway_url(&stack) };
    let logs = |service: &str| {
        let out =
            Command::new("docker").args(["service", "logs", "--tail", "30", &format!("{stack}_{service}")]).output();
        out.map(|o| format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
            .unwrap_or_default()
    };

    // 1. One actor trains the learner.
    let s = wait_status(&url, Duration::from_secs(300), "a policy version from the first actor", |s| {
        s.policy_version >= 1 && !streaming(s).is_empty()
    })
    .unwrap_or_else(|e| panic!("{e}\nlearner:\n{}\nactor:\n{}", logs("learner"), logs("actor")));
    println!("{}", serde_json::json!({"swarm": "trained with one actor", "status": summary(&s)}));

    // 2. Scaled to 3: three runs stream, and training reaches new versions.
    docker(&["service", "scale", "--detach", &format!("{stack}_actor=3")]);
    let at_scale = s.policy_version;
    let s = wait_status(&url, Duration::from_secs(300), "3 streaming runs and 2 more versions", |s| {
        streaming(s).len() == 3 && s.policy_version >= at_scale + 2
    })
    .unwrap_or_else(|e| panic!("{e}\nactor:\n{}", logs("actor")));
    let actors = tasks(&stack, "actor");
    assert_eq!(actors.len(), 3, "three actor tasks run: {actors:?}");
    let runs_before = streaming(&s);
    println!(
        "{}",
        serde_json::json!({"swarm": "scaled to 3", "version_at_scale": at_scale, "policy_version": s.policy_version,
            "streaming_runs": runs_before.iter().map(|(a, r)| serde_json::json!({"actor_id": a, "run_id": r})).collect::<Vec<_>>()})
    );

    // 3. One task's container killed: Swarm's restart policy (on-failure; SIGKILL exits 137)
    //    starts a new task in a new container, which the learner sees as a new run.
    let victim = actors[0].clone();
    let host = inspect(&victim, "{{.Config.Hostname}}");
    docker(&["kill", &victim]);
    let at_kill = s.policy_version;
    let s = wait_status(&url, Duration::from_secs(300), "a rescheduled actor streaming as a new run", |s| {
        let now = streaming(s);
        let victim_gone = now.iter().all(|(actor, _)| !actor.starts_with(&host));
        let new_runs = now.iter().filter(|run| !runs_before.contains(run)).count();
        victim_gone && new_runs >= 1 && now.len() == 3 && s.policy_version > at_kill
    })
    .unwrap_or_else(|e| panic!("{e}\nactor:\n{}", logs("actor")));
    let after = tasks(&stack, "actor");
    assert_eq!(after.len(), 3, "Swarm keeps three actor tasks: {after:?}");
    assert!(!after.contains(&victim), "the killed container is not among the running tasks");
    let exit = inspect(&victim, "{{.State.ExitCode}}");
    assert_eq!(exit, "137", "the killed container's exit code (SIGKILL: 128 + 9)");
    let history = docker(&[
        "service",
        "ps",
        "--format",
        "{{.Name}} {{.DesiredState}} {{.CurrentState}}",
        &format!("{stack}_actor"),
    ]);
    let new_runs: Vec<_> = streaming(&s).into_iter().filter(|run| !runs_before.contains(run)).collect();
    let killed_runs = chunks_of(&s, &host);
    assert!(
        killed_runs.iter().all(|&(_, _, connected)| !connected),
        "the killed task's run is disconnected: {killed_runs:?}"
    );
    println!(
        "{}",
        serde_json::json!({"swarm": "rescheduled", "killed_container": &victim[..12], "exit_code": exit,
            "version_at_kill": at_kill, "policy_version": s.policy_version,
            "new_runs": new_runs.iter().map(|(a, r)| serde_json::json!({"actor_id": a, "run_id": r})).collect::<Vec<_>>(),
            "tasks": history.lines().collect::<Vec<_>>()})
    );
    let s = wait_status(&url, Duration::from_secs(180), "2 more versions after the reschedule", |t| {
        t.policy_version >= s.policy_version + 2
    })
    .unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{}",
        serde_json::json!({"swarm": "training went on", "policy_version": s.policy_version,
            "runs_seen": s.runs.len(), "wall_s": started.elapsed().as_secs()})
    );
    drop(swarm);
    let state_after = docker(&["info", "--format", "{{.Swarm.LocalNodeState}}"]);
    assert_eq!(state_after, state, "the engine's swarm state is as the test found it");
    let label = format!("label=com.docker.stack.namespace={stack}");
    assert_eq!(docker(&["ps", "-aq", "--filter", &label]), "", "no container of the stack is left");
}
