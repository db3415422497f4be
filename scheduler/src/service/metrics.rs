//! The scheduler's Prometheus metrics (`--metrics ADDR`): its status in the text exposition
//! format, served by the learner crate's shared endpoint ([`plumbing::metrics`]).

use std::sync::{Arc, Mutex};

use plumbing::metrics::Exposition;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::service::core::{Core, Status};
use crate::service::grpc::lock;

/// The exposition of `status`.
pub fn render(status: &Status) -> String {
    let mut page = Exposition::new();
    page.counter("scheduler_reports_total", "Window reports accepted.", status.reports as f64);
    page.counter("scheduler_reports_rejected_total", "Window reports refused.", status.reports_rejected as f64);
    page.counter("scheduler_tuples_total", "Decisions closed into (s, w, r) tuples.", status.tuples as f64);
    page.counter("scheduler_tuples_dropped_total", "Decisions dropped without a reward.", status.tuples_dropped as f64);
    page.gauge("scheduler_open_decisions", "Decisions handed out and not closed.", status.open_decisions as f64);
    page.counter(
        "scheduler_even_windows_total",
        "Windows given the even demand instead of the estimator's mixture (even_share).",
        status.even_windows as f64,
    );
    page.counter(
        "scheduler_held_windows_total",
        "Closed windows of episodes held on one training group (held_share).",
        status.held_windows as f64,
    );
    page.gauge("scheduler_estimator_iterations", "Estimator training iterations done.", status.iterations as f64);
    page.gauge(
        "scheduler_last_mean_reward_seconds",
        "Mean window waiting time of the last iteration's tuples, vehicle-seconds.",
        status.last_mean_reward_s,
    );
    page.gauge("scheduler_training_done", "1 once training reached its iterations.", f64::from(u8::from(status.done)));
    page.finish()
}

/// Answers every connection on `listener` with the metrics of `core` until `stop`.
pub async fn serve_metrics(listener: TcpListener, core: Arc<Mutex<Core>>, stop: watch::Receiver<bool>) {
    plumbing::metrics::serve_metrics(listener, move || render(&lock(&core).status()), stop).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_metric_has_help_type_and_value() {
        let status = Status {
            reports: 5,
            tuples: 3,
            done: true,
            last_mean_reward_s: 812.5,
            held_windows: 4,
            ..Status::default()
        };
        let text = render(&status);
        assert!(text.contains("scheduler_reports_total 5\n"), "{text}");
        assert!(text.contains("scheduler_tuples_total 3\n"));
        assert!(text.contains("scheduler_training_done 1\n"));
        assert!(text.contains("scheduler_last_mean_reward_seconds 812.5\n"));
        assert_eq!(text.matches("# TYPE").count(), text.matches("# HELP").count());
        assert!(text.contains("scheduler_held_windows_total 4\n"));
        assert_eq!(text.lines().filter(|l| !l.starts_with('#')).count(), 10);
    }
}
