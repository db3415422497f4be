//! The decision ledger: which mixtures are out, for which run, episode and window, and which of
//! them can no longer be closed. Pure bookkeeping, no estimator, no counters, no transport.
//!
//! A decision is **opened** when a mixture is handed out and **closed** by the run's next
//! report naming it. It is **dropped** (never trained on) when its run is replaced by a new run
//! id under the same actor id, when the run reports a later episode, or when the run has sent
//! nothing for the timeout. [`super::core::Core`] counts what the ledger returns.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use super::core::{Report, ReportError};

/// One open decision.
#[derive(Debug, Clone)]
pub struct Decision {
    /// The actor's stable name.
    pub actor_id: String,
    /// The actor run.
    pub run_id: u64,
    /// The episode within the run.
    pub episode_id: u64,
    /// The window the mixture is for.
    pub window_index: u32,
    /// The context s_τ the mixture was chosen in.
    pub context: Vec<f32>,
    /// ln w_τ of the mixture handed out.
    pub log_weights: Vec<f32>,
    /// The training group the window's episode is held on (`held_share`), if it is.
    pub held_group: Option<usize>,
}

/// Decisions dropped at once, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dropped {
    /// How many.
    pub decisions: usize,
    /// Why.
    pub reason: &'static str,
}

/// What a run last did.
#[derive(Debug, Clone)]
struct RunState {
    actor_id: String,
    episode_id: u64,
    last_seen: Instant,
}

/// The open decisions and the runs they belong to.
#[derive(Debug)]
pub struct Ledger {
    /// Silence after which a run's decisions are dropped.
    timeout: Duration,
    open: HashMap<u64, Decision>,
    runs: HashMap<u64, RunState>,
    /// The current run of each actor id.
    actors: HashMap<String, u64>,
    next_id: u64,
}

impl Ledger {
    /// An empty ledger whose first decision id is `first_id` (non-zero).
    pub fn new(timeout: Duration, first_id: u64) -> Self {
        Self { timeout, open: HashMap::new(), runs: HashMap::new(), actors: HashMap::new(), next_id: first_id.max(1) }
    }

    /// The open decisions.
    pub fn open_decisions(&self) -> impl Iterator<Item = &Decision> {
        self.open.values()
    }

    /// Refuses a report that names an open decision of another run or episode, or the wrong
    /// window. A report naming no open decision passes (it is counted as unknown when closed).
    pub fn check(&self, report: &Report) -> Result<(), ReportError> {
        let Some(d) = self.open.get(&report.decision_id) else { return Ok(()) };
        if d.run_id != report.run_id || d.episode_id != report.episode_id {
            return Err(ReportError {
                field: "decision_id",
                message: format!(
                    "decision {} belongs to run {} episode {}, not run {} episode {}",
                    report.decision_id, d.run_id, d.episode_id, report.run_id, report.episode_id
                ),
            });
        }
        if d.window_index + 1 != report.window_index {
            return Err(ReportError {
                field: "window_index",
                message: format!(
                    "is {}, but decision {} was for window {}",
                    report.window_index, report.decision_id, d.window_index
                ),
            });
        }
        Ok(())
    }

    /// Records the run's activity at `now`; drops what a restart or a new episode orphaned.
    pub fn track(&mut self, report: &Report, now: Instant) -> Vec<Dropped> {
        let mut dropped = Vec::new();
        let run_id = report.run_id;
        if let Some(old) = self.actors.insert(report.actor_id.clone(), run_id)
            && old != run_id
        {
            self.runs.remove(&old);
            dropped.extend(self.drop_where(|d| d.run_id == old, "the actor restarted (new run id)"));
        }
        let episode = report.episode_id;
        let state = self.runs.entry(run_id).or_insert_with(|| RunState {
            actor_id: report.actor_id.clone(),
            episode_id: episode,
            last_seen: now,
        });
        state.last_seen = now;
        if episode > state.episode_id {
            state.episode_id = episode;
            dropped.extend(
                self.drop_where(|d| d.run_id == run_id && d.episode_id < episode, "the run started a later episode"),
            );
        }
        dropped
    }

