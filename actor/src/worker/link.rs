//! The async side of the worker: the connection to the learner. One task streams chunks
//! (`PushTrajectories`), one follows new policies (`WatchPolicy`); both reconnect with
//! exponential backoff when the learner goes away, and both stop on the stop signal.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use plumbing::auth::Token;
use plumbing::convert::{Chunk, chunk_to_wire, snapshot_from_wire};
use policy::inference::PolicySnapshot;
use proto::v1;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use crate::worker::WorkerCounters;
use crate::worker::clients::trainer_client;

/// First and largest wait between reconnection attempts.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// The doubling wait between attempts, reset after a success.
struct Backoff(Duration);

impl Backoff {
    fn new() -> Self {
        Self(BACKOFF_MIN)
    }

    /// Waits the current delay (or until stop); false when stopped.
    async fn wait(&mut self, stop: &mut watch::Receiver<bool>) -> bool {
        let delay = self.0;
        self.0 = (self.0 * 2).min(BACKOFF_MAX);
        tokio::select! {
            _ = stopped(stop) => false,
            _ = tokio::time::sleep(delay) => true,
        }
    }

    fn reset(&mut self) {
        self.0 = BACKOFF_MIN;
    }
}

/// Resolves once the stop signal is set (or its sender is gone).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Follows `WatchPolicy`, publishing each snapshot to the environment thread, until stopped.
pub async fn watch_policies(
    channel: Channel,
    token: Token,
    actor_id: String,
    policies: watch::Sender<Option<Arc<PolicySnapshot>>>,
    mut stop: watch::Receiver<bool>,
) {
    let mut backoff = Backoff::new();
    loop {
        let mut client = trainer_client(channel.clone(), token.clone());
        let request = v1::WatchPolicyRequest { actor_id: actor_id.clone() };
        let opened = tokio::select! {
            _ = stopped(&mut stop) => return,
            opened = client.watch_policy(request) => opened,
        };
        match opened {
            Ok(response) => {
                let mut stream = response.into_inner();
                loop {
                    let message = tokio::select! {
                        _ = stopped(&mut stop) => return,
                        message = stream.message() => message,
                    };
                    match message {
                        Ok(Some(snapshot)) => {
                            backoff.reset();
                            policies.send_replace(Some(Arc::new(snapshot_from_wire(snapshot))));
                        }
                        Ok(None) => break,
                        Err(status) => {
                            tracing::warn!(code = ?status.code(), message = status.message(), "policy stream broke");
                            break;
                        }
                    }
                }
            }
            Err(status) => tracing::warn!(code = ?status.code(), message = status.message(), "cannot watch policies"),
        }
        if !backoff.wait(&mut stop).await {
            return;
        }
    }
}

