//! Helpers of the deployment tests (`compose.rs`, `netns.rs`): the learner's status over gRPC,
//! polled until a condition holds, and what the tests print about each run.

use std::time::{Duration, Instant};

use proto::v1;
use proto::v1::live_policy_client::LivePolicyClient;

/// Runs one gRPC exchange on a runtime of its own, dropped with everything it spawned: the
/// connection closes at once, so no idle client is left holding a server's graceful shutdown.
fn once<T>(call: impl std::future::Future<Output = Result<T, String>>) -> Result<T, String> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| e.to_string())?;
    rt.block_on(async { tokio::time::timeout(Duration::from_secs(5), call).await.map_err(|_| "timed out".to_owned())? })
}

/// A plain channel to `url` (2 s to connect).
async fn connect(url: &str) -> Result<tonic::transport::Channel, String> {
    tonic::transport::Endpoint::from_shared(url.to_owned())
        .map_err(|e| e.to_string())?
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await
        .map_err(|e| format!("connect {url}: {e}"))
}

/// The learner's `GetStatus` (no token), or the error that kept it from answering (within 5 s).
pub fn status(url: &str) -> Result<v1::LearnerStatus, String> {
    once(async {
        LivePolicyClient::new(connect(url).await?)
            .get_status(v1::StatusRequest {})
            .await
            .map(|r| r.into_inner())
            .map_err(|e| format!("GetStatus: {e}"))
    })
}

/// Polls the status every 250 ms until `done` holds; on timeout, an error naming `what` and the
/// last status (or the last error).
pub fn wait_status(
    url: &str,
    timeout: Duration,
    what: &str,
    done: impl Fn(&v1::LearnerStatus) -> bool,
) -> Result<v1::LearnerStatus, String> {
    let deadline = Instant::now() + timeout;
    loop {
        let last = match status(url) {
            Ok(s) if done(&s) => return Ok(s),
            Ok(s) => format!("{}", summary(&s)),
            Err(e) => e,
        };
        if Instant::now() > deadline {
            return Err(format!("timed out after {timeout:?} waiting for {what}; last: {last}"));
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// The status in one JSON value: version, updates, env steps/s, and each run the learner saw.
pub fn summary(s: &v1::LearnerStatus) -> serde_json::Value {
    serde_json::json!({
        "policy_version": s.policy_version,
        "updates": s.updates,
        "chunks_accepted": s.chunks_accepted,
        "episodes_received": s.episodes_received,
        "partial_episodes_discarded": s.partial_episodes_discarded,
        "env_steps_per_s": s.env_steps_per_s,
        "runs": s.runs.iter().map(|r| serde_json::json!({
            "actor_id": r.actor_id, "run_id": r.run_id, "connected": r.connected,
            "chunks": r.chunks, "episodes": r.episodes,
        })).collect::<Vec<_>>(),
    })
}

/// Chunks the learner accepted from runs whose actor id starts with `prefix`, per run id.
pub fn chunks_of(s: &v1::LearnerStatus, prefix: &str) -> Vec<(u64, u64, bool)> {
    s.runs.iter().filter(|r| r.actor_id.starts_with(prefix)).map(|r| (r.run_id, r.chunks, r.connected)).collect()
}

/// A token of 32 hex characters from the kernel's random source.
pub fn random_token() -> String {
    plumbing::process::random_token().expect("/dev/urandom reads")
}

/// The scheduler's `GetStatus` (no token), or the error that kept it from answering (within 5 s).
pub fn scheduler_status(url: &str) -> Result<v1::SchedulerStatus, String> {
    once(async {
        proto::v1::scheduler_client::SchedulerClient::new(connect(url).await?)
            .get_status(v1::SchedulerStatusRequest {})
            .await
            .map(|r| r.into_inner())
            .map_err(|e| format!("scheduler GetStatus: {e}"))
    })
}

/// The scheduler's counters in one JSON value.
pub fn scheduler_summary(s: &v1::SchedulerStatus) -> serde_json::Value {
    serde_json::json!({
        "mode": s.mode, "reports": s.reports, "reports_rejected": s.reports_rejected, "tuples": s.tuples,
        "tuples_dropped": s.tuples_dropped, "open_decisions": s.open_decisions,
    })
}
