//! The worker's side of the scheduler: window reports out, demand mixtures in (paper §3.3).
//!
//! The environment thread holds a [`MixtureClient`] and asks it at every window boundary
//! ([`MixtureClient::ask`] waits up to the worker's patience for the next demand). An async
//! task ([`serve_requests`]) makes the `ReportWindow` call; when the scheduler cannot be reached
//! it retries the same report with exponential backoff (100 ms doubling to 5 s) until it answers
//! or the worker stops, counting each retry in `scheduler_retries`. A refusal
//! (INVALID_ARGUMENT, UNAUTHENTICATED, …) is not retried: the episode is abandoned.
//!
//! A scheduler that is down does not stop the simulation. When no reply comes within the
//! patience the report stays in flight and the answer is [`Answer::Unanswered`]: the environment
//! keeps the demand it has for the next window, under no decision (decision id 0). While that
//! report is still unanswered, later window reports are not sent (their windows ran on a kept
//! demand and no decision). When it is answered, its reply is for a window that has passed: it is
//! discarded (`scheduler_late_replies`; the scheduler drops the decision it opened when it times
//! out) and the next window's report goes out as usual. A scheduler restarted from its
//! checkpoint (`--estimator`) thus gets reports again from the first window boundary after it
//! is back.
//!
//! Wire types of the scheduler appear only in this file.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, mpsc as std_mpsc};
use std::time::Duration;

use plumbing::auth::{BearerAuth, Token, client_interceptor};
use proto::v1;
use proto::v1::scheduler_client::SchedulerClient;
use tokio::sync::{mpsc, watch};
use tonic::transport::Channel;

use crate::worker::WorkerCounters;

pub use plumbing::window::WindowReport;

/// First and largest wait between attempts.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// The demand the scheduler chose.
#[derive(Debug, Clone, PartialEq)]
pub enum Demand {
    /// Mixture weights over groups 0–7.
    Mixture(Vec<f64>),
    /// The grid's even baseline demand.
    Baseline,
    /// Nothing (the reply to an episode end).
    None,
}

/// A reply, as the environment uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct MixtureReply {
    /// The demand for the next window.
    pub demand: Demand,
    /// The decision id to send back at the window's end.
    pub decision_id: u64,
    /// The estimator version that chose.
    pub estimator_version: u64,
}

/// Why no reply came.
#[derive(Debug, thiserror::Error)]
pub enum MixtureError {
    /// The worker is stopping.
    #[error("stopped")]
    Stopped,
    /// The scheduler refused the report.
    #[error("the scheduler refused the report: {0}")]
    Refused(String),
}

type ReplySender = std_mpsc::SyncSender<Result<MixtureReply, MixtureError>>;
type ReplyReceiver = std_mpsc::Receiver<Result<MixtureReply, MixtureError>>;
type Request = (WindowReport, ReplySender);

/// What [`MixtureClient::ask`] got.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// The scheduler's reply to this report.
    Reply(MixtureReply),
    /// No reply within the patience (or an earlier report is still unanswered): keep the
    /// current demand for the next window, under no decision.
    Unanswered,
}

/// The environment thread's handle.
pub struct MixtureClient {
    requests: mpsc::Sender<Request>,
    /// How long a window boundary waits for the scheduler before the window runs on.
    patience: Duration,
    /// The reply channel of a report still in flight past its patience.
    pending: Mutex<Option<ReplyReceiver>>,
    counters: Arc<WorkerCounters>,
}

