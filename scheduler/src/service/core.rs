//! The scheduler's state, without any transport: how reports close decisions into tuples (the
//! decisions themselves are in [`super::ledger`]), the mode's chooser, training iterations and
//! checkpoints, and the counters.
//!
//! A **decision** is a mixture handed out for window τ of one episode of one run. The next
//! report of that run and episode names it (`decision_id`) and carries the window's total
//! waiting time r_τ: the decision is closed into the tuple (s_τ, w_τ, r_τ), with s_τ the context
//! it was chosen in. Decisions are **dropped** (counted, never trained on) when their run is
//! replaced (a new run id under the same actor id: the actor restarted), when the run reports a
//! later episode (the actor abandoned the episode after a SUMO failure), or when their run has
//! sent nothing for `decision_timeout_s` wall seconds (the actor died).

use plumbing::events::{CheckpointEvent, DroppedEvent, Event, IterationEvent, WindowEvent};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use policy::rng::Rng;
use serde::Serialize;

use crate::checkpoint;
use crate::config::{Action, FileConfig, ModeKind, WindowReward};
use crate::dirichlet;
use crate::error::EstimatorError;
use crate::estimator::{Estimator, Tuple};
use plumbing::events::IterationStats;

use super::held::{Held, one_hot};
use super::ledger::{Decision, Dropped, Ledger};

/// A window report, as the domain sees it (the type the actor sends, `plumbing::window`).
pub type Report = plumbing::window::WindowReport;

/// The demand for the next window.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    /// Mixture weights over the groups; empty for `baseline` and episode ends.
    pub weights: Vec<f32>,
    /// The even baseline demand instead of a mixture.
    pub baseline: bool,
    /// The new decision's id; 0 for an episode end.
    pub decision_id: u64,
    /// The estimator version that chose (0 without an estimator).
    pub estimator_version: u64,
}

/// A report that cannot be accepted; `field` names the wire field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ReportError {
    /// The offending field.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

/// Failures of the scheduler's own work (not the caller's fault).
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    /// The estimator failed.
    #[error(transparent)]
    Estimator(#[from] EstimatorError),
    /// A checkpoint was asked for where none can be written.
    #[error("{0}")]
    Precondition(&'static str),
}

/// The counters and state `GetStatus` shows.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Status {
    /// The mode's name.
    pub mode: &'static str,
    /// Reports accepted.
    pub reports: u64,
    /// Reports refused.
    pub reports_rejected: u64,
    /// Closed decisions.
    pub tuples: u64,
    /// Dropped decisions.
    pub tuples_dropped: u64,
    /// Open decisions.
    pub open_decisions: u64,
    /// Reports naming an unknown decision.
    pub unknown_decisions: u64,
    /// Training iterations done.
    pub iterations: u64,
    /// Iterations training mode is configured for.
    pub target_iterations: u64,
    /// Training mode reached `target_iterations`.
    pub done: bool,
    /// The answering estimator's version.
    pub estimator_version: u64,
    /// The last iteration's mean weights.
    pub last_mean_weights: Vec<f64>,
    /// The last iteration's mean reward, vehicle-seconds.
    pub last_mean_reward_s: f64,
    /// Running reward mean, vehicle-seconds.
    pub reward_mean_s: f64,
    /// Running reward standard deviation, vehicle-seconds.
    pub reward_std_s: f64,
    /// Tuples waiting for the next iteration.
    pub pending_tuples: u64,
    /// The newest checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
    /// Closed decisions per actor id.
    pub tuples_by_actor: BTreeMap<String, u64>,
    /// Open decisions per actor id.
    pub open_by_actor: BTreeMap<String, u64>,
    /// Windows given the even demand instead of the estimator's mixture (`even_share`).
    pub even_windows: u64,
    /// Closed windows of held episodes (`held_share`).
    pub held_windows: u64,
    /// The probabilities the next held episode's group is drawn with (empty when none are).
    pub held_weights: Vec<f64>,
    /// The mean reward of each group's held windows so far, vehicle-seconds.
    pub held_mean_reward_s: Vec<f64>,
}

