//! The environment of a scenario from files ([`crate::network_scenario`]): SUMO inserts the
//! route files' vehicles itself, the actor subscribes to each one as it departs (lane, position,
//! speed: what the grid's environment reads too), and the controlled lights run
//! [`Signal<usize>`]s over their programs' green phases. One [`NetEnv::step`] is one simulated
//! second; a controller decides every `decision_step_s`.
//!
//! **Movements.** A light's movement is one incoming lane → outgoing lane that one of its links
//! carries; phase p serves movement m when some link of m is green in p. Every measure is per
//! lane, from the vehicles on it and their distance to its end: the queue (halting, speed below
//! 0.1 m/s), the approaching vehicles (moving), both within a distance of the stop line. An
//! incoming lane shorter than that distance is extended upstream through junctions no light
//! controls ([`approach`]), so a queue that spilled back past it still counts.
//!
//! **Classical controllers** ([`Controller`]), under the same timing as any learned policy:
//! - `fixed-time`: the net's own programs, untouched (RESCO's FIXED);
//! - `max-pressure`: the phase whose served movements have the largest Σ (queue on the incoming
//!   approach − queue on the outgoing lane), queues within 200 m (RESCO's MAXPRESSURE);
//! - `greedy`: the phase whose served movements have the most vehicles queued or approaching on
//!   their incoming approaches within 50 m (RESCO's MAXWAVE).
//!
//! **Backends.** SUMO runs in the actor's process (libsumo) when the build has it and no other
//! simulation of the process holds it, else as a child over TraCI (`sumo.backend` chooses). On
//! both a vehicle is seen from the step after the one it departed in (over TraCI its subscription
//! goes with the next step; libsumo leaves it out of that step to match), so a vehicle in its
//! first second on its first lane is not counted, and the two backends see the same samples.

use crate::config::{Backend, SignalConfig, SumoConfig};
use crate::delay::{read_tripinfo, resco_delay};
use crate::install::SumoInstall;
use crate::libsumo::LibsumoSimulation;
use crate::netfile::LaneId;
use crate::network_scenario::NetworkScenario;
use crate::route_groups::Insertion;
use crate::signal::{PhaseTable, Signal};
use crate::sim::{Departure, SimError, Simulation, TraciSimulation, VehicleSink};
use plumbing::events::NetRolloutRecord;
use policy::layout::{Layout, MOVEMENT_FEATURES, PHASE_FEATURES};
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Halting: slower than this, m/s (SUMO's own threshold for a halting vehicle).
pub const HALTING_SPEED: f64 = 0.1;
/// RESCO's detection ranges: 200 m for max-pressure's queues, 50 m for greedy's wave.
pub const PRESSURE_RANGE_M: f64 = 200.0;
pub const WAVE_RANGE_M: f64 = 50.0;

#[derive(Debug, thiserror::Error)]
pub enum NetEnvError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Tripinfo(#[from] crate::delay::TripinfoError),
    #[error("{0}")]
    Invalid(String),
}

/// One incoming lane → outgoing lane of a light.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Movement {
    pub from_lane: LaneId,
    pub to_lane: LaneId,
}

/// What one controlled light is to its controllers.
#[derive(Debug, Clone)]
pub struct LightLayout {
    pub id: String,
    pub movements: Vec<Movement>,
    /// `serves[p][m]`: phase p gives movement m green.
    pub serves: Vec<Vec<bool>>,
    pub table: PhaseTable,
    /// Per movement, its incoming lane's approach within max-pressure's and greedy's ranges.
    pub pressure_approach: Vec<Vec<(LaneId, f64)>>,
    pub wave_approach: Vec<Vec<(LaneId, f64)>>,
}

impl LightLayout {
    fn new(scenario: &NetworkScenario, j: usize) -> Self {
        let light = &scenario.net.lights[scenario.controlled[j]];
        let table = scenario.phase_table(j);
        let mut movements: Vec<Movement> = Vec::new();
        let mut links_of: Vec<Vec<usize>> = Vec::new();
        for (k, connections) in light.links.iter().enumerate() {
            for c in connections {
                let (Some(from_lane), Some(to_lane)) = (c.from_lane, c.to_lane) else { continue };
                let m = Movement { from_lane, to_lane };
                match movements.iter().position(|x| *x == m) {
                    Some(i) => links_of[i].push(k),
                    None => {
                        movements.push(m);
                        links_of.push(vec![k]);
                    }
                }
            }
        }
        let serves = table.green.iter().map(|g| links_of.iter().map(|ks| ks.iter().any(|&k| g[k])).collect()).collect();
        Self {
            id: light.id.clone(),
            movements,
            serves,
            table,
            pressure_approach: Vec::new(),
            wave_approach: Vec::new(),
        }
    }

    fn set_ranges(&mut self, net: &crate::netfile::NetFile, ranges: Ranges) {
        self.pressure_approach = self.movements.iter().map(|m| approach(net, m.from_lane, ranges.pressure_m)).collect();
        self.wave_approach = self.movements.iter().map(|m| approach(net, m.from_lane, ranges.wave_m)).collect();
    }
}

