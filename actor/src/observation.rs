//! The paper's 79-feature local observation and the speed-minus-queue reward.
//!
//! **Traffic features (64)**: for each approach in the order N, E, S, W and each of its two
//! aggregated movements — SR (straight/right, lanes 0–1) then LT (left, lanes 2–3) — eight values:
//!
//! | # | feature | normalization |
//! |---|---|---|
//! | 0 | movement id | 0 for SR, 1 for LT |
//! | 1 | distance of the closest vehicle to the stop line | ÷ lane length, in [0, 1]; 1 when there is none |
//! | 2 | speed of the closest vehicle | ÷ speed limit, clipped to [0, 1] (SUMO drivers may exceed the limit by up to ~20 %); 0 when there is none |
//! | 3 | distance of the second-closest vehicle | as 1 |
//! | 4 | speed of the second-closest vehicle | as 2 |
//! | 5 | lane density | vehicles ÷ (lanes × lane length ÷ jam spacing), clipped to [0, 1] |
//! | 6 | mean speed | ÷ speed limit, clipped to [0, 1]; 1 (free flow) when the movement's lanes are empty |
//! | 7 | queue fraction | halting vehicles (v < 0.1 m/s) ÷ 10, clipped to [0, 1]; with `observation.queue_normalisation = "storage"`, ÷ the lanes' jammed storage instead |
//!
//! **Signal features (15)**: for the intersection itself, then its neighbours on the N, E, S and
//! W sides, three values: time since the last phase change ÷ `max_phase_time_s` (clipped to 1);
//! (phase index + 1) ÷ 8, where the phase is the one shown or, during a clearance, the one being
//! switched to; and 1 during a clearance, else 0. A missing neighbour at the grid's edge gives
//! 0, 0, 0 (the phase value 0 is what marks it missing, since a real phase is at least 1/8).
//! With `observation.phase_encoding = "one-hot"` the intersection's own phase value becomes 8
//! values, 1 for its phase and 0 for the others (86 features in all), so that "the phase I
//! show" is one input per phase instead of a position on a scale. With
//! `observation.pressure_features` the environment appends each phase's max-pressure (8 more).
//!
//! **Reward** of intersection i: r_i = κ_s·s_i − κ_q·q̄_i, with s_i the mean speed of all vehicles
//! on its incoming lanes ÷ speed limit, at most 1 (1 when they are empty) and q̄_i the mean of its eight
//! queue fractions (feature 7). The team reward is Σ_i r_i. Options beyond the paper (see
//! `RewardConfig`): a penalty on the insertion backlog, −κ_b·b / (B·N) on every r_i, and local
//! or neighbourhood rewards per agent in place of the team reward.

use crate::config::{ObservationConfig, PhaseEncoding, QueueNormalisation, RewardConfig, RewardSharing};
use crate::grid::Side;
use crate::network::{Intersection, Network};
use crate::signal::{PHASE_COUNT, Signal};
use crate::traffic::{LaneStats, Traffic};

pub use crate::config::OBSERVATION_DIM;
/// Features per aggregated movement.
pub const MOVEMENT_FEATURES: usize = 8;
/// Lanes of the SR and the LT movement.
pub const MOVEMENT_LANES: [[usize; 2]; 2] = [[0, 1], [2, 3]];

/// Sums over the lanes of one movement (or of a whole intersection).
#[derive(Debug, Clone, Copy, Default)]
struct Group {
    vehicles: u32,
    speed_sum: f64,
    halting: u32,
    lane_length: f64,
    closest: [Option<(f64, f64)>; 2],
}

impl Group {
    fn add(&mut self, stats: &LaneStats, length: f64) {
        self.vehicles += stats.vehicles;
        self.speed_sum += stats.speed_sum;
        self.halting += stats.halting;
        self.lane_length += length;
        for v in stats.closest.iter().flatten() {
            let item = Some((v.distance, v.speed));
            match self.closest {
                [None, _] => self.closest[0] = item,
                [Some(a), _] if v.distance < a.0 => self.closest = [item, Some(a)],
                [Some(_), None] => self.closest[1] = item,
                [Some(_), Some(b)] if v.distance < b.0 => self.closest[1] = item,
                _ => {}
            }
        }
    }
}

fn movement(
    network: &Network,
    traffic: &Traffic,
    intersection: &Intersection,
    side: Side,
    lanes: [usize; 2],
) -> (Group, f64) {
    let edge = &network.edges[intersection.incoming[side as usize]];
    let mut group = Group::default();
    for &k in &lanes {
        let lane = edge.lanes[k];
        group.add(traffic.lane(lane), network.lanes[lane].length);
    }
    (group, network.lanes[edge.lanes[lanes[0]]].length)
}

