//! The same-host link: the environment thread's chunks published on the learner's iceoryx2
//! service instead of a `PushTrajectories` stream, with the same semantics as [`super::link`]:
//! the environment waits while the learner is behind (the publisher retries, never drops);
//! when the learner goes away or restarts, the chunk in hand is counted as skipped and chunks
//! are skipped until the next episode starts (window 0), since the learner has discarded the
//! broken episode's start; a clean stop tells the learner the run ended.
//!
//! [`choose`] decides the transport: `auto` takes shared memory when the learner's address is
//! on this host (loopback or one of its addresses) and a live learner offers the service.

use std::net::{IpAddr, ToSocketAddrs, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use plumbing::convert::Chunk;
use plumbing::shm::{ShmError, ShmSender, TransportChoice, frame_bytes, learner_offers_shm};
use tokio::sync::mpsc;

use crate::worker::{WorkerConfig, WorkerCounters};

/// The transport [`choose`] picked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Chosen {
    /// `PushTrajectories`.
    Grpc,
    /// The iceoryx2 service of the learner on this gRPC port.
    Shm {
        /// The learner's gRPC port (names its service).
        port: u16,
    },
}

/// Why the transport asked for cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ChooseError {
    /// The learner URL has no host or port.
    #[error("learner URL {0:?} needs a host and a port for shared memory")]
    Url(String),
    /// `--transport shm` with a learner on another host.
    #[error("--transport shm needs a learner on this host, but {0:?} is not a local address")]
    NotLocal(String),
}

/// The learner's gRPC port when its host is this host.
fn local_learner_port(url: &str) -> Result<Option<u16>, ChooseError> {
    let uri: tonic::codegen::http::Uri = url.parse().map_err(|_| ChooseError::Url(url.to_owned()))?;
    let (Some(host), Some(port)) = (uri.host(), uri.port_u16()) else {
        return Err(ChooseError::Url(url.to_owned()));
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let addrs: Vec<IpAddr> = (host, port).to_socket_addrs().map(|a| a.map(|s| s.ip()).collect()).unwrap_or_default();
    // An address is local when it is a loopback one or a socket can be bound to it.
    let local = !addrs.is_empty() && addrs.iter().all(|ip| ip.is_loopback() || UdpSocket::bind((*ip, 0)).is_ok());
    Ok(local.then_some(port))
}

/// Looks for the learner's service `AUTO_TRIES` times, 100 ms apart, before `auto` takes gRPC.
const AUTO_TRIES: u32 = 10;

fn offered_after(port: u16, attempt: u32) -> bool {
    if attempt > 0 {
        std::thread::sleep(Duration::from_millis(100));
    }
    learner_offers_shm(port)
}

/// Picks the transport for `choice` and the learner at `url`.
pub fn choose(choice: TransportChoice, url: &str) -> Result<Chosen, ChooseError> {
    let chosen = match choice {
        TransportChoice::Grpc => Chosen::Grpc,
        TransportChoice::Shm => match local_learner_port(url)? {
            Some(port) => Chosen::Shm { port },
            None => return Err(ChooseError::NotLocal(url.to_owned())),
        },
        TransportChoice::Auto => match local_learner_port(url) {
            // A learner that just started may need a moment to offer its service.
            Ok(Some(port)) if (0..AUTO_TRIES).any(|i| offered_after(port, i)) => Chosen::Shm { port },
            _ => Chosen::Grpc,
        },
    };
    tracing::info!(?chosen, ?choice, url, "trajectory transport");
    Ok(chosen)
}

/// What the frame size depends on.
#[derive(Debug, Clone, Copy)]
pub struct Sizes {
    /// Intersections of the world.
    pub agents: usize,
    /// Features of one observation.
    pub obs_dim: usize,
}

/// The frame size a publisher preallocates: one full chunk.
pub fn frame_bytes_for(sizes: &Sizes, config: &WorkerConfig) -> usize {
    frame_bytes(config.chunk_steps.min(config.horizon), sizes.agents, sizes.obs_dim, config.actor_id.len())
}

/// The shared-memory link of one run; [`ShmLink::run`] runs on its own thread.
pub struct ShmLink {
    /// The learner's gRPC port.
    pub port: u16,
    /// Bytes of a full chunk's frame.
    pub frame_bytes: usize,
    /// This run.
    pub run_id: u64,
    /// Shared counters.
    pub counters: Arc<WorkerCounters>,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
}

const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(5);

impl ShmLink {
    /// Publishes chunks until the environment thread closes the channel or the stop flag is set.
    pub fn run(self, mut chunks: mpsc::Receiver<Chunk>) {
        let mut sender: Option<ShmSender> = None;
        let mut need_episode_start = false;
        let mut sent_generation: Option<u64> = None;
        while let Some(chunk) = chunks.blocking_recv() {
            if need_episode_start && chunk.header.window_index != 0 {
                self.counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            need_episode_start = false;
            let Some(s) = self.wait_for_learner(&mut sender) else { break };
            let generation = s.learner_generation();
            if sent_generation.is_some_and(|g| g != generation) {
                // The learner restarted: it never saw this episode's start.
                self.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                sent_generation = Some(generation);
                if chunk.header.window_index != 0 {
                    self.counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                    need_episode_start = true;
                    continue;
                }
            }
            sent_generation = Some(generation);
            match s.send(&chunk) {
                Ok(true) => self.counters.shm_sent.add(plumbing::shm::frame_len(&chunk)),
                Ok(false) => {
                    tracing::warn!(episode_id = chunk.header.episode_id, "no learner received the chunk");
                    self.counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                    need_episode_start = true;
                }
                Err(error) => {
                    if !self.stop.load(Ordering::Relaxed) {
                        tracing::warn!(%error, "shared-memory send failed");
                    }
                    self.counters.skipped_chunks.fetch_add(1, Ordering::Relaxed);
                    need_episode_start = true;
                }
            }
        }
        if let Some(s) = &sender
            && s.learner_ready()
        {
            s.send_end_of_run(self.run_id);
        }
    }

    /// Opens the service if needed and waits until a learner listens; none when stopped.
    fn wait_for_learner<'a>(&self, sender: &'a mut Option<ShmSender>) -> Option<&'a ShmSender> {
        let mut backoff = BACKOFF_MIN;
        let mut warned = false;
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            if sender.is_none() {
                match ShmSender::open(self.port, self.frame_bytes, self.stop.clone()) {
                    Ok(s) => *sender = Some(s),
                    Err(error) => {
                        if !warned {
                            warned = true;
                            match &error {
                                ShmError::NotFound { .. } => tracing::warn!(%error, "waiting for the learner"),
                                _ => tracing::error!(%error, "shared memory unavailable; retrying"),
                            }
                        }
                    }
                }
            }
            if sender.as_ref().is_some_and(ShmSender::learner_ready) {
                return sender.as_ref();
            }
            std::thread::sleep(backoff);
            backoff = (backoff * 2).min(BACKOFF_MAX);
        }
    }
}
