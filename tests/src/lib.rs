//! Helpers shared by the integration tests: the project's configuration and a built world.

pub mod cluster;
pub mod docker;

use actor::config::ActorConfig;
use actor::env::World;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The default configuration, `configs/actor.toml`, on the TraCI backend: tests in one binary
/// run in parallel threads, and libsumo holds one simulation per process (the libsumo backend
/// is checked against this one step by step in `actor/tests/backends.rs`).
pub fn config() -> ActorConfig {
    let mut config = ActorConfig::load(&root().join("configs/actor.toml")).expect("configs/actor.toml loads");
    config.sumo.backend = actor::config::Backend::Traci;
    config
}

/// The default world (the Athens 3 × 3 grid), built with real netconvert.
pub fn world() -> Arc<World> {
    World::build(config()).expect("the default world builds")
}

/// A release binary of the workspace (`actor`, `learner`, `scheduler`, `launcher`, `grpc-health`),
/// found next to this test executable (`target/release/deps/..` → `target/release/`). Cargo builds
/// a package's binaries only for that package's own integration tests, and the scheduler and the
/// launcher have none, so build them all first: `cargo build --release --workspace --bins` (as
/// `make test` does before `cargo test`).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable has a path");
    // target/release/deps/<test> → target/release.
    let dir = exe.parent().and_then(|p| p.parent()).expect("the test executable sits in target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build it first with `cargo build --release --workspace --bins`",
        path.display()
    );
    path
}

/// A child process that is killed (SIGKILL) and reaped when dropped, so a failing test leaves
/// no process behind; its stdout lines arrive on a channel.
pub struct Child {
    /// The process.
    pub child: std::process::Child,
    /// Its stdout, line by line.
    pub lines: std::sync::mpsc::Receiver<String>,
    /// Every line read so far.
    pub seen: Vec<String>,
}

impl Child {
    /// Spawns `command` with stdout piped (stderr goes to the test's stderr).
    pub fn spawn(mut command: std::process::Command) -> Self {
        use std::io::BufRead;
        command.stdout(std::process::Stdio::piped()).stdin(std::process::Stdio::null());
        let mut child = command.spawn().expect("the binary starts");
        let stdout = child.stdout.take().expect("stdout is piped");
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Self { child, lines, seen: Vec::new() }
    }

    /// Collects the lines printed so far.
    pub fn drain(&mut self) -> &[String] {
        while let Ok(line) = self.lines.try_recv() {
            self.seen.push(line);
        }
        &self.seen
    }

