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
    MeanCi { mean, half_width: student_t_975(n - 1) * sample_sd(values) / (n as f64).sqrt(), n }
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
    aggregate_by(group_means, metric.higher_is_better(), alpha)
}

/// [`aggregate`] for any measure, given its direction (RESCO's delay: lower is better).
pub fn aggregate_by(group_means: &[f64], higher_is_better: bool, alpha: f64) -> Option<GroupAggregate> {
    if group_means.is_empty() {
        return None;
    }
    let mut order: Vec<usize> = (0..group_means.len()).collect();
    // Worst first.
    order.sort_by(|&a, &b| {
        let (x, y) = (group_means[a], group_means[b]);
        if higher_is_better { x.total_cmp(&y) } else { y.total_cmp(&x) }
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

/// The per-seed differences `b − a` of `metric` over the rollouts both controllers ran with the
/// same seed (common random numbers), with their 95 % interval; `None` without a shared seed.
pub fn paired_difference(a: &[RolloutRecord], b: &[RolloutRecord], metric: Metric) -> Option<MeanCi> {
    let diffs = paired_diffs(a, b, metric);
    (!diffs.is_empty()).then(|| mean_ci(&diffs))
}

/// `(a, b)` values of `metric` for every seed both ran, in seed order.
fn paired_values(a: &[RolloutRecord], b: &[RolloutRecord], metric: Metric) -> Vec<(f64, f64)> {
    let mut pairs: Vec<(u64, f64, f64)> = a
        .iter()
        .filter_map(|x| b.iter().find(|y| y.seed == x.seed).map(|y| (x.seed, metric.of(x), metric.of(y))))
        .collect();
    pairs.sort_by_key(|p| p.0);
    pairs.into_iter().map(|(_, x, y)| (x, y)).collect()
}

/// A bootstrap percentile interval of a difference `b − a`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapCi {
    /// The difference on the data as observed.
    pub point: f64,
    /// 2.5 % and 97.5 % quantiles over the resamples.
    pub low: f64,
    pub high: f64,
}

impl BootstrapCi {
    /// Whether the interval excludes zero.
    pub fn separates(&self) -> bool {
        self.low > 0.0 || self.high < 0.0
    }
}

/// J_worst and CVaR_α differences `b − a` with paired bootstrap intervals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorstCaseDifference {
    pub j_worst: BootstrapCi,
    pub cvar: BootstrapCi,
}

/// Resamples of [`worst_case_bootstrap`].
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// The paired, stratified bootstrap of J_worst and CVaR_α (over groups) of `b` against `a`:
/// within every group the shared seeds are drawn with replacement, both controllers keep the
/// rollouts of the drawn seeds, and the group means, J_worst and CVaR are computed again; the
/// interval is the 2.5–97.5 % percentile range over [`BOOTSTRAP_RESAMPLES`] draws (fixed `seed`).
/// `None` unless every group has at least two shared seeds.
pub fn worst_case_bootstrap(
    a: &std::collections::BTreeMap<u32, Vec<RolloutRecord>>,
    b: &std::collections::BTreeMap<u32, Vec<RolloutRecord>>,
    metric: Metric,
    alpha: f64,
    seed: u64,
) -> Option<WorstCaseDifference> {
    let groups: Vec<Vec<(f64, f64)>> =
        a.iter().map(|(g, ra)| b.get(g).map(|rb| paired_values(ra, rb, metric)).unwrap_or_default()).collect();
    worst_case_bootstrap_pairs(&groups, metric.higher_is_better(), alpha, seed)
}

/// [`worst_case_bootstrap`] on the `(a, b)` values of every shared seed, per group, of a measure
/// in the given direction.
pub fn worst_case_bootstrap_pairs(
    groups: &[Vec<(f64, f64)>],
    higher_is_better: bool,
    alpha: f64,
    seed: u64,
) -> Option<WorstCaseDifference> {
    if groups.is_empty() || groups.iter().any(|pairs| pairs.len() < 2) {
        return None;
    }
    let measure = |draw: &dyn Fn(usize, usize) -> usize| -> Option<(f64, f64)> {
        let mut means = (Vec::with_capacity(groups.len()), Vec::with_capacity(groups.len()));
        for (k, pairs) in groups.iter().enumerate() {
            let n = pairs.len();
            let (mut x, mut y) = (0.0, 0.0);
            for i in 0..n {
                let (xa, yb) = pairs[draw(k, i)];
                x += xa;
                y += yb;
            }
            means.0.push(x / n as f64);
            means.1.push(y / n as f64);
        }
        let (ga, gb) =
            (aggregate_by(&means.0, higher_is_better, alpha)?, aggregate_by(&means.1, higher_is_better, alpha)?);
        Some((gb.j_worst - ga.j_worst, gb.cvar - ga.cvar))
    };
    let (worst, cvar) = measure(&|_, i| i)?;
    let mut rng = policy::rng::Rng::seed_from_u64(seed);
    let mut draws = (Vec::with_capacity(BOOTSTRAP_RESAMPLES), Vec::with_capacity(BOOTSTRAP_RESAMPLES));
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let picks: Vec<Vec<usize>> =
            groups.iter().map(|p| (0..p.len()).map(|_| rng.below(p.len())).collect()).collect();
        let (w, c) = measure(&|k, i| picks[k][i])?;
        draws.0.push(w);
        draws.1.push(c);
    }
    let interval = |point: f64, mut values: Vec<f64>| {
        values.sort_by(f64::total_cmp);
        let at = |q: f64| values[((q * (values.len() - 1) as f64).round() as usize).min(values.len() - 1)];
        BootstrapCi { point, low: at(0.025), high: at(0.975) }
    };
    Some(WorstCaseDifference { j_worst: interval(worst, draws.0), cvar: interval(cvar, draws.1) })
}

