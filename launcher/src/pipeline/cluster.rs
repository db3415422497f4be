//! The processes of one pipeline stage: the learner, the scheduler and the actors as children of
//! this process, each with its output in a log file and its JSON events on one channel.
//!
//! Children get `PR_SET_PDEATHSIG` (SIGKILL), so even a `kill -9` of the pipeline leaves no
//! orphan, and an actor's SUMO dies with its actor. A stage stops its children in dependency
//! order: actors first (they stop streaming), then the scheduler, then the learner, each with
//! SIGTERM (the learner and the scheduler write their final checkpoints) and SIGKILL after a
//! grace period.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use plumbing::process::{die_with_parent, reap, terminate};

use super::PipelineError;

/// One event line a child printed on stdout.
#[derive(Debug, Clone)]
pub struct Event {
    /// The child's name (`learner`, `scheduler`, `actor-0`, …).
    pub from: String,
    /// The parsed line ([`plumbing::events::Event::Other`] for lines that are no event).
    pub event: plumbing::events::Event,
    /// The line as printed.
    pub line: String,
}

struct Member {
    name: String,
    child: Child,
    /// The thread that forwards the child's stdout; it ends at the child's end of file.
    reader: std::thread::JoinHandle<()>,
}

/// The children of one stage.
pub struct Cluster {
    members: Vec<Member>,
    events_tx: mpsc::Sender<Event>,
    events: mpsc::Receiver<Event>,
    logs: PathBuf,
    token: String,
}

impl Cluster {
    /// A cluster whose children log into `logs/` and share the bearer `token` (`LEARNER_TOKEN`).
    pub fn new(logs: &Path, token: &str) -> Result<Self, PipelineError> {
        std::fs::create_dir_all(logs).map_err(|e| PipelineError::io(logs, e))?;
        let (events_tx, events) = mpsc::channel();
        Ok(Self { members: Vec::new(), events_tx, events, logs: logs.to_path_buf(), token: token.to_owned() })
    }

    /// Starts `command` as the child `name`: stdout lines go to `logs/<name>.log` and, when
    /// they are JSON, onto the event channel; stderr goes to the same log.
    pub fn spawn(&mut self, name: &str, mut command: Command) -> Result<(), PipelineError> {
        let path = self.logs.join(format!("{name}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| PipelineError::io(&path, e))?;
        let stderr = log.try_clone().map_err(|e| PipelineError::io(&path, e))?;
        command.env("LEARNER_TOKEN", &self.token).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(stderr);
        die_with_parent(&mut command);
        let program = command.get_program().to_string_lossy().into_owned();
        let mut child =
            command.spawn().map_err(|source| PipelineError::Spawn { name: name.to_owned(), program, source })?;
        let stdout = child.stdout.take().ok_or_else(|| PipelineError::Child {
            name: name.to_owned(),
            message: "its stdout is not piped".to_owned(),
        })?;
        let (from, tx) = (name.to_owned(), self.events_tx.clone());
        let reader = std::thread::spawn(move || {
            let mut log = log;
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = writeln!(log, "{line}");
                // Event lines are typed; other lines (rollout records) are read by their waiter.
                let event = plumbing::events::Event::parse(&line).unwrap_or(plumbing::events::Event::Other);
                let _ = tx.send(Event { from: from.clone(), event, line });
            }
        });
        self.members.push(Member { name: name.to_owned(), child, reader });
        Ok(())
    }

    /// Waits for the first event for which `pick` returns a value; fails when a child exits
    /// first (its log is named), on `timeout`, or when `stop` is set.
    pub fn wait_for<T>(
        &mut self,
        timeout: Option<Duration>,
        stop: &AtomicBool,
        mut pick: impl FnMut(&Event) -> Option<T>,
    ) -> Result<T, PipelineError> {
        let started = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) {
                return Err(PipelineError::Stopped);
            }
            if timeout.is_some_and(|t| started.elapsed() > t) {
                return Err(PipelineError::Timeout { what: "an expected event".to_owned(), after: started.elapsed() });
            }
            // The cluster holds a sender itself: the channel cannot disconnect, only time out.
            if let Ok(event) = self.events.recv_timeout(Duration::from_millis(100))
                && let Some(value) = pick(&event)
            {
                return Ok(value);
            }
            if let Err(exited) = self.check_alive() {
                // Its last lines may still be on their way: give the reader a moment.
                std::thread::sleep(Duration::from_millis(300));
                for event in self.events.try_iter() {
                    if let Some(value) = pick(&event) {
                        return Ok(value);
                    }
                }
                return Err(exited);
            }
        }
    }

    /// An error when a child has exited (children run until told to stop).
    fn check_alive(&mut self) -> Result<(), PipelineError> {
        for m in &mut self.members {
            if let Ok(Some(status)) = m.child.try_wait() {
                return Err(PipelineError::Child {
                    name: m.name.clone(),
                    message: format!(
                        "exited on its own ({status}); see {}",
                        self.logs.join(format!("{}.log", m.name)).display()
                    ),
                });
            }
        }
        Ok(())
    }

    /// Stops every child: all actors at once (SIGTERM, then SIGKILL after 30 s), then the other
    /// children newest first (the scheduler, then the learner; 120 s each, so that final
    /// checkpoints get written). Returns each child's exit status (`None`: it had to be killed).
    /// Every line a stopped child printed is on the event channel when this returns ([`drain`]
    /// reads them), unless its stdout stayed open 5 s past its exit (a grandchild holding it).
    ///
    /// [`drain`]: Self::drain
    pub fn stop(&mut self) -> Vec<(String, Option<ExitStatus>)> {
        let members = std::mem::take(&mut self.members);
        let (mut actors, mut services): (Vec<Member>, Vec<Member>) =
            members.into_iter().partition(|m| m.name.starts_with("actor"));
        let mut out = Vec::new();
        for a in &mut actors {
            terminate(&a.child);
        }
        for mut a in actors {
            let status = reap(&mut a.child, Duration::from_secs(30));
            finish_reading(a.reader);
            out.push((a.name, status));
        }
        while let Some(mut m) = services.pop() {
            terminate(&m.child);
            let status = reap(&mut m.child, Duration::from_secs(120));
            finish_reading(m.reader);
            out.push((m.name, status));
        }
        out
    }

    /// Events already received, without waiting.
    pub fn drain(&mut self) -> Vec<Event> {
        self.events.try_iter().collect()
    }
}

/// Waits (up to 5 s) for a reaped child's reader to forward its last lines.
fn finish_reading(reader: std::thread::JoinHandle<()>) {
    let deadline = Instant::now() + Duration::from_secs(5);
    while !reader.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    if reader.is_finished() {
        let _ = reader.join();
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for m in &mut self.members {
            let _ = m.child.kill();
            let _ = m.child.wait();
        }
    }
}
