//! Server-side micro-batching of `Act`: concurrent callers' observations go through one forward
//! pass.
//!
//! One thread owns the batching. It takes the first waiting request, then gathers more until
//! `max_rows` observations are collected, no request is waiting and `window` has passed since
//! the first (with the default window of 0 it takes exactly what is already queued, so a lone
//! caller never waits for company), runs the live policy once on all rows, and answers each
//! caller with its own rows. Every request of a batch is answered by the same policy version.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use burn::prelude::*;
use burn::tensor::activation::softmax;
use tokio::sync::{oneshot, watch};

use crate::service::trainer::LivePolicy;

/// Requests that may wait for the batcher; more are refused as overloaded.
const QUEUE: usize = 4096;

/// Settings of the batcher.
#[derive(Debug, Clone, Copy)]
pub struct ActBatching {
    /// Most observations in one forward pass.
    pub max_rows: usize,
    /// How long the first request of a batch may wait for others.
    pub window: Duration,
}

impl Default for ActBatching {
    fn default() -> Self {
        Self { max_rows: 256, window: Duration::ZERO }
    }
}

/// The answer to one request.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutput {
    /// Argmax phase per observation.
    pub phases: Vec<u32>,
    /// Probabilities, `[rows, actions]`.
    pub probabilities: Vec<f32>,
    /// The policy version that answered.
    pub policy_version: u64,
    /// Observations in the forward pass that answered (this request's and others').
    pub batch_rows: usize,
}

/// Why a request got no answer.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ActError {
    /// Too many requests wait already.
    #[error("too many Act requests are waiting")]
    Overloaded,
    /// The batcher stopped.
    #[error("the Act batcher has stopped")]
    Stopped,
    /// The forward pass failed.
    #[error("forward pass failed: {0}")]
    Forward(String),
}

struct Job {
    observations: Vec<f32>,
    rows: usize,
    reply: oneshot::Sender<Result<ActOutput, ActError>>,
}

/// The handle callers use; cloning it is cheap. The thread stops when every handle is dropped.
#[derive(Clone)]
pub struct ActBatcher {
    jobs: SyncSender<Job>,
}

impl ActBatcher {
    /// Starts the batching thread on the live policy.
    pub fn start(live: watch::Receiver<Arc<LivePolicy>>, settings: ActBatching) -> std::io::Result<Self> {
        let (jobs, rx) = sync_channel(QUEUE);
        std::thread::Builder::new().name("act-batcher".to_owned()).spawn(move || batch_loop(&rx, &live, settings))?;
        Ok(Self { jobs })
    }

    /// Answers `rows` observations (validated by the caller), batched with concurrent callers.
    pub async fn act(&self, observations: Vec<f32>, rows: usize) -> Result<ActOutput, ActError> {
        let (reply, answer) = oneshot::channel();
        self.jobs.try_send(Job { observations, rows, reply }).map_err(|e| match e {
            TrySendError::Full(_) => ActError::Overloaded,
            TrySendError::Disconnected(_) => ActError::Stopped,
        })?;
        answer.await.map_err(|_| ActError::Stopped)?
    }
}

fn batch_loop(rx: &Receiver<Job>, live: &watch::Receiver<Arc<LivePolicy>>, settings: ActBatching) {
    let mut batch: Vec<Job> = Vec::new();
    while let Ok(first) = rx.recv() {
        let deadline = Instant::now() + settings.window;
        let mut rows = first.rows;
        batch.push(first);
        while rows < settings.max_rows {
            let next = match rx.try_recv() {
                Ok(job) => Some(job),
                Err(_) => match deadline.checked_duration_since(Instant::now()) {
                    Some(left) if !left.is_zero() => rx.recv_timeout(left).ok(),
                    _ => None,
                },
            };
            let Some(job) = next else { break };
            rows += job.rows;
            batch.push(job);
        }
        let policy = live.borrow().clone();
        answer(&policy, std::mem::take(&mut batch), rows);
    }
}

/// One forward pass for every job of the batch; each job gets its rows.
fn answer(live: &LivePolicy, batch: Vec<Job>, rows: usize) {
    let config = live.policy.config();
    let (obs_dim, actions) = (config.obs_dim, config.action_count);
    let mut all = Vec::with_capacity(rows * obs_dim);
    for job in &batch {
        all.extend_from_slice(&job.observations);
    }
    let device = Device::flex();
    let obs = Tensor::<2>::from_data(TensorData::new(all, [rows, obs_dim]), &device);
    let probabilities = softmax(live.policy.model().logits(obs), 1).into_data().try_into_vec::<f32>();
    let probabilities = match probabilities {
        Ok(p) => p,
        Err(e) => {
            for job in batch {
                let _ = job.reply.send(Err(ActError::Forward(format!("{e:?}"))));
            }
            return;
        }
    };
    let mut offset = 0;
    for job in batch {
        let mine = probabilities[offset * actions..(offset + job.rows) * actions].to_vec();
        offset += job.rows;
        let phases = mine.chunks_exact(actions).map(argmax).collect();
        // A caller that gave up does not need its answer.
        let _ = job.reply.send(Ok(ActOutput {
            phases,
            probabilities: mine,
            policy_version: live.snapshot.version,
            batch_rows: rows,
        }));
    }
}

fn argmax(row: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &p) in row.iter().enumerate() {
        if p > row[best] {
            best = i;
        }
    }
    best as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PpoConfig;
    use crate::ppo::PpoLearner;
    use policy::config::ModelConfig;

    #[test]
    fn concurrent_callers_share_forward_passes_and_get_their_own_rows() {
        let policy = PpoLearner::new(ModelConfig::default(), PpoConfig::default(), 1).expect("learner").policy();
        let (_tx, live) = watch::channel(Arc::new(LivePolicy::new(policy).expect("live")));
        let settings = ActBatching { max_rows: 64, window: Duration::from_millis(20) };
        let batcher = ActBatcher::start(live.clone(), settings).expect("batcher");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("rt");
        let d = ModelConfig::default().obs_dim;
        let obs = |k: usize| -> Vec<f32> { (0..d).map(|i| ((i * 7 + k * 13) % 100) as f32 / 100.0).collect() };
        let outputs: Vec<ActOutput> = rt.block_on(async {
            let calls: Vec<_> = (0..16)
                .map(|k| {
                    let b = batcher.clone();
                    let o = obs(k);
                    tokio::spawn(async move { b.act(o, 1).await })
                })
                .collect();
            let mut out = Vec::new();
            for c in calls {
                out.push(c.await.expect("task").expect("answer"));
            }
            out
        });
        // With a 20 ms window, 16 callers arriving together share passes.
        let sizes: Vec<usize> = outputs.iter().map(|o| o.batch_rows).collect();
        assert!(sizes.iter().any(|&n| n > 1), "no batching: {sizes:?}");
        // Each answer is the one a lone forward pass gives for that caller's observation.
        let alone = ActBatcher::start(live, ActBatching { max_rows: 1, window: Duration::ZERO }).expect("batcher");
        for (k, o) in outputs.iter().enumerate() {
            let single = rt.block_on(alone.act(obs(k), 1)).expect("answer");
            assert_eq!(single.batch_rows, 1);
            assert_eq!(o.phases, single.phases);
            for (a, b) in o.probabilities.iter().zip(&single.probabilities) {
                assert!((a - b).abs() < 1e-5, "caller {k}: {a} vs {b}");
            }
        }
    }
}