/// The lanes within `range` metres upstream of lane `lane`'s end, with each one's offset (the
/// distance from its end to `lane`'s end): `lane` itself at 0, then its feeders through
/// junctions no light controls, and theirs, until the range is covered. A queue that spills back
/// past a short incoming lane stays visible to the light that has to clear it.
pub fn approach(net: &crate::netfile::NetFile, lane: LaneId, range: f64) -> Vec<(LaneId, f64)> {
    let mut out = vec![(lane, 0.0)];
    let mut k = 0;
    while k < out.len() {
        let (l, offset) = out[k];
        let reach = offset + net.lanes[l].length;
        if reach < range {
            for &f in &net.feeders[l] {
                if !out.iter().any(|&(x, _)| x == f) {
                    out.push((f, reach));
                }
            }
        }
        k += 1;
    }
    out
}

/// A scenario ready to run: the files, SUMO, the timing and each controlled light's layout.
#[derive(Debug, Clone)]
pub struct NetWorld {
    pub name: String,
    pub scenario: NetworkScenario,
    pub install: SumoInstall,
    /// Timeouts and extra options for SUMO (`time_to_teleport_s` is not used: see
    /// `time_to_teleport`).
    pub sumo: SumoConfig,
    pub timing: SignalConfig,
    /// Seconds between two decisions.
    pub decision_step_s: u32,
    /// SUMO's `--time-to-teleport` (RESCO: −1, never).
    pub time_to_teleport: i64,
    /// How far from the stop line the classical controllers see, m.
    pub ranges: Ranges,
    pub lights: Vec<LightLayout>,
}

/// The classical controllers' detection ranges, metres from the stop line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ranges {
    /// Max-pressure's queues (RESCO: 200 m).
    pub pressure_m: f64,
    /// Greedy's queued and approaching vehicles (RESCO: 50 m).
    pub wave_m: f64,
}

impl Default for Ranges {
    fn default() -> Self {
        Self { pressure_m: PRESSURE_RANGE_M, wave_m: WAVE_RANGE_M }
    }
}

impl NetWorld {
    pub fn new(
        name: &str,
        scenario: NetworkScenario,
        install: SumoInstall,
        sumo: SumoConfig,
        timing: SignalConfig,
        decision_step_s: u32,
        time_to_teleport: i64,
    ) -> Result<Arc<Self>, NetEnvError> {
        if decision_step_s == 0 {
            return Err(NetEnvError::Invalid("the decision step must be at least 1 s".into()));
        }
        if timing.yellow_s + timing.all_red_s == 0 {
            return Err(NetEnvError::Invalid("signal.yellow_s + signal.all_red_s must be at least 1 s".into()));
        }
        let ranges = Ranges::default();
        let lights = (0..scenario.controlled.len())
            .map(|j| {
                let mut layout = LightLayout::new(&scenario, j);
                layout.set_ranges(&scenario.net, ranges);
                layout
            })
            .collect();
        Ok(Arc::new(Self {
            name: name.to_owned(),
            scenario,
            install,
            sumo,
            timing,
            decision_step_s,
            time_to_teleport,
            ranges,
            lights,
        }))
    }

    /// This world with other detection ranges (the approaches are recomputed).
    pub fn with_ranges(&self, ranges: Ranges) -> Arc<Self> {
        let mut world = self.clone();
        world.ranges = ranges;
        for layout in &mut world.lights {
            layout.set_ranges(&world.scenario.net, ranges);
        }
        Arc::new(world)
    }

    /// RESCO's timing for a scenario: its yellow, no all-red, its decision step, and a minimum
    /// green of the step less the yellow, so a light decides every step as in RESCO.
    pub fn resco_timing(protocol: &crate::resco::Protocol) -> (SignalConfig, u32) {
        let timing = SignalConfig {
            yellow_s: protocol.yellow,
            all_red_s: 0,
            min_green_s: protocol.step.saturating_sub(protocol.yellow),
            ..SignalConfig::default()
        };
        (timing, protocol.step)
    }
}

/// The vehicles on every lane after a step: (distance to the lane's end, speed).
#[derive(Debug, Clone, Default)]
pub struct Lanes {
    on: Vec<Vec<(f64, f64)>>,
}

impl Lanes {
    /// Halting vehicles within `range` metres of the lane's end.
    pub fn queue(&self, lane: LaneId, range: f64) -> usize {
        self.on[lane].iter().filter(|&&(d, v)| d <= range && v < HALTING_SPEED).count()
    }

    /// (halting, moving) vehicles within `range` metres of the end of `approach`'s first lane,
    /// along the approach ([`approach`]).
    pub fn along(&self, approach: &[(LaneId, f64)], range: f64) -> (usize, usize) {
        let seen = self.seen_along(approach, range);
        (seen.halting, seen.moving)
    }

    /// What [`Lanes::along`] counts, and the sum of those vehicles' speeds.
    pub fn seen_along(&self, approach: &[(LaneId, f64)], range: f64) -> Seen {
        let mut seen = Seen::default();
        for &(lane, offset) in approach {
            for &(d, v) in &self.on[lane] {
                if d + offset <= range {
                    if v < HALTING_SPEED {
                        seen.halting += 1;
                    } else {
                        seen.moving += 1;
                    }
                    seen.speed_sum += v;
                }
            }
        }
        seen
    }