/// How mixtures are chosen.
pub enum Chooser {
    /// The same weights every window.
    Mixture(Vec<f64>),
    /// The even baseline demand every window.
    Baseline,
    /// Dirichlet(1, …, 1) draws.
    Random(Rng),
    /// The estimator; it learns while `learning`.
    Estimator {
        /// π_ψ and its training state.
        estimator: Box<Estimator>,
        /// Training iterations run on closed decisions.
        learning: bool,
        /// Sample, or take the mean (frozen mode, or training after `done`).
        action: Action,
    },
}

/// The mixture chosen for one window.
#[derive(Debug, Clone, PartialEq)]
struct Choice {
    /// Mixture weights; empty for the baseline demand.
    weights: Vec<f32>,
    /// ln of the weights (what the estimator's tuple keeps); empty for the baseline demand.
    log_weights: Vec<f32>,
    /// The even baseline demand instead of a mixture.
    baseline: bool,
    /// The estimator version that chose (0 without an estimator).
    estimator_version: u64,
}

/// Something to print as a JSON line (iterations, checkpoints, drops).
pub type Events = tokio::sync::mpsc::UnboundedSender<String>;

/// The whole state behind the service's lock.
pub struct Core {
    mode: ModeKind,
    chooser: Chooser,
    target_iterations: u64,
    continue_training: bool,
    checkpoint_dir: Option<PathBuf>,
    /// The open decisions and their runs.
    ledger: Ledger,
    /// The share of windows given the even demand instead of the estimator's mixture, and the
    /// draws that pick them.
    even_share: f64,
    even_rng: Rng,
    /// Held episodes (`held_share`) and the draw of their groups.
    held: Held,
    /// Values per report's context (`estimator.context_dim`: 2 per intersection or light).
    context_dim: usize,
    status: Status,
    /// TensorBoard scalars: per iteration (step = iteration) and per closed window (step =
    /// windows closed so far).
    pub tensorboard: Option<plumbing::tensorboard::EventWriter>,
    events: Option<Events>,
}

impl Core {
    /// The state for a validated `config` and its chooser.
    pub fn new(config: &FileConfig, chooser: Chooser, events: Option<Events>) -> Self {
        let s = &config.scheduler;
        // An estimator read from a checkpoint knows its own context's size.
        let context_dim = match &chooser {
            Chooser::Estimator { estimator, .. } => estimator.config().context_dim,
            _ => config.estimator.context_dim,
        };
        let mut core = Self {
            mode: s.mode,
            chooser,
            target_iterations: config.estimator.iterations,
            continue_training: s.continue_training,
            checkpoint_dir: s.checkpoint_dir.clone(),
            ledger: Ledger::new(Duration::from_secs_f64(s.decision_timeout_s), first_decision_id()),
            even_share: s.even_share,
            // Its own stream, so that the mixtures drawn stay those of a run without it.
            even_rng: Rng::seed_from_u64(s.seed ^ 0x00e7_e75a_a2e0),
            held: Held::new(config.estimator.groups, s.held_share, s.held_temperature, s.held_floor, s.seed),
            context_dim,
            status: Status { mode: s.mode.name(), ..Status::default() },
            events,
            tensorboard: None,
        };
        core.refresh_estimator_status();
        if core.held.enabled() {
            core.refresh_held_status();
        }
        // A resumed estimator that already reached its budget stops learning at once.
        core.check_done();
        core
    }

    /// The mode.
    pub fn mode(&self) -> ModeKind {
        self.mode
    }

    /// Counters and state.
    pub fn status(&self) -> Status {
        let mut status = self.status.clone();
        status.open_decisions = self.ledger.open_decisions().count() as u64;
        for d in self.ledger.open_decisions() {
            *status.open_by_actor.entry(d.actor_id.clone()).or_default() += 1;
        }
        status
    }

