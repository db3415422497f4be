//! Admission: actors ask before they simulate an episode, and the learner answers only while
//! the episodes under way fit what it will train within `max_policy_lag`.
//!
//! Without it the learner's only flow control is to stop reading: a full queue blocks the
//! streams, HTTP/2 blocks the actors' links, and each actor simulates until its own buffers are
//! full. With many actors that is several updates' worth of episodes waiting, all acted by a
//! policy that ages while they wait; whatever ends up more than `max_policy_lag` versions old is
//! dropped after it was simulated (194 400 and 1 398 600 agent-steps with 8 and 32 synthetic
//! actors, issue 17).
//!
//! The rule: an actor calls `AdmitEpisode(run, episode)` before the episode's warm-up, and the
//! learner grants it (a *ticket*) once fewer than `budget` tickets are open. A ticket closes when
//! the trainer takes that episode (into a batch, or as stale), when its partial episode is
//! discarded, when its run's stream ends (the actor died or reconnected; either way the episode
//! is lost), or, for a run that never opened a stream, `timeout` after the grant (an actor
//! killed between the grant and its first chunk). The budget defaults to
//! `rollouts_per_update × (max_policy_lag − 2)` episodes (at least one batch): an admitted
//! episode has at most that many ahead of it, so it is in one of the next `max_policy_lag − 2`
//! batches, two versions short of the limit to spare for episodes that finish out of order or
//! wait behind their run's earlier episodes in a stream (with `− 1`, 8 synthetic actors still
//! lost 2.8 % of their steps as stale; with `− 2`, none: issue 17's note).
//! Granting is idempotent per (run, episode), so an actor that retries after a lost reply does
//! not take two tickets.
//!
//! Episodes that arrive without a ticket (an actor built before admission, or `--no-admission`)
//! are accepted and trained as before; they are just not counted against the budget.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{Notify, watch};

/// A granted ticket, as the actor is told.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grant {
    /// Tickets open after this one was granted.
    pub outstanding: usize,
    /// The budget.
    pub budget: usize,
}

#[derive(Default)]
struct Tickets {
    /// Open tickets by (run id, episode id), with their grant time.
    open: HashMap<(u64, u64), Instant>,
    /// Streams open per run id.
    streaming: HashMap<u64, usize>,
}

/// The learner's admission of episodes (see the module doc).
pub struct Admission {
    budget: usize,
    timeout: Duration,
    tickets: Mutex<Tickets>,
    changed: Notify,
    /// Tickets granted.
    pub granted: AtomicU64,
    /// Tickets closed by the timeout.
    pub expired: AtomicU64,
    /// Wall time callers waited for a ticket, ns, summed.
    pub waited_ns: AtomicU64,
}

impl Admission {
    /// Admission with `budget` open tickets at most, expiring tickets of runs without a stream
    /// after `timeout`.
    pub fn new(budget: usize, timeout: Duration) -> Self {
        Self {
            budget: budget.max(1),
            timeout,
            tickets: Mutex::new(Tickets::default()),
            changed: Notify::new(),
            granted: AtomicU64::new(0),
            expired: AtomicU64::new(0),
            waited_ns: AtomicU64::new(0),
        }
    }

    /// The budget (open tickets at most).
    pub fn budget(&self) -> usize {
        self.budget
    }

