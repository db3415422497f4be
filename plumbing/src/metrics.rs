//! Prometheus metrics over plain HTTP, shared by the learner, the scheduler and the actors.
//!
//! - [`Exposition`] writes the text exposition format (version 0.0.4): counters, gauges,
//!   labelled families and [`Histogram`]s, each with its `# HELP` and `# TYPE` lines.
//! - [`serve_metrics`] answers every HTTP request on a listener, whatever its path, with what a
//!   render function returns at that moment, until the stop signal. Each connection is answered
//!   once and closed; the render function runs on the accepting task, so it should only read
//!   counters (it must not block).
//!
//! Rates (env steps/s, chunks/s, bytes/s) are Prometheus `rate()`s of the `_total` counters;
//! the gauges beside them are for a human with `curl`.

use std::fmt::Write as _;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::sync::watch;

/// A metrics page being written.
#[derive(Debug, Default)]
pub struct Exposition {
    out: String,
}

impl Exposition {
    /// An empty page.
    pub fn new() -> Self {
        Self::default()
    }

    fn header(&mut self, name: &str, kind: &str, help: &str) {
        // Writing to a String cannot fail.
        let _ = writeln!(self.out, "# HELP {name} {help}\n# TYPE {name} {kind}");
    }

    /// A monotonic counter (its name should end in `_total`).
    pub fn counter(&mut self, name: &str, help: &str, value: f64) {
        self.header(name, "counter", help);
        let _ = writeln!(self.out, "{name} {value}");
    }

    /// A value that goes up and down.
    pub fn gauge(&mut self, name: &str, help: &str, value: f64) {
        self.header(name, "gauge", help);
        let _ = writeln!(self.out, "{name} {value}");
    }

    /// A family of one kind (`counter` or `gauge`) with one label: one sample per `(label
    /// value, value)`.
    pub fn labelled(&mut self, name: &str, kind: &str, help: &str, label: &str, samples: &[(&str, f64)]) {
        self.header(name, kind, help);
        for (label_value, value) in samples {
            let _ = writeln!(self.out, "{name}{{{label}=\"{label_value}\"}} {value}");
        }
    }

    /// A histogram: cumulative `_bucket`s with `le`, then `_sum` and `_count`.
    pub fn histogram(&mut self, name: &str, help: &str, histogram: &Histogram) {
        self.header(name, "histogram", help);
        let mut cumulative = 0;
        for (bound, count) in histogram.bounds.iter().zip(&histogram.counts) {
            cumulative += count;
            let _ = writeln!(self.out, "{name}_bucket{{le=\"{bound}\"}} {cumulative}");
        }
        let _ = writeln!(self.out, "{name}_bucket{{le=\"+Inf\"}} {}", histogram.count);
        let _ = writeln!(self.out, "{name}_sum {}\n{name}_count {}", histogram.sum, histogram.count);
    }

    /// The page.
    pub fn finish(self) -> String {
        self.out
    }
}

/// Observations counted into fixed buckets (upper bounds, ascending; values above the last
/// bound are counted only in `+Inf`).
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    bounds: Vec<f64>,
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    /// An empty histogram with these upper bounds (sorted here).
    pub fn new(bounds: &[f64]) -> Self {
        let mut bounds = bounds.to_vec();
        bounds.sort_by(f64::total_cmp);
        Self { counts: vec![0; bounds.len()], bounds, sum: 0.0, count: 0 }
    }

    /// Counts `value` `times` times.
    pub fn observe_n(&mut self, value: f64, times: u64) {
        if let Some(i) = self.bounds.iter().position(|&b| value <= b) {
            self.counts[i] += times;
        }
        self.sum += value * times as f64;
        self.count += times;
    }

    /// Counts `value` once.
    pub fn observe(&mut self, value: f64) {
        self.observe_n(value, 1);
    }

    /// Observations so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Sum of the observations.
    pub fn sum(&self) -> f64 {
        self.sum
    }
}

/// Binds the metrics listener of `addr` when one is given.
pub async fn bind(addr: Option<&str>) -> std::io::Result<Option<TcpListener>> {
    match addr {
        Some(addr) => {
            let listener = TcpListener::bind(addr).await?;
            tracing::info!(addr = %listener.local_addr()?, "metrics listening");
            Ok(Some(listener))
        }
        None => Ok(None),
    }
}

/// Answers every connection on `listener` with `render()` until `stop` is set (or its sender
/// is gone).
pub async fn serve_metrics(
    listener: TcpListener,
    render: impl Fn() -> String + Send + 'static,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        let accepted = tokio::select! {
            _ = stop.wait_for(|s| *s) => return,
            accepted = listener.accept() => accepted,
        };
        let Ok((mut socket, _)) = accepted else { continue };
        let body = render();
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
    fn the_page_has_help_type_and_cumulative_buckets() {
        let mut h = Histogram::new(&[4.0, 1.0, 2.0]);
        h.observe(0.5);
        h.observe_n(2.0, 3);
        h.observe(9.0);
        let mut page = Exposition::new();
        page.counter("x_total", "Things.", 7.0);
        page.labelled("y_total", "counter", "Per kind.", "transport", &[("grpc", 1.0), ("shm", 2.0)]);
        page.histogram("lag", "Lag.", &h);
        let text = page.finish();
        assert!(text.starts_with("# HELP x_total Things.\n# TYPE x_total counter\nx_total 7\n"), "{text}");
        assert!(text.contains("y_total{transport=\"shm\"} 2\n"), "{text}");
        assert!(text.contains("lag_bucket{le=\"1\"} 1\nlag_bucket{le=\"2\"} 4\nlag_bucket{le=\"4\"} 4\n"), "{text}");
        assert!(text.contains("lag_bucket{le=\"+Inf\"} 5\nlag_sum 15.5\nlag_count 5\n"), "{text}");
    }
}
