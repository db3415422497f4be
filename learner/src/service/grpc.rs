//! The tonic services: `Trainer` (trajectories in, policies out, control) and `LivePolicy`
//! (`Act`, status). This is the only place where `tonic::Status` is made: errors of the layers
//! below are mapped to status codes here.

use std::pin::Pin;
use std::sync::{Arc, Mutex};

use proto::v1;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::service::act::{ActBatcher, ActError};
use crate::service::ingest::{Book, ChunkSource, Episode, EpisodeRef, Ingest, IngestError, SourceError, Transport};
use crate::service::trainer::{Control, LivePolicy};
use plumbing::convert::{self, Chunk, chunk_from_wire, validate_act_input};
use policy::config::ModelConfig;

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
    /// The scenarios `Describe` reports (`--describe`).
    pub descriptions: Arc<Vec<plumbing::describe::ScenarioDescription>>,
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
    /// The ingest every transport feeds (none: this learner serves a fixed checkpoint).
    pub ingest: Option<Ingest>,
    /// Whether `PushTrajectories` is offered (false when the learner takes shared memory only).
    pub accept_grpc: bool,
    /// Control requests to the trainer.
    pub control: Option<mpsc::Sender<Control>>,
}

/// One `PushTrajectories` stream as a [`ChunkSource`]: wire chunks converted and validated at
/// the edge.
struct GrpcSource {
    stream: Streaming<v1::TrajectoryChunk>,
    model: ModelConfig,
}

impl ChunkSource for GrpcSource {
    fn transport(&self) -> Transport {
        Transport::Grpc
    }

    async fn next_chunk(&mut self) -> Result<Option<(Chunk, usize)>, SourceError> {
        match self.stream.message().await {
            Ok(Some(wire)) => {
                let bytes = prost::Message::encoded_len(&wire);
                Ok(Some((chunk_from_wire(wire, &self.model)?, bytes)))
            }
            Ok(None) => Ok(None),
            Err(status) => Err(SourceError::Broken(status.to_string())),
        }
    }
}

/// The status of an ingest error.
fn ingest_status(error: IngestError) -> Status {
    match error {
        IngestError::TooManyStreams => Status::resource_exhausted(error.to_string()),
        IngestError::ShuttingDown | IngestError::TrainerStopped => Status::unavailable(error.to_string()),
        IngestError::RunChanged { .. } | IngestError::Source(SourceError::Malformed(_)) => {
            Status::invalid_argument(error.to_string())
        }
        IngestError::Source(SourceError::Broken(_)) => Status::cancelled(error.to_string()),
    }
}

type PolicyStream = Pin<Box<dyn Stream<Item = Result<v1::PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl v1::trainer_server::Trainer for TrainerService {
    async fn push_trajectories(
        &self,
        request: Request<Streaming<v1::TrajectoryChunk>>,
    ) -> Result<Response<v1::PushSummary>, Status> {
        let Some(ingest) = &self.ingest else {
            return Err(Status::failed_precondition("this learner serves a fixed checkpoint and does not train"));
        };
        if !self.accept_grpc {
            return Err(Status::failed_precondition(
                "this learner takes trajectories over same-host shared memory only (--transport shm)",
            ));
        }
        let permit = ingest.try_admit().map_err(ingest_status)?;
        let source = GrpcSource { stream: request.into_inner(), model: self.shared.model.clone() };
        let summary = ingest.consume(source, permit).await.map_err(ingest_status)?;
        Ok(Response::new(v1::PushSummary { chunks: summary.chunks, episodes: summary.episodes }))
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

    async fn admit_episode(
        &self,
        request: Request<v1::AdmitEpisodeRequest>,
    ) -> Result<Response<v1::AdmitEpisodeReply>, Status> {
        let Some(ingest) = &self.ingest else {
            return Err(Status::failed_precondition("this learner serves a fixed checkpoint and does not train"));
        };
        let request = request.into_inner();
        let mut stop = self.shared.stop.clone();
        let grant = ingest
            .admission
            .admit(request.run_id, request.episode_id, &mut stop)
            .await
            .ok_or_else(|| Status::unavailable("the learner is shutting down"))?;
        tracing::debug!(
            run_id = request.run_id,
            episode_id = request.episode_id,
            actor_id = request.actor_id,
            outstanding = grant.outstanding,
            "episode admitted"
        );
        Ok(Response::new(v1::AdmitEpisodeReply {
            policy_version: self.shared.live.borrow().snapshot.version,
            outstanding: u32::try_from(grant.outstanding).unwrap_or(u32::MAX),
            budget: u64::try_from(grant.budget).unwrap_or(u64::MAX),
        }))
    }
}

/// The `LivePolicy` service (no token needed).
pub struct LivePolicyService {
    /// Shared state.
    pub shared: Shared,
    /// Queue depth of the trainer, for the status.
    pub queue: Option<mpsc::Sender<Episode>>,
    /// Batches concurrent `Act` calls into shared forward passes.
    pub batcher: ActBatcher,
}

#[tonic::async_trait]
impl v1::live_policy_server::LivePolicy for LivePolicyService {
    async fn act(&self, request: Request<v1::ActRequest>) -> Result<Response<v1::ActReply>, Status> {
        let observations = request.into_inner().observations;
        let obs_dim = self.shared.model.obs_dim;
        let rows = validate_act_input(&observations, obs_dim).map_err(|e| Status::invalid_argument(e.to_string()))?;
        let out = self.batcher.act(observations, rows).await.map_err(|e| match e {
            ActError::Overloaded => Status::resource_exhausted(e.to_string()),
            ActError::Stopped => Status::unavailable(e.to_string()),
            ActError::Forward(_) => Status::internal(e.to_string()),
        })?;
        Ok(Response::new(v1::ActReply {
            phases: out.phases,
            probabilities: out.probabilities,
            policy_version: out.policy_version,
        }))
    }

    async fn describe(
        &self,
        _request: Request<v1::DescribeRequest>,
    ) -> Result<Response<v1::PolicyDescription>, Status> {
        let version = self.shared.live.borrow().policy.version();
        Ok(Response::new(plumbing::describe::to_wire(&self.shared.model, version, &self.shared.descriptions)))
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
                    transport: r.transport.to_owned(),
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
                    digest: b.digest,
                })
                .collect(),
            discarded_partials: book.discarded_partials.iter().map(episode).collect(),
            chunks_grpc: book.grpc.chunks,
            chunks_shm: book.shm.chunks,
            shm_service: book.shm_service.clone().unwrap_or_default(),
        }))
    }
}