    /// Handles one report: closes its decision (training when due) and chooses the next mixture.
    /// Nothing changes when the report is refused.
    pub fn report(&mut self, report: Report, now: Instant) -> Result<Reply, ReportOutcome> {
        if let Err(error) = self.validate(&report) {
            self.status.reports_rejected += 1;
            return Err(ReportOutcome::Invalid(error));
        }
        self.status.reports += 1;
        self.sweep(now);
        let dropped = self.ledger.track(&report, now);
        self.count_dropped(dropped);

        if report.decision_id != 0 {
            match self.ledger.close(report.decision_id) {
                None => self.status.unknown_decisions += 1,
                Some(decision) => {
                    self.status.tuples += 1;
                    *self.status.tuples_by_actor.entry(decision.actor_id).or_default() += 1;
                    let reward = match &self.chooser {
                        Chooser::Estimator { estimator, .. } => estimator.config().reward,
                        _ => WindowReward::Waiting,
                    };
                    let reward_s = reward.of(report.total_waiting_time_s, report.entry_waiting_time_s);
                    if let Some(group) = decision.held_group {
                        self.held.record(group, reward_s);
                        self.refresh_held_status();
                    }
                    self.scalars(
                        self.status.tuples as i64,
                        &[
                            ("scheduler/windows_served", self.status.tuples as f64),
                            ("scheduler/even_windows", self.status.even_windows as f64),
                            ("scheduler/window_reward_s", reward_s),
                        ],
                    );
                    self.emit(&Event::Window(WindowEvent {
                        actor_id: report.actor_id.clone(),
                        run_id: decision.run_id,
                        episode_id: decision.episode_id,
                        window_index: decision.window_index,
                        weights: match decision.held_group {
                            Some(group) => one_hot(group, self.held.groups()),
                            None => decision.log_weights.iter().map(|l| l.exp()).collect(),
                        },
                        reward_s,
                        entry_waiting_s: report.entry_waiting_time_s,
                        held_group: decision.held_group,
                    }));
                    let tuple = Tuple { context: decision.context, log_weights: decision.log_weights, reward_s };
                    // A window given the even demand chose no mixture: nothing to learn from.
                    if !tuple.log_weights.is_empty() {
                        self.learn(tuple).map_err(ReportOutcome::Failed)?;
                    }
                }
            }
        }
        if report.episode_end {
            self.held.end(&report.actor_id, report.run_id);
            return Ok(Reply { weights: Vec::new(), baseline: false, decision_id: 0, estimator_version: 0 });
        }
        let held_group = if matches!(self.chooser, Chooser::Estimator { .. }) {
            self.held.group_for(&report.actor_id, report.run_id, report.episode_id, report.window_index)
        } else {
            None
        };
        let Choice { weights, log_weights, baseline, estimator_version } = match held_group {
            Some(group) => self.held_choice(group),
            None => self.choose(&report.context).map_err(ReportOutcome::Failed)?,
        };
        let decision_id = self.ledger.open(Decision {
            actor_id: report.actor_id,
            run_id: report.run_id,
            episode_id: report.episode_id,
            window_index: report.window_index,
            context: report.context,
            log_weights,
            held_group,
        });
        Ok(Reply { weights, baseline, decision_id, estimator_version })
    }

    /// Drops decisions whose run has been silent for longer than the timeout.
    pub fn sweep(&mut self, now: Instant) {
        let dropped = self.ledger.sweep(now);
        self.count_dropped(dropped);
    }

    /// Writes a checkpoint of the estimator now.
    pub fn checkpoint(&mut self) -> Result<(PathBuf, u64), CoreError> {
        let Some(root) = self.checkpoint_dir.clone() else {
            return Err(CoreError::Precondition("no checkpoint directory is set (--checkpoint-dir)"));
        };
        let Chooser::Estimator { estimator, .. } = &self.chooser else {
            return Err(CoreError::Precondition("this mode has no estimator to checkpoint"));
        };
        let version = estimator.version();
        let path = checkpoint::save(&root, estimator)?;
        self.status.last_checkpoint = Some(path.clone());
        self.emit(&Event::Checkpoint(CheckpointEvent {
            path: path.clone(),
            policy_version: None,
            estimator_version: Some(version),
        }));
        Ok((path, version))
    }

    /// Drops the event sender, so the printer ends even while connection tasks still hold the
    /// core (after the shutdown grace period they are abandoned, not joined).
    pub fn close_events(&mut self) {
        self.events = None;
    }

