//! The traffic picture after each step, built from the backend's vehicle samples: every tracked
//! vehicle (route, OD pair, where it is) and, per lane, count, speed sum, halting count and the
//! two vehicles closest to the stop line. Observations, rewards, metrics and the classical
//! controllers all read this one picture.

use crate::network::{EdgeId, LaneId, Network};
use crate::sim::VehicleSink;
use rustc_hash::FxHashMap;
use std::sync::Arc;

/// One vehicle nearest the stop line: distance to it (m) and speed (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Approaching {
    pub distance: f64,
    pub speed: f64,
}

/// One lane after a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LaneStats {
    pub vehicles: u32,
    pub speed_sum: f64,
    pub halting: u32,
    /// Closest and second-closest vehicle to the lane's end.
    pub closest: [Option<Approaching>; 2],
}

impl LaneStats {
    fn add(&mut self, distance: f64, speed: f64, halting: bool) {
        self.vehicles += 1;
        self.speed_sum += speed;
        self.halting += halting as u32;
        let v = Approaching { distance, speed };
        match self.closest {
            [None, _] => self.closest[0] = Some(v),
            [Some(a), _] if distance < a.distance => self.closest = [Some(v), Some(a)],
            [Some(_), None] => self.closest[1] = Some(v),
            [Some(_), Some(b)] if distance < b.distance => self.closest[1] = Some(v),
            _ => {}
        }
    }
}

#[derive(Debug, Clone)]
struct Vehicle {
    origin: usize,
    destination: usize,
    route: Arc<[EdgeId]>,
    /// Index in `route` of the edge the vehicle was last seen on.
    route_pos: usize,
    inserted: bool,
    seen: u64,
}

/// Totals over the whole network after a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NetworkTotals {
    /// Vehicles on a lane (junction-internal lanes included).
    pub running: u32,
    pub halting: u32,
    pub speed_sum: f64,
}

/// A sample the picture could not place: the backend and the environment disagree.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TrafficError {
    #[error("SUMO reported vehicle `{0}`, which the environment never inserted")]
    UnknownVehicle(String),
    #[error("SUMO reported vehicle `{vehicle}` on lane `{lane}`, which is not in the network")]
    UnknownLane { vehicle: String, lane: String },
}

pub struct Traffic {
    network: Arc<Network>,
    halting_speed: f64,
    vehicles: FxHashMap<u64, Vehicle>,
    lanes: Vec<LaneStats>,
    /// Per edge, vehicles on it by the turn they will take next (index into `Edge::next`).
    turns: Vec<[u32; 4]>,
    totals: NetworkTotals,
    stamp: u64,
    inserted_by_od: Vec<Vec<u64>>,
    error: Option<TrafficError>,
}

impl Traffic {
    pub fn new(network: Arc<Network>, halting_speed: f64) -> Self {
        let n = network.grid.outer.len();
        Self {
            lanes: vec![LaneStats::default(); network.lanes.len()],
            turns: vec![[0; 4]; network.edges.len()],
            network,
            halting_speed,
            vehicles: FxHashMap::default(),
            totals: NetworkTotals::default(),
            stamp: 0,
            inserted_by_od: vec![vec![0; n]; n],
            error: None,
        }
    }

    /// Registers a vehicle the environment is inserting.
    pub fn register(
        &mut self,
        number: u64,
        origin: usize,
        destination: usize,
        route: Arc<[EdgeId]>,
    ) {
        self.vehicles.insert(
            number,
            Vehicle {
                origin,
                destination,
                route,
                route_pos: 0,
                inserted: false,
                seen: self.stamp,
            },
        );
    }

    /// Clears the per-step statistics before a step's samples arrive.
    pub fn begin_step(&mut self) {
        self.stamp += 1;
        self.lanes.fill(LaneStats::default());
        self.turns.fill([0; 4]);
        self.totals = NetworkTotals::default();
    }

    /// Drops vehicles that no longer report (they arrived) and returns the first sample error.
    pub fn end_step(&mut self) -> Result<(), TrafficError> {
        let stamp = self.stamp;
        self.vehicles.retain(|_, v| v.seen == stamp);
        match self.error.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    pub fn lane(&self, lane: LaneId) -> &LaneStats {
        &self.lanes[lane]
    }

    /// Vehicles on `edge` that will turn onto `edge.next[k]`, for each k.
    pub fn turns(&self, edge: EdgeId) -> [u32; 4] {
        self.turns[edge]
    }

    pub fn totals(&self) -> NetworkTotals {
        self.totals
    }

    /// Vehicles inserted so far by (origin, destination).
    pub fn inserted_by_od(&self) -> &[Vec<u64>] {
        &self.inserted_by_od
    }

    /// Vehicles tracked now (running, waiting to be inserted or teleporting).
    pub fn tracked(&self) -> usize {
        self.vehicles.len()
    }
}

impl VehicleSink for Traffic {
    fn vehicle(&mut self, id: &str, lane: &str, position: f64, speed: f64) {
        let Some(vehicle) = id
            .strip_prefix('v')
            .and_then(|n| n.parse::<u64>().ok())
            .and_then(|n| self.vehicles.get_mut(&n))
        else {
            self.error
                .get_or_insert(TrafficError::UnknownVehicle(id.to_owned()));
            return;
        };
        vehicle.seen = self.stamp;
        if lane.is_empty() {
            return; // waiting to be inserted, or teleporting
        }
        if !vehicle.inserted {
            vehicle.inserted = true;
            self.inserted_by_od[vehicle.origin][vehicle.destination] += 1;
        }
        let halting = speed < self.halting_speed;
        self.totals.running += 1;
        self.totals.halting += halting as u32;
        self.totals.speed_sum += speed;
        if lane.starts_with(':') {
            return; // inside a junction
        }
        let Some(lane_id) = self.network.lane(lane) else {
            self.error.get_or_insert(TrafficError::UnknownLane {
                vehicle: id.to_owned(),
                lane: lane.to_owned(),
            });
            return;
        };
        let info = &self.network.lanes[lane_id];
        self.lanes[lane_id].add((info.length - position).max(0.0), speed, halting);
        let edge = info.edge;
        if let Some(k) = vehicle.route[vehicle.route_pos..]
            .iter()
            .position(|&e| e == edge)
        {
            vehicle.route_pos += k;
        }
        if let Some(&next) = vehicle.route.get(vehicle.route_pos + 1)
            && let Some(turn) = self.network.edges[edge]
                .next
                .iter()
                .position(|&(_, e)| e == next)
        {
            self.turns[edge][turn] += 1;
        }
    }
}