    /// Forgets the runs silent for longer than the timeout at `now`, dropping their decisions.
    pub fn sweep(&mut self, now: Instant) -> Vec<Dropped> {
        let silent: Vec<u64> = self
            .runs
            .iter()
            .filter(|(_, run)| now.duration_since(run.last_seen) > self.timeout)
            .map(|(&id, _)| id)
            .collect();
        let mut dropped = Vec::new();
        for run_id in silent {
            if let Some(run) = self.runs.remove(&run_id) {
                if self.actors.get(&run.actor_id) == Some(&run_id) {
                    self.actors.remove(&run.actor_id);
                }
                dropped.extend(self.drop_where(|d| d.run_id == run_id, "run silent past the decision timeout"));
            }
        }
        dropped
    }

    /// Closes the decision `id`; `None` when it is not open.
    pub fn close(&mut self, id: u64) -> Option<Decision> {
        self.open.remove(&id)
    }

    /// Opens `decision` under a new id and returns the id.
    pub fn open(&mut self, decision: Decision) -> u64 {
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1).max(1);
        self.open.insert(id, decision);
        id
    }

    fn drop_where(&mut self, matches: impl Fn(&Decision) -> bool, reason: &'static str) -> Option<Dropped> {
        let ids: Vec<u64> = self.open.iter().filter(|(_, d)| matches(d)).map(|(&id, _)| id).collect();
        for id in &ids {
            self.open.remove(id);
        }
        (!ids.is_empty()).then_some(Dropped { decisions: ids.len(), reason })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(actor: &str, run_id: u64, episode_id: u64, window_index: u32, decision_id: u64) -> Report {
        Report {
            actor_id: actor.to_owned(),
            run_id,
            episode_id,
            window_index,
            context: Vec::new(),
            total_waiting_time_s: 0.0,
            entry_waiting_time_s: 0.0,
            decision_id,
            time_s: 0.0,
            episode_end: false,
        }
    }

    fn decision(r: &Report) -> Decision {
        Decision {
            actor_id: r.actor_id.clone(),
            run_id: r.run_id,
            episode_id: r.episode_id,
            window_index: r.window_index,
            context: Vec::new(),
            log_weights: Vec::new(),
            held_group: None,
        }
    }

    #[test]
    fn decisions_close_once_and_orphans_are_dropped_with_their_reason() {
        let t0 = Instant::now();
        let mut ledger = Ledger::new(Duration::from_secs(10), 7);
        let first = report("a", 1, 0, 0, 0);
        assert!(ledger.track(&first, t0).is_empty());
        let id = ledger.open(decision(&first));
        assert_eq!(id, 7);
        // The next window of the same run and episode closes it; the wrong window is refused.
        assert_eq!(ledger.check(&report("a", 1, 0, 2, id)).unwrap_err().field, "window_index");
        assert_eq!(ledger.check(&report("a", 2, 0, 1, id)).unwrap_err().field, "decision_id");
        ledger.check(&report("a", 1, 0, 1, id)).unwrap();
        assert_eq!(ledger.close(id).map(|d| d.window_index), Some(0));
        assert!(ledger.close(id).is_none());

        // A later episode drops the earlier episode's open decision.
        let open = ledger.open(decision(&report("a", 1, 0, 1, 0)));
        let later = ledger.track(&report("a", 1, 1, 0, 0), t0);
        assert_eq!(later, vec![Dropped { decisions: 1, reason: "the run started a later episode" }]);
        assert!(ledger.close(open).is_none());

        // A new run id under the same actor drops the old run's decisions.
        ledger.open(decision(&report("a", 1, 1, 0, 0)));
        let restart = ledger.track(&report("a", 3, 0, 0, 0), t0);
        assert_eq!(restart, vec![Dropped { decisions: 1, reason: "the actor restarted (new run id)" }]);

        // Silence past the timeout drops the run's decisions; within it nothing happens.
        ledger.open(decision(&report("a", 3, 0, 0, 0)));
        assert!(ledger.sweep(t0 + Duration::from_secs(5)).is_empty());
        let silent = ledger.sweep(t0 + Duration::from_secs(11));
        assert_eq!(silent, vec![Dropped { decisions: 1, reason: "run silent past the decision timeout" }]);
        assert_eq!(ledger.open_decisions().count(), 0);
    }
}
