//! `learner bench-transport`: one paper-sized chunk (600 steps × 9 agents by default) through
//! each transport into the learner's real ingest, in one process: gRPC over loopback TCP (the
//! actor's conversion, tonic client streaming, the `Trainer` service with its token check and
//! validation) and iceoryx2 shared memory (the actor's `ShmSender`, the learner's
//! `ShmReceiver`, the same validation). Each chunk is a whole episode, so it leaves the
//! ingest at once; a drain stands in for the trainer.
//!
//! Two modes per transport, one JSON line each: `stream` sends `chunks` back to back
//! (throughput; latency then includes queueing), `one_at_a_time` sends the next chunk only when
//! the previous one came out of the ingest (latency of one chunk, p50/p99).

use std::io::Write;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use proto::MAX_MESSAGE_BYTES;
use proto::v1::trainer_server::TrainerServer;
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;

use crate::config::PpoConfig;
use crate::ppo::PpoLearner;
use crate::service::grpc::{Shared, TrainerService};
use crate::service::ingest::{Book, Episode, Ingest};
use crate::service::shm::ShmReceiver;
use crate::service::trainer::LivePolicy;
use crate::service::{ServiceError, run::RunError};
use plumbing::auth::{self, Token};
use plumbing::convert::{Chunk, ChunkHeader, chunk_to_wire, with_frame_view};
use plumbing::shm::ShmSender;
use policy::config::ModelConfig;
use policy::rollout::{FinalObservation, Trajectory};

/// Sizes of the benchmark.
#[derive(Debug, Clone, clap::Args)]
pub struct TransportBenchArgs {
    /// Chunks sent back to back per transport (throughput).
    #[arg(long, default_value_t = 300)]
    pub chunks: usize,
    /// Chunks sent one at a time per transport (latency).
    #[arg(long, default_value_t = 200)]
    pub latency_chunks: usize,
    /// Steps per chunk.
    #[arg(long, default_value_t = 600)]
    pub steps: usize,
    /// Agents per step.
    #[arg(long, default_value_t = 9)]
    pub agents: usize,
}

const TOKEN: &str = "bench-transport";

/// A whole episode of `steps` steps in one chunk, with varied values.
fn bench_chunk(steps: usize, agents: usize, obs_dim: usize, episode_id: u64) -> Chunk {
    let mut t = Trajectory::new(agents, obs_dim);
    t.observations = (0..steps * agents * obs_dim).map(|i| (i % 1000) as f32 / 1000.0).collect();
    t.actions = (0..steps * agents).map(|i| (i % 8) as u32).collect();
    t.behaviour_log_probs = vec![-2.07; steps * agents];
    t.values = (0..steps * agents).map(|i| -((i % 97) as f32)).collect();
    t.can_act = (0..steps * agents).map(|i| i % 7 != 0).collect();
    t.team_rewards = (0..steps).map(|i| -(i as f32) / 10.0).collect();
    t.terminated = vec![false; steps];
    t.truncated = vec![false; steps];
    t.truncated[steps - 1] = true;
    t.policy_versions = vec![0; steps];
    t.final_observations = vec![FinalObservation { step: steps - 1, observations: vec![0.5; agents * obs_dim] }];
    Chunk {
        header: ChunkHeader {
            actor_id: "bench".to_owned(),
            run_id: 1 + episode_id / 1_000_000,
            episode_id,
            window_index: 0,
            start_time_s: 0.0,
            last_in_episode: true,
        },
        trajectory: t,
    }
}

fn percentile(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e6
}

/// One line of results.
fn line(
    out: &mut impl Write,
    transport: &str,
    mode: &str,
    frame_bytes: usize,
    sent: &[Instant],
    arrived: &[Instant],
) -> Result<f64, std::io::Error> {
    let n = arrived.len().min(sent.len());
    let wall = arrived[n - 1].duration_since(sent[0]).as_secs_f64();
    let mut latencies: Vec<Duration> = (0..n).map(|i| arrived[i].duration_since(sent[i])).collect();
    latencies.sort();
    let chunks_per_s = n as f64 / wall;
    writeln!(
        out,
        "{}",
        serde_json::json!({
            "bench": "transport", "transport": transport, "mode": mode, "chunks": n,
            "chunk_bytes": frame_bytes, "chunks_per_s": chunks_per_s,
            "bytes_per_s": chunks_per_s * frame_bytes as f64,
            "gib_per_s": chunks_per_s * frame_bytes as f64 / f64::from(1u32 << 30),
            "p50_us": percentile(&latencies, 0.5), "p99_us": percentile(&latencies, 0.99),
        })
    )?;
    Ok(chunks_per_s)
}

