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
    /// The step in which SUMO first reported the vehicle on a lane or in a junction.
    inserted_at: Option<u64>,
}

/// One sample of a step, kept until the step's end so that the aggregation runs in vehicle
/// order whatever order the backend reported in (sums of floats depend on their order).
#[derive(Debug, Clone, Copy)]
struct Sample {
    vehicle: u64,
    /// `None` inside a junction.
    lane: Option<LaneId>,
    position: f64,
    speed: f64,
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

/// Vehicles stay tracked from their registration until SUMO reports their arrival, whether or
/// not a step reports them (vehicles waiting for insertion or teleporting may not be).
pub struct Traffic {
    network: Arc<Network>,
    halting_speed: f64,
    vehicles: FxHashMap<u64, Vehicle>,
    samples: Vec<Sample>,
    lanes: Vec<LaneStats>,
    /// Per edge, vehicles on it by the turn they will take next (index into `Edge::next`).
    turns: Vec<[u32; 4]>,
    totals: NetworkTotals,
    inserted_by_od: Vec<Vec<u64>>,
    /// Steps begun so far (the index of the current step).
    step: u64,
    /// Completed trips and their summed travel time (arrival step − insertion step), seconds.
    trips: TripTotals,
    error: Option<TrafficError>,
}

/// Trips completed since the start: vehicles that arrived after SUMO had reported them in the
/// network. A trip's travel time runs from the step the vehicle was first seen to the step of its
/// arrival (the time spent waiting for insertion is not part of it).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TripTotals {
    pub trips: u64,
    pub travel_time_s: f64,
}

fn vehicle_number(id: &str) -> Option<u64> {
    id.strip_prefix('v').and_then(|n| n.parse::<u64>().ok())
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
            samples: Vec::new(),
            totals: NetworkTotals::default(),
            inserted_by_od: vec![vec![0; n]; n],
            step: 0,
            trips: TripTotals::default(),
            error: None,
        }
    }

    /// Registers a vehicle the environment is inserting.
    pub fn register(&mut self, number: u64, origin: usize, destination: usize, route: Arc<[EdgeId]>) {
        self.vehicles.insert(number, Vehicle { origin, destination, route, route_pos: 0, inserted_at: None });
    }

    /// Clears the per-step statistics before a step's samples arrive.
    pub fn begin_step(&mut self) {
        self.samples.clear();
        self.error = None;
        self.step += 1;
    }

    /// Aggregates the step's samples (in vehicle order) and returns the first sample error.
    pub fn end_step(&mut self) -> Result<(), TrafficError> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        self.lanes.fill(LaneStats::default());
        self.turns.fill([0; 4]);
        self.totals = NetworkTotals::default();
        self.samples.sort_unstable_by_key(|s| s.vehicle);
        for s in &self.samples {
            let halting = s.speed < self.halting_speed;
            self.totals.running += 1;
            self.totals.halting += halting as u32;
            self.totals.speed_sum += s.speed;
            let Some(lane) = s.lane else { continue };
            // Samples are only kept for registered vehicles.
            let Some(vehicle) = self.vehicles.get_mut(&s.vehicle) else {
                continue;
            };
            if vehicle.inserted_at.is_none() {
                vehicle.inserted_at = Some(self.step);
                self.inserted_by_od[vehicle.origin][vehicle.destination] += 1;
            }
            let info = &self.network.lanes[lane];
            self.lanes[lane].add((info.length - s.position).max(0.0), s.speed, halting);
            let edge = info.edge;
            if let Some(k) = vehicle.route[vehicle.route_pos..].iter().position(|&e| e == edge) {
                vehicle.route_pos += k;
            }
            if let Some(&next) = vehicle.route.get(vehicle.route_pos + 1)
                && let Some(turn) = self.network.edges[edge].next.iter().position(|&(_, e)| e == next)
            {
                self.turns[edge][turn] += 1;
            }
        }
        // A vehicle first seen inside a junction counts as inserted there.
        for s in self.samples.iter().filter(|s| s.lane.is_none()) {
            if let Some(vehicle) = self.vehicles.get_mut(&s.vehicle)
                && vehicle.inserted_at.is_none()
            {
                vehicle.inserted_at = Some(self.step);
                self.inserted_by_od[vehicle.origin][vehicle.destination] += 1;
            }
        }
        Ok(())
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

    /// Trips completed so far.
    pub fn trips(&self) -> TripTotals {
        self.trips
    }

    /// Vehicles tracked now (running, waiting to be inserted or teleporting).
    pub fn tracked(&self) -> usize {
        self.vehicles.len()
    }
}

impl VehicleSink for Traffic {
    fn vehicle(&mut self, id: &str, lane: &str, position: f64, speed: f64) {
        let Some(vehicle) = vehicle_number(id).filter(|n| self.vehicles.contains_key(n)) else {
            self.error.get_or_insert(TrafficError::UnknownVehicle(id.to_owned()));
            return;
        };
        if lane.is_empty() {
            return; // waiting to be inserted, or teleporting
        }
        let lane = if lane.starts_with(':') {
            None // inside a junction
        } else {
            match self.network.lane(lane) {
                Some(l) => Some(l),
                None => {
                    self.error
                        .get_or_insert(TrafficError::UnknownLane { vehicle: id.to_owned(), lane: lane.to_owned() });
                    return;
                }
            }
        };
        self.samples.push(Sample { vehicle, lane, position, speed });
    }

    fn arrived(&mut self, id: &str) {
        if let Some(n) = vehicle_number(id)
            && let Some(Vehicle { inserted_at: Some(at), .. }) = self.vehicles.remove(&n)
        {
            self.trips.trips += 1;
            self.trips.travel_time_s += (self.step - at) as f64;
        }
    }
}