/// Streams the environment thread's chunks to the learner until stopped, reconnecting when the
/// stream breaks. After a break, chunks are skipped until the next episode starts (window 0):
/// the learner has discarded the broken episode's start, so its rest would be orphans. With
/// `record`, every chunk sent is also appended to it (see [`crate::worker::recording`]).
pub async fn push_chunks(
    channel: Channel,
    token: Token,
    mut chunks: mpsc::Receiver<Chunk>,
    counters: Arc<WorkerCounters>,
    mut record: Option<std::io::BufWriter<std::fs::File>>,
    mut stop: watch::Receiver<bool>,
) {
    let mut backoff = Backoff::new();
    let mut need_episode_start = false;
    loop {
        let mut client = trainer_client(channel.clone(), token.clone());
        let (tx, rx) = mpsc::channel::<v1::TrajectoryChunk>(1);
        let mut call = tokio::spawn(async move { client.push_trajectories(ReceiverStream::new(rx)).await });
        let mut delivered_any = false;
        loop {
            tokio::select! {
                _ = stopped(&mut stop) => {
                    // Closing the stream ends the call cleanly; the learner drops the partial episode.
                    drop(tx);
                    let _ = tokio::time::timeout(Duration::from_secs(2), &mut call).await;
                    return;
                }
                ended = &mut call => {
                    match ended {
                        Ok(Ok(summary)) => tracing::info!(chunks = summary.get_ref().chunks, "trajectory stream ended"),
                        Ok(Err(status)) => tracing::warn!(code = ?status.code(), message = status.message(), "trajectory stream broke"),
                        Err(error) => tracing::warn!(%error, "trajectory stream task failed"),
                    }
                    break;
                }
                chunk = chunks.recv() => {
                    let Some(chunk) = chunk else { return };
                    if need_episode_start && chunk.header.window_index != 0 {
                        counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    need_episode_start = false;
                    // Waits while the learner is behind (flow control), but not past a stop.
                    let wire = chunk_to_wire(&chunk);
                    let bytes = prost::Message::encoded_len(&wire);
                    if let Some(out) = &mut record
                        && let Err(error) = crate::worker::recording::record(out, &wire).and_then(|()| std::io::Write::flush(out))
                    {
                        tracing::error!(%error, "recording failed; recording stops");
                        record = None;
                    }
                    let sent = tokio::select! {
                        _ = stopped(&mut stop) => return,
                        sent = tx.send(wire) => sent,
                    };
                    if sent.is_err() {
                        counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                    counters.grpc_sent.add(bytes);
                    if !delivered_any {
                        delivered_any = true;
                        backoff.reset();
                    }
                }
            }
        }
        need_episode_start = true;
        counters.reconnects.fetch_add(1, Ordering::Relaxed);
        if !backoff.wait(&mut stop).await {
            return;
        }
    }
}

/// The environment thread's handle for `AdmitEpisode`: it asks before every episode and waits
/// for the grant (retrying with backoff while the learner is unreachable), so that the actor
/// simulates nothing the learner would train too late to keep.
pub struct AdmissionClient {
    /// The worker's runtime (the environment thread is not one of its threads).
    pub runtime: tokio::runtime::Handle,
    /// The learner.
    pub channel: Channel,
    /// The bearer token.
    pub token: Token,
    /// This run.
    pub run_id: u64,
    /// This actor's name.
    pub actor_id: String,
    /// The stop signal.
    pub stop: watch::Receiver<bool>,
    /// Where the waiting time is counted.
    pub counters: Arc<WorkerCounters>,
    /// Cleared when the learner does not offer admission (an older learner): then no more asks.
    pub supported: bool,
}

impl AdmissionClient {
    /// Waits until the learner admits `episode_id`; false when stopped first.
    pub fn admit(&mut self, episode_id: u64) -> bool {
        if !self.supported {
            return true;
        }
        let started = std::time::Instant::now();
        let mut stop = self.stop.clone();
        let request = v1::AdmitEpisodeRequest { run_id: self.run_id, episode_id, actor_id: self.actor_id.clone() };
        let mut client = trainer_client(self.channel.clone(), self.token.clone());
        let outcome = self.runtime.block_on(async {
            let mut backoff = Backoff::new();
            loop {
                let reply = tokio::select! {
                    _ = stopped(&mut stop) => return None,
                    reply = client.admit_episode(request.clone()) => reply,
                };
                match reply {
                    Ok(reply) => return Some(Some(reply.into_inner())),
                    Err(status) if status.code() == tonic::Code::Unimplemented => return Some(None),
                    Err(status) => {
                        tracing::debug!(code = ?status.code(), message = status.message(), episode_id, "admission not answered; retrying");
                        if !backoff.wait(&mut stop).await {
                            return None;
                        }
                    }
                }
            }
        });
        self.counters.admission_wait_ns.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        match outcome {
            None => false,
            Some(None) => {
                tracing::warn!("the learner does not offer AdmitEpisode; episodes start without admission");
                self.supported = false;
                true
            }
            Some(Some(reply)) => {
                tracing::debug!(
                    episode_id,
                    outstanding = reply.outstanding,
                    budget = reply.budget,
                    version = reply.policy_version,
                    "episode admitted"
                );
                true
            }
        }
    }
}
