//! The SUMO child process: started on a free port with the run's seed, connected to within
//! milliseconds, and killed when its owner is dropped, panics or dies.
//!
//! The child also gets `PR_SET_PDEATHSIG = SIGKILL` ([`plumbing::process::die_with_parent`]), so
//! that it dies with its parent even after a `kill -9` of the actor. The kernel sends that signal
//! when the *thread* that started the child exits, so an environment must be created on the
//! thread that keeps it.

use std::net::{Ipv4Addr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use plumbing::process::{die_with_parent, wait_timeout};

use super::connection::Connection;
use super::{Client, TraciError};

/// How to start SUMO.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    pub binary: PathBuf,
    /// SUMO's home, passed to the child as `SUMO_HOME`.
    pub home: PathBuf,
    /// Everything but `--remote-port` (net file, seed, …).
    pub args: Vec<String>,
    pub connect_timeout: Duration,
    pub reply_timeout: Duration,
}

/// A running SUMO and the TraCI client connected to it.
pub struct SumoProcess {
    child: Child,
    /// SUMO's standard error, kept in a file so that a chatty SUMO can never block on a full pipe.
    log: PathBuf,
    pub client: Client,
    pub version: String,
}

impl SumoProcess {
    /// Starts SUMO and connects. A port taken between our probe and SUMO's bind is retried.
    pub fn launch(options: &LaunchOptions) -> Result<Self, TraciError> {
        let mut last = None;
        for _ in 0..3 {
            match Self::try_launch(options) {
                Ok(p) => return Ok(p),
                Err(e @ TraciError::Connect { .. }) => last = Some(e),
                Err(e) => return Err(e),
            }
        }
        Err(last.unwrap_or(TraciError::Connect { seconds: 0.0, detail: String::new() }))
    }

    fn try_launch(options: &LaunchOptions) -> Result<Self, TraciError> {
        let port = free_port().map_err(TraciError::Io)?;
        let log = std::env::temp_dir().join(format!("sumo-{}-{port}.log", std::process::id()));
        let log_file = std::fs::File::create(&log).map_err(TraciError::Io)?;
        let mut command = Command::new(&options.binary);
        command
            .args(&options.args)
            .args(["--remote-port", &port.to_string()])
            .env("SUMO_HOME", &options.home)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log_file);
        die_with_parent(&mut command);
        let mut child =
            command.spawn().map_err(|source| TraciError::Spawn { program: options.binary.clone(), source })?;
        let deadline = Instant::now() + options.connect_timeout;
        let stream = loop {
            match TcpStream::connect((Ipv4Addr::LOCALHOST, port)) {
                Ok(s) => break s,
                Err(_) => {
                    if let Ok(Some(status)) = child.try_wait() {
                        let detail = format!(": SUMO exited with {status}{}", log_tail(&log));
                        let _ = std::fs::remove_file(&log);
                        return Err(TraciError::Connect { seconds: 0.0, detail });
                    }
                    if Instant::now() > deadline {
                        let _ = child.kill();
                        let _ = child.wait();
                        let _ = std::fs::remove_file(&log);
                        return Err(TraciError::Connect {
                            seconds: options.connect_timeout.as_secs_f64(),
                            detail: String::new(),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        };
        let connection = Connection::new(stream, options.reply_timeout)?;
        let mut process = SumoProcess { child, log, client: Client::new(connection), version: String::new() };
        process.version = process.client.handshake().map_err(|e| process.explain(e))?;
        Ok(process)
    }

    /// Adds SUMO's exit status and last error output to a connection error.
    pub fn explain(&mut self, error: TraciError) -> TraciError {
        match error {
            TraciError::Closed { .. } => {
                let status = match wait_timeout(&mut self.child, Duration::from_secs(2)) {
                    Some(status) => format!(": SUMO exited with {status}{}", log_tail(&self.log)),
                    None => String::new(),
                };
                TraciError::Closed { status }
            }
            other => other,
        }
    }

    /// Asks SUMO to exit and waits for it; kills it if it does not.
    pub fn close(mut self) -> Result<(), TraciError> {
        let result = self.client.close();
        if wait_timeout(&mut self.child, Duration::from_secs(5)).is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        result
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for SumoProcess {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.log);
    }
}

/// The last 2000 characters SUMO wrote to its standard error.
fn log_tail(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let text = text.trim();
    if text.is_empty() {
        return String::new();
    }
    let start = text.char_indices().rev().nth(2000).map_or(0, |(i, _)| i);
    format!("; stderr: {}", &text[start..])
}

fn free_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind((Ipv4Addr::LOCALHOST, 0))?.local_addr()?.port())
}

/// Builds SUMO's command line: the network, the seed, one-second steps, `--time-to-teleport`
/// (−1: never) and quiet logs, then `extra`.
pub fn sumo_args(net: &Path, seed: u64, time_to_teleport_s: i64, extra: &[String]) -> Vec<String> {
    let mut args: Vec<String> = [
        "--net-file",
        &net.display().to_string(),
        "--seed",
        &seed.to_string(),
        "--step-length",
        "1",
        "--time-to-teleport",
        &time_to_teleport_s.to_string(),
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().cloned());
    args
}