    /// Vehicles on `lane`, anywhere on it.
    pub fn count(&self, lane: LaneId) -> usize {
        self.on[lane].len()
    }
}

/// Vehicles seen along an approach.
#[derive(Debug, Clone, Copy, Default)]
pub struct Seen {
    pub halting: usize,
    pub moving: usize,
    pub speed_sum: f64,
}

impl Seen {
    pub fn vehicles(&self) -> usize {
        self.halting + self.moving
    }
}

/// A jammed vehicle's share of a lane, m (SUMO's default length 5 m and gap 2.5 m).
pub const JAM_SPACING_M: f64 = 7.5;
/// Vehicles a queue or approach feature counts as 1.
pub const COUNT_SCALE: f32 = 10.0;
/// Seconds of green the time-in-phase feature counts as 1 (clipped at 2).
pub const PHASE_TIME_SCALE_S: f32 = 60.0;

/// The padded layout that fits every controlled light of `world`: its most movements and phases.
pub fn smallest_layout(world: &NetWorld) -> Layout {
    Layout {
        movements: world.lights.iter().map(|l| l.movements.len()).max().unwrap_or(0),
        phases: world.lights.iter().map(|l| l.table.phase_count()).max().unwrap_or(0),
    }
}

/// An internal lane's id → the (light, link) pairs that cross the junction on it.
type InternalLanes = FxHashMap<String, Vec<(usize, usize)>>;

/// Each internal lane of the controlled lights' links → the (light, link) pairs that cross on
/// it, and a cleared per-light, per-link flag table for [`Collector`] to fill.
fn internal_lanes(world: &NetWorld) -> (InternalLanes, Vec<Vec<bool>>) {
    let net = &world.scenario.net;
    let mut internal = InternalLanes::default();
    let mut inside = Vec::with_capacity(world.lights.len());
    for (j, &l) in world.scenario.controlled.iter().enumerate() {
        let light = &net.lights[l];
        for (k, connections) in light.links.iter().enumerate() {
            for lane in connections.iter().flat_map(|c| &c.internal) {
                let pairs = internal.entry(lane.clone()).or_default();
                if !pairs.contains(&(j, k)) {
                    pairs.push((j, k));
                }
            }
        }
        inside.push(vec![false; light.links.len()]);
    }
    (internal, inside)
}

/// Checks that every controlled light fits `layout`; the error names the first that does not.
pub fn check_layout(world: &NetWorld, layout: Layout) -> Result<(), NetEnvError> {
    for light in &world.lights {
        let (m, p) = (light.movements.len(), light.table.phase_count());
        if m > layout.movements || p > layout.phases {
            return Err(NetEnvError::Invalid(format!(
                "light {} of {} has {m} movements and {p} green phases; the policy's layout holds at most {} and {} \
                 (model.movements and model.action_count)",
                light.id, world.name, layout.movements, layout.phases
            )));
        }
    }
    Ok(())
}

/// What the step's samples go into.
struct Collector<'a> {
    scenario: &'a NetworkScenario,
    lanes: &'a mut Lanes,
    /// [`NetEnv`]'s `internal` and `inside` (empty without a clearance extension).
    internal: &'a InternalLanes,
    inside: &'a mut [Vec<bool>],
}

impl VehicleSink for Collector<'_> {
    fn vehicle(&mut self, _id: &str, lane: &str, position: f64, speed: f64) {
        if let Some(k) = self.scenario.net.lane(lane) {
            let length = self.scenario.net.lanes[k].length;
            self.lanes.on[k].push(((length - position).max(0.0), speed));
        } else if let Some(links) = self.internal.get(lane) {
            for &(j, k) in links {
                self.inside[j][k] = true;
            }
        }
    }

    fn arrived(&mut self, _id: &str) {}
}

/// Totals over an episode, beside the tripinfo.
#[derive(Debug, Clone, Default)]
pub struct Totals {
    /// The backend that ran SUMO, and SUMO's version.
    pub backend: String,
    pub steps: u64,
    pub teleports: u64,
    pub arrived: u64,
    /// Σ over steps of the halting vehicles on the controlled lights' incoming lanes.
    pub queue_sum: f64,
    /// Σ over steps of the vehicles waiting to enter: scheduled by the route files at or before
    /// the step's time (vehicles and trips; flows are not counted) and not yet departed.
    pub waiting_to_enter_sum: f64,
}

/// Starts SUMO from its full command line (the network and every option).
pub type Launch<'a> = &'a mut dyn FnMut(Vec<String>) -> Result<Box<dyn Simulation>, SimError>;

/// Starts SUMO with exactly `args` on the backend `world.sumo.backend` names: `auto` takes
/// libsumo when this build has it and no other simulation of the process holds it.
fn launch(world: &NetWorld, args: Vec<String>) -> Result<Box<dyn Simulation>, SimError> {
    let traci = |args| {
        TraciSimulation::launch(&world.install, &world.install.sumo(), args, &world.sumo)
            .map(|s| Box::new(s) as Box<dyn Simulation>)
    };
    let libsumo = |args| LibsumoSimulation::launch(&world.install, args).map(|s| Box::new(s) as Box<dyn Simulation>);
    match world.sumo.backend {
        Backend::Traci => traci(args),
        Backend::Libsumo => libsumo(args),
        Backend::Auto if crate::libsumo::available() && !LibsumoSimulation::in_use() => {
            match libsumo(args.clone()) {
                // Another thread took it between the check and the start.
                Err(_) if LibsumoSimulation::in_use() => traci(args),
                started => started,
            }
        }
        Backend::Auto => traci(args),
    }
}

