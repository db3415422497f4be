//! Held episodes: a share of the episodes get one training group for every window, the group
//! drawn by its measured hardness (group DRO over whole episodes).
//!
//! Why (issue 32, `docs/seeds-25`): the evaluation holds one group for an hour, and the grid's
//! worst group there gridlocks (group 6, the cross-town diagonal) only after about 900 s of it.
//! The CB-WCE chooses one 600 s window at a time by that window's waiting time, on which group 1
//! is the hardest; it gave group 6 a mean weight of 0.07, so the fine-tuning never saw an hour
//! of it. A held episode is such an hour (or longer), and which group is held leans to the
//! groups whose held windows were the hardest so far, so the fine-tuning spends its held
//! episodes where the policy is weakest under sustained demand.
//!
//! The draw: with `m_k` the mean reward of group `k`'s held windows (vehicle-seconds, the
//! window reward the scheduler counts) and `m̄` their mean over the groups measured,
//! `q_k = floor / K + (1 − floor) · softmax_k((m_k / m̄ − 1) / temperature)`. A group not yet
//! measured counts as the hardest measured one, so every group is tried early; before any is
//! measured the draw is uniform. Held windows are never the estimator's tuples (no mixture was
//! chosen by it).

use std::collections::HashMap;

use policy::rng::Rng;

/// The held-episode state of one scheduler.
pub struct Held {
    share: f64,
    temperature: f64,
    floor: f64,
    rng: Rng,
    /// Per (actor id, run id): the episode it is in and the group held there (None: not held).
    episodes: HashMap<(String, u64), (u64, Option<usize>)>,
    /// Per group: the sum and count of its held windows' rewards.
    sums: Vec<f64>,
    counts: Vec<u64>,
}

impl Held {
    /// Held episodes over `groups` training groups at `share` (0 disables them), the softmax's
    /// `temperature` and the uniform `floor`; `seed` starts the draws.
    pub fn new(groups: usize, share: f64, temperature: f64, floor: f64, seed: u64) -> Self {
        Self {
            share,
            temperature,
            floor,
            rng: Rng::seed_from_u64(seed ^ 0x0068_e1d0_e915),
            episodes: HashMap::new(),
            sums: vec![0.0; groups],
            counts: vec![0; groups],
        }
    }

    /// The number of training groups.
    pub fn groups(&self) -> usize {
        self.counts.len()
    }

    /// Whether any episode can be held.
    pub fn enabled(&self) -> bool {
        self.share > 0.0
    }

    /// The group held for this window of `episode` of (`actor_id`, `run_id`), if it is held.
    /// An episode's first report (window 0) decides for the whole episode.
    pub fn group_for(&mut self, actor_id: &str, run_id: u64, episode: u64, window_index: u32) -> Option<usize> {
        if !self.enabled() {
            return None;
        }
        let key = (actor_id.to_owned(), run_id);
        if let Some(&(current, group)) = self.episodes.get(&key)
            && current == episode
        {
            return group;
        }
        // An episode joined after its start (a scheduler restarted mid-episode) is not held:
        // its earlier windows had other demand.
        let group = if window_index == 0 && self.rng.next_f64() < self.share { Some(self.draw()) } else { None };
        self.episodes.insert(key, (episode, group));
        group
    }

    /// Forgets the episode of (`actor_id`, `run_id`) at its end.
    pub fn end(&mut self, actor_id: &str, run_id: u64) {
        self.episodes.remove(&(actor_id.to_owned(), run_id));
    }

    /// Counts a closed held window of `group` with its reward.
    pub fn record(&mut self, group: usize, reward_s: f64) {
        self.sums[group] += reward_s;
        self.counts[group] += 1;
    }

