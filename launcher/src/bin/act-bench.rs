//! `act-bench`: queries/s and latency of the live `Act` RPC at several concurrency levels, one
//! JSON line per level. Point it at a running `learner serve --checkpoint DIR` (or serve-train).

use std::time::{Duration, Instant};

use clap::Parser;
use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;

/// Times `Act` with one 79-float observation per call.
#[derive(Debug, Parser)]
struct Args {
    /// The learner's URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    learner: String,
    /// Concurrent callers, one level after another.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64")]
    concurrency: Vec<usize>,
    /// Wall time per level.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let channel = tonic::transport::Endpoint::from_shared(args.learner.clone())?.tcp_nodelay(true).connect().await?;
    for &callers in &args.concurrency {
        let deadline = Instant::now() + Duration::from_secs_f64(args.seconds);
        let mut tasks = Vec::new();
        for _ in 0..callers {
            let mut client = LivePolicyClient::new(channel.clone());
            tasks.push(tokio::spawn(async move {
                let mut latencies = Vec::new();
                while Instant::now() < deadline {
                    let started = Instant::now();
                    client.act(v1::ActRequest { observations: vec![0.5; 79] }).await?;
                    latencies.push(started.elapsed());
                }
                Ok::<_, tonic::Status>(latencies)
            }));
        }
        let started = Instant::now();
        let mut all = Vec::new();
        for task in tasks {
            all.extend(task.await??);
        }
        let wall = started.elapsed().as_secs_f64();
        all.sort();
        let pct = |q: f64| all[((all.len() - 1) as f64 * q) as usize].as_secs_f64() * 1e6;
        println!(
            "{}",
            serde_json::json!({
                "bench": "act", "callers": callers, "queries": all.len(),
                "queries_per_s": all.len() as f64 / wall, "p50_us": pct(0.5), "p99_us": pct(0.99),
            })
        );
    }
    Ok(())
}