/// One episode of a [`NetWorld`].
pub struct NetEnv {
    world: Arc<NetWorld>,
    sim: Box<dyn Simulation>,
    /// Empty when the net's programs run (`fixed-time`).
    signals: Vec<Signal<usize>>,
    lanes: Lanes,
    /// The route files' departures in the window, sorted, and how many are due so far.
    schedule: Vec<f64>,
    due: usize,
    /// Vehicles departed so far.
    departed_total: u64,
    time: f64,
    totals: Totals,
    incoming: Vec<LaneId>,
    /// Vehicles of demand groups handed in by [`NetEnv::schedule`], not yet given to SUMO, by
    /// departure; and every one handed in (id, departure), for the delay.
    pending: std::collections::VecDeque<Insertion>,
    scheduled_here: Vec<(String, f64)>,
    /// With a clearance extension: each internal lane → the (light, link) pairs crossing on it,
    /// and per light, per link, whether a vehicle was on one of its internal lanes after the
    /// last step. Empty without.
    internal: InternalLanes,
    inside: Vec<Vec<bool>>,
}

impl NetEnv {
    /// Starts SUMO on the scenario's window with `seed`. With `control`, the controlled lights
    /// start in their first green phase and follow [`NetEnv::step`]'s decisions; without, they
    /// run the net's programs. `tripinfo`: where SUMO writes its tripinfo (unfinished included).
    pub fn start(world: Arc<NetWorld>, seed: u64, control: bool, tripinfo: Option<&Path>) -> Result<Self, NetEnvError> {
        let on = world.clone();
        Self::start_with(world, seed, control, tripinfo, &mut |args| launch(&on, args))
    }

    /// [`NetEnv::start`] with SUMO started by `launch` from its full command line (sumo-gui
    /// for `actor network watch`).
    pub fn start_with(
        world: Arc<NetWorld>,
        seed: u64,
        control: bool,
        tripinfo: Option<&Path>,
        launch: Launch,
    ) -> Result<Self, NetEnvError> {
        let files = &world.scenario.files;
        let mut args = crate::traci::process::sumo_args(&files.net, seed, world.time_to_teleport, &[]);
        args.extend(world.scenario.sumo_args());
        if let Some(path) = tripinfo {
            args.extend(
                ["--tripinfo-output", &path.display().to_string(), "--tripinfo-output.write-unfinished", "true"]
                    .map(String::from),
            );
        }
        args.extend(world.sumo.extra_args.iter().cloned());
        let mut sim = launch(args)?;
        sim.follow_route_files()?;
        let backend = sim.describe();
        let signals = if control {
            world.lights.iter().map(|l| Signal::new(l.table.clone(), world.timing.clone(), 0)).collect()
        } else {
            Vec::new()
        };
        let mut incoming: Vec<LaneId> =
            world.lights.iter().flat_map(|l| l.movements.iter().map(|m| m.from_lane)).collect();
        incoming.sort_unstable();
        incoming.dedup();
        let lanes = Lanes { on: vec![Vec::new(); world.scenario.net.lanes.len()] };
        let (internal, inside) = if control && world.timing.clearance_extension_s > 0 {
            internal_lanes(&world)
        } else {
            (FxHashMap::default(), Vec::new())
        };
        let time = f64::from(files.begin_s);
        let mut schedule: Vec<f64> = world.scenario.routes.scheduled.iter().map(|(_, d)| *d).collect();
        schedule.sort_by(f64::total_cmp);
        Ok(Self {
            world,
            sim,
            signals,
            lanes,
            schedule,
            due: 0,
            departed_total: 0,
            time,
            totals: Totals { backend, ..Totals::default() },
            incoming,
            pending: std::collections::VecDeque::new(),
            scheduled_here: Vec::new(),
            internal,
            inside,
        })
    }

    /// Hands SUMO `vehicles` (of [`crate::route_groups`], by departure, none departing before
    /// now): each is given its route and inserted at its departure second, with its own type and
    /// departure attributes, and counts from then on in [`NetEnv::waiting_to_enter`] and in
    /// [`NetEnv::scheduled`] as a route file's vehicle does.
    pub fn schedule(&mut self, vehicles: &[&Insertion]) {
        for v in vehicles {
            self.pending.push_back((*v).clone());
            self.schedule.push(v.depart_s);
            self.scheduled_here.push((v.id.clone(), v.depart_s));
        }
        self.pending.make_contiguous().sort_by(|a, b| a.depart_s.total_cmp(&b.depart_s));
        self.schedule[self.due..].sort_by(f64::total_cmp);
    }

    /// Every vehicle the episode schedules in its window: the route files' and those handed in
    /// by [`NetEnv::schedule`] (RESCO's delay counts each, inserted or not).
    pub fn scheduled(&self) -> Vec<(String, f64)> {
        let mut all = self.world.scenario.routes.scheduled.clone();
        all.extend(self.scheduled_here.iter().cloned());
        all
    }