    /// Waits up to `timeout` for a line containing `needle`.
    pub fn wait_for_line(&mut self, needle: &str, timeout: std::time::Duration) -> Option<String> {
        let deadline = std::time::Instant::now() + timeout;
        if let Some(line) = self.seen.iter().find(|l| l.contains(needle)) {
            return Some(line.clone());
        }
        while let Some(left) = deadline.checked_duration_since(std::time::Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return Some(line);
                    }
                }
                Err(_) => return None,
            }
        }
        None
    }

    /// Waits up to 60 s for the process's `event` line (`listening` or `metrics`) and returns
    /// the address it names.
    pub fn wait_address(&mut self, event: &str) -> String {
        let line = self
            .wait_for_line(&format!("\"{event}\""), std::time::Duration::from_secs(60))
            .unwrap_or_else(|| panic!("no {event} line; seen: {:?}", self.seen));
        match plumbing::events::Event::parse(&line) {
            Some(plumbing::events::Event::Listening(a) | plumbing::events::Event::Metrics(a)) => a.addr,
            other => panic!("not an address line: {line} ({other:?})"),
        }
    }

    /// Waits up to 60 s for an actor's `started` line and returns its run id.
    pub fn wait_started(&mut self) -> u64 {
        let line = self.wait_for_line("\"started\"", std::time::Duration::from_secs(60)).expect("the actor starts");
        match plumbing::events::Event::parse(&line) {
            Some(plumbing::events::Event::Started(started)) => started.run_id,
            other => panic!("not a started line: {line} ({other:?})"),
        }
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`) to the process.
    pub fn signal(&self, signal: i32) {
        plumbing::process::signal(&self.child, signal);
    }

    /// Waits up to `timeout` for the process to exit; its status if it did.
    pub fn wait_exit(&mut self, timeout: std::time::Duration) -> Option<std::process::ExitStatus> {
        plumbing::process::wait_timeout(&mut self.child, timeout)
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A single-threaded tokio runtime for the tests' gRPC calls.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a runtime")
}

/// Calls `fetch` every 50 ms until it returns a value for which `done` holds, and returns that
/// value; panics after `timeout` naming `what` and the last value fetched.
pub fn poll_until<T: std::fmt::Debug>(
    timeout: std::time::Duration,
    what: &str,
    mut fetch: impl FnMut() -> Option<T>,
    done: impl Fn(&T) -> bool,
) -> T {
    let deadline = std::time::Instant::now() + timeout;
    let mut last = None;
    loop {
        if let Some(value) = fetch() {
            if done(&value) {
                return value;
            }
            last = Some(value);
        }
        assert!(std::time::Instant::now() < deadline, "timed out waiting for {what}; last status: {last:?}");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// The variable that lets a test whose tool (Docker, root, a validator) is missing pass without
/// running. `.ci/run` does not set it.
pub const SKIP_UNAVAILABLE_ENV: &str = "SKIP_UNAVAILABLE_TESTS";

/// `test` cannot run because `why`: it fails, unless `SKIP_UNAVAILABLE_TESTS=1` says to skip, in
/// which case it prints that it did not run. The caller returns after this.
pub fn unavailable(test: &str, why: &str) {
    if std::env::var(SKIP_UNAVAILABLE_ENV).is_ok_and(|v| v == "1") {
        println!("{test}: DID NOT RUN ({SKIP_UNAVAILABLE_ENV}=1): {why}");
    } else {
        panic!("{test} cannot run: {why}. Install what it needs, or set {SKIP_UNAVAILABLE_ENV}=1 to skip it");
    }
}

/// The body of an HTTP GET of `addr`'s metrics page.
pub fn scrape(addr: &str) -> String {
    use std::io::{Read, Write};
    let mut socket = std::net::TcpStream::connect(addr).expect("the metrics endpoint accepts");
    socket.set_read_timeout(Some(std::time::Duration::from_secs(5))).expect("timeout set");
    socket.write_all(b"GET /metrics HTTP/1.1\r\nHost: test\r\n\r\n").expect("request sent");
    let mut response = String::new();
    socket.read_to_string(&mut response).expect("response read");
    assert!(response.starts_with("HTTP/1.1 200 OK"), "{response}");
    response.split_once("\r\n\r\n").map(|(_, body)| body.to_owned()).unwrap_or_default()
}

/// The value of the sample `name` (with its labels, e.g. `x_total{transport="grpc"}`) on `page`.
pub fn sample(page: &str, name: &str) -> f64 {
    page.lines()
        .find_map(|line| line.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("no sample {name} on the page:\n{page}"))
        .parse()
        .expect("a number")
}

/// A junction `C` with one two-lane road in and out per arm at the given angles (degrees),
/// built by netconvert with `tls_layout`, and a flow from every arm to every other.
pub fn hand_built(
    dir: &std::path::Path,
    name: &str,
    arms: &[f64],
    tls_layout: &str,
) -> actor::network_scenario::NetworkScenario {
    let mut nodes = String::from("<nodes>\n  <node id=\"C\" x=\"0\" y=\"0\" type=\"traffic_light\"/>\n");
    let mut edges = String::from("<edges>\n");
    let mut flows = String::from("<routes>\n");
    for (k, angle) in arms.iter().enumerate() {
        let (x, y) = (300.0 * angle.to_radians().cos(), 300.0 * angle.to_radians().sin());
        nodes += &format!("  <node id=\"A{k}\" x=\"{x:.1}\" y=\"{y:.1}\" type=\"priority\"/>\n");
        edges += &format!("  <edge id=\"in{k}\" from=\"A{k}\" to=\"C\" numLanes=\"2\" speed=\"13.89\"/>\n");
        edges += &format!("  <edge id=\"out{k}\" from=\"C\" to=\"A{k}\" numLanes=\"2\" speed=\"13.89\"/>\n");
        for to in (0..arms.len()).filter(|&to| to != k) {
            flows += &format!(
                "  <flow id=\"f{k}_{to}\" from=\"in{k}\" to=\"out{to}\" begin=\"0\" end=\"900\" vehsPerHour=\"120\"/>\n"
            );
        }
    }
    nodes += "</nodes>\n";
    edges += "</edges>\n";
    flows += "</routes>\n";
    let path = |ext: &str| dir.join(format!("{name}.{ext}"));
    std::fs::write(path("nod.xml"), nodes).unwrap();
    std::fs::write(path("edg.xml"), edges).unwrap();
    std::fs::write(path("rou.xml"), flows).unwrap();
    let install = actor::install::SumoInstall::locate(None).expect("SUMO is installed (make sumo)");
    let out = std::process::Command::new(install.netconvert())
        .env("SUMO_HOME", &install.home)
        .args(["--node-files", &path("nod.xml").display().to_string()])
        .args(["--edge-files", &path("edg.xml").display().to_string()])
        .args(["--output-file", &path("net.xml").display().to_string()])
        .args(["--no-turnarounds", "true", "--tls.layout", tls_layout])
        .output()
        .expect("netconvert runs");
    assert!(out.status.success(), "netconvert: {}", String::from_utf8_lossy(&out.stderr));
    actor::network_scenario::NetworkScenario::load(actor::network_scenario::ScenarioFiles {
        net: path("net.xml"),
        routes: vec![path("rou.xml")],
        begin_s: 0,
        end_s: 900,
        lights: Vec::new(),
    })
    .unwrap()
}

/// `actor network derive --resco SCENARIO --spec SPEC --out OUT`, run from the repository root.
pub fn derive_groups(scenario: &str, spec: &Path, out: &Path) -> std::process::Output {
    std::process::Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "derive", "--resco", scenario, "--spec"])
        .arg(spec)
        .arg("--out")
        .arg(out)
        .output()
        .expect("actor network derive starts")
}
