//! Prometheus metrics over plain HTTP (`--metrics ADDR`): every request, whatever its path, gets
//! the text exposition format (version 0.0.4) of the scheduler's status. One task accepts
//! connections until the stop signal; each connection is answered once and closed.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::service::core::{Core, Status};
use crate::service::grpc::lock;

/// The exposition of `status`.
pub fn render(status: &Status) -> String {
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        out.push_str(&format!("# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n"));
    };
    metric("scheduler_reports_total", "counter", "Window reports accepted.", status.reports as f64);
    metric("scheduler_reports_rejected_total", "counter", "Window reports refused.", status.reports_rejected as f64);
    metric("scheduler_tuples_total", "counter", "Decisions closed into (s, w, r) tuples.", status.tuples as f64);
    metric(
        "scheduler_tuples_dropped_total",
        "counter",
        "Decisions dropped without a reward.",
        status.tuples_dropped as f64,
    );
    metric("scheduler_open_decisions", "gauge", "Decisions handed out and not closed.", status.open_decisions as f64);
    metric("scheduler_estimator_iterations", "gauge", "Estimator training iterations done.", status.iterations as f64);
    metric(
        "scheduler_last_mean_reward_seconds",
        "gauge",
        "Mean window waiting time of the last iteration's tuples, vehicle-seconds.",
        status.last_mean_reward_s,
    );
    metric(
        "scheduler_training_done",
        "gauge",
        "1 once training reached its iterations.",
        f64::from(u8::from(status.done)),
    );
    out
}

/// Answers every connection on `listener` with the metrics of `core` until `stop`.
pub async fn serve_metrics(listener: TcpListener, core: Arc<Mutex<Core>>, mut stop: watch::Receiver<bool>) {
    loop {
        let accepted = tokio::select! {
            _ = stop.wait_for(|s| *s) => return,
            accepted = listener.accept() => accepted,
        };
        let Ok((mut socket, _)) = accepted else { continue };
        let body = render(&lock(&core).status());
        tokio::spawn(async move {
            // The request itself does not matter; read what arrived (bounded) and answer.
            let mut buffer = [0u8; 1024];
            let _ = tokio::time::timeout(Duration::from_secs(1), socket.read(&mut buffer)).await;
            let response = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = socket.write_all(response.as_bytes()).await;
            let _ = socket.shutdown().await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_metric_has_help_type_and_value() {
        let status = Status { reports: 5, tuples: 3, done: true, last_mean_reward_s: 812.5, ..Status::default() };
        let text = render(&status);
        assert!(text.contains("scheduler_reports_total 5\n"), "{text}");
        assert!(text.contains("scheduler_tuples_total 3\n"));
        assert!(text.contains("scheduler_training_done 1\n"));
        assert!(text.contains("scheduler_last_mean_reward_seconds 812.5\n"));
        assert_eq!(text.matches("# TYPE").count(), text.matches("# HELP").count());
        assert_eq!(text.lines().filter(|l| !l.starts_with('#')).count(), 8);
    }
}
