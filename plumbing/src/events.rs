//! The JSON lines one process writes and another reads, as serde types both sides share.
//!
//! `actor evaluate` writes one [`RolloutRecord`] per rollout; the pipeline's report reads them
//! back. A rollout runs one controller on one demand group for a fixed horizon with a fixed
//! policy (deterministic actions); rollouts of a group differ only in their seed, and rollout r
//! uses the same seed under every controller (common random numbers).

use serde::{Deserialize, Serialize};

/// One evaluation rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRecord {
    /// Controller name: `fixed-time`, `webster`, `max-pressure`, or a policy's label
    /// (`marl`, `dr-marl`, `dr-marl-cotrain`).
    pub controller: String,
    /// Demand group index (0–8).
    pub group: u32,
    /// Rollout index within the group (0, 1, ...).
    pub rollout: u32,
    /// Seed of SUMO and the demand.
    pub seed: u64,
    /// Horizon, simulated seconds.
    pub seconds: u64,
    /// Policy version of a learned controller.
    pub policy_version: Option<u64>,
    /// Horizon-averaged number of halting vehicles (v < 0.1 m/s) in the network.
    pub mean_queue: f64,
    /// Horizon-averaged mean speed of the vehicles in the network, m/s.
    pub mean_speed: f64,
    /// Mean travel time of the completed trips, seconds (insertion to arrival).
    pub mean_travel_time_s: f64,
    /// Total waiting time of all vehicles over the horizon, vehicle-seconds.
    pub total_waiting_s: f64,
    /// Completed trips over the horizon.
    pub throughput: u64,
    /// Vehicles inserted over the horizon.
    pub inserted: u64,
    /// Vehicles SUMO teleported (jams it resolved by force).
    pub teleports: u64,
    /// Vehicles the demand generated that SUMO had not inserted by the end of the horizon (no
    /// room at their entry): a blocked network shows here, not in the queue. 0 in older records.
    #[serde(default)]
    pub backlog: u64,
    /// Horizon mean of that insertion backlog, vehicles. 0 in older records.
    #[serde(default)]
    pub mean_backlog: f64,
    /// Collisions SUMO registered over the horizon (on lanes, and at junctions when
    /// `junction_collisions_checked`). 0 in older records.
    #[serde(default)]
    pub collisions: u64,
    /// Whether SUMO checked collisions at junctions (`--collision.check-junctions`); false in
    /// older records, whose `collisions` then say nothing about junctions.
    #[serde(default)]
    pub junction_collisions_checked: bool,
    /// Wall time of the rollout, seconds.
    pub wall_s: f64,
    /// Seconds per point of the series below.
    pub series_every_s: u64,
    /// Queue averaged over each `series_every_s` seconds.
    pub queue_series: Vec<f64>,
    /// Mean speed averaged over each `series_every_s` seconds (m/s).
    pub speed_series: Vec<f64>,
}
