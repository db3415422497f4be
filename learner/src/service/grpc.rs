//! The tonic services: `Trainer` (trajectories in, policies out, control) and `LivePolicy`
//! (`Act`, status). This is the only place where `tonic::Status` is made: errors of the layers
//! below are mapped to status codes here.

use std::pin::Pin;
use std::sync::{Arc, Mutex};

use burn::prelude::*;
use burn::tensor::activation::softmax;
use proto::v1;
use tokio::sync::{Semaphore, mpsc, oneshot, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::ModelConfig;
use crate::service::convert::{self, chunk_from_wire, validate_act_input};
use crate::service::ingest::{Book, Episode, EpisodeRef, Pushed, StreamAssembler};
use crate::service::trainer::{Control, LivePolicy};

/// What both services share.
#[derive(Clone)]
pub struct Shared {
    /// The status book.
    pub book: Arc<Mutex<Book>>,
    /// The live policy.
    pub live: watch::Receiver<Arc<LivePolicy>>,
    /// Set once to stop.
    pub stop: watch::Receiver<bool>,
    /// The model's sizes, for validation.
    pub model: ModelConfig,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Book> {
        // A panic while holding the lock would already have failed the service.
        self.book.lock().expect("status lock poisoned")
    }
}

/// The `Trainer` service (behind the token interceptor).
pub struct TrainerService {
    /// Shared state.
    pub shared: Shared,
    /// Complete episodes to the batcher (bounded: this is the flow control).
    pub episodes: Option<mpsc::Sender<Episode>>,
    /// Control requests to the trainer.
    pub control: Option<mpsc::Sender<Control>>,
    /// Limits the open push streams.
    pub streams: Arc<Semaphore>,
    /// Longest episode accepted, steps.
    pub max_episode_steps: usize,
}

/// Marks a run disconnected and discards its partial episode however the stream ends
/// (including when tonic drops the handler because the connection died).
struct StreamGuard {
    shared: Shared,
    assembler: StreamAssembler,
    run_id: Option<u64>,
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        let mut book = self.shared.lock();
        if let Some(run) = self.run_id.and_then(|id| book.runs.get_mut(&id)) {
            run.connected = false;
            run.pending = None;
        }
        if let Some(partial) = self.assembler.discard() {
            book.discarded(partial);
        }
        tracing::info!(run_id = self.run_id, "trajectory stream closed");
    }
}

type PolicyStream = Pin<Box<dyn Stream<Item = Result<v1::PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl v1::trainer_server::Trainer for TrainerService {
    async fn push_trajectories(
        &self,
        request: Request<Streaming<v1::TrajectoryChunk>>,
    ) -> Result<Response<v1::PushSummary>, Status> {
        let Some(episodes) = self.episodes.clone() else {
            return Err(Status::failed_precondition("this learner serves a fixed checkpoint and does not train"));
        };
        let _permit = self
            .streams
            .clone()
            .try_acquire_owned()
            .map_err(|_| Status::resource_exhausted("too many trajectory streams are open"))?;
        let mut stream = request.into_inner();
        let mut stop = self.shared.stop.clone();
        let mut guard =
            StreamGuard { shared: self.shared.clone(), assembler: StreamAssembler::default(), run_id: None };
        let mut summary = v1::PushSummary::default();
        loop {
            let message = tokio::select! {
                _ = stop.wait_for(|s| *s) => return Err(Status::unavailable("the learner is shutting down")),
                message = stream.message() => message?,
            };
            let Some(wire) = message else { break };
            let run_id = wire.run_id;
            if guard.run_id.is_some_and(|id| id != run_id) {
                self.shared.lock().chunks_rejected += 1;
                return Err(Status::invalid_argument(format!(
                    "run_id changed within a stream (from {} to {run_id}); open one stream per run",
                    guard.run_id.unwrap_or_default()
                )));
            }
            let chunk = match chunk_from_wire(wire, &self.shared.model) {
                Ok(chunk) => chunk,
                Err(error) => {
                    self.shared.lock().chunks_rejected += 1;
                    tracing::warn!(run_id, %error, "malformed chunk refused");
                    return Err(Status::invalid_argument(format!("malformed chunk: {error}")));
                }
            };
            let steps = chunk.trajectory.len();
            let actor_id = chunk.header.actor_id.clone();
            let mut discarded: Option<EpisodeRef> = None;
            let pushed = guard.assembler.push(chunk, self.max_episode_steps, &mut discarded);
            {
                let mut book = self.shared.lock();
                if guard.run_id.is_none() {
                    guard.run_id = Some(run_id);
                    tracing::info!(run_id, actor_id, "trajectory stream opened");
                }
                book.chunks_accepted += 1;
                book.steps_received += steps as u64;
                if let Some(partial) = discarded {
                    book.discarded(partial);
                }
                if matches!(pushed, Pushed::Orphan) {
                    book.orphan_chunks += 1;
                }
                if matches!(pushed, Pushed::Complete(_)) {
                    book.episodes_received += 1;
                }
                let run = book.runs.entry(run_id).or_default();
                run.actor_id = actor_id;
                run.connected = true;
                run.chunks += 1;
                run.pending = guard.assembler.pending();
                if matches!(pushed, Pushed::Complete(_)) {
                    run.episodes += 1;
                }
            }
            summary.chunks += 1;
            if let Pushed::Complete(episode) = pushed {
                summary.episodes += 1;
                // Waiting here stops reading the stream: HTTP/2 flow control makes the actor wait.
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => return Err(Status::unavailable("the learner is shutting down")),
                    sent = episodes.send(*episode) => sent.map_err(|_| Status::unavailable("the trainer has stopped"))?,
                }
            }
        }
        Ok(Response::new(summary))
    }

    type WatchPolicyStream = PolicyStream;

    async fn watch_policy(
        &self,
        request: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let actor_id = request.into_inner().actor_id;
        let mut live = self.shared.live.clone();
        let mut stop = self.shared.stop.clone();
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(async move {
            tracing::info!(actor_id, "policy watch opened");
            loop {
                let snapshot = convert::snapshot_to_wire(&live.borrow_and_update().snapshot);
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => break,
                    sent = tx.send(Ok(snapshot)) => if sent.is_err() { break },
                }
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => break,
                    changed = live.changed() => if changed.is_err() { break },
                    _ = tx.closed() => break,
                }
            }
            tracing::info!(actor_id, "policy watch closed");
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx)) as PolicyStream))
    }

    async fn checkpoint(
        &self,
        _request: Request<v1::CheckpointRequest>,
    ) -> Result<Response<v1::CheckpointReply>, Status> {
        let Some(control) = &self.control else {
            return Err(Status::failed_precondition("this learner does not train"));
        };
        let (tx, rx) = oneshot::channel();
        control.send(Control::Checkpoint(tx)).await.map_err(|_| Status::unavailable("the trainer has stopped"))?;
        let (path, version) = rx
            .await
            .map_err(|_| Status::unavailable("the trainer has stopped"))?
            .map_err(Status::failed_precondition)?;
        Ok(Response::new(v1::CheckpointReply { path: path.display().to_string(), version }))
    }
}

