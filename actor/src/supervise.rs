//! A supervisor for one actor process: runs it as a child, restarts it when it dies abnormally
//! (a signal such as SIGABRT or SIGSEGV, or a non-zero exit), and stops it on SIGTERM/SIGINT.
//!
//! With the in-process libsumo backend a fatal abort inside SUMO takes the whole actor process
//! down and cannot be caught; this is what brings it back (`actor supervise -- simulate …`), as
//! compose's `restart: on-failure` does in containers. A clean exit (status 0) ends supervision.

use std::process::{Command, ExitStatus};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// How a supervised run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The child exited with status 0.
    Finished { restarts: u32 },
    /// The supervisor was asked to stop; the child was stopped too.
    Stopped { restarts: u32 },
    /// The child kept failing.
    GaveUp { restarts: u32, last: String },
}

/// Restart policy.
#[derive(Debug, Clone)]
pub struct Policy {
    pub max_restarts: u32,
    /// Wait before the first restart; doubles after each, up to `max_backoff`.
    pub backoff: Duration,
    pub max_backoff: Duration,
}

/// Runs `program args…` until it exits cleanly, restarting it on abnormal ends.
pub fn supervise(program: &std::path::Path, args: &[String], policy: &Policy) -> std::io::Result<Outcome> {
    let stop = plumbing::process::stop_on_signals()?;
    let mut restarts = 0;
    let mut backoff = policy.backoff;
    loop {
        let mut child = Command::new(program).args(args).spawn()?;
        tracing::info!(pid = child.id(), restarts, "supervised actor started");
        let status: ExitStatus = loop {
            if let Some(status) = child.try_wait()? {
                break status;
            }
            if stop.load(Ordering::SeqCst) {
                plumbing::process::terminate(&child);
                let deadline = Instant::now() + Duration::from_secs(10);
                while child.try_wait()?.is_none() {
                    if Instant::now() > deadline {
                        child.kill()?;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                return Ok(Outcome::Stopped { restarts });
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        if status.success() {
            return Ok(Outcome::Finished { restarts });
        }
        let last = describe(status);
        if restarts >= policy.max_restarts {
            return Ok(Outcome::GaveUp { restarts, last });
        }
        tracing::warn!(status = %last, restarts, "supervised actor died; restarting after {backoff:?}");
        let until = Instant::now() + backoff;
        while Instant::now() < until {
            if stop.load(Ordering::SeqCst) {
                return Ok(Outcome::Stopped { restarts });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        restarts += 1;
        backoff = (backoff * 2).min(policy.max_backoff);
    }
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit status {code}"),
        (None, Some(signal)) => format!("killed by signal {signal}"),
        _ => status.to_string(),
    }
}