    /// Held windows closed so far.
    pub fn windows(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// The mean reward of each group's held windows (0 where none closed yet).
    pub fn means(&self) -> Vec<f64> {
        self.sums.iter().zip(&self.counts).map(|(&s, &n)| if n == 0 { 0.0 } else { s / n as f64 }).collect()
    }

    /// The probabilities the next held episode's group is drawn with.
    pub fn weights(&self) -> Vec<f64> {
        let groups = self.counts.len();
        let means = self.means();
        let measured: Vec<usize> = (0..groups).filter(|&k| self.counts[k] > 0).collect();
        let uniform = 1.0 / groups as f64;
        let average = measured.iter().map(|&k| means[k]).sum::<f64>() / measured.len().max(1) as f64;
        if measured.is_empty() || average <= 0.0 {
            return vec![uniform; groups];
        }
        let hardest = measured.iter().map(|&k| means[k]).fold(f64::MIN, f64::max);
        let logits: Vec<f64> = (0..groups)
            .map(|k| {
                let m = if self.counts[k] > 0 { means[k] } else { hardest };
                (m / average - 1.0) / self.temperature
            })
            .collect();
        let top = logits.iter().copied().fold(f64::MIN, f64::max);
        let exp: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
        let total: f64 = exp.iter().sum();
        exp.iter().map(|e| self.floor * uniform + (1.0 - self.floor) * e / total).collect()
    }

    fn draw(&mut self) -> usize {
        let weights = self.weights();
        let u = self.rng.next_f64();
        let mut acc = 0.0;
        for (k, w) in weights.iter().enumerate() {
            acc += w;
            if u < acc {
                return k;
            }
        }
        weights.len() - 1
    }
}

/// The one-hot mixture of `group` among `groups`.
pub fn one_hot(group: usize, groups: usize) -> Vec<f32> {
    (0..groups).map(|k| if k == group { 1.0 } else { 0.0 }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GROUPS: usize = 8;

    #[test]
    fn an_episode_is_held_on_one_group_for_every_window_and_decided_at_its_start() {
        let mut held = Held::new(GROUPS, 1.0, 0.1, 0.2, 7);
        let g = held.group_for("a", 1, 0, 0).expect("share 1 holds every episode");
        for w in 1..8 {
            assert_eq!(held.group_for("a", 1, 0, w), Some(g));
        }
        held.end("a", 1);
        // A scheduler that first hears of an episode mid-way does not hold it.
        assert_eq!(held.group_for("b", 1, 3, 4), None);
        assert_eq!(held.group_for("b", 1, 3, 5), None);
        // The next episode of the same run decides anew.
        assert!(held.group_for("b", 1, 4, 0).is_some());
        let mut off = Held::new(GROUPS, 0.0, 0.1, 0.2, 7);
        assert!(!off.enabled());
        assert_eq!(off.group_for("a", 1, 0, 0), None);
    }

    #[test]
    fn the_share_of_held_episodes_is_the_configured_one() {
        let mut held = Held::new(GROUPS, 0.5, 0.1, 0.2, 11);
        let n = 4000;
        let held_episodes = (0..n).filter(|&e| held.group_for("a", 1, e, 0).is_some()).count();
        let share = held_episodes as f64 / n as f64;
        assert!((share - 0.5).abs() < 0.03, "{share}");
    }

    #[test]
    fn the_draw_leans_to_the_hardest_group_and_keeps_the_floor() {
        let mut held = Held::new(GROUPS, 1.0, 0.1, 0.2, 3);
        assert_eq!(held.weights(), vec![1.0 / GROUPS as f64; GROUPS], "uniform before any measure");
        // Unmeasured groups count as the hardest measured one.
        held.record(0, 100.0);
        held.record(1, 200.0);
        let w = held.weights();
        assert!(w[0] < w[1] && (w[1] - w[5]).abs() < 1e-12, "{w:?}");
        for k in 2..GROUPS {
            held.record(k, 100.0);
        }
        held.record(6, 300.0); // group 6 now averages 200, as group 1
        let w = held.weights();
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{w:?}");
        assert!(w[1] > 0.35 && (w[1] - w[6]).abs() < 1e-12, "the two hardest share the mass: {w:?}");
        let floor = 0.2 / GROUPS as f64;
        assert!(w.iter().all(|&x| x >= floor - 1e-12), "{w:?}");
        assert!(w[0] < 2.0 * floor, "an easy group gets little more than the floor: {w:?}");
        // The draws follow the weights.
        let n = 20_000;
        let mut drawn = [0usize; GROUPS];
        for e in 0..n {
            drawn[held.group_for("a", 1, e, 0).expect("held")] += 1;
        }
        for k in 0..GROUPS {
            let share = drawn[k] as f64 / n as f64;
            assert!((share - w[k]).abs() < 0.015, "group {k}: drawn {share}, weight {}", w[k]);
        }
        assert_eq!(held.windows(), GROUPS as u64 + 1);
        assert_eq!(one_hot(2, GROUPS), vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }
}
