//! TLS and the metrics endpoints with real `learner`, `scheduler` and `actor` processes on real
//! SUMO: a learner and a scheduler with a certificate signed by a test CA; an actor that trusts
//! that CA trains over `https://`; plain clients and clients trusting another CA are refused; the
//! learner's and the actor's Prometheus pages count what went over the wire; `grpc-health`, the
//! containers' health check, passes over TLS.
//!
//! Needs the release binaries: `cargo build --release --workspace --bins`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use integration_tests::{Child, binary, poll_until, root, runtime, sample, scrape};
use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;
use proto::v1::scheduler_client::SchedulerClient;
use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

const TOKEN: &str = "test-token-tls";

/// A CA certificate (PEM) and a server certificate and key it signed for `localhost`, written
/// in `dir`; returns (ca, cert, key).
fn write_certificates(dir: &Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let ca_key = KeyPair::generate().expect("a CA key");
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).expect("CA parameters");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca_cert = ca_params.self_signed(&ca_key).expect("a CA certificate");
    let issuer = Issuer::new(ca_params, ca_key);
    let server_key = KeyPair::generate().expect("a server key");
    let server_cert = CertificateParams::new(vec!["localhost".to_owned()])
        .expect("server parameters")
        .signed_by(&server_key, &issuer)
        .expect("a server certificate");
    let paths =
        (dir.join(format!("{name}-ca.pem")), dir.join(format!("{name}-cert.pem")), dir.join(format!("{name}-key.pem")));
    std::fs::write(&paths.0, ca_cert.pem()).expect("CA written");
    std::fs::write(&paths.1, server_cert.pem()).expect("certificate written");
    std::fs::write(&paths.2, server_key.serialize_pem()).expect("key written");
    paths
}

/// An `https://` endpoint of `addr` that trusts `ca` and expects the name `localhost`.
fn tls_endpoint(addr: &str, ca: &Path) -> Endpoint {
    let ca = Certificate::from_pem(std::fs::read(ca).expect("CA read"));
    Endpoint::from_shared(format!("https://{addr}"))
        .expect("a URL")
        .connect_timeout(Duration::from_secs(2))
        .tls_config(ClientTlsConfig::new().ca_certificate(ca).domain_name("localhost"))
        .expect("a TLS configuration")
}

fn learner_status(rt: &tokio::runtime::Runtime, endpoint: Endpoint) -> Result<v1::LearnerStatus, String> {
    rt.block_on(async {
        let channel = endpoint.connect().await.map_err(|e| format!("connect: {e:?}"))?;
        LivePolicyClient::new(channel)
            .get_status(v1::StatusRequest {})
            .await
            .map(tonic::Response::into_inner)
            .map_err(|e| format!("GetStatus: {e}"))
    })
}