/// Runs the benchmark, printing JSON lines to `out`.
pub fn run(args: &TransportBenchArgs, out: &mut impl Write) -> Result<(), RunError> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let model = ModelConfig::default();
    let obs_dim = model.obs_dim;
    let (stop_tx, stop_rx) = watch::channel(false);
    let (episode_tx, mut episode_rx) = mpsc::channel::<Episode>(16);
    let book = Arc::new(Mutex::new(Book::new(0, 0)));
    let ingest = Ingest {
        book: book.clone(),
        episodes: episode_tx,
        streams: Arc::new(Semaphore::new(8)),
        stop: stop_rx.clone(),
        max_episode_steps: args.steps,
        admission: Arc::new(crate::service::admission::Admission::new(usize::MAX, Duration::from_secs(120))),
    };
    let template = bench_chunk(args.steps, args.agents, obs_dim, 0);
    let chunks: Arc<Vec<Chunk>> = Arc::new(
        (0..args.chunks.max(args.latency_chunks))
            .map(|i| bench_chunk(args.steps, args.agents, obs_dim, i as u64))
            .collect(),
    );
    // The drain: the arrival time of every episode and whether it came out intact. It drops
    // each episode at once, as the trainer frees its batches, so the benchmark's memory stays
    // flat (holding every arrival until the end made it page-fault on fresh memory).
    let (arrival_tx, arrival_rx) = std::sync::mpsc::channel::<(Instant, bool)>();
    let expected = chunks.clone();
    runtime.spawn(async move {
        while let Some(episode) = episode_rx.recv().await {
            let at = Instant::now();
            // One episode in 10 is compared whole, so the check does not take the cores the
            // transports are measured on.
            let intact =
                episode.episode_id % 10 != 0 || episode.trajectory == expected[episode.episode_id as usize].trajectory;
            drop(episode);
            if arrival_tx.send((at, intact)).is_err() {
                break;
            }
        }
    });

    let policy = PpoLearner::new(model.clone(), PpoConfig::default(), 1)?.policy();
    let (_publish, live) = watch::channel(Arc::new(LivePolicy::new(policy)?));
    let shared = Shared {
        book: book.clone(),
        live,
        stop: stop_rx.clone(),
        model: model.clone(),
        descriptions: Default::default(),
    };
    let token = Token::new(TOKEN).map_err(std::io::Error::other)?;
    let listener = runtime.block_on(tokio::net::TcpListener::bind(SocketAddr::from(([127, 0, 0, 1], 0))))?;
    let addr = listener.local_addr()?;
    let service = TrainerService { shared, ingest: Some(ingest.clone()), accept_grpc: true, control: None };
    let server = TrainerServer::new(service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let check = token.clone();
    let server = InterceptedService::new(server, move |r: tonic::Request<()>| auth::check(&check, &r).map(|()| r));
    let mut stop_server = stop_rx.clone();
    // The product's server and client settings (windows, frame size), without TLS.
    let mut builder = plumbing::tls::server_builder(&Default::default()).map_err(ServiceError::from)?;
    runtime.spawn(builder.add_service(server).serve_with_incoming_shutdown(
        TcpIncoming::from(listener).with_nodelay(Some(true)),
        async move {
            let _ = stop_server.wait_for(|s| *s).await;
        },
    ));
    let receiver = ShmReceiver::start(addr.port(), ingest, model.clone(), runtime.handle().clone(), 8)
        .map_err(ServiceError::from)?;

    let frame_bytes = with_frame_view(&template, proto::shm::encoded_len);
    let grpc_bytes = prost::Message::encoded_len(&chunk_to_wire(&template));
    writeln!(
        out,
        "{}",
        serde_json::json!({"bench": "transport", "steps": args.steps, "agents": args.agents,
            "shm_frame_bytes": frame_bytes, "grpc_message_bytes": grpc_bytes})
    )?;

    let mut throughput = Vec::new();
    for transport in ["grpc", "shm"] {
        let mut intact = true;
        let receive = |n: usize, intact: &mut bool| -> Vec<Instant> {
            (0..n)
                .map(|_| {
                    let (at, ok) = arrival_rx.recv().expect("the drain runs");
                    *intact &= ok;
                    at
                })
                .collect()
        };
        for (mode, n) in [("stream", args.chunks), ("one_at_a_time", args.latency_chunks)] {
            let one_at_a_time = mode == "one_at_a_time";
            let (sent, arrived) = match transport {
                "grpc" => {
                    let (tx, rx) = mpsc::channel(2);
                    let endpoint = plumbing::tls::endpoint(&format!("http://{addr}"), &Default::default())
                        .map_err(ServiceError::from)?;
                    let channel = runtime.block_on(endpoint.connect());
                    let channel = channel.map_err(ServiceError::from)?;
                    let mut client = proto::v1::trainer_client::TrainerClient::with_interceptor(
                        channel,
                        auth::client_interceptor(token.clone()),
                    )
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES);
                    let call = runtime.spawn(async move { client.push_trajectories(ReceiverStream::new(rx)).await });
                    let mut sent = Vec::with_capacity(n);
                    let mut arrived = Vec::with_capacity(n);
                    for chunk in &chunks[..n] {
                        sent.push(Instant::now());
                        tx.blocking_send(chunk_to_wire(chunk))
                            .map_err(|_| std::io::Error::other("the gRPC stream closed"))?;
                        if one_at_a_time {
                            arrived.extend(receive(1, &mut intact));
                        }
                    }
                    if !one_at_a_time {
                        arrived = receive(n, &mut intact);
                    }
                    drop(tx);
                    let _ = runtime.block_on(call);
                    (sent, arrived)
                }
                _ => {
                    let stop = Arc::new(AtomicBool::new(false));
                    let port = addr.port();
                    let to_send = chunks[..n].to_vec();
                    let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
                    let sender = std::thread::spawn(move || -> Result<Vec<Instant>, String> {
                        let shm = ShmSender::open(port, frame_bytes, stop).map_err(|e| e.to_string())?;
                        let mut sent = Vec::with_capacity(to_send.len());
                        for chunk in &to_send {
                            if one_at_a_time {
                                go_rx.recv().map_err(|e| e.to_string())?;
                            }
                            sent.push(Instant::now());
                            if !shm.send(chunk).map_err(|e| e.to_string())? {
                                return Err("no subscriber received a chunk".to_owned());
                            }
                        }
                        shm.send_end_of_run(to_send[0].header.run_id);
                        Ok(sent)
                    });
                    let mut arrived = Vec::with_capacity(n);
                    if one_at_a_time {
                        for _ in 0..n {
                            let _ = go_tx.send(());
                            arrived.extend(receive(1, &mut intact));
                        }
                    } else {
                        arrived = receive(n, &mut intact);
                    }
                    let sent = sender
                        .join()
                        .map_err(|_| std::io::Error::other("the shm sender panicked"))?
                        .map_err(std::io::Error::other)?;
                    (sent, arrived)
                }
            };
            let rate = line(out, transport, mode, frame_bytes, &sent, &arrived)?;
            if mode == "stream" {
                throughput.push(rate);
            }
        }
        writeln!(out, "{}", serde_json::json!({"bench": "transport", "transport": transport, "intact": intact}))?;
    }
    writeln!(
        out,
        "{}",
        serde_json::json!({"bench": "transport", "shm_over_grpc_throughput": throughput[1] / throughput[0]})
    )?;
    let _ = stop_tx.send(true);
    receiver.join();
    runtime.shutdown_timeout(Duration::from_secs(2));
    Ok(())
}