    /// Whether this mode writes checkpoints (training with a directory).
    pub fn checkpoints(&self) -> bool {
        self.mode == ModeKind::Training && self.checkpoint_dir.is_some()
    }

    fn validate(&self, report: &Report) -> Result<(), ReportError> {
        let expected = self.context_dim;
        if report.context.len() != expected {
            return Err(ReportError {
                field: "context",
                message: format!("has {} values, expected {expected}", report.context.len()),
            });
        }
        if let Some(i) = report.context.iter().position(|v| !v.is_finite() || *v < 0.0) {
            return Err(ReportError {
                field: "context",
                message: format!("value {i} is {}, not a finite non-negative number", report.context[i]),
            });
        }
        for (field, wait) in [
            ("total_waiting_time_s", report.total_waiting_time_s),
            ("entry_waiting_time_s", report.entry_waiting_time_s),
        ] {
            if !(wait.is_finite() && wait >= 0.0) {
                return Err(ReportError { field, message: format!("is {wait}, not a finite non-negative number") });
            }
        }
        self.ledger.check(report)
    }

    /// Counts and announces decisions the ledger dropped.
    fn count_dropped(&mut self, dropped: Vec<Dropped>) {
        for Dropped { decisions, reason } in dropped {
            self.status.tuples_dropped += decisions as u64;
            tracing::info!(count = decisions, reason, "open decisions dropped");
            self.emit(&Event::Dropped(DroppedEvent { decisions: decisions as u64, reason: reason.to_owned() }));
        }
    }

    /// Hands a closed decision to a learning estimator; runs an iteration when one is due.
    fn learn(&mut self, tuple: Tuple) -> Result<(), EstimatorError> {
        let Chooser::Estimator { estimator, learning: true, .. } = &mut self.chooser else { return Ok(()) };
        if !estimator.push(tuple) {
            self.status.pending_tuples = estimator.pending() as u64;
            return Ok(());
        }
        let span = tracing::info_span!("iteration", iteration = estimator.version() + 1);
        let _entered = span.enter();
        let stats = estimator.iterate()?;
        self.after_iteration(&stats)?;
        Ok(())
    }

    fn after_iteration(&mut self, stats: &IterationStats) -> Result<(), EstimatorError> {
        self.refresh_estimator_status();
        self.check_done();
        if let Some(root) = &self.checkpoint_dir {
            checkpoint::append_training_log(root, stats)?;
        }
        self.emit(&Event::Iteration(IterationEvent { stats: stats.clone(), done: self.status.done }));
        let weights: Vec<String> =
            (0..stats.mean_weights.len()).map(|k| format!("estimator/mean_weight_group_{k}")).collect();
        let mut values = vec![
            ("estimator/objective_s", stats.mean_reward_s),
            ("estimator/loss", stats.loss),
            ("estimator/entropy", stats.entropy),
            ("estimator/grad_norm", stats.grad_norm),
        ];
        values.extend(weights.iter().map(String::as_str).zip(stats.mean_weights.iter().copied()));
        self.scalars(stats.iteration as i64, &values);
        if self.checkpoints() {
            self.checkpoint().map_err(|e| match e {
                CoreError::Estimator(e) => e,
                CoreError::Precondition(m) => EstimatorError::Format { path: PathBuf::new(), message: m.to_owned() },
            })?;
        }
        Ok(())
    }

    /// One TensorBoard record; a writer that fails is reported once and dropped.
    fn scalars(&mut self, step: i64, values: &[(&str, f64)]) {
        if let Some(writer) = &mut self.tensorboard
            && let Err(error) = writer.scalars(step, values)
        {
            tracing::error!(%error, "TensorBoard scalars stop here");
            self.tensorboard = None;
        }
    }

    /// Sets `done` once training reached its iterations, and stops learning unless continuing.
    fn check_done(&mut self) {
        if self.mode != ModeKind::Training {
            return;
        }
        if let Chooser::Estimator { estimator, learning, .. } = &mut self.chooser
            && estimator.version() >= self.target_iterations
        {
            self.status.done = true;
            if !self.continue_training {
                *learning = false;
            }
        }
    }

