//! `grpc-health`: asks a gRPC server's standard health service (`grpc.health.v1.Health/Check`)
//! whether a service is serving, and exits 0 when it is, 1 when it is not or does not answer.
//! The container image carries it for health checks (compose, Swarm, Kubernetes `exec` probes):
//! the learner and the scheduler both register the health service, and no grpcurl is in the image.
//! An `https://` URL speaks TLS, with `--tls-ca` and `--tls-domain` as every other client of the
//! system (`plumbing::tls::endpoint`).

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use plumbing::tls::{ClientTlsArgs, endpoint, error_chain};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// One health check.
#[derive(Debug, Parser)]
#[command(name = "grpc-health", version, about)]
struct Args {
    /// The server's URL (`https://` for a server with TLS on).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    addr: String,
    #[command(flatten)]
    tls: ClientTlsArgs,
    /// The service to ask about (the empty name asks about the server as a whole).
    #[arg(long, default_value = "")]
    service: String,
    /// Seconds to wait for the connection and for the answer, each.
    #[arg(long, default_value_t = 2.0)]
    timeout_s: f64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match check(&args) {
        Ok(ServingStatus::Serving) => {
            println!("{}", serde_json::json!({"addr": args.addr, "service": args.service, "status": "SERVING"}));
            ExitCode::SUCCESS
        }
        Ok(status) => {
            println!(
                "{}",
                serde_json::json!({"addr": args.addr, "service": args.service, "status": status.as_str_name()})
            );
            ExitCode::FAILURE
        }
        Err(error) => {
            eprintln!("grpc-health: {}: {error:#}", args.addr);
            ExitCode::FAILURE
        }
    }
}

fn check(args: &Args) -> anyhow::Result<ServingStatus> {
    anyhow::ensure!(
        args.timeout_s.is_finite() && args.timeout_s > 0.0,
        "--timeout-s must be a positive number of seconds, got {}",
        args.timeout_s
    );
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    runtime.block_on(async {
        let channel = endpoint(&args.addr, &args.tls)?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .map_err(|e| anyhow::anyhow!("cannot connect: {}", error_chain(&e)))?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest { service: args.service.clone() })
            .await
            .map_err(|e| anyhow::anyhow!("health check: {}", error_chain(&e)))?;
        let status = reply.into_inner().status;
        ServingStatus::try_from(status).map_err(|_| anyhow::anyhow!("unknown serving status {status}"))
    })
}