    /// Halting vehicles on every lane of the net after the last step (the window report's
    /// waiting, one vehicle-second per vehicle and step).
    pub fn halting(&self) -> usize {
        self.lanes.on.iter().map(|lane| lane.iter().filter(|&&(_, v)| v < HALTING_SPEED).count()).sum()
    }

    /// Per controlled light, the mean speed (m/s; the lanes' mean speed limit when empty) and
    /// the density (vehicles per km of lane) on its incoming lanes after the last step: the
    /// window context of the worst-case estimator, as the grid's is per intersection.
    pub fn context(&self, out: &mut Vec<[f64; 2]>) {
        out.clear();
        let net = &self.world.scenario.net;
        for light in &self.world.lights {
            let mut lanes: Vec<LaneId> = light.movements.iter().map(|m| m.from_lane).collect();
            lanes.sort_unstable();
            lanes.dedup();
            let (mut vehicles, mut speed_sum, mut length, mut limit) = (0usize, 0.0, 0.0, 0.0);
            for &lane in &lanes {
                vehicles += self.lanes.on[lane].len();
                speed_sum += self.lanes.on[lane].iter().map(|&(_, v)| v).sum::<f64>();
                length += net.lanes[lane].length;
                limit += net.lanes[lane].speed;
            }
            let speed = if vehicles == 0 { limit / lanes.len().max(1) as f64 } else { speed_sum / vehicles as f64 };
            out.push([speed, vehicles as f64 / (length / 1000.0).max(1e-3)]);
        }
    }

    pub fn world(&self) -> &Arc<NetWorld> {
        &self.world
    }

    /// Simulated time after the last step, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Whether the window is over.
    pub fn done(&self) -> bool {
        self.time >= f64::from(self.world.scenario.files.end_s)
    }

    /// One simulated second: applies `decisions` (a green phase per controlled light, or none)
    /// where a light can act, sets the lights' states and steps SUMO.
    pub fn step(&mut self, decisions: &[Option<usize>]) -> Result<(), NetEnvError> {
        while self.pending.front().is_some_and(|v| v.depart_s <= self.time) {
            let v = self.pending.pop_front().expect("a front");
            let route = format!("{}.route", v.id);
            let edges: Vec<&str> = v.edges.iter().map(String::as_str).collect();
            self.sim.add_route(&route, &edges)?;
            self.sim.add_departure(&Departure {
                id: &v.id,
                route: &route,
                type_id: &v.type_id,
                depart_lane: &v.depart_lane,
                depart_pos: &v.depart_pos,
                depart_speed: &v.depart_speed,
            })?;
        }
        for (j, signal) in self.signals.iter_mut().enumerate() {
            if let Some(p) = decisions.get(j).copied().flatten()
                && p < self.world.lights[j].table.phase_count()
            {
                signal.decide(p);
            }
            self.sim.set_signal_state(&self.world.lights[j].id, &signal.state())?;
        }
        for lane in &mut self.lanes.on {
            lane.clear();
        }
        for links in &mut self.inside {
            links.fill(false);
        }
        let mut collector = Collector {
            scenario: &self.world.scenario,
            lanes: &mut self.lanes,
            internal: &self.internal,
            inside: &mut self.inside,
        };
        let counts = self.sim.step(&mut collector)?;
        for (j, signal) in self.signals.iter_mut().enumerate() {
            match self.inside.get(j) {
                Some(links) => signal.advance_clearing(|k| links.get(k).copied().unwrap_or(false)),
                None => signal.advance(),
            }
        }
        self.time = counts.time;
        self.departed_total += u64::from(counts.departed);
        while self.due < self.schedule.len() && self.schedule[self.due] <= self.time {
            self.due += 1;
        }
        self.totals.steps += 1;
        self.totals.teleports += u64::from(counts.teleports);
        self.totals.arrived += u64::from(counts.arrived);
        self.totals.queue_sum +=
            self.incoming.iter().map(|&l| self.lanes.queue(l, f64::INFINITY)).sum::<usize>() as f64;
        self.totals.waiting_to_enter_sum += self.waiting_to_enter() as f64;
        Ok(())
    }

    /// The controlled lights' signals (empty when the net's programs run).
    pub fn signals(&self) -> &[Signal<usize>] {
        &self.signals
    }

    /// Per controlled light, whether a decision now would be applied.
    pub fn can_act(&self) -> Vec<bool> {
        self.signals.iter().map(Signal::can_act).collect()
    }