impl MixtureClient {
    /// Sends `report` and waits up to the patience for the reply (blocking; call from the
    /// environment thread). See the module doc for what happens while the scheduler is down.
    pub fn ask(&self, report: WindowReport) -> Result<Answer, MixtureError> {
        let mut pending = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(rx) = pending.as_ref() {
            match rx.try_recv() {
                Err(std_mpsc::TryRecvError::Empty) => {
                    self.counters.scheduler_unanswered.fetch_add(1, Ordering::Relaxed);
                    return Ok(Answer::Unanswered);
                }
                Err(std_mpsc::TryRecvError::Disconnected) => return Err(MixtureError::Stopped),
                Ok(Err(error)) => {
                    *pending = None;
                    return Err(error);
                }
                Ok(Ok(late)) => {
                    tracing::info!(decision = late.decision_id, "the scheduler answered a past window; discarded");
                    self.counters.scheduler_late_replies.fetch_add(1, Ordering::Relaxed);
                    *pending = None;
                }
            }
        }
        let (tx, rx) = std_mpsc::sync_channel(1);
        self.requests.blocking_send((report, tx)).map_err(|_| MixtureError::Stopped)?;
        match rx.recv_timeout(self.patience) {
            Ok(reply) => reply.map(Answer::Reply),
            Err(std_mpsc::RecvTimeoutError::Disconnected) => Err(MixtureError::Stopped),
            Err(std_mpsc::RecvTimeoutError::Timeout) => {
                tracing::warn!(patience = ?self.patience, "no reply from the scheduler; the window keeps its demand");
                self.counters.scheduler_unanswered.fetch_add(1, Ordering::Relaxed);
                *pending = Some(rx);
                Ok(Answer::Unanswered)
            }
        }
    }
}

/// A client that waits up to `patience` per window, and its request queue, for
/// [`serve_requests`].
pub fn channel(patience: Duration, counters: Arc<WorkerCounters>) -> (MixtureClient, mpsc::Receiver<Request>) {
    let (requests, rx) = mpsc::channel(1);
    (MixtureClient { requests, patience, pending: Mutex::new(None), counters }, rx)
}

fn from_wire(r: v1::MixtureReply) -> Result<MixtureReply, MixtureError> {
    let demand = if r.baseline {
        Demand::Baseline
    } else if r.decision_id == 0 {
        Demand::None
    } else {
        let weights: Vec<f64> = r.weights.iter().map(|&w| f64::from(w)).collect();
        let sum: f64 = weights.iter().sum();
        // f32 weights sum to 1 within ~1e-6; renormalising in f64 meets the mixture's check.
        if !(sum.is_finite() && sum > 0.5 && weights.iter().all(|w| *w >= 0.0)) {
            return Err(MixtureError::Refused(format!("the scheduler sent unusable weights {:?}", r.weights)));
        }
        Demand::Mixture(weights.iter().map(|w| w / sum).collect())
    };
    Ok(MixtureReply { demand, decision_id: r.decision_id, estimator_version: r.estimator_version })
}

/// Answers the environment thread's requests until stopped.
pub async fn serve_requests(
    channel: Channel,
    token: Token,
    mut requests: mpsc::Receiver<Request>,
    counters: Arc<WorkerCounters>,
    mut stop: watch::Receiver<bool>,
) {
    let mut client: SchedulerClient<tonic::service::interceptor::InterceptedService<Channel, BearerAuth>> =
        SchedulerClient::with_interceptor(channel, client_interceptor(token));
    loop {
        let request = tokio::select! {
            _ = stop.wait_for(|s| *s) => return,
            request = requests.recv() => request,
        };
        let Some((report, reply)) = request else { return };
        let wire = v1::WindowReport::from(report);
        let mut delay = BACKOFF_MIN;
        let outcome = loop {
            let call = tokio::select! {
                _ = stop.wait_for(|s| *s) => return,
                call = client.report_window(wire.clone()) => call,
            };
            match call {
                Ok(response) => break from_wire(response.into_inner()),
                Err(status) if retryable(status.code()) => {
                    tracing::warn!(code = ?status.code(), message = status.message(), ?delay, "scheduler unreachable; retrying");
                    counters.scheduler_retries.fetch_add(1, Ordering::Relaxed);
                    tokio::select! {
                        _ = stop.wait_for(|s| *s) => return,
                        _ = tokio::time::sleep(delay) => {}
                    }
                    delay = (delay * 2).min(BACKOFF_MAX);
                }
                Err(status) => break Err(MixtureError::Refused(format!("{:?}: {}", status.code(), status.message()))),
            }
        };
        // The environment thread may have stopped meanwhile; then nobody needs the reply.
        let _ = reply.send(outcome);
    }
}

/// Failures that a later attempt can fix (the scheduler is down, restarting or busy).
fn retryable(code: tonic::Code) -> bool {
    matches!(
        code,
        tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::DeadlineExceeded | tonic::Code::Cancelled
    )
}