/// The rollouts per group at which a paired difference of `relative` × `base` would be resolved
/// (its 95 % half-width no larger than the difference), given the per-seed differences'
/// standard deviation `sd`; `None` when `sd` or the difference is not positive.
pub fn rollouts_to_resolve(sd: f64, base: f64, relative: f64) -> Option<usize> {
    let delta = (relative * base).abs();
    if !(sd > 0.0 && delta > 0.0) {
        return None;
    }
    (2..=10_000).find(|&n| student_t_975(n - 1) * sd / (n as f64).sqrt() <= delta)
}

/// The sample standard deviation of `values` (0 for fewer than two).
pub fn sample_sd(values: &[f64]) -> f64 {
    let n = values.len();
    if n < 2 {
        return 0.0;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
}

/// The per-seed differences `b − a` (see [`paired_difference`]).
pub fn paired_diffs(a: &[RolloutRecord], b: &[RolloutRecord], metric: Metric) -> Vec<f64> {
    paired_values(a, b, metric).into_iter().map(|(x, y)| y - x).collect()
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

    fn record(controller: &str, group: u32, seed: u64, queue: f64) -> RolloutRecord {
        let line = format!(
            r#"{{"controller":"{controller}","group":{group},"rollout":0,"seed":{seed},"seconds":60,"policy_version":null,
            "mean_queue":{queue},"mean_speed":5.0,"mean_travel_time_s":80.0,"total_waiting_s":90.0,"throughput":20,
            "inserted":30,"teleports":0,"wall_s":0.5,"series_every_s":10,"queue_series":[],"speed_series":[]}}"#
        );
        serde_json::from_str(&line).unwrap()
    }

    #[test]
    fn paired_differences_cancel_the_seed_effect() {
        // The seed moves both controllers alike; b is 2 below a on every seed.
        let a: Vec<_> = [(1, 10.0), (2, 30.0), (3, 20.0)].map(|(s, q)| record("a", 0, s, q)).to_vec();
        let b: Vec<_> = [(3, 18.0), (1, 8.0), (2, 28.0), (9, 0.0)].map(|(s, q)| record("b", 0, s, q)).to_vec();
        let d = paired_difference(&a, &b, Metric::Queue).unwrap();
        assert_eq!((d.mean, d.half_width, d.n), (-2.0, 0.0, 3));
        // Unpaired, the same data would not separate.
        let (ma, mb) = (mean_ci(&[10.0, 30.0, 20.0]), mean_ci(&[18.0, 8.0, 28.0]));
        assert!(ma.half_width > 2.0 && mb.half_width > 2.0);
        assert!(paired_difference(&a, &[record("b", 0, 7, 1.0)], Metric::Queue).is_none());
        // One shared seed per group gives no bootstrap interval.
        let one = std::collections::BTreeMap::from([(0, a[..1].to_vec())]);
        let other = std::collections::BTreeMap::from([(0, b[1..2].to_vec())]);
        assert!(worst_case_bootstrap(&one, &other, Metric::Queue, 1.0, 1).is_none());
    }

    #[test]
    fn the_bootstrap_separates_a_clear_worst_case_gain_and_not_noise() {
        use std::collections::BTreeMap;
        let mut a = BTreeMap::new();
        let mut b = BTreeMap::new();
        let mut noise = BTreeMap::new();
        for g in 0..3u32 {
            let base = if g == 1 { 200.0 } else { 60.0 };
            let seeds = 1000..1005u64;
            a.insert(g, seeds.clone().map(|s| record("a", g, s, base + (s % 3) as f64)).collect::<Vec<_>>());
            // b removes most of group 1's queue; elsewhere equal.
            let gain = if g == 1 { 100.0 } else { 0.0 };
            b.insert(g, seeds.clone().map(|s| record("b", g, s, base - gain + (s % 3) as f64)).collect::<Vec<_>>());
            // Differences of ±5 around zero in every group.
            noise.insert(
                g,
                seeds.map(|s| record("n", g, s, base + (s % 3) as f64 + if s % 2 == 0 { 5.0 } else { -5.0 })).collect(),
            );
        }
        let clear = worst_case_bootstrap(&a, &b, Metric::Queue, 0.34, 7).unwrap();
        assert!((clear.j_worst.point - (-100.0)).abs() < 1e-9, "{clear:?}");
        assert!(clear.j_worst.separates() && clear.j_worst.high < -90.0, "{clear:?}");
        let unclear = worst_case_bootstrap(&a, &noise, Metric::Queue, 0.34, 7).unwrap();
        assert!(!unclear.j_worst.separates(), "{unclear:?}");
        // The same seed gives the same interval.
        assert_eq!(worst_case_bootstrap(&a, &noise, Metric::Queue, 0.34, 7), Some(unclear));
    }

    #[test]
    fn rollouts_to_resolve_follow_the_variance() {
        // sd 10 against a difference of 15: t(n−1)·10/√n is 15.9 at n = 4 and 12.4 at n = 5.
        let n = rollouts_to_resolve(10.0, 100.0, 0.15).unwrap();
        assert_eq!(n, 5);
        assert!(student_t_975(n - 1) * 10.0 / (n as f64).sqrt() <= 15.0);
        assert!(student_t_975(n - 2) * 10.0 / ((n - 1) as f64).sqrt() > 15.0);
        assert!(rollouts_to_resolve(40.0, 100.0, 0.15).unwrap() > n);
        assert_eq!(rollouts_to_resolve(0.0, 100.0, 0.15), None);
        assert!((sample_sd(&[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
    }
}