#[test]
fn an_actor_trains_over_tls_and_the_metrics_count_the_wire() {
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (ca, cert, key) = write_certificates(&dir, "good");
    let (other_ca, _, _) = write_certificates(&dir, "other");
    let config = dir.join("learner.toml");
    std::fs::write(&config, "[service]\nrollouts_per_update = 1\ncheckpoint_every = 0\nseed = 5\n").expect("config");

    let mut command = Command::new(binary("learner"));
    command
        .args(["serve-train", "--listen", "127.0.0.1:0", "--transport", "grpc", "--metrics", "127.0.0.1:0"])
        .arg("--config")
        .arg(&config)
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    let learner_metrics = learner.wait_address("metrics");
    let learner_addr = learner.wait_address("listening");

    let mut command = Command::new(binary("scheduler"));
    command
        .args(["serve", "--listen", "127.0.0.1:0", "--mode", "fixed", "--group", "3"])
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .env("LEARNER_TOKEN", TOKEN);
    let mut scheduler = Child::spawn(command);
    let scheduler_addr = scheduler.wait_address("listening");

    let rt = runtime();
    // TLS with the right CA answers; plain HTTP/2 and a client trusting another CA do not.
    let s = learner_status(&rt, tls_endpoint(&learner_addr, &ca)).expect("GetStatus over TLS");
    assert_eq!(s.updates, 0);
    let plain = Endpoint::from_shared(format!("http://{learner_addr}")).expect("a URL");
    let refused = learner_status(&rt, plain).expect_err("plain HTTP/2 is refused by a TLS server");
    assert!(refused.starts_with("GetStatus") || refused.starts_with("connect"), "{refused}");
    let refused = learner_status(&rt, tls_endpoint(&learner_addr, &other_ca)).expect_err("unknown CA refused");
    assert!(refused.to_lowercase().contains("certificate"), "{refused}");
    let scheduled = rt.block_on(async {
        let channel = tls_endpoint(&scheduler_addr, &ca).connect().await.map_err(|e| format!("{e:?}"))?;
        SchedulerClient::new(channel).get_status(v1::SchedulerStatusRequest {}).await.map_err(|e| e.to_string())
    });
    assert!(scheduled.is_ok(), "the scheduler answers over TLS: {scheduled:?}");

    // The containers' health check, `grpc-health`, passes over TLS with the CA and fails without.
    let health = |addr: &str, ca: Option<&Path>| {
        let mut command = Command::new(binary("grpc-health"));
        command.args(["--addr", addr, "--timeout-s", "5"]);
        if let Some(ca) = ca {
            command.arg("--tls-ca").arg(ca).args(["--tls-domain", "localhost"]);
        }
        command.output().expect("grpc-health runs")
    };
    for addr in [&learner_addr, &scheduler_addr] {
        let ok = health(&format!("https://{addr}"), Some(&ca));
        let stdout = String::from_utf8_lossy(&ok.stdout);
        assert!(ok.status.success(), "grpc-health over TLS: {stdout} {}", String::from_utf8_lossy(&ok.stderr));
        assert!(stdout.contains("SERVING"), "{stdout}");
        let plain = health(&format!("http://{addr}"), None);
        assert!(!plain.status.success(), "grpc-health over plain HTTP/2 passed against a TLS server");
        let wrong = health(&format!("https://{addr}"), Some(&other_ca));
        assert!(!wrong.status.success(), "grpc-health trusted a certificate of another CA");
        assert!(String::from_utf8_lossy(&wrong.stderr).to_lowercase().contains("certificate"), "{wrong:?}");
    }

    let mut command = Command::new(binary("actor"));
    command
        .current_dir(root())
        .arg("--config")
        .arg(root().join("configs/actor.toml"))
        .args(["train-worker", "--actor-id", "actor-tls", "--transport", "grpc", "--seed", "2"])
        .args(["--learner", &format!("https://{learner_addr}"), "--scheduler", &format!("https://{scheduler_addr}")])
        .arg("--tls-ca")
        .arg(&ca)
        .args(["--tls-domain", "localhost", "--horizon", "60", "--chunk-steps", "30", "--window-s", "30"])
        .args(["--warmup-s", "10", "--metrics", "127.0.0.1:0"])
        .env("LEARNER_TOKEN", TOKEN);
    let mut actor = Child::spawn(command);
    let run_id = actor.wait_started();
    let actor_metrics = actor.wait_address("metrics");

    let s = poll_until(
        Duration::from_secs(180),
        "2 updates on the actor's chunks over TLS",
        || learner_status(&rt, tls_endpoint(&learner_addr, &ca)).ok(),
        |s| s.updates >= 2,
    );
    let run = s.runs.iter().find(|r| r.run_id == run_id).expect("the learner saw the actor's run");
    assert_eq!(run.transport, "grpc");
    assert_eq!(s.chunks_rejected, 0, "{s:?}");

    // The learner's page first, then the actor's: the actor has sent at least what was counted.
    let page = scrape(&learner_metrics);
    let chunks = sample(&page, "learner_chunks_total{transport=\"grpc\"}");
    let bytes = sample(&page, "learner_chunk_bytes_total{transport=\"grpc\"}");
    let updates = sample(&page, "learner_updates_total");
    assert!(chunks >= 4.0, "two 60 s episodes in 30 s chunks:\n{page}");
    assert_eq!(sample(&page, "learner_chunks_total{transport=\"shm\"}"), 0.0);
    // A 30-step chunk of 9 agents carries 30 × 9 observations of 79 f32 (85 kB) and more.
    assert!(bytes / chunks > 30.0 * 9.0 * 79.0 * 4.0, "{bytes} bytes in {chunks} chunks");
    assert!(sample(&page, "learner_env_steps_total") >= 120.0, "{page}");
    // Every trained agent-step has a lag; each update trained one 60-step episode of 9 agents.
    assert_eq!(sample(&page, "learner_policy_lag_count"), updates * 60.0 * 9.0, "{page}");
    assert_eq!(sample(&page, "learner_update_seconds_count"), updates, "{page}");
    assert_eq!(sample(&page, "learner_episode_queue_capacity"), 10.0);

    let page = scrape(&actor_metrics);
    assert!(sample(&page, "actor_chunks_sent_total{transport=\"grpc\"}") >= chunks, "{page}");
    assert!(sample(&page, "actor_chunk_bytes_sent_total{transport=\"grpc\"}") >= bytes, "{page}");
    assert!(sample(&page, "actor_env_steps_total") >= 120.0, "{page}");
    assert!(sample(&page, "actor_scheduler_reports_total") >= 2.0, "{page}");
    assert_eq!(sample(&page, "actor_sumo_restarts_total"), 0.0, "{page}");

    for (child, name) in [(&mut actor, "the actor"), (&mut learner, "the learner"), (&mut scheduler, "the scheduler")] {
        child.signal(libc::SIGTERM);
        let exit = child.wait_exit(Duration::from_secs(30)).unwrap_or_else(|| panic!("{name} stops on SIGTERM"));
        assert!(exit.success(), "{name} exit: {exit:?}");
    }
}

#[test]
fn a_certificate_that_is_not_pem_is_refused_naming_the_files() {
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, "-----BEGIN CERTIFICATE-----\nnot base64\n").expect("written");
    std::fs::write(&key, "").expect("written");
    let output = Command::new(binary("learner"))
        .args(["serve-train", "--listen", "127.0.0.1:0"])
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .env("LEARNER_TOKEN", TOKEN)
        .output()
        .expect("the learner runs");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("TLS identity from") && stderr.contains("cert.pem"), "{stderr}");
    let output = Command::new(binary("learner"))
        .args(["serve-train", "--listen", "127.0.0.1:0", "--tls-cert"])
        .arg(&cert)
        .env("LEARNER_TOKEN", TOKEN)
        .output()
        .expect("the learner runs");
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("--tls-key"), "a certificate needs its key");
}