/// A Dirichlet(1, …, 1) draw over `groups` from `rng`: normalised Exp(1) variables, the warm-up's
/// random mixture.
pub fn random_mixture(groups: usize, rng: &mut policy::rng::Rng) -> Vec<f64> {
    // 1 − u is in (0, 1], so −ln(1 − u) is finite and non-negative.
    let x: Vec<f64> = (0..groups).map(|_| -(1.0 - rng.next_f64()).ln()).collect();
    let sum: f64 = x.iter().sum();
    if sum > 0.0 { x.iter().map(|v| v / sum).collect() } else { vec![1.0 / groups as f64; groups] }
}

/// Sums the per-step window context and waiting time over a window.
#[derive(Debug, Clone, Default)]
pub struct WindowAccumulator {
    sums: Vec<[f64; 2]>,
    steps: u64,
    waiting_s: f64,
    entry_waiting_s: f64,
}

/// What a window accumulated: its context and the two waiting times (vehicle-seconds).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowTotals {
    /// Mean [speed, density] per intersection, interleaved.
    pub context: Vec<f32>,
    /// Waiting of the vehicles in the network.
    pub waiting_s: f64,
    /// Waiting of the vehicles not yet inserted (the insertion backlog, one second per step).
    pub entry_waiting_s: f64,
}

impl WindowAccumulator {
    /// Adds one step's per-intersection [speed, density], its waiting vehicle-seconds and its
    /// insertion backlog (vehicles).
    pub fn add(&mut self, intersections: &[[f64; 2]], waiting_s: f64, backlog: u32) {
        if self.sums.len() != intersections.len() {
            self.sums = vec![[0.0; 2]; intersections.len()];
        }
        for (s, v) in self.sums.iter_mut().zip(intersections) {
            s[0] += v[0];
            s[1] += v[1];
        }
        self.steps += 1;
        self.waiting_s += waiting_s;
        self.entry_waiting_s += f64::from(backlog);
    }

    /// The window's context (means over its steps, interleaved) and waiting times; resets.
    pub fn take(&mut self) -> WindowTotals {
        let n = self.steps.max(1) as f64;
        let context = self.sums.iter().flat_map(|s| [(s[0] / n) as f32, (s[1] / n) as f32]).collect();
        let totals = WindowTotals { context, waiting_s: self.waiting_s, entry_waiting_s: self.entry_waiting_s };
        *self = Self::default();
        totals
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_mixtures_are_on_the_simplex_and_the_accumulator_averages() {
        let mut rng = policy::rng::Rng::seed_from_u64(1);
        let w = random_mixture(8, &mut rng);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12 && w.iter().all(|x| *x >= 0.0));
        assert_ne!(w, random_mixture(8, &mut rng));
        let mut acc = WindowAccumulator::default();
        acc.add(&[[10.0, 20.0], [2.0, 0.0]], 3.0, 0);
        acc.add(&[[12.0, 40.0], [4.0, 10.0]], 5.0, 7);
        let totals = acc.take();
        assert_eq!(totals.context, vec![11.0, 30.0, 3.0, 5.0]);
        assert_eq!((totals.waiting_s, totals.entry_waiting_s), (8.0, 7.0));
        assert_eq!(acc.take().waiting_s, 0.0);
    }

    #[test]
    fn replies_become_demands() {
        let reply = |weights: Vec<f32>, baseline, decision_id| v1::MixtureReply {
            weights,
            baseline,
            decision_id,
            mode: "fixed".into(),
            estimator_version: 0,
        };
        assert_eq!(from_wire(reply(vec![], true, 5)).unwrap().demand, Demand::Baseline);
        assert_eq!(from_wire(reply(vec![], false, 0)).unwrap().demand, Demand::None);
        let Demand::Mixture(w) = from_wire(reply(vec![0.5, 0.25, 0.25], false, 7)).unwrap().demand else {
            panic!("a mixture")
        };
        assert_eq!(w, vec![0.5, 0.25, 0.25]);
        assert!(from_wire(reply(vec![-1.0, 2.0], false, 7)).is_err());
    }
}