    fn refresh_estimator_status(&mut self) {
        self.status.target_iterations = if self.mode == ModeKind::Training { self.target_iterations } else { 0 };
        if let Chooser::Estimator { estimator, .. } = &self.chooser {
            self.status.iterations = estimator.version();
            self.status.estimator_version = estimator.version();
            self.status.pending_tuples = estimator.pending() as u64;
            let rewards = estimator.reward_stats();
            self.status.reward_mean_s = rewards.mean;
            self.status.reward_std_s = rewards.std();
            if let Some(last) = estimator.last_iteration() {
                self.status.last_mean_weights = last.mean_weights.clone();
                self.status.last_mean_reward_s = last.mean_reward_s;
            }
        }
    }

    /// The mixture for `context`.
    /// The demand of a window of an episode held on `group`: that group alone, no estimator
    /// draw (so no tuple the estimator learns from).
    fn held_choice(&self, group: usize) -> Choice {
        let estimator_version = match &self.chooser {
            Chooser::Estimator { estimator, .. } => estimator.version(),
            _ => 0,
        };
        Choice {
            weights: one_hot(group, self.held.groups()),
            log_weights: Vec::new(),
            baseline: false,
            estimator_version,
        }
    }

    fn refresh_held_status(&mut self) {
        self.status.held_windows = self.held.windows();
        self.status.held_weights = self.held.weights();
        self.status.held_mean_reward_s = self.held.means();
    }

    fn choose(&mut self, context: &[f32]) -> Result<Choice, EstimatorError> {
        let even = Choice { weights: Vec::new(), log_weights: Vec::new(), baseline: true, estimator_version: 0 };
        if matches!(self.chooser, Chooser::Estimator { .. })
            && self.even_share > 0.0
            && self.even_rng.next_f64() < self.even_share
        {
            self.status.even_windows += 1;
            return Ok(even);
        }
        Ok(match &mut self.chooser {
            Chooser::Baseline => even,
            Chooser::Mixture(w) => {
                let ln: Vec<f64> = w.iter().map(|&x| x.ln()).collect();
                mixture(w, &ln, 0)
            }
            Chooser::Random(rng) => {
                let draw = dirichlet::sample(&[1.0; crate::config::GROUPS], rng);
                mixture(&draw.weights, &draw.log_weights, 0)
            }
            Chooser::Estimator { estimator, action, .. } => {
                let draw = estimator.choose(context, *action)?;
                mixture(&draw.weights, &draw.log_weights, estimator.version())
            }
        })
    }

    fn emit<T: serde::Serialize>(&self, value: &T) {
        if let (Some(events), Ok(line)) = (&self.events, serde_json::to_string(value)) {
            // The printer may be gone at shutdown; the line is then lost, nothing else.
            let _ = events.send(line);
        }
    }
}

/// Why [`Core::report`] did not answer.
#[derive(Debug)]
pub enum ReportOutcome {
    /// The report was refused (INVALID_ARGUMENT).
    Invalid(ReportError),
    /// The scheduler failed (INTERNAL).
    Failed(EstimatorError),
}

/// A mixture (not the baseline demand) as handed out.
fn mixture(weights: &[f64], log_weights: &[f64], estimator_version: u64) -> Choice {
    Choice { weights: to_f32(weights), log_weights: to_f32(log_weights), baseline: false, estimator_version }
}

fn to_f32(xs: &[f64]) -> Vec<f32> {
    xs.iter().map(|&x| x as f32).collect()
}

