//! The shared-memory transport in one process: the actor's `ShmSender` publishing into the
//! learner's `ShmReceiver` and real ingest. Lossless backpressure, the run going away, and
//! validation identical to gRPC's. (The `kill -9` cases start real processes: see
//! `tests/tests/transport.rs`.)

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use learner::service::ingest::{Book, Episode, Ingest};
use learner::service::shm::ShmReceiver;
use plumbing::convert::{Chunk, ChunkHeader};
use plumbing::shm::{SUBSCRIBER_BUFFER, ShmSender, frame_bytes};
use policy::config::ModelConfig;
use policy::rollout::{FinalObservation, Trajectory};
use tokio::sync::{Semaphore, mpsc, watch};

const STEPS: usize = 10;
const AGENTS: usize = 2;

/// A service name no real learner uses: one per test and process.
fn port(test: u16) -> u16 {
    20_000 + (std::process::id() % 10_000) as u16 * 4 + test
}

fn chunk(episode_id: u64, window_index: u32, last: bool) -> Chunk {
    let d = ModelConfig::default().obs_dim;
    let mut t = Trajectory::new(AGENTS, d);
    t.observations = (0..STEPS * AGENTS * d).map(|i| (i % 100) as f32 / 100.0).collect();
    t.actions = vec![3; STEPS * AGENTS];
    t.behaviour_log_probs = vec![-2.0; STEPS * AGENTS];
    t.values = vec![0.5; STEPS * AGENTS];
    t.team_rewards = vec![-1.0; STEPS];
    t.terminated = vec![false; STEPS];
    t.truncated = vec![false; STEPS];
    t.can_act = vec![true; STEPS * AGENTS];
    t.policy_versions = vec![0; STEPS];
    if last {
        t.truncated[STEPS - 1] = true;
        t.final_observations = vec![FinalObservation { step: STEPS - 1, observations: vec![0.25; AGENTS * d] }];
    } else {
        t.next_observations = vec![0.75; AGENTS * d];
    }
    Chunk {
        header: ChunkHeader {
            actor_id: "shm-test".to_owned(),
            run_id: 77,
            episode_id,
            window_index,
            start_time_s: f64::from(window_index) * STEPS as f64,
            last_in_episode: last,
        },
        trajectory: t,
    }
}

struct Learner {
    rt: tokio::runtime::Runtime,
    book: Arc<Mutex<Book>>,
    episodes: mpsc::Receiver<Episode>,
    stop: watch::Sender<bool>,
    receiver: Option<ShmReceiver>,
}

impl Learner {
    fn start(port: u16, queue: usize) -> Self {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
        let (stop, stop_rx) = watch::channel(false);
        let (episode_tx, episodes) = mpsc::channel(queue);
        let book = Arc::new(Mutex::new(Book::new(0, 0)));
        let ingest = Ingest {
            book: book.clone(),
            episodes: episode_tx,
            streams: Arc::new(Semaphore::new(4)),
            stop: stop_rx,
            max_episode_steps: 1000,
            admission: Arc::new(learner::service::admission::Admission::new(usize::MAX, Duration::from_secs(120))),
        };
        let receiver = ShmReceiver::start(port, ingest, ModelConfig::default(), rt.handle().clone(), 4)
            .expect("the receiver starts");
        Self { rt, book, episodes, stop, receiver: Some(receiver) }
    }

    fn next_episode(&mut self) -> Episode {
        self.rt
            .block_on(async { tokio::time::timeout(Duration::from_secs(10), self.episodes.recv()).await })
            .expect("an episode within 10 s")
            .expect("the queue is open")
    }

    fn book<T>(&self, f: impl FnOnce(&Book) -> T) -> T {
        f(&self.book.lock().expect("book"))
    }

    fn wait_book(&self, what: &str, done: impl Fn(&Book) -> bool) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !self.book(&done) {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        if let Some(r) = self.receiver.take() {
            r.join();
        }
    }
}

fn sender(port: u16) -> ShmSender {
    ShmSender::open(
        port,
        frame_bytes(STEPS, AGENTS, ModelConfig::default().obs_dim, 8),
        Arc::new(AtomicBool::new(false)),
    )
    .expect("the learner's service opens")
}

