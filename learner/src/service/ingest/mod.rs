//! Turning one actor stream's chunks into complete episodes, and the book of what came in.
//!
//! A stream's chunks are buffered until the chunk that ends the episode; only then does the
//! episode leave the stream for the batcher. A window-0 chunk while an episode is buffered
//! means the actor started over (SUMO restarted): the partial episode is discarded. A chunk
//! that does not continue the buffered episode (sent after a reconnect) is an orphan and is
//! dropped. When the stream ends, whatever is buffered is discarded. So **no step of an
//! incomplete episode ever enters a batch**.
//!
//! Every transport feeds the learner through one entry point: it implements [`ChunkSource`] for
//! one run's chunks (already converted to domain [`Chunk`]s) and hands it to
//! [`Ingest::consume`], which validates nothing itself but counts, assembles, applies the flow
//! control and discards partial episodes, the same for gRPC and for shared memory.
//!
//! This module is the admission (the stream slots) and the per-run loop; `assembler.rs` turns
//! one stream's chunks into episodes and `book.rs` keeps the counters the status RPC and the
//! metrics report.

use std::future::Future;
use std::sync::{Arc, Mutex};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc, watch};

use plumbing::convert::{Chunk, ChunkError};

use crate::service::admission::Admission;

mod assembler;
mod book;

pub use assembler::{Episode, EpisodeRef, Pushed, StreamAssembler};
pub use book::{BatchBook, Book, HISTORY, POLICY_LAG_BUCKETS, RunBook, TransportBook, UPDATE_SECONDS_BUCKETS};

/// The transports that deliver trajectory chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Transport {
    /// `PushTrajectories` streams (any host).
    Grpc,
    /// iceoryx2 shared memory (same host).
    Shm,
}

impl Transport {
    /// The name used in status and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Grpc => "grpc",
            Self::Shm => "shm",
        }
    }
}

/// Why a source could not give its next chunk.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The chunk arrived but is malformed (nothing of it is kept).
    #[error("malformed chunk: {0}")]
    Malformed(#[from] ChunkError),
    /// The transport broke (the peer went away mid-stream).
    #[error("the stream broke: {0}")]
    Broken(String),
}

/// One run's chunks, in order, as some transport delivers them. `Ok(None)` is the end of the
/// run's stream (the actor closed it, stopped, or died).
pub trait ChunkSource: Send {
    /// Which transport this is (for the counters only: the ingest does not branch on it).
    fn transport(&self) -> Transport;
    /// The next chunk and the bytes it travelled in; waits until one arrives.
    fn next_chunk(&mut self) -> impl Future<Output = Result<Option<(Chunk, usize)>, SourceError>> + Send;
}

/// Why the ingest of a run ended early.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// More runs are open than `max_streams` allows.
    #[error("too many trajectory streams are open")]
    TooManyStreams,
    /// The stop signal was set.
    #[error("the learner is shutting down")]
    ShuttingDown,
    /// The trainer's queue is closed.
    #[error("the trainer has stopped")]
    TrainerStopped,
    /// A chunk of another run arrived on this run's source.
    #[error("run_id changed within a stream (from {from} to {to}); open one stream per run")]
    RunChanged {
        /// The run the stream started with.
        from: u64,
        /// The run of the offending chunk.
        to: u64,
    },
    /// The source failed.
    #[error(transparent)]
    Source(#[from] SourceError),
}

/// What one run's ingest accepted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IngestSummary {
    /// Chunks accepted.
    pub chunks: u64,
    /// Complete episodes handed to the batcher.
    pub episodes: u64,
}

/// What every transport's runs share: the book, the bounded episode queue and the limits.
#[derive(Clone)]
pub struct Ingest {
    /// The status book.
    pub book: Arc<Mutex<Book>>,
    /// Complete episodes to the batcher (bounded: this is the flow control).
    pub episodes: mpsc::Sender<Episode>,
    /// Limits the runs open at once, over all transports.
    pub streams: Arc<Semaphore>,
    /// Set once to stop.
    pub stop: watch::Receiver<bool>,
    /// Longest episode accepted, steps.
    pub max_episode_steps: usize,
    /// The episodes actors may have under way (closes the tickets of discarded episodes and
    /// of runs whose stream ended).
    pub admission: Arc<Admission>,
}

/// Marks a run disconnected and discards its partial episode however the run's ingest ends
/// (including when a gRPC handler is dropped because its connection died).
struct RunGuard {
    book: Arc<Mutex<Book>>,
    admission: Arc<Admission>,
    assembler: StreamAssembler,
    run_id: Option<u64>,
    transport: Transport,
}