    /// Every controlled light's observation in `layout` ([`policy::layout`]), appended to `out`
    /// light after light: per movement its queue, approaching vehicles and their speed along the
    /// incoming approach within max-pressure's range, the outgoing lane's queue and occupancy;
    /// per phase whether it shows (or is being switched to), for how long, the clearance, and the
    /// movements it serves. The layout must fit ([`check_layout`]).
    pub fn observe(&self, layout: Layout, out: &mut Vec<f32>) {
        let range = self.world.ranges.pressure_m;
        let net = &self.world.scenario.net;
        for (j, light) in self.world.lights.iter().enumerate() {
            let start = out.len();
            out.resize(start + layout.obs_dim(), 0.0);
            let o = &mut out[start..];
            for (k, m) in light.movements.iter().enumerate().take(layout.movements) {
                let seen = self.lanes.seen_along(&light.pressure_approach[k], range);
                let limit = net.lanes[m.from_lane].speed.max(0.1);
                let speed = match seen.vehicles() {
                    0 => 1.0,
                    n => (seen.speed_sum / n as f64 / limit).min(1.0),
                };
                let out_lane = &net.lanes[m.to_lane];
                let storage = (out_lane.length / JAM_SPACING_M).max(1.0);
                let at = layout.movement(k);
                o[at..at + MOVEMENT_FEATURES].copy_from_slice(&[
                    1.0,
                    seen.halting as f32 / COUNT_SCALE,
                    seen.moving as f32 / COUNT_SCALE,
                    speed as f32,
                    self.lanes.queue(m.to_lane, range) as f32 / COUNT_SCALE,
                    (self.lanes.count(m.to_lane) as f64 / storage).min(1.0) as f32,
                ]);
            }
            let signal = self.signals.get(j);
            for (p, serves) in light.serves.iter().enumerate().take(layout.phases) {
                let at = layout.phase(p);
                let current = signal.is_some_and(|s| s.phase() == p);
                let time = match signal {
                    Some(s) if current => (s.green_elapsed() as f32 / PHASE_TIME_SCALE_S).min(2.0),
                    _ => 0.0,
                };
                let clearance = signal.is_some_and(Signal::in_clearance);
                o[at..at + PHASE_FEATURES].copy_from_slice(&[
                    1.0,
                    f32::from(u8::from(current)),
                    time,
                    f32::from(u8::from(clearance)),
                ]);
                for (m, &served) in serves.iter().enumerate().take(layout.movements) {
                    o[at + PHASE_FEATURES + m] = f32::from(u8::from(served));
                }
            }
        }
    }

    /// Each controlled light's reward for the state after the last step, the paper's
    /// κ_s·s − κ_q·q̄: s the mean speed of the vehicles on its incoming approaches within
    /// max-pressure's range over the speed limit (1 when none), q̄ the mean over its incoming
    /// lanes of the halting vehicles there ÷ 10, clipped to 1.
    pub fn rewards(&self, reward: &crate::config::RewardConfig, out: &mut [f32]) {
        let range = self.world.ranges.pressure_m;
        let net = &self.world.scenario.net;
        for (j, light) in self.world.lights.iter().enumerate() {
            let (mut speed, mut vehicles, mut queue, mut lanes) = (0.0, 0usize, 0.0, 0usize);
            let mut seen_lanes: Vec<LaneId> = Vec::with_capacity(light.movements.len());
            for (k, m) in light.movements.iter().enumerate() {
                if seen_lanes.contains(&m.from_lane) {
                    continue;
                }
                seen_lanes.push(m.from_lane);
                let seen = self.lanes.seen_along(&light.pressure_approach[k], range);
                speed += seen.speed_sum / net.lanes[m.from_lane].speed.max(0.1);
                vehicles += seen.vehicles();
                queue += (seen.halting as f64 / f64::from(COUNT_SCALE)).min(1.0);
                lanes += 1;
            }
            let s = if vehicles == 0 { 1.0 } else { (speed / vehicles as f64).min(1.0) };
            let q = queue / lanes.max(1) as f64;
            out[j] = (reward.kappa_speed * s - reward.kappa_queue * q) as f32;
        }
    }

    /// Vehicles the route files scheduled by now that have not departed yet.
    pub fn waiting_to_enter(&self) -> u64 {
        (self.due as u64).saturating_sub(self.departed_total)
    }

    pub fn close(self) -> Result<Totals, NetEnvError> {
        self.sim.close()?;
        Ok(self.totals)
    }
}

/// A classical controller on any network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Controller {
    /// The net's own signal programs (RESCO's FIXED).
    FixedTime,
    /// The phase with the largest Σ (incoming − outgoing queue) over its movements.
    MaxPressure,
    /// The phase with the most vehicles queued or approaching within 50 m.
    Greedy,
}

impl Controller {
    pub fn name(self) -> &'static str {
        match self {
            Self::FixedTime => "fixed-time",
            Self::MaxPressure => "max-pressure",
            Self::Greedy => "greedy",
        }
    }

    /// Each controlled light's phase now, or `None` for the programs.
    pub fn decide(self, env: &NetEnv, decisions: &mut [Option<usize>]) {
        let world = env.world();
        for (j, layout) in world.lights.iter().enumerate() {
            decisions[j] = match self {
                Self::FixedTime => None,
                Self::MaxPressure => {
                    let range = world.ranges.pressure_m;
                    best_phase(layout, |k, m| {
                        let (halting, _) = env.lanes.along(&layout.pressure_approach[k], range);
                        halting as f64 - env.lanes.queue(m.to_lane, range) as f64
                    })
                }
                Self::Greedy => {
                    let range = world.ranges.wave_m;
                    best_phase(layout, |k, _| {
                        let (halting, moving) = env.lanes.along(&layout.wave_approach[k], range);
                        (halting + moving) as f64
                    })
                }
            };
        }
    }
}

