//! Several hosts on one machine: a learner, the scheduler and two actors, each in its own network
//! namespace with only its own address (10.77.0.x/24), joined by veth pairs to a bridge that
//! lives in a namespace of its own; nothing is added to the machine's own network. The actors
//! reach the learner and the scheduler only over gRPC across the bridge. Training advances;
//! cutting one actor's link (its bridge port down, as a pulled cable) for 10 s does not stop it;
//! restoring the link lets that actor's chunks arrive again, its policy catch up and its new
//! episodes train. Namespaces are deleted on drop, pass or fail.
//!
//! Needs root and iproute2's `ip`; where either is missing the test prints plainly that it did
//! not run and returns. The release binaries must be built (`make test` builds them).

use std::os::fd::AsRawFd;
use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::cluster::{self, chunks_of, random_token, summary, wait_status};
use integration_tests::{Child, binary, root};

const SUBNET_PREFIX: &str = "10.77.0";
const PORT: u16 = 50051;
const SCHEDULER_PORT: u16 = 50061;

fn ip(args: &[&str]) -> Result<(), String> {
    let output = Command::new("ip").args(args).output().map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!("ip {} failed: {}", args.join(" "), String::from_utf8_lossy(&output.stderr).trim()))
    }
}

fn ip_out(args: &[&str]) -> String {
    let output = Command::new("ip").args(args).output().expect("ip runs");
    assert!(output.status.success(), "ip {}: {}", args.join(" "), String::from_utf8_lossy(&output.stderr));
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// The test's hosts: one namespace per host plus the bridge's; all deleted on drop.
struct Hosts {
    bridge: String,
    names: Vec<String>,
}

impl Hosts {
    /// Creates the bridge namespace and one namespace per `(name, last address byte)`, each
    /// with `lo` and an `eth0` whose peer is a port of the bridge.
    fn new(tag: &str, hosts: &[(&str, u8)]) -> Result<Self, String> {
        let bridge = format!("{tag}-br");
        ip(&["netns", "add", &bridge])?;
        let mut me = Self { bridge: bridge.clone(), names: Vec::new() };
        ip(&["-n", &bridge, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &bridge, "link", "set", "br0", "up"])?;
        for &(host, byte) in hosts {
            let ns = me.ns(host);
            ip(&["netns", "add", &ns])?;
            me.names.push(ns.clone());
            let port = format!("p-{host}");
            ip(&["-n", &bridge, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &ns])?;
            ip(&["-n", &bridge, "link", "set", &port, "master", "br0", "up"])?;
            ip(&["-n", &ns, "addr", "add", &format!("{SUBNET_PREFIX}.{byte}/24"), "dev", "eth0"])?;
            ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(me)
    }

    fn ns(&self, host: &str) -> String {
        format!("{}-{host}", self.bridge.trim_end_matches("-br"))
    }

    /// Takes `host`'s bridge port down (false) or up (true).
    fn link(&self, host: &str, up: bool) {
        ip(&["-n", &self.bridge, "link", "set", &format!("p-{host}"), if up { "up" } else { "down" }])
            .expect("the bridge port changes state");
    }

    /// A command that runs `program` inside `host`'s namespace.
    fn command(&self, host: &str, program: &std::path::Path) -> Command {
        let mut command = Command::new("ip");
        command.args(["netns", "exec", &self.ns(host)]).arg(program);
        command
    }

    /// Moves the calling thread (only it) into `host`'s network namespace.
    fn enter(&self, host: &str) {
        let file = std::fs::File::open(format!("/run/netns/{}", self.ns(host))).expect("the namespace file");
        // SAFETY: setns(2) with a valid namespace file descriptor; it changes only this thread.
        let rc = unsafe { libc::setns(file.as_raw_fd(), libc::CLONE_NEWNET) };
        assert_eq!(rc, 0, "setns: {}", std::io::Error::last_os_error());
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace destroys its end of each veth pair, and so the pair.
        for ns in self.names.iter().chain(std::iter::once(&self.bridge)) {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

/// Why this machine cannot run the test, if it cannot.
fn missing_requirement() -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root (network namespaces need CAP_SYS_ADMIN)".into());
    }
    match Command::new("ip").arg("-V").output() {
        Ok(o) if o.status.success() => None,
        _ => Some("iproute2's `ip` is not installed".into()),
    }
}

#[test]
fn actors_in_their_own_namespaces_train_lose_a_link_and_rejoin() {
    if let Some(why) = missing_requirement() {
        integration_tests::unavailable("netns", &why);
        return;
    }
    // setns changes only the calling thread: the body runs on its own thread, so no other test
    // of this binary ever finds itself in a test namespace.
    let body = std::thread::spawn(train_across_namespaces);
    if let Err(panic) = body.join() {
        std::panic::resume_unwind(panic);
    }
}

fn train_across_namespaces() {
    let started = Instant::now();
    let tag = format!("drm{}", std::process::id());
    let hosts = Hosts::new(&tag, &[("learner", 1), ("sched", 2), ("a1", 11), ("a2", 12)])
        .unwrap_or_else(|e| panic!("setting up the namespaces: {e}"));
    // Each host has only loopback and its own address.
    for (host, byte) in [("learner", 1), ("sched", 2), ("a1", 11), ("a2", 12)] {
        let addrs = ip_out(&["-n", &hosts.ns(host), "-4", "-o", "addr", "show"]);
        let own: Vec<&str> = addrs.split_whitespace().filter(|w| w.contains('/')).collect();
        assert_eq!(own, ["127.0.0.1/8", &format!("{SUBNET_PREFIX}.{byte}/24")], "{host}: {addrs}");
    }

    let token = random_token();
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let config = dir.join("learner.toml");
    std::fs::write(&config, "[service]\nrollouts_per_update = 2\nqueue_episodes = 2\ncheckpoint_every = 0\n")
        .expect("config written");
    let learner_addr = format!("{SUBNET_PREFIX}.1:{PORT}");
    let mut command = hosts.command("learner", &binary("learner"));
    command.args(["serve-train", "--listen", &learner_addr, "--config"]).arg(&config).env("LEARNER_TOKEN", &token);
    let mut learner = Child::spawn(command);
    learner.wait_for_line("\"listening\"", Duration::from_secs(30)).expect("the learner listens");
    let url = format!("http://{learner_addr}");
    let scheduler_addr = format!("{SUBNET_PREFIX}.2:{SCHEDULER_PORT}");
    let mut command = hosts.command("sched", &binary("scheduler"));
    command.args(["serve", "--listen", &scheduler_addr, "--mode", "fixed", "--even"]).env("LEARNER_TOKEN", &token);
    let mut scheduler = Child::spawn(command);
    scheduler.wait_for_line("\"listening\"", Duration::from_secs(30)).expect("the scheduler listens");
    let scheduler_url = format!("http://{scheduler_addr}");

    let mut actors = Vec::new();
    for (i, host) in ["a1", "a2"].into_iter().enumerate() {
        let mut command = hosts.command(host, &binary("actor"));
        command
            .current_dir(root())
            .arg("--config")
            .arg(root().join("configs/actor.toml"))
            .args(["train-worker", "--learner", &url, "--actor-id", host, "--seed", &(i + 1).to_string()])
            .args(["--horizon", "120", "--chunk-steps", "60", "--scheduler", &scheduler_url])
            .args(["--window-s", "60", "--warmup-s", "30"])
            .env("LEARNER_TOKEN", &token);
        let mut actor = Child::spawn(command);
        actor.wait_for_line("\"started\"", Duration::from_secs(60)).expect("the actor starts");
        actors.push(actor);
    }

    // The test itself reads the learner's status from inside the learner's namespace.
    hosts.enter("learner");
    let s = wait_status(&url, Duration::from_secs(180), "2 policy versions with both actors", |s| {
        s.policy_version >= 2 && ["a1", "a2"].iter().all(|a| chunks_of(s, a).iter().any(|&(_, c, _)| c > 0))
    })
    .unwrap_or_else(|e| panic!("{e}"));
    // The scheduler is reached from the learner's namespace across the bridge, as the actors reach it.
    let sched = cluster::scheduler_status(&scheduler_url).unwrap_or_else(|e| panic!("{e}"));
    assert!(sched.reports >= 2 && sched.reports_rejected == 0, "both actors report their windows: {sched:?}");
    println!(
        "{}",
        serde_json::json!({"netns": "trained", "after_s": started.elapsed().as_secs(), "status": summary(&s),
            "scheduler": cluster::scheduler_summary(&sched)})
    );

    // Cut a1's link. Its chunks stop arriving; the learner trains on a2's episodes.
    hosts.link("a1", false);
    let cut_at = s.policy_version;
    let cut = Instant::now();
    let a1_chunks = |s: &proto::v1::LearnerStatus| chunks_of(s, "a1").iter().map(|r| r.1).sum::<u64>();
    // Chunks already in flight may still land: a1's count is frozen once it has not moved for 2 s.
    let (mut frozen, mut since) = (a1_chunks(&cluster::status(&url).expect("status")), Instant::now());
    while since.elapsed() < Duration::from_secs(2) {
        assert!(cut.elapsed() < Duration::from_secs(30), "a1's chunks still arrive 30 s after its link was cut");
        std::thread::sleep(Duration::from_millis(250));
        let now = a1_chunks(&cluster::status(&url).expect("status"));
        if now != frozen {
            (frozen, since) = (now, Instant::now());
        }
    }
    let before = cluster::status(&url).expect("status");
    wait_status(&url, Duration::from_secs(120), "2 more versions while a1 is cut off", |s| {
        assert_eq!(a1_chunks(s), frozen, "no chunk of a1 crosses a link that is down: {}", summary(s));
        s.policy_version >= before.policy_version + 2
    })
    .unwrap_or_else(|e| panic!("{e}"));
    // At least 10 s off the network in all, long past TCP's first retransmissions; checked all along.
    let s = wait_status(&url, Duration::from_secs(30), "10 s since the cut", |s| {
        assert_eq!(a1_chunks(s), frozen, "no chunk of a1 crosses a link that is down: {}", summary(s));
        cut.elapsed() >= Duration::from_secs(10)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        chunks_of(&s, "a2").iter().map(|r| r.1).sum::<u64>()
            > chunks_of(&before, "a2").iter().map(|r| r.1).sum::<u64>(),
        "a2 goes on"
    );
    println!(
        "{}",
        serde_json::json!({"netns": "a1 link down", "version_at_cut": cut_at, "version_after": s.policy_version,
            "a1_chunks_frozen_at": frozen, "status": summary(&s)})
    );

    // Restore it: a1's chunks arrive again (on the same connection, or a new one after backoff).
    hosts.link("a1", true);
    let restored = Instant::now();
    let s =
        wait_status(&url, Duration::from_secs(120), "a1's chunks after the link is back", |s| a1_chunks(s) > frozen)
            .unwrap_or_else(|e| panic!("{e}"));
    let rejoin_s = restored.elapsed().as_secs_f64();
    // Rejoined for real: a1 follows the policy again, so its new episodes are fresh enough to
    // train (its backlog from before the cut is dropped as stale).
    let version = s.policy_version;
    let a1_runs: Vec<u64> = chunks_of(&s, "a1").iter().map(|r| r.0).collect();
    let s = wait_status(&url, Duration::from_secs(120), "a batch holding a1's episodes after the cut", |s| {
        s.recent_batches
            .iter()
            .any(|b| b.policy_version > version && b.episodes.iter().any(|e| a1_runs.contains(&e.run_id)))
    })
    .unwrap_or_else(|e| panic!("{e}"));
    let a1_policy = actors[0]
        .drain()
        .iter()
        .filter(|l| l.contains("\"policy\""))
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["version"].as_u64())
        .max()
        .unwrap_or(0);
    assert!(a1_policy > cut_at, "a1 swapped in a policy newer than {cut_at} after the cut (newest: {a1_policy})");
    println!(
        "{}",
        serde_json::json!({"netns": "a1 rejoined", "first_chunk_after_s": rejoin_s, "a1_chunks": a1_chunks(&s),
            "a1_policy_version": a1_policy, "policy_version": s.policy_version, "status": summary(&s)})
    );

    // A clean stop: actors report their rates, the learner its final version.
    for actor in &mut actors {
        actor.signal(libc::SIGTERM);
        let exit = actor.wait_exit(Duration::from_secs(30)).expect("the actor stops on SIGTERM");
        assert!(exit.success(), "actor exit: {exit:?}");
        let line = actor.drain().iter().find(|l| l.contains("\"stopped\"")).cloned().expect("a stopped line");
        println!("netns: {line}");
    }
    let sched_end = cluster::scheduler_status(&scheduler_url).unwrap_or_else(|e| panic!("{e}"));
    assert!(sched_end.reports > sched.reports && sched_end.tuples > 0, "the scheduler went on: {sched_end:?}");
    println!("{}", serde_json::json!({"netns": "scheduler", "status": cluster::scheduler_summary(&sched_end)}));
    for (name, child) in [("learner", &mut learner), ("scheduler", &mut scheduler)] {
        child.signal(libc::SIGTERM);
        let exit = child.wait_exit(Duration::from_secs(60)).expect("it stops on SIGTERM");
        assert!(exit.success(), "{name} exit: {exit:?}");
    }
    drop(actors);
    drop(learner);
    drop(scheduler);
    drop(hosts);
    println!("{}", serde_json::json!({"netns": "done", "wall_s": started.elapsed().as_secs()}));
}