/// The `LivePolicy` service (no token needed).
pub struct LivePolicyService {
    /// Shared state.
    pub shared: Shared,
    /// Queue depth of the trainer, for the status.
    pub queue: Option<mpsc::Sender<Episode>>,
}

#[tonic::async_trait]
impl v1::live_policy_server::LivePolicy for LivePolicyService {
    async fn act(&self, request: Request<v1::ActRequest>) -> Result<Response<v1::ActReply>, Status> {
        let observations = request.into_inner().observations;
        let live = self.shared.live.borrow().clone();
        let config = live.policy.config();
        let (obs_dim, actions) = (config.obs_dim, config.action_count);
        let rows = validate_act_input(&observations, obs_dim).map_err(|e| Status::invalid_argument(e.to_string()))?;
        let device = Device::flex();
        let obs = Tensor::<2>::from_data(TensorData::new(observations, [rows, obs_dim]), &device);
        let probabilities = softmax(live.policy.model().logits(obs), 1)
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| Status::internal(format!("tensor read-back failed: {e:?}")))?;
        let phases = probabilities
            .chunks_exact(actions)
            .map(|row| {
                let mut best = 0;
                for (i, &p) in row.iter().enumerate() {
                    if p > row[best] {
                        best = i;
                    }
                }
                best as u32
            })
            .collect();
        Ok(Response::new(v1::ActReply { phases, probabilities, policy_version: live.snapshot.version }))
    }

    async fn get_status(&self, _request: Request<v1::StatusRequest>) -> Result<Response<v1::LearnerStatus>, Status> {
        let queued = self.queue.as_ref().map_or(0, |q| q.max_capacity() - q.capacity());
        let book = self.shared.lock();
        let episode =
            |e: &EpisodeRef| v1::EpisodeRef { run_id: e.run_id, episode_id: e.episode_id, steps: e.steps as u32 };
        Ok(Response::new(v1::LearnerStatus {
            policy_version: book.policy_version,
            updates: book.updates,
            chunks_accepted: book.chunks_accepted,
            chunks_rejected: book.chunks_rejected,
            episodes_received: book.episodes_received,
            partial_episodes_discarded: book.partial_episodes_discarded,
            orphan_chunks: book.orphan_chunks,
            dropped_stale_samples: book.dropped_stale_samples,
            queued_episodes: queued as u32,
            env_steps_per_s: book.steps_received as f64 / book.started.elapsed().as_secs_f64(),
            runs: book
                .runs
                .iter()
                .map(|(&run_id, r)| v1::RunStatus {
                    run_id,
                    actor_id: r.actor_id.clone(),
                    connected: r.connected,
                    chunks: r.chunks,
                    episodes: r.episodes,
                    pending_steps: r.pending.map_or(0, |p| p.1 as u32),
                    pending_episode_id: r.pending.map_or(0, |p| p.0),
                })
                .collect(),
            recent_batches: book
                .recent_batches
                .iter()
                .map(|b| v1::BatchRecord {
                    policy_version: b.policy_version,
                    episodes: b.episodes.iter().map(episode).collect(),
                    dropped_stale: b.dropped_stale,
                    mean_episode_reward: b.mean_episode_reward,
                })
                .collect(),
            discarded_partials: book.discarded_partials.iter().map(episode).collect(),
        }))
    }
}