/// A first decision id that differs between scheduler starts (time and pid), so that a report
/// naming a decision of a previous scheduler process is not mistaken for one of this process.
fn first_decision_id() -> u64 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let mut rng = Rng::seed_from_u64(nanos ^ u64::from(std::process::id()).rotate_left(32));
    // The top bits are random, the low 32 bits count from 1: ids stay far from wrapping.
    (rng.next_u64() & !0xFFFF_FFFF) | 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::build_chooser;

    fn report(actor: &str, run_id: u64, episode_id: u64, window_index: u32, decision_id: u64, wait: f64) -> Report {
        Report {
            actor_id: actor.to_owned(),
            run_id,
            episode_id,
            window_index,
            context: (0..18).map(|i| if i % 2 == 0 { 8.0 } else { 30.0 + i as f32 }).collect(),
            total_waiting_time_s: wait,
            entry_waiting_time_s: 0.0,
            decision_id,
            time_s: 600.0 * window_index as f64,
            episode_end: false,
        }
    }

    fn core(toml_text: &str) -> Core {
        let config: FileConfig = toml::from_str(toml_text).expect("config");
        let chooser = build_chooser(&config).expect("chooser");
        Core::new(&config, chooser, None)
    }

    #[test]
    fn reports_close_decisions_into_tuples_and_training_reaches_done() {
        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        let mut c = core(&format!(
            "[scheduler]\nmode = \"training\"\ncheckpoint_dir = {:?}\n[estimator]\nbatch_tuples = 2\niterations = 1\n",
            dir.display().to_string()
        ));
        let now = Instant::now();
        let r0 = c.report(report("a", 1, 0, 0, 0, 0.0), now).expect("window 0");
        assert_eq!(r0.weights.len(), 8);
        assert!((r0.weights.iter().sum::<f32>() - 1.0).abs() < 1e-5 && !r0.baseline && r0.decision_id != 0);
        let r1 = c.report(report("a", 1, 0, 1, r0.decision_id, 900.0), now).expect("window 1");
        assert_ne!(r1.decision_id, r0.decision_id);
        assert_eq!(c.status().tuples, 1);
        assert_eq!(c.status().iterations, 0);
        let end = Report { episode_end: true, ..report("a", 1, 0, 2, r1.decision_id, 1500.0) };
        let r2 = c.report(end, now).expect("episode end");
        assert_eq!((r2.decision_id, r2.weights.len()), (0, 0));
        let s = c.status();
        assert_eq!((s.tuples, s.iterations, s.open_decisions, s.estimator_version), (2, 1, 0, 1));
        assert!(s.done);
        assert_eq!(s.tuples_by_actor.get("a"), Some(&2));
        assert!((s.last_mean_reward_s - 1200.0).abs() < 1e-9);
        assert_eq!(s.last_mean_weights.len(), 8);
        assert!(dir.join("LATEST").exists() && dir.join("training.csv").exists());
        // Done without --continue: tuples are still counted, but no longer trained on.
        let r3 = c.report(report("a", 1, 1, 0, 0, 0.0), now).expect("next episode");
        c.report(report("a", 1, 1, 1, r3.decision_id, 10.0), now).expect("window 1");
        c.report(report("a", 1, 1, 2, 0, 10.0), now).expect("no decision");
        assert_eq!(c.status().tuples, 3);
        assert_eq!(c.status().iterations, 1);
    }

    #[test]
    fn the_delay_reward_counts_the_entries_and_even_windows_are_not_trained_on() {
        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        let mut c = core(&format!(
            "[scheduler]\nmode = \"training\"\neven_share = 0.5\ncheckpoint_dir = {:?}\n\
             [estimator]\nbatch_tuples = 1000\nreward = \"delay\"\n",
            dir.display().to_string()
        ));
        let now = Instant::now();
        let (mut even, mut mixtures) = (0u64, 0u64);
        let mut open = c.report(report("a", 1, 0, 0, 0, 0.0), now).expect("window 0");
        for w in 1..=200u32 {
            if open.baseline {
                even += 1
            } else {
                mixtures += 1
            }
            let next = Report { entry_waiting_time_s: 50.0, ..report("a", 1, 0, w, open.decision_id, 100.0) };
            open = c.report(next, now).expect("a window");
        }
        // About half of the windows got the even demand; only the others are trained on.
        assert!((70..=130).contains(&even), "{even} even windows of 200");
        let s = c.status();
        assert_eq!((s.tuples, s.even_windows), (200, even + u64::from(open.baseline)));
        // Each tuple's reward is the waiting time plus the entry waiting time.
        let Chooser::Estimator { estimator, .. } = &c.chooser else { panic!("an estimator") };
        assert!(estimator.buffer.iter().all(|t| t.reward_s == 150.0), "the delay reward");
        assert_eq!(estimator.buffer.len() as u64, mixtures);
    }

    #[test]
    fn held_episodes_get_one_group_every_window_are_not_trained_on_and_lean_to_the_hardest() {
        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        let mut c = core(&format!(
            "[scheduler]\nmode = \"training\"\nheld_share = 0.5\ncheckpoint_dir = {:?}\n\
             [estimator]\nbatch_tuples = 100000\n",
            dir.display().to_string()
        ));
        let now = Instant::now();
        // Group 6's held windows cost 3 times the others': after a few hundred episodes the
        // held draw gives it most of the held episodes.
        let (mut held_episodes, mut mixture_windows, mut by_group) = (0u64, 0u64, [0u64; 8]);
        for episode in 0..400u64 {
            let mut open = c.report(report("a", 1, episode, 0, 0, 0.0), now).expect("window 0");
            let group = open.weights.iter().position(|&w| w == 1.0);
            if let Some(g) = group {
                held_episodes += 1;
                by_group[g] += 1;
            }
            for w in 1..=4u32 {
                match group {
                    Some(g) => assert_eq!(open.weights, one_hot(g, 8), "episode {episode} window {w}"),
                    None => mixture_windows += 1,
                }
                let wait = if group == Some(6) { 300.0 } else { 100.0 };
                open = c.report(report("a", 1, episode, w, open.decision_id, wait), now).expect("a window");
            }
            let wait = if group == Some(6) { 300.0 } else { 100.0 };
            let end = Report { episode_end: true, ..report("a", 1, episode, 5, open.decision_id, wait) };
            c.report(end, now).expect("episode end");
        }
        assert!((160..=240).contains(&held_episodes), "{held_episodes} of 400 episodes held at 0.5");
        let s = c.status();
        assert_eq!(s.held_windows, 5 * held_episodes);
        assert!((s.held_mean_reward_s[6] - 300.0).abs() < 1e-9 && (s.held_mean_reward_s[0] - 100.0).abs() < 1e-9);
        assert!(s.held_weights[6] > 0.8, "{:?}", s.held_weights);
        assert!(by_group[6] * 2 > held_episodes, "group 6 drawn for most held episodes: {by_group:?}");
        assert!(by_group.iter().all(|&n| n >= 1), "every group tried: {by_group:?}");
        // Only the estimator's own mixtures are its tuples.
        let Chooser::Estimator { estimator, .. } = &c.chooser else { panic!("an estimator") };
        assert_eq!(estimator.buffer.len() as u64, mixture_windows + (400 - held_episodes));
    }

    #[test]
    fn every_closed_window_is_logged_with_the_demand_it_got_and_its_reward() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let config: FileConfig = toml::from_str(&format!(
            "[scheduler]\nmode = \"training\"\neven_share = 0.5\ncheckpoint_dir = {:?}\n\
             [estimator]\nbatch_tuples = 1000\nreward = \"delay\"\n",
            dir.path().display().to_string()
        ))
        .expect("config");
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let mut c = Core::new(&config, build_chooser(&config).expect("chooser"), Some(tx));
        let now = Instant::now();
        let mut handed = Vec::new();
        let mut open = c.report(report("a", 7, 3, 0, 0, 0.0), now).expect("window 0");
        for w in 1..=20u32 {
            handed.push(open.weights.clone());
            let next = Report { entry_waiting_time_s: 50.0, ..report("a", 7, 3, w, open.decision_id, 100.0) };
            open = c.report(next, now).expect("a window");
        }
        let mut windows = Vec::new();
        while let Ok(line) = rx.try_recv() {
            if let Some(Event::Window(w)) = plumbing::events::Event::parse(&line) {
                windows.push(w);
            }
        }
        assert_eq!(windows.len(), 20, "one line per closed window");
        for (i, (w, weights)) in windows.iter().zip(&handed).enumerate() {
            assert_eq!((w.actor_id.as_str(), w.run_id, w.episode_id, w.window_index), ("a", 7, 3, i as u32));
            assert_eq!((w.reward_s, w.entry_waiting_s), (150.0, 50.0));
            assert_eq!(w.weights.len(), weights.len(), "window {i}: empty for the even demand only");
            for (a, b) in w.weights.iter().zip(weights) {
                assert!((a - b).abs() < 1e-5, "window {i}: logged {a}, handed out {b}");
            }
        }
        let even = windows.iter().filter(|w| w.weights.is_empty()).count();
        assert!(even > 0 && even < 20, "{even} of 20 windows even");
    }

    #[test]
    fn bad_reports_are_refused_naming_the_field_and_change_nothing() {
        let mut c = core("[scheduler]\nmode = \"random\"\n");
        let now = Instant::now();
        let d = c.report(report("a", 1, 0, 0, 0, 0.0), now).expect("window 0").decision_id;
        let mut short = report("a", 1, 0, 1, d, 5.0);
        short.context.pop();
        let mut nan = report("a", 1, 0, 1, d, 5.0);
        nan.context[3] = f32::NAN;
        let cases = [
            (short, "context"),
            (nan, "context"),
            (report("a", 1, 0, 1, d, -1.0), "total_waiting_time_s"),
            (Report { entry_waiting_time_s: f64::INFINITY, ..report("a", 1, 0, 1, d, 5.0) }, "entry_waiting_time_s"),
            (report("b", 2, 0, 1, d, 5.0), "decision_id"),
            (report("a", 1, 0, 3, d, 5.0), "window_index"),
        ];
        for (bad, field) in cases {
            match c.report(bad, now) {
                Err(ReportOutcome::Invalid(e)) => assert_eq!(e.field, field, "{e}"),
                other => panic!("expected INVALID_ARGUMENT on {field}, got {other:?}"),
            }
        }
        let s = c.status();
        assert_eq!((s.reports, s.reports_rejected, s.tuples, s.open_decisions), (1, 6, 0, 1));
        c.report(report("a", 1, 0, 1, d, 5.0), now).expect("the right report still closes it");
        assert_eq!(c.status().tuples, 1);
        // An id this process never handed out is counted and the report still answered.
        c.report(report("a", 1, 0, 2, 12345, 5.0), now).expect("unknown decision");
        assert_eq!(c.status().unknown_decisions, 1);
    }

    #[test]
    fn restarts_later_episodes_and_silence_drop_open_decisions() {
        let mut c = core("[scheduler]\nmode = \"fixed\"\ngroup = 3\ndecision_timeout_s = 5.0\n");
        let now = Instant::now();
        let r = c.report(report("a", 1, 0, 0, 0, 0.0), now).expect("window 0");
        assert_eq!(r.weights, vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        // The same actor under a new run id: it restarted, its decision can never close.
        c.report(report("a", 2, 0, 0, 0, 0.0), now).expect("new run");
        assert_eq!(c.status().tuples_dropped, 1);
        // A later episode of the same run abandons the earlier one's decision.
        c.report(report("a", 2, 1, 0, 0, 0.0), now).expect("next episode");
        assert_eq!(c.status().tuples_dropped, 2);
        // Silence past the timeout drops the rest.
        c.report(report("b", 7, 0, 0, 0, 0.0), now).expect("another actor");
        assert_eq!(c.status().open_decisions, 2);
        assert_eq!(c.status().open_by_actor.get("b"), Some(&1));
        c.sweep(now + Duration::from_secs(4));
        assert_eq!(c.status().open_decisions, 2);
        c.sweep(now + Duration::from_secs(6));
        assert_eq!((c.status().open_decisions, c.status().tuples_dropped), (0, 4));
        assert!(matches!(c.checkpoint(), Err(CoreError::Precondition(_))));
    }

    #[test]
    fn fixed_even_hands_out_the_baseline() {
        let mut c = core("[scheduler]\nmode = \"fixed\"\neven = true\n");
        let r = c.report(report("a", 1, 0, 0, 0, 0.0), Instant::now()).expect("window 0");
        assert!(r.baseline && r.weights.is_empty() && r.decision_id != 0);
        assert_eq!(c.status().mode, "fixed");
    }
}