#[test]
fn a_learner_that_falls_behind_makes_the_publisher_wait_and_nothing_is_dropped() {
    const N: usize = 40;
    let mut learner = Learner::start(port(0), 1);
    let sent = Arc::new(AtomicUsize::new(0));
    let counter = sent.clone();
    let publisher = std::thread::spawn(move || {
        let s = sender(port(0));
        for i in 0..N {
            assert!(s.send(&chunk(i as u64, 0, true)).expect("send"), "chunk {i} reached no subscriber");
            counter.fetch_add(1, Ordering::SeqCst);
        }
    });
    // Nobody takes episodes: the publisher must stall once the bounded buffers are full, that is
    // when its count has not moved for 500 ms (within 30 s).
    let deadline = Instant::now() + Duration::from_secs(30);
    let (mut stalled, mut since) = (sent.load(Ordering::SeqCst), Instant::now());
    while since.elapsed() < Duration::from_millis(500) || stalled == 0 {
        assert!(Instant::now() < deadline, "the publisher neither sent nor stalled within 30 s: {stalled} sent");
        std::thread::sleep(Duration::from_millis(20));
        let now = sent.load(Ordering::SeqCst);
        if now != stalled {
            (stalled, since) = (now, Instant::now());
        }
    }
    assert!(stalled < N, "the publisher never stalled: all {N} chunks went out with nobody taking episodes");
    // Queue (1) + the ingest task's episode in hand + run channel (1) + the receiver's item in
    // hand + the subscriber buffer + the publisher's own sample.
    let bound = 1 + 1 + 1 + 1 + SUBSCRIBER_BUFFER + 1;
    assert!(stalled <= bound, "the publisher ran ahead: {stalled} chunks sent, at most {bound} may be buffered");
    // The stall is the buffers filling, not a slow start: at least the subscriber's buffer and the
    // receiver's item in hand were filled.
    assert!(stalled > SUBSCRIBER_BUFFER, "the publisher stalled after {stalled} chunks, before the buffers filled");
    // Now drain: every chunk arrives, in order, none lost.
    for i in 0..N {
        let episode = learner.next_episode();
        assert_eq!(episode.episode_id, i as u64, "episodes out of order or lost");
        assert_eq!(episode.trajectory, chunk(i as u64, 0, true).trajectory);
    }
    publisher.join().expect("the publisher finishes");
    learner.book(|b| {
        assert_eq!((b.shm.chunks, b.grpc.chunks, b.chunks_rejected), (N as u64, 0, 0));
        assert_eq!(b.episodes_received, N as u64);
    });
}

#[test]
fn a_run_whose_publisher_leaves_loses_its_partial_episode() {
    let mut learner = Learner::start(port(1), 4);
    let s = sender(port(1));
    assert!(s.send(&chunk(0, 0, false)).expect("send"));
    assert!(s.send(&chunk(0, 1, true)).expect("send"));
    assert!(s.send(&chunk(1, 0, false)).expect("send"));
    assert_eq!(learner.next_episode().episode_id, 0);
    learner.wait_book("the partial episode to be buffered", |b| b.runs.get(&77).is_some_and(|r| r.pending.is_some()));
    // The publisher goes away without an end-of-run frame: the learner notices it left.
    drop(s);
    learner.wait_book("the partial episode to be discarded", |b| b.partial_episodes_discarded == 1);
    learner.book(|b| {
        let partial = b.discarded_partials.back().expect("one discarded partial");
        assert_eq!((partial.run_id, partial.episode_id, partial.steps), (77, 1, STEPS));
        assert!(!b.runs[&77].connected);
    });
    assert!(learner.episodes.try_recv().is_err(), "nothing of the partial episode entered the queue");
}

#[test]
fn malformed_chunks_over_shared_memory_are_refused_like_over_grpc() {
    let mut learner = Learner::start(port(2), 4);
    let s = sender(port(2));
    let mut bad = chunk(0, 0, true);
    bad.trajectory.observations.pop();
    assert!(s.send(&bad).expect("send"));
    learner.wait_book("the malformed chunk to be refused", |b| b.chunks_rejected == 1);
    // The run goes on with its next episode, which is complete and valid.
    assert!(s.send(&chunk(1, 0, true)).expect("send"));
    let episode = learner.next_episode();
    assert_eq!(episode.episode_id, 1);
    learner.book(|b| assert_eq!((b.shm.chunks, b.episodes_received), (1, 1)));
    // A clean end of run closes it at once.
    s.send_end_of_run(77);
    learner.wait_book("the run to close", |b| !b.runs[&77].connected);
}