impl Drop for RunGuard {
    fn drop(&mut self) {
        let mut book = lock(&self.book);
        if let Some(run) = self.run_id.and_then(|id| book.runs.get_mut(&id)) {
            run.connected = false;
            run.pending = None;
        }
        if let Some(partial) = self.assembler.discard() {
            book.discarded(partial);
        }
        drop(book);
        if let Some(run_id) = self.run_id {
            self.admission.stream_closed(run_id);
        }
        tracing::info!(run_id = self.run_id, transport = self.transport.name(), "trajectory stream closed");
    }
}

/// Locks the book.
pub fn lock(book: &Mutex<Book>) -> std::sync::MutexGuard<'_, Book> {
    // A panic while holding the lock would already have failed the service.
    book.lock().expect("status lock poisoned")
}

impl Ingest {
    /// Takes a slot for a new run now, or fails with [`IngestError::TooManyStreams`].
    pub fn try_admit(&self) -> Result<OwnedSemaphorePermit, IngestError> {
        self.streams.clone().try_acquire_owned().map_err(|_| IngestError::TooManyStreams)
    }

    /// Waits for a slot for a new run (until stopped).
    pub async fn admit(&self) -> Result<OwnedSemaphorePermit, IngestError> {
        let mut stop = self.stop.clone();
        tokio::select! {
            _ = stop.wait_for(|s| *s) => Err(IngestError::ShuttingDown),
            permit = self.streams.clone().acquire_owned() => permit.map_err(|_| IngestError::ShuttingDown),
        }
    }

    /// Consumes one run's chunks until its source ends: counts them, assembles episodes, and
    /// hands each complete one to the batcher, waiting while the queue is full (so the source,
    /// and its actor, wait too). Whatever episode is incomplete when this returns is discarded.
    pub async fn consume(
        &self,
        mut source: impl ChunkSource,
        _permit: OwnedSemaphorePermit,
    ) -> Result<IngestSummary, IngestError> {
        let transport = source.transport();
        let mut stop = self.stop.clone();
        let mut guard = RunGuard {
            book: self.book.clone(),
            admission: self.admission.clone(),
            assembler: StreamAssembler::default(),
            run_id: None,
            transport,
        };
        let mut summary = IngestSummary::default();
        loop {
            let next = tokio::select! {
                _ = stop.wait_for(|s| *s) => return Err(IngestError::ShuttingDown),
                next = source.next_chunk() => next,
            };
            let (chunk, wire_bytes) = match next {
                Ok(Some(delivered)) => delivered,
                Ok(None) => break,
                Err(error) => {
                    if matches!(error, SourceError::Malformed(_)) {
                        lock(&self.book).chunks_rejected += 1;
                        tracing::warn!(run_id = guard.run_id, transport = transport.name(), %error, "malformed chunk refused");
                    }
                    return Err(error.into());
                }
            };
            let run_id = chunk.header.run_id;
            if let Some(from) = guard.run_id.filter(|&id| id != run_id) {
                lock(&self.book).chunks_rejected += 1;
                return Err(IngestError::RunChanged { from, to: run_id });
            }
            let steps = chunk.trajectory.len();
            let actor_id = chunk.header.actor_id.clone();
            let mut discarded: Option<EpisodeRef> = None;
            let pushed = guard.assembler.push(chunk, self.max_episode_steps, &mut discarded);
            {
                let mut book = lock(&self.book);
                if guard.run_id.is_none() {
                    guard.run_id = Some(run_id);
                    self.admission.stream_opened(run_id);
                    tracing::info!(run_id, actor_id, transport = transport.name(), "trajectory stream opened");
                }
                book.chunks_accepted += 1;
                let counts = book.by_transport(transport);
                counts.chunks += 1;
                counts.bytes += wire_bytes as u64;
                book.steps_received += steps as u64;
                if let Some(partial) = discarded {
                    self.admission.retire(partial.run_id, partial.episode_id);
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
                run.transport = transport.name();
                run.chunks += 1;
                run.pending = guard.assembler.pending();
                if matches!(pushed, Pushed::Complete(_)) {
                    run.episodes += 1;
                }
            }
            summary.chunks += 1;
            if let Pushed::Complete(episode) = pushed {
                summary.episodes += 1;
                // Waiting here stops reading the source: its transport makes the actor wait.
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => return Err(IngestError::ShuttingDown),
                    sent = self.episodes.send(*episode) => sent.map_err(|_| IngestError::TrainerStopped)?,
                }
            }
        }
        Ok(summary)
    }
}
