//! `act-bench`: queries/s and latency of the live `Act` RPC at several concurrency levels, one
//! JSON line per level. Point it at a running `learner serve --checkpoint DIR` (or serve-train),
//! or give `--learner-binary` to start a learner (serve-train, its initial policy) for the run.

use std::time::{Duration, Instant};

use clap::Parser;
use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;

/// Times `Act` with one 79-float observation per call.
#[derive(Debug, Parser)]
struct Args {
    /// The learner's URL (`https://` for a learner with TLS on).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    learner: String,
    #[command(flatten)]
    tls: plumbing::tls::ClientTlsArgs,
    /// Concurrent callers, one level after another.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64")]
    concurrency: Vec<usize>,
    /// Wall time per level.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// HTTP/2 connections the callers are spread over.
    #[arg(long, default_value_t = 1)]
    connections: usize,
    /// Start this `learner` binary (`serve-train` on a free loopback port) instead of using
    /// `--learner`; it is stopped at the end.
    #[arg(long)]
    learner_binary: Option<std::path::PathBuf>,
    /// With `--learner-binary`: a learner TOML config (e.g. `[service] act_batch_window_us`).
    #[arg(long)]
    learner_config: Option<std::path::PathBuf>,
}

/// A learner started for the benchmark; killed when dropped.
struct SpawnedLearner(std::process::Child);

impl Drop for SpawnedLearner {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `binary serve-train` on a free port and returns it with its URL.
fn spawn_learner(
    binary: &std::path::Path,
    config: Option<&std::path::Path>,
) -> anyhow::Result<(SpawnedLearner, String)> {
    use std::io::BufRead;
    let mut command = std::process::Command::new(binary);
    command.args(["serve-train", "--listen", "127.0.0.1:0", "--transport", "grpc"]);
    if let Some(config) = config {
        command.arg("--config").arg(config);
    }
    let mut child = command
        .env("LEARNER_TOKEN", "act-bench")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()?;
    let stdout = child.stdout.take().ok_or_else(|| anyhow::anyhow!("no stdout"))?;
    let learner = SpawnedLearner(child);
    let mut line = String::new();
    std::io::BufReader::new(stdout).read_line(&mut line)?;
    let Some(plumbing::events::Event::Listening(address)) = plumbing::events::Event::parse(&line) else {
        anyhow::bail!("the learner's first line is not its address: {line}");
    };
    Ok((learner, format!("http://{}", address.addr)))
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (_learner, url) = match &args.learner_binary {
        Some(binary) => {
            let (learner, url) = spawn_learner(binary, args.learner_config.as_deref())?;
            (Some(learner), url)
        }
        None => (None, args.learner.clone()),
    };
    let mut channels = Vec::new();
    for _ in 0..args.connections.max(1) {
        channels.push(plumbing::tls::endpoint(&url, &args.tls)?.connect().await?);
    }
    for &callers in &args.concurrency {
        let deadline = Instant::now() + Duration::from_secs_f64(args.seconds);
        let mut tasks = Vec::new();
        for caller in 0..callers {
            let mut client = LivePolicyClient::new(channels[caller % channels.len()].clone());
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
                "bench": "act", "callers": callers, "connections": channels.len(), "queries": all.len(),
                "queries_per_s": all.len() as f64 / wall, "p50_us": pct(0.5), "p90_us": pct(0.9),
                "p99_us": pct(0.99),
            })
        );
    }
    Ok(())
}
