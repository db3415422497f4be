//! The tonic `Scheduler` service: wire ↔ domain conversion at the edge and the only place
//! `tonic::Status` is made. The work itself runs in [`super::core::Core`] on a blocking thread
//! (a training iteration may run inside a report).

use std::sync::{Arc, Mutex};
use std::time::Instant;

use plumbing::auth::{self, Token};
use proto::v1;
use tonic::{Request, Response, Status};

use crate::service::core::{Core, CoreError, Report, ReportOutcome, Status as CoreStatus};

/// The service.
pub struct SchedulerService {
    /// The state.
    pub core: Arc<Mutex<Core>>,
    /// The bearer token of ReportWindow and Checkpoint.
    pub token: Token,
}

/// Locks the core; a panic while holding the lock already failed the service.
pub fn lock(core: &Mutex<Core>) -> std::sync::MutexGuard<'_, Core> {
    core.lock().expect("scheduler state lock poisoned")
}

/// Checks the bearer token of `request` (GetStatus is open, so the check is per method).
fn check_token<T>(token: &Token, request: &Request<T>) -> Result<(), Status> {
    let mut bare = Request::new(());
    *bare.metadata_mut() = request.metadata().clone();
    auth::check(token, &bare)
}

fn status_to_wire(s: CoreStatus) -> v1::SchedulerStatus {
    v1::SchedulerStatus {
        mode: s.mode.to_owned(),
        reports: s.reports,
        reports_rejected: s.reports_rejected,
        tuples: s.tuples,
        tuples_dropped: s.tuples_dropped,
        open_decisions: s.open_decisions,
        unknown_decisions: s.unknown_decisions,
        iterations: s.iterations,
        target_iterations: s.target_iterations,
        done: s.done,
        estimator_version: s.estimator_version,
        last_mean_weights: s.last_mean_weights.iter().map(|&w| w as f32).collect(),
        last_mean_reward_s: s.last_mean_reward_s,
        reward_mean_s: s.reward_mean_s,
        reward_std_s: s.reward_std_s,
        pending_tuples: s.pending_tuples,
        last_checkpoint: s.last_checkpoint.map(|p| p.display().to_string()).unwrap_or_default(),
        tuples_by_actor: s.tuples_by_actor.into_iter().collect(),
        open_by_actor: s.open_by_actor.into_iter().collect(),
        even_windows: s.even_windows,
        held_windows: s.held_windows,
        held_weights: s.held_weights,
        held_mean_reward_s: s.held_mean_reward_s,
    }
}

#[tonic::async_trait]
impl v1::scheduler_server::Scheduler for SchedulerService {
    async fn report_window(&self, request: Request<v1::WindowReport>) -> Result<Response<v1::MixtureReply>, Status> {
        check_token(&self.token, &request)?;
        let report = Report::from(request.into_inner());
        let span = tracing::info_span!(
            "report",
            run_id = report.run_id,
            episode_id = report.episode_id,
            window = report.window_index
        );
        let core = self.core.clone();
        let outcome = tokio::task::spawn_blocking(move || {
            let _entered = span.enter();
            let mut core = lock(&core);
            let mode = core.mode().name();
            core.report(report, Instant::now()).map(|reply| (reply, mode))
        })
        .await
        .map_err(|e| Status::internal(format!("report handler failed: {e}")))?;
        match outcome {
            Ok((reply, mode)) => Ok(Response::new(v1::MixtureReply {
                weights: reply.weights,
                baseline: reply.baseline,
                decision_id: reply.decision_id,
                mode: mode.to_owned(),
                estimator_version: reply.estimator_version,
            })),
            Err(ReportOutcome::Invalid(error)) => Err(Status::invalid_argument(error.to_string())),
            Err(ReportOutcome::Failed(error)) => {
                tracing::error!(%error, "the estimator failed");
                Err(Status::internal(error.to_string()))
            }
        }
    }

    async fn get_status(
        &self,
        _request: Request<v1::SchedulerStatusRequest>,
    ) -> Result<Response<v1::SchedulerStatus>, Status> {
        let status = lock(&self.core).status();
        Ok(Response::new(status_to_wire(status)))
    }

    async fn checkpoint(
        &self,
        request: Request<v1::SchedulerCheckpointRequest>,
    ) -> Result<Response<v1::SchedulerCheckpointReply>, Status> {
        check_token(&self.token, &request)?;
        let core = self.core.clone();
        let result = tokio::task::spawn_blocking(move || lock(&core).checkpoint())
            .await
            .map_err(|e| Status::internal(format!("checkpoint handler failed: {e}")))?;
        match result {
            Ok((path, version)) => Ok(Response::new(v1::SchedulerCheckpointReply {
                path: path.display().to_string(),
                estimator_version: version,
            })),
            Err(CoreError::Precondition(message)) => Err(Status::failed_precondition(message)),
            Err(CoreError::Estimator(error)) => Err(Status::internal(error.to_string())),
        }
    }
}