/// Writes the observation of every intersection (row-major) into `out` (n × `obs.dim()`) and returns
/// each intersection's reward into `rewards`.
#[allow(clippy::too_many_arguments)]
pub fn observe(
    network: &Network,
    traffic: &Traffic,
    signals: &[Signal],
    obs: &ObservationConfig,
    reward: &RewardConfig,
    speed_limit: f64,
    out: &mut [f32],
    rewards: &mut [f32],
) {
    let dim = obs.dim();
    for (j, intersection) in network.intersections.iter().enumerate() {
        let o = &mut out[j * dim..(j + 1) * dim];
        let mut k = 0;
        let mut all = Group::default();
        let mut queue_sum = 0.0;
        for side in Side::ALL {
            for (m, lanes) in MOVEMENT_LANES.iter().enumerate() {
                let (g, length) = movement(network, traffic, intersection, side, *lanes);
                let distance = |v: Option<(f64, f64)>| v.map_or(1.0, |(d, _)| (d / length).clamp(0.0, 1.0));
                let speed = |v: Option<(f64, f64)>| v.map_or(0.0, |(_, s)| (s / speed_limit).clamp(0.0, 1.0));
                let capacity = g.lane_length / obs.jam_spacing_m;
                let queue = match obs.queue_normalisation {
                    QueueNormalisation::Cap => g.halting as f64 / obs.queue_norm_vehicles,
                    QueueNormalisation::Storage => g.halting as f64 / capacity,
                }
                .min(1.0);
                let mean_speed =
                    if g.vehicles == 0 { 1.0 } else { (g.speed_sum / g.vehicles as f64 / speed_limit).clamp(0.0, 1.0) };
                let features = [
                    m as f64,
                    distance(g.closest[0]),
                    speed(g.closest[0]),
                    distance(g.closest[1]),
                    speed(g.closest[1]),
                    (g.vehicles as f64 / capacity).min(1.0),
                    mean_speed,
                    queue,
                ];
                for f in features {
                    o[k] = f as f32;
                    k += 1;
                }
                queue_sum += queue;
                all.vehicles += g.vehicles;
                all.speed_sum += g.speed_sum;
            }
        }
        let neighbourhood =
            std::iter::once(Some(j)).chain(Side::ALL.iter().map(|&s| intersection.neighbours[s as usize]));
        for n in neighbourhood {
            if n == Some(j) && obs.phase_encoding == PhaseEncoding::OneHot {
                let s = &signals[j];
                o[k] = (s.since_change() as f64 / obs.max_phase_time_s).min(1.0) as f32;
                for p in 0..PHASE_COUNT {
                    o[k + 1 + p] = f32::from(u8::from(s.phase().index() == p));
                }
                o[k + 1 + PHASE_COUNT] = f32::from(u8::from(s.in_clearance()));
                k += 2 + PHASE_COUNT;
                continue;
            }
            let features = match n {
                Some(n) => {
                    let s = &signals[n];
                    [
                        (s.since_change() as f64 / obs.max_phase_time_s).min(1.0),
                        (s.phase().index() + 1) as f64 / PHASE_COUNT as f64,
                        s.in_clearance() as u8 as f64,
                    ]
                }
                None => [0.0; 3],
            };
            for f in features {
                o[k] = f as f32;
                k += 1;
            }
        }
        debug_assert_eq!(k, obs.base_dim());
        let s = if all.vehicles == 0 { 1.0 } else { (all.speed_sum / all.vehicles as f64 / speed_limit).min(1.0) };
        let q = queue_sum / (2 * Side::ALL.len()) as f64;
        rewards[j] = (reward.kappa_speed * s - reward.kappa_queue * q) as f32;
    }
}

/// Applies the backlog penalty of `pending` vehicles waiting to enter to the `local` rewards
/// (−κ_b·b / (B·N) each), then writes into `out` the reward each agent trains on under
/// `reward.sharing`: empty for `team`, where every agent carries the team reward instead.
pub fn share_rewards(network: &Network, reward: &RewardConfig, pending: u32, local: &mut [f32], out: &mut Vec<f32>) {
    if reward.kappa_backlog != 0.0 {
        let n = local.len() as f64;
        let penalty = (reward.kappa_backlog * f64::from(pending) / (reward.backlog_norm_vehicles * n)) as f32;
        local.iter_mut().for_each(|r| *r -= penalty);
    }
    let local = &*local;
    out.clear();
    match reward.sharing {
        RewardSharing::Team => {}
        RewardSharing::Local => out.extend_from_slice(local),
        RewardSharing::Neighbourhood => {
            let beta = reward.neighbour_weight as f32;
            out.extend(network.intersections.iter().zip(local).map(|(intersection, &r)| {
                r + beta * intersection.neighbours.iter().flatten().map(|&n| local[n]).sum::<f32>()
            }));
        }
    }
}

/// Mean speed (m/s; the speed limit when empty) and density (veh/km per lane) on the incoming
/// lanes of every intersection: the 18-value window context of the worst-case estimator.
pub fn context(network: &Network, traffic: &Traffic, speed_limit: f64, out: &mut Vec<[f64; 2]>) {
    out.clear();
    for intersection in &network.intersections {
        let mut g = Group::default();
        for side in Side::ALL {
            let edge = &network.edges[intersection.incoming[side as usize]];
            for &lane in &edge.lanes {
                g.add(traffic.lane(lane), network.lanes[lane].length);
            }
        }
        let speed = if g.vehicles == 0 { speed_limit } else { g.speed_sum / g.vehicles as f64 };
        out.push([speed, g.vehicles as f64 / (g.lane_length / 1000.0)]);
    }
}
