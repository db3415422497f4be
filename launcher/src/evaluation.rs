//! Evaluation records and the statistics the report draws from them.
//!
//! `actor evaluate` writes one [`RolloutRecord`] per rollout as a JSON line; the pipeline's
//! report reads them back. A rollout runs one controller on one demand group for a fixed horizon
//! with a fixed policy (deterministic actions); rollouts of a group differ only in their seed,
//! and rollout r uses the same seed under every controller (common random numbers).

pub use plumbing::events::RolloutRecord;

/// The metrics a report tabulates, with their direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    Queue,
    Speed,
    TravelTime,
    Waiting,
    Throughput,
}

impl Metric {
    pub const ALL: [Metric; 5] =
        [Metric::Queue, Metric::Speed, Metric::TravelTime, Metric::Waiting, Metric::Throughput];

    /// The record's value of this metric.
    pub fn of(self, r: &RolloutRecord) -> f64 {
        match self {
            Metric::Queue => r.mean_queue,
            Metric::Speed => r.mean_speed,
            Metric::TravelTime => r.mean_travel_time_s,
            Metric::Waiting => r.total_waiting_s,
            Metric::Throughput => r.throughput as f64,
        }
    }

    /// Whether larger values are better (speed, throughput) or worse (queue, times).
    pub fn higher_is_better(self) -> bool {
        matches!(self, Metric::Speed | Metric::Throughput)
    }

    pub fn name(self) -> &'static str {
        match self {
            Metric::Queue => "queue (veh)",
            Metric::Speed => "speed (m/s)",
            Metric::TravelTime => "travel time (s)",
            Metric::Waiting => "total waiting (veh·s)",
            Metric::Throughput => "throughput (trips)",
        }
    }

    pub fn key(self) -> &'static str {
        match self {
            Metric::Queue => "queue",
            Metric::Speed => "speed",
            Metric::TravelTime => "travel_time",
            Metric::Waiting => "waiting",
            Metric::Throughput => "throughput",
        }
    }
}

/// Mean and the half-width of a 95 % confidence interval (Student's t, n − 1 degrees of
/// freedom; 0 for a single value).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MeanCi {
    pub mean: f64,
    pub half_width: f64,
    pub n: usize,
}

/// The mean of `values` with its 95 % confidence half-width.
pub fn mean_ci(values: &[f64]) -> MeanCi {
    let n = values.len();
    if n == 0 {
        return MeanCi::default();
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return MeanCi { mean, half_width: 0.0, n };
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    MeanCi { mean, half_width: student_t_975(n - 1) * (var / n as f64).sqrt(), n }
}

/// The 0.975 quantile of Student's t with `dof` degrees of freedom (table to 30, then the
/// normal quantile with the first Cornish–Fisher correction).
pub fn student_t_975(dof: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::INFINITY,
        d if d <= 30 => TABLE[d - 1],
        d => {
            let z: f64 = 1.959_964;
            z + (z.powi(3) + z) / (4.0 * d as f64)
        }
    }
}

/// Per-group means of one controller and metric → J_avg, J_worst and CVaR_α over groups.
///
/// "Worst" follows the metric's direction (the largest queue, the smallest speed). CVaR_α is the
/// mean of the worst ⌈α·K⌉ groups (α = 1 gives J_avg, α → 0 gives J_worst).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupAggregate {
    pub j_avg: f64,
    pub j_worst: f64,
    /// Index into the input of the worst group.
    pub worst: usize,
    pub cvar: f64,
}

/// Aggregates the per-group means `group_means` of a metric (see [`GroupAggregate`]).
pub fn aggregate(group_means: &[f64], metric: Metric, alpha: f64) -> Option<GroupAggregate> {
    if group_means.is_empty() {
        return None;
    }
    let mut order: Vec<usize> = (0..group_means.len()).collect();
    // Worst first.
    order.sort_by(|&a, &b| {
        let (x, y) = (group_means[a], group_means[b]);
        if metric.higher_is_better() { x.total_cmp(&y) } else { y.total_cmp(&x) }
    });
    let k = ((alpha * group_means.len() as f64).ceil() as usize).clamp(1, group_means.len());
    let cvar = order[..k].iter().map(|&i| group_means[i]).sum::<f64>() / k as f64;
    Some(GroupAggregate {
        j_avg: group_means.iter().sum::<f64>() / group_means.len() as f64,
        j_worst: group_means[order[0]],
        worst: order[0],
        cvar,
    })
}

/// Relative change from `from` to `to`, percent.
pub fn relative_change(from: f64, to: f64) -> f64 {
    if from == 0.0 { 0.0 } else { 100.0 * (to - from) / from.abs() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_interval_matches_a_hand_computation() {
        // mean 2, sample sd 1, n 3: half-width = t(2) · 1/√3.
        let ci = mean_ci(&[1.0, 2.0, 3.0]);
        assert!((ci.mean - 2.0).abs() < 1e-12);
        assert!((ci.half_width - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        assert_eq!(mean_ci(&[5.0]).half_width, 0.0);
        assert!(student_t_975(1000) > 1.96 && student_t_975(1000) < 1.963);
    }

    #[test]
    fn worst_follows_the_metric_direction() {
        let means = [10.0, 40.0, 20.0, 30.0];
        let q = aggregate(&means, Metric::Queue, 0.5).unwrap();
        assert_eq!((q.worst, q.j_worst), (1, 40.0));
        assert_eq!(q.cvar, 35.0); // the worst two: 40 and 30
        assert_eq!(q.j_avg, 25.0);
        let s = aggregate(&means, Metric::Speed, 0.25).unwrap();
        assert_eq!((s.worst, s.j_worst, s.cvar), (0, 10.0, 10.0));
        assert!(aggregate(&[], Metric::Speed, 0.5).is_none());
        assert_eq!(relative_change(80.0, 40.0), -50.0);
    }

    #[test]
    fn records_without_backlog_or_collisions_still_read() {
        let old = r#"{"controller":"webster","group":3,"rollout":0,"seed":7,"seconds":60,"policy_version":null,
            "mean_queue":1.5,"mean_speed":9.0,"mean_travel_time_s":80.0,"total_waiting_s":90.0,"throughput":20,
            "inserted":30,"teleports":0,"wall_s":0.5,"series_every_s":10,"queue_series":[1.5],"speed_series":[9.0]}"#;
        let r: RolloutRecord = serde_json::from_str(old).unwrap();
        assert_eq!((r.backlog, r.mean_backlog, r.collisions, r.junction_collisions_checked), (0, 0.0, 0, false));
        let again: RolloutRecord = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(again, r);
    }
}
