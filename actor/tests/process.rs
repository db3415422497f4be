//! SUMO as a child process: crashes and hangs surface as errors one can recover from, and no
//! SUMO outlives the actor that started it, even after a kill -9.

use actor::env::{EnvError, Environment};
use actor::sim::SimError;
use actor::traci::TraciError;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// These tests are about SUMO as a child process: the TraCI backend.
fn config() -> actor::config::ActorConfig {
    let mut config = actor::config::ActorConfig::load(&root().join("configs/actor.toml")).unwrap();
    config.sumo.backend = actor::config::Backend::Traci;
    config
}

fn world() -> Arc<actor::env::World> {
    actor::env::World::build(config()).unwrap()
}

fn signal(pid: u32, sig: &str) {
    let status = std::process::Command::new("kill").args([sig, &pid.to_string()]).status().unwrap();
    assert!(status.success());
}

fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    f()
}

#[test]
fn a_killed_sumo_is_an_error_and_a_restart_recovers() {
    let world = world();
    let decisions = vec![None; world.intersections()];
    let mut env = Environment::start(world.clone(), world.baseline_demand(), 1).unwrap();
    for _ in 0..30 {
        env.step(&decisions).unwrap();
    }
    let pid = env.backend_pid().unwrap();
    signal(pid, "-9");
    let err = loop {
        match env.step(&decisions) {
            Ok(_) => continue,
            Err(e) => break e,
        }
    };
    assert!(
        matches!(err, EnvError::Sim { source: SimError::Traci(TraciError::Closed { .. } | TraciError::Io(_)), .. }),
        "{err}"
    );
    assert!(err.to_string().contains("SUMO"), "{err}");
    drop(env);
    let mut env = Environment::start(world.clone(), world.baseline_demand(), 1).unwrap();
    for _ in 0..30 {
        env.step(&decisions).unwrap();
    }
    env.close().unwrap();
}

#[test]
fn a_hung_sumo_times_out() {
    let mut config = config();
    config.sumo.reply_timeout_s = 0.5;
    let world = actor::env::World::build(config).unwrap();
    let decisions = vec![None; world.intersections()];
    let mut env = Environment::start(world.clone(), world.baseline_demand(), 1).unwrap();
    env.step(&decisions).unwrap();
    let pid = env.backend_pid().unwrap();
    signal(pid, "-STOP");
    let started = Instant::now();
    let err = env.step(&decisions).unwrap_err();
    assert!(matches!(err, EnvError::Sim { source: SimError::Traci(TraciError::Timeout { .. }), .. }), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5));
    signal(pid, "-CONT");
    drop(env);
    assert!(wait_until(Duration::from_secs(5), || !alive(pid)), "dropping the environment kills SUMO");
}

#[test]
fn killing_the_actor_with_sigkill_leaves_no_sumo_behind() {
    let root = root();
    let mut actor = std::process::Command::new(env!("CARGO_BIN_EXE_actor"))
        .current_dir(&root)
        .args(["simulate", "--backend", "traci", "--controller", "fixed-time", "--seconds", "1000000"])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut sumo = Vec::new();
    assert!(
        wait_until(Duration::from_secs(30), || {
            sumo = children_of(actor.id());
            !sumo.is_empty()
        }),
        "the actor started SUMO"
    );
    std::thread::sleep(Duration::from_millis(300));
    actor.kill().unwrap();
    actor.wait().unwrap();
    for pid in sumo {
        assert!(wait_until(Duration::from_secs(5), || !alive(pid)), "SUMO {pid} outlived its actor");
    }
}

/// Process ids whose parent is `parent` (from /proc).
pub fn children_of(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return out;
    };
    for entry in entries.flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // Fields after the parenthesised command: state, ppid, …
        if let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r)
            && rest.split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent)
        {
            out.push(pid);
        }
    }
    out
}

/// Whether a process exists and is not a zombie.
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(')').and_then(|(_, r)| r.split_whitespace().next()) != Some("Z"),
        Err(_) => false,
    }
}

#[test]
fn the_supervisor_restarts_an_actor_that_aborted() {
    use std::os::unix::process::CommandExt;
    let mut supervisor = std::process::Command::new(env!("CARGO_BIN_EXE_actor"));
    supervisor
        .current_dir(root())
        .args(["supervise", "--max-restarts", "3", "--"])
        .args(["simulate", "--backend", "auto", "--controller", "fixed-time", "--seconds", "1000000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    // SAFETY: only setrlimit runs between fork and exec; it is async-signal-safe. No core files.
    unsafe {
        supervisor.pre_exec(|| {
            let none = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            libc::setrlimit(libc::RLIMIT_CORE, &none);
            Ok(())
        });
    }
    let mut supervisor = supervisor.spawn().unwrap();
    let mut first = Vec::new();
    assert!(wait_until(Duration::from_secs(30), || {
        first = children_of(supervisor.id());
        !first.is_empty()
    }));
    std::thread::sleep(Duration::from_millis(500));
    // A fatal abort of the actor process, as an abort inside libsumo would be.
    signal(first[0], "-ABRT");
    let mut second = Vec::new();
    assert!(
        wait_until(Duration::from_secs(30), || {
            second = children_of(supervisor.id()).into_iter().filter(|p| !first.contains(p) && alive(*p)).collect();
            !second.is_empty()
        }),
        "the supervisor started a new actor"
    );
    assert!(!alive(first[0]), "the aborted actor is gone");
    signal(supervisor.id(), "-TERM");
    let status = supervisor.wait().unwrap();
    assert!(status.success(), "a stopped supervisor exits cleanly: {status}");
    assert!(wait_until(Duration::from_secs(5), || !alive(second[0])), "stopping the supervisor stops its actor");
}
