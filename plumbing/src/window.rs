//! The window report both sides of `ReportWindow` share: the actor builds it at every window
//! boundary, the scheduler closes a decision with it. Converted to and from the wire here only.

use proto::v1;

/// One window report (see `proto/traffic/v1/scheduler.proto` for every field's unit).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowReport {
    /// The actor's stable name.
    pub actor_id: String,
    /// The actor run.
    pub run_id: u64,
    /// The episode within the run.
    pub episode_id: u64,
    /// Index of the window about to start (the number of windows at the episode's end).
    pub window_index: u32,
    /// Mean speed (m/s) and density (veh/km/lane) per intersection, interleaved.
    pub context: Vec<f32>,
    /// Vehicle-seconds of waiting in the window that ended (vehicles in the network).
    pub total_waiting_time_s: f64,
    /// Vehicle-seconds spent waiting to enter in the window that ended (the insertion backlog).
    pub entry_waiting_time_s: f64,
    /// The decision applied in the window that ended (0 for none, as in the warm-up).
    pub decision_id: u64,
    /// Simulated seconds since the episode started (the warm-up not counted).
    pub time_s: f64,
    /// The episode's last report: no new mixture wanted.
    pub episode_end: bool,
}

impl WindowReport {
    /// The report of window `window_index` with its `context`, before the caller fills in the
    /// waiting times, the decision, the time and the end flag (all zero or false here).
    pub fn new(actor_id: &str, run_id: u64, episode_id: u64, window_index: u32, context: Vec<f32>) -> Self {
        Self {
            actor_id: actor_id.to_owned(),
            run_id,
            episode_id,
            window_index,
            context,
            total_waiting_time_s: 0.0,
            entry_waiting_time_s: 0.0,
            decision_id: 0,
            time_s: 0.0,
            episode_end: false,
        }
    }
}

impl From<WindowReport> for v1::WindowReport {
    fn from(r: WindowReport) -> Self {
        Self {
            actor_id: r.actor_id,
            run_id: r.run_id,
            episode_id: r.episode_id,
            window_index: r.window_index,
            context: r.context,
            total_waiting_time_s: r.total_waiting_time_s,
            entry_waiting_time_s: r.entry_waiting_time_s,
            decision_id: r.decision_id,
            time_s: r.time_s,
            episode_end: r.episode_end,
        }
    }
}

impl From<v1::WindowReport> for WindowReport {
    fn from(r: v1::WindowReport) -> Self {
        Self {
            actor_id: r.actor_id,
            run_id: r.run_id,
            episode_id: r.episode_id,
            window_index: r.window_index,
            context: r.context,
            total_waiting_time_s: r.total_waiting_time_s,
            entry_waiting_time_s: r.entry_waiting_time_s,
            decision_id: r.decision_id,
            time_s: r.time_s,
            episode_end: r.episode_end,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_survives_the_wire() {
        let report = WindowReport {
            actor_id: "a".into(),
            run_id: 3,
            episode_id: 2,
            window_index: 5,
            context: vec![8.0, 30.5],
            total_waiting_time_s: 1234.5,
            entry_waiting_time_s: 40.0,
            decision_id: 77,
            time_s: 3000.0,
            episode_end: true,
        };
        assert_eq!(WindowReport::from(v1::WindowReport::from(report.clone())), report);
    }
}