    /// Tickets open now.
    pub fn outstanding(&self) -> usize {
        self.lock().open.len()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Tickets> {
        // A panic while holding the lock would already have failed the service.
        self.tickets.lock().expect("admission lock poisoned")
    }

    /// Waits until episode `episode_id` of run `run_id` may be simulated and grants its ticket;
    /// None if `stop` is set first. A ticket already open for it is granted again at once.
    pub async fn admit(&self, run_id: u64, episode_id: u64, stop: &mut watch::Receiver<bool>) -> Option<Grant> {
        let asked = Instant::now();
        loop {
            // Registered before the check, so a ticket closed in between still wakes us.
            let changed = self.changed.notified();
            tokio::pin!(changed);
            changed.as_mut().enable();
            {
                let mut tickets = self.lock();
                let open = tickets.open.len();
                if tickets.open.contains_key(&(run_id, episode_id)) || open < self.budget {
                    if tickets.open.insert((run_id, episode_id), Instant::now()).is_none() {
                        self.granted.fetch_add(1, Ordering::Relaxed);
                    }
                    self.waited_ns.fetch_add(asked.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    return Some(Grant { outstanding: tickets.open.len(), budget: self.budget });
                }
            }
            tokio::select! {
                _ = stop.wait_for(|s| *s) => return None,
                _ = changed => {}
            }
        }
    }

    /// Closes the ticket of `(run_id, episode_id)`, if one is open.
    pub fn retire(&self, run_id: u64, episode_id: u64) {
        if self.lock().open.remove(&(run_id, episode_id)).is_some() {
            self.changed.notify_waiters();
        }
    }

    /// A stream of `run_id` opened.
    pub fn stream_opened(&self, run_id: u64) {
        *self.lock().streaming.entry(run_id).or_default() += 1;
    }

    /// A stream of `run_id` ended: when it was the run's last, every ticket of the run closes
    /// (whatever the run had under way is lost with its stream).
    pub fn stream_closed(&self, run_id: u64) {
        let mut tickets = self.lock();
        let left = tickets.streaming.get_mut(&run_id).map(|n| {
            *n = n.saturating_sub(1);
            *n
        });
        if left == Some(0) {
            tickets.streaming.remove(&run_id);
            let before = tickets.open.len();
            tickets.open.retain(|&(run, _), _| run != run_id);
            if tickets.open.len() != before {
                self.changed.notify_waiters();
            }
        }
    }

    /// Closes the tickets of runs with no open stream that were granted more than `timeout` ago.
    pub fn expire(&self, now: Instant) {
        let mut tickets = self.lock();
        let Tickets { open, streaming } = &mut *tickets;
        let before = open.len();
        open.retain(|&(run, _), &mut granted| {
            streaming.contains_key(&run) || now.duration_since(granted) < self.timeout
        });
        let expired = before - open.len();
        if expired > 0 {
            self.expired.fetch_add(expired as u64, Ordering::Relaxed);
            self.changed.notify_waiters();
        }
    }

    /// The admission's lines of the metrics page.
    pub fn exposition(&self, page: &mut plumbing::metrics::Exposition) {
        let load = |x: &AtomicU64| x.load(Ordering::Relaxed) as f64;
        page.counter("learner_admitted_episodes_total", "Episodes admitted (tickets granted).", load(&self.granted));
        page.counter(
            "learner_admission_wait_seconds_total",
            "Wall time actors waited for an episode's admission, summed over actors.",
            load(&self.waited_ns) / 1e9,
        );
        page.counter(
            "learner_admission_expired_total",
            "Tickets closed because their run never streamed within the timeout.",
            load(&self.expired),
        );
        page.gauge(
            "learner_admission_outstanding",
            "Admitted episodes not yet taken by the trainer.",
            self.outstanding() as f64,
        );
        page.gauge("learner_admission_budget", "Admitted episodes allowed at once.", self.budget as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime")
    }

    #[test]
    fn a_full_budget_waits_until_a_ticket_closes() {
        runtime().block_on(async {
            let admission = std::sync::Arc::new(Admission::new(2, Duration::from_secs(60)));
            let (_stop_tx, mut stop) = watch::channel(false);
            assert_eq!(admission.admit(1, 0, &mut stop).await, Some(Grant { outstanding: 1, budget: 2 }));
            assert_eq!(admission.admit(2, 0, &mut stop).await, Some(Grant { outstanding: 2, budget: 2 }));
            // The same episode again takes no second ticket.
            assert_eq!(admission.admit(2, 0, &mut stop).await, Some(Grant { outstanding: 2, budget: 2 }));
            let waiting = {
                let admission = admission.clone();
                let mut stop = stop.clone();
                tokio::spawn(async move { admission.admit(3, 0, &mut stop).await })
            };
            tokio::time::sleep(Duration::from_millis(50)).await;
            assert!(!waiting.is_finished(), "a third ticket was granted over a budget of 2");
            admission.retire(1, 0);
            let grant = tokio::time::timeout(Duration::from_secs(5), waiting).await.expect("woken").expect("task");
            assert_eq!(grant, Some(Grant { outstanding: 2, budget: 2 }));
            assert_eq!(admission.granted.load(Ordering::Relaxed), 3);
        });
    }

    #[test]
    fn a_closed_stream_closes_its_runs_tickets_and_silent_runs_expire() {
        runtime().block_on(async {
            let admission = Admission::new(8, Duration::from_secs(30));
            let (stop_tx, mut stop) = watch::channel(false);
            for episode in 0..3 {
                admission.admit(7, episode, &mut stop).await.expect("granted");
            }
            admission.admit(9, 0, &mut stop).await.expect("granted");
            admission.stream_opened(7);
            admission.stream_opened(7);
            admission.stream_closed(7);
            assert_eq!(admission.outstanding(), 4, "run 7 still has a stream");
            admission.stream_closed(7);
            assert_eq!(admission.outstanding(), 1, "run 7's tickets close with its last stream");
            // Run 9 never streamed: its ticket expires after the timeout, not before.
            admission.expire(Instant::now());
            assert_eq!(admission.outstanding(), 1);
            admission.expire(Instant::now() + Duration::from_secs(31));
            assert_eq!(admission.outstanding(), 0);
            assert_eq!(admission.expired.load(Ordering::Relaxed), 1);
            // A stop ends a wait without a ticket.
            let full = Admission::new(1, Duration::from_secs(30));
            full.admit(1, 0, &mut stop).await.expect("granted");
            let _ = stop_tx.send(true);
            assert_eq!(full.admit(2, 0, &mut stop).await, None);
        });
    }
}