/// The phase with the largest Σ of `score` over its served movements (the first on a tie).
fn best_phase(layout: &LightLayout, score: impl Fn(usize, &Movement) -> f64) -> Option<usize> {
    let scores: Vec<f64> = layout.movements.iter().enumerate().map(|(k, m)| score(k, m)).collect();
    let mut best: Option<(usize, f64)> = None;
    for (p, serves) in layout.serves.iter().enumerate() {
        let total: f64 = serves.iter().zip(&scores).filter(|(s, _)| **s).map(|(_, x)| x).sum();
        if best.is_none_or(|(_, b)| total > b) {
            best = Some((p, total));
        }
    }
    best.map(|(p, _)| p)
}

/// Who decides the controlled lights' phases in a rollout.
pub enum Driver<'a> {
    /// A classical controller.
    Classical(Controller),
    /// A learned phase-competition policy: its most probable phase (`Deterministic`), or each
    /// phase drawn from its distribution as in training (`Stochastic`, a generator seeded with
    /// the rollout's SUMO seed).
    Policy(&'a policy::inference::Policy, policy::inference::ActionMode),
}

impl Driver<'_> {
    /// The name the rollout's record carries: the controller's, or `marl`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Classical(c) => c.name(),
            Self::Policy(_, policy::inference::ActionMode::Deterministic) => "marl",
            Self::Policy(_, policy::inference::ActionMode::Stochastic) => "marl-sampled",
        }
    }
}

/// Runs `driver` over `world`'s whole window with `seed`, deciding every `decision_step_s`
/// (never, for `fixed-time`: the programs run), SUMO writing its tripinfo to `tripinfo` when
/// given; the episode's totals.
fn run_window(
    world: &Arc<NetWorld>,
    driver: &Driver,
    seed: u64,
    tripinfo: Option<&Path>,
) -> Result<Totals, NetEnvError> {
    run_window_with(world, driver, seed, tripinfo, &mut |args| launch(world, args), &mut |_| {})
}

/// [`run_window`] with SUMO started by `launch` and `each_step` called after every step.
fn run_window_with(
    world: &Arc<NetWorld>,
    driver: &Driver,
    seed: u64,
    tripinfo: Option<&Path>,
    launch: Launch,
    each_step: &mut dyn FnMut(&NetEnv),
) -> Result<Totals, NetEnvError> {
    let control = !matches!(driver, Driver::Classical(Controller::FixedTime));
    let layout = match driver {
        Driver::Policy(p, _) => {
            let layout = p.config().layout().ok_or_else(|| {
                NetEnvError::Invalid(
                    "the policy is an MLP; a scenario from files needs a phase-competition policy".into(),
                )
            })?;
            check_layout(world, layout)?;
            Some(layout)
        }
        Driver::Classical(_) => None,
    };
    let mut env = NetEnv::start_with(world.clone(), seed, control, tripinfo, launch)?;
    let mut decisions = vec![None; world.lights.len()];
    let mut observations = Vec::new();
    let mut rng = policy::rng::Rng::seed_from_u64(seed);
    let begin = f64::from(world.scenario.files.begin_s);
    while !env.done() {
        let elapsed = (env.time() - begin).round() as u64;
        decisions.iter_mut().for_each(|d| *d = None);
        if control && elapsed.is_multiple_of(u64::from(world.decision_step_s)) {
            match (driver, layout) {
                (Driver::Classical(c), _) => c.decide(&env, &mut decisions),
                (Driver::Policy(p, mode), Some(layout)) => {
                    observations.clear();
                    env.observe(layout, &mut observations);
                    let d = p
                        .act(&observations, world.lights.len(), *mode, &mut rng)
                        .map_err(|e| NetEnvError::Invalid(format!("the policy cannot act: {e}")))?;
                    for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                        *slot = Some(a as usize);
                    }
                }
                (Driver::Policy(..), None) => unreachable!("a policy driver has a layout"),
            }
        }
        env.step(&decisions)?;
        each_step(&env);
    }
    env.close()
}

/// Runs `controller` over the whole window with `seed` and measures it by RESCO's delay.
/// With `keep_tripinfo`, SUMO's tripinfo of the rollout is written there and kept.
pub fn rollout(
    world: &Arc<NetWorld>,
    controller: Controller,
    seed: u64,
    keep_tripinfo: Option<&Path>,
) -> Result<NetRolloutRecord, NetEnvError> {
    rollout_with(world, &Driver::Classical(controller), seed, keep_tripinfo)
}

/// [`rollout`] with any [`Driver`], a learned policy included.
pub fn rollout_with(
    world: &Arc<NetWorld>,
    driver: &Driver,
    seed: u64,
    keep_tripinfo: Option<&Path>,
) -> Result<NetRolloutRecord, NetEnvError> {
    rollout_on(world, driver, seed, keep_tripinfo, &mut |args| launch(world, args), &mut |_| {})
}

