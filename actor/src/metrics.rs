//! Network metrics every simulated second, and their horizon summary.

use serde::Serialize;

/// The network after one step.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StepMetrics {
    /// Simulated time at the end of the step, seconds.
    pub time: f64,
    /// Halting vehicles (v < 0.1 m/s) in the network: the queue.
    pub queue: u32,
    /// Mean speed of all vehicles in the network, m/s; `None` when it is empty.
    pub mean_speed: Option<f64>,
    /// Vehicles in the network.
    pub running: u32,
    /// Waiting time accrued during this step by all vehicles, seconds (queue × 1 s).
    pub waiting_s: f64,
    /// Totals since the start.
    pub inserted: u64,
    pub arrived: u64,
    pub teleports: u64,
    /// Collisions SUMO registered since the start (half its colliding-vehicles number, which
    /// names both vehicles of a collision). At junctions only when SUMO runs with
    /// `--collision.check-junctions` (evaluation does, training does not).
    pub collisions: u64,
    /// Vehicles generated but not yet inserted (no room at their entry): the insertion backlog.
    pub pending: u32,
    /// Trips completed since the start and their summed travel time, seconds (see
    /// [`crate::traffic::TripTotals`]).
    pub trips: u64,
    pub travel_time_s: f64,
    /// Per intersection: mean speed on incoming lanes (m/s) and density (veh/km per lane).
    pub intersections: Vec<[f64; 2]>,
}

/// Horizon averages and totals, as `actor simulate` prints them.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    pub steps: u64,
    /// Mean over steps of the queue.
    pub mean_queue: f64,
    /// Mean over the steps with vehicles in the network of their mean speed, m/s.
    pub mean_speed: f64,
    pub total_waiting_s: f64,
    pub inserted: u64,
    pub arrived: u64,
    pub teleports: u64,
    pub collisions: u64,
    /// The insertion backlog at the end of the horizon, and its mean over steps.
    pub pending: u32,
    pub mean_pending: f64,
    /// Trips completed (the throughput) and their mean travel time, seconds (0 without trips).
    pub trips: u64,
    pub mean_travel_time_s: f64,
}

/// Accumulates [`StepMetrics`] into a [`Summary`].
#[derive(Debug, Clone, Default)]
pub struct Accumulator {
    steps: u64,
    queue_sum: f64,
    speed_sum: f64,
    speed_steps: u64,
    waiting: f64,
    pending_sum: f64,
    last: StepMetrics,
}

impl Accumulator {
    pub fn add(&mut self, m: &StepMetrics) {
        self.steps += 1;
        self.queue_sum += m.queue as f64;
        if let Some(s) = m.mean_speed {
            self.speed_sum += s;
            self.speed_steps += 1;
        }
        self.waiting += m.waiting_s;
        self.pending_sum += f64::from(m.pending);
        self.last.clone_from(m);
    }

    pub fn summary(&self) -> Summary {
        let mean = |sum: f64, n: u64| if n == 0 { 0.0 } else { sum / n as f64 };
        Summary {
            steps: self.steps,
            mean_queue: mean(self.queue_sum, self.steps),
            mean_speed: mean(self.speed_sum, self.speed_steps),
            total_waiting_s: self.waiting,
            inserted: self.last.inserted,
            arrived: self.last.arrived,
            teleports: self.last.teleports,
            collisions: self.last.collisions,
            pending: self.last.pending,
            mean_pending: mean(self.pending_sum, self.steps),
            trips: self.last.trips,
            mean_travel_time_s: if self.last.trips == 0 {
                0.0
            } else {
                self.last.travel_time_s / self.last.trips as f64
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Accumulator, StepMetrics};

    #[test]
    fn the_summary_keeps_the_last_backlog_and_averages_it() {
        let mut acc = Accumulator::default();
        for (pending, collisions) in [(4, 0), (0, 1), (2, 3)] {
            acc.add(&StepMetrics { pending, collisions, ..Default::default() });
        }
        let s = acc.summary();
        assert_eq!((s.pending, s.mean_pending, s.collisions), (2, 2.0, 3));
    }
}