/// [`rollout_with`] with SUMO started by `launch` and `each_step` called after every step (what
/// `actor network watch` shows: the same decisions, the same record).
pub fn rollout_on(
    world: &Arc<NetWorld>,
    driver: &Driver,
    seed: u64,
    keep_tripinfo: Option<&Path>,
    launch: Launch,
    each_step: &mut dyn FnMut(&NetEnv),
) -> Result<NetRolloutRecord, NetEnvError> {
    let started = Instant::now();
    let dir = tempfile::tempdir().map_err(|e| NetEnvError::Invalid(format!("a temporary folder: {e}")))?;
    let tripinfo: PathBuf = keep_tripinfo.map_or_else(|| dir.path().join("tripinfo.xml"), Path::to_path_buf);
    let totals = run_window_with(world, driver, seed, Some(&tripinfo), launch, each_step)?;
    let trips = read_tripinfo(&tripinfo)?;
    let delay = resco_delay(&trips, &world.scenario.routes.scheduled, f64::from(world.scenario.files.end_s));
    let steps = totals.steps.max(1) as f64;
    Ok(NetRolloutRecord {
        scenario: world.name.clone(),
        controller: driver.name().to_owned(),
        seed,
        delay_s: delay.delay_s,
        vehicles: delay.vehicles,
        trips: delay.trips,
        unfinished: delay.unfinished,
        never_inserted: delay.never_inserted,
        trip_time_s: delay.trip_time_s,
        waiting_time_s: delay.waiting_time_s,
        queue: totals.queue_sum / steps,
        waiting_to_enter: totals.waiting_to_enter_sum / steps,
        teleports: totals.teleports,
        wall_s: started.elapsed().as_secs_f64(),
        group: None,
        set: None,
    })
}

/// `actor network bench`'s line: SUMO alone against the actor on the same window.
#[derive(Debug, Clone, Serialize)]
pub struct NetBenchReport {
    pub scenario: String,
    /// The backend of the actor's runs (`libsumo (…)` or `traci (…)`, with SUMO's version).
    pub backend: String,
    /// Simulated seconds of each run (the window).
    pub seconds: u64,
    /// Runs of SUMO alone and of the actor each; the figures are their medians.
    pub repeats: usize,
    /// Plain `sumo` on the route files with the net's own programs, no TraCI.
    pub sumo_alone_steps_per_s: f64,
    /// The actor's environment on the same programs (`fixed-time`: every vehicle read, the
    /// lanes rebuilt every second; over TraCI one round trip per second).
    pub actor_steps_per_s: f64,
    pub ratio_vs_sumo: f64,
    /// The same ratio in CPU time (SUMO's child processes included).
    pub cpu_ratio_vs_sumo: f64,
    /// The actor under max-pressure (states set every second, decisions every step); its
    /// traffic differs from the programs', so it is beside the ratio, not in it.
    pub actor_max_pressure_steps_per_s: f64,
}

/// Times SUMO alone and the actor on `world`'s window with `seed`, `repeats` times each,
/// alternating (so that a slow spell of the machine hits both); the medians.
pub fn bench(world: &Arc<NetWorld>, seed: u64, repeats: usize) -> Result<NetBenchReport, NetEnvError> {
    let files = &world.scenario.files;
    let seconds = u64::from(files.end_s - files.begin_s);
    let mut args = crate::traci::process::sumo_args(&files.net, seed, world.time_to_teleport, &[]);
    args.extend(world.scenario.sumo_args());
    let sumo_alone = || -> Result<(f64, f64), NetEnvError> {
        let cpu_before = crate::run::cpu_seconds();
        let started = Instant::now();
        let status = std::process::Command::new(world.install.sumo())
            .env("SUMO_HOME", &world.install.home)
            .args(&args)
            .stdout(std::process::Stdio::null())
            .status()
            .map_err(|e| NetEnvError::Invalid(format!("cannot start {}: {e}", world.install.sumo().display())))?;
        if !status.success() {
            return Err(NetEnvError::Invalid(format!("SUMO alone on {} failed: {status}", world.name)));
        }
        Ok((started.elapsed().as_secs_f64(), crate::run::cpu_seconds() - cpu_before))
    };
    let run = |controller: Controller| -> Result<(f64, f64, String), NetEnvError> {
        let cpu_before = crate::run::cpu_seconds();
        let started = Instant::now();
        let totals = run_window(world, &Driver::Classical(controller), seed, None)?;
        Ok((started.elapsed().as_secs_f64(), crate::run::cpu_seconds() - cpu_before, totals.backend))
    };
    let (mut sumo_wall, mut sumo_cpu, mut actor_wall, mut actor_cpu) = (vec![], vec![], vec![], vec![]);
    let mut backend = String::new();
    for _ in 0..repeats.max(1) {
        let (wall, cpu) = sumo_alone()?;
        sumo_wall.push(wall);
        sumo_cpu.push(cpu);
        let (wall, cpu, used) = run(Controller::FixedTime)?;
        actor_wall.push(wall);
        actor_cpu.push(cpu);
        backend = used;
    }
    let (pressure_wall, _, _) = run(Controller::MaxPressure)?;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (sumo_wall, sumo_cpu) = (median(sumo_wall), median(sumo_cpu));
    let (actor_wall, actor_cpu) = (median(actor_wall), median(actor_cpu));
    Ok(NetBenchReport {
        scenario: world.name.clone(),
        backend,
        seconds,
        repeats: repeats.max(1),
        sumo_alone_steps_per_s: seconds as f64 / sumo_wall,
        actor_steps_per_s: seconds as f64 / actor_wall,
        ratio_vs_sumo: sumo_wall / actor_wall,
        cpu_ratio_vs_sumo: sumo_cpu / actor_cpu,
        actor_max_pressure_steps_per_s: seconds as f64 / pressure_wall,
    })
}
