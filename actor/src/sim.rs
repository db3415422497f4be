//! The one trait through which the environment talks to SUMO, and its TraCI implementation.
//!
//! A backend queues changes (routes, vehicles, signal states) and applies them with the next
//! [`Simulation::step`], which advances SUMO by one second and reports every vehicle in the
//! network (lane, position on it, speed) plus the simulation's counters. Everything the
//! environment computes — observations, rewards, metrics — comes from these samples, so two
//! backends that report the same samples yield the same environment, bit for bit.

use crate::config::SumoConfig;
use crate::install::SumoInstall;
use crate::traci::TraciError;
use crate::traci::process::{LaunchOptions, SumoProcess, sumo_args};
use std::path::Path;
use std::time::Duration;

/// What a step reports about the simulation itself.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimulationCounts {
    /// Simulated time after the step, seconds.
    pub time: f64,
    /// Vehicles that entered the network during the step.
    pub departed: u32,
    /// Vehicles that reached their destination during the step.
    pub arrived: u32,
    /// Teleports that started during the step.
    pub teleports: u32,
    /// Vehicles running plus those still waiting to be inserted.
    pub min_expected: u32,
    /// Vehicles a collision began for during the step: SUMO's colliding-vehicles number, which
    /// names both vehicles of each new collision (a collision that goes on is not counted again).
    pub colliding: u32,
    /// Vehicles handed to SUMO that it has not inserted yet, after the step: the insertion
    /// backlog (see [`Backlog`]).
    pub pending: u32,
}

/// The insertion backlog, counted the same way on every backend: vehicles the backend handed to
/// SUMO (`add_vehicle`, departing "now") minus those SUMO reported departed. SUMO keeps trying a
/// vehicle it could not insert every step (no `--max-depart-delay` is set), so this is exactly
/// the vehicles waiting at their entry; unlike `min_expected` minus the vehicles seen on a lane,
/// it does not count teleporting vehicles.
#[derive(Debug, Clone, Copy, Default)]
pub struct Backlog {
    added: u64,
    departed: u64,
}

impl Backlog {
    /// One vehicle was handed to SUMO.
    pub fn added(&mut self) {
        self.added += 1;
    }

    /// Counts a step's departures and fills `counts.pending`.
    pub fn stepped(&mut self, counts: &mut SimulationCounts) {
        self.departed += u64::from(counts.departed);
        counts.pending = u32::try_from(self.added.saturating_sub(self.departed)).unwrap_or(u32::MAX);
    }
}

/// A route-file vehicle handed to SUMO at run time: its id, the route it was given (added with
/// [`Simulation::add_route`]) and the attributes a route file gives it, as SUMO reads them
/// (`type`, `departLane`, `departPos`, `departSpeed`; SUMO's defaults are `DEFAULT_VEHTYPE`,
/// `first`, `base`, `0`).
#[derive(Debug, Clone, Copy)]
pub struct Departure<'a> {
    pub id: &'a str,
    pub route: &'a str,
    pub type_id: &'a str,
    pub depart_lane: &'a str,
    pub depart_pos: &'a str,
    pub depart_speed: &'a str,
}

/// Receives each vehicle's sample from a step, in any order.
pub trait VehicleSink {
    /// A vehicle in the network: `lane` is its lane id (empty while it waits to be inserted or
    /// teleports: such samples may or may not be reported), `position` metres from the lane's
    /// start, `speed` m/s.
    fn vehicle(&mut self, id: &str, lane: &str, position: f64, speed: f64);
    /// A vehicle that reached its destination during the step.
    fn arrived(&mut self, id: &str);
    /// A vehicle that entered the network during the step (reported only after
    /// [`Simulation::follow_route_files`]).
    fn departed(&mut self, _id: &str) {}
}

/// A failure of the simulation backend; the environment recovers by restarting SUMO.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Traci(#[from] TraciError),
    #[error("libsumo: {0}")]
    Libsumo(String),
}

/// A running SUMO simulation with one-second steps.
pub trait Simulation {
    /// Queues a route named `id` through `edges`.
    fn add_route(&mut self, id: &str, edges: &[&str]) -> Result<(), SimError>;
    /// Queues a vehicle `id` that departs now on route `route`, entering on the best lane at
    /// its maximum speed; it is reported by every step from then until it arrives.
    fn add_vehicle(&mut self, id: &str, route: &str) -> Result<(), SimError>;
    /// Queues a vehicle of a route file that departs now on route `route` with its own type and
    /// departure attributes ([`Departure`]). It is not subscribed to: like the route files'
    /// vehicles it is reported from the step after its departure, under
    /// [`Simulation::follow_route_files`], and it is not counted in [`SimulationCounts::pending`].
    fn add_departure(&mut self, departure: &Departure<'_>) -> Result<(), SimError>;
    /// From the next step on, also reports the vehicles SUMO inserts by itself (a scenario's
    /// route files), each from the step after the one it departed in: TraCI can subscribe to a
    /// vehicle only once its departure is known, and libsumo leaves it out of its first step so
    /// that both backends report the same samples.
    fn follow_route_files(&mut self) -> Result<(), SimError>;
    /// Queues a signal state for traffic light `tls`: one of `G g y r` per link index.
    fn set_signal_state(&mut self, tls: &str, state: &str) -> Result<(), SimError>;
    /// Applies what was queued, advances one second and reports every vehicle to `sink`.
    fn step(&mut self, sink: &mut dyn VehicleSink) -> Result<SimulationCounts, SimError>;
    /// The signal state SUMO shows now for `tls` (for checks; not needed to run).
    fn signal_state(&mut self, tls: &str) -> Result<String, SimError>;
    /// Ends the simulation.
    fn close(self: Box<Self>) -> Result<(), SimError>;
    /// Backend and SUMO version, for logs.
    fn describe(&self) -> String;
    /// Process id of a SUMO child process, if the backend has one.
    fn pid(&self) -> Option<u32>;
}

/// SUMO as a child process, driven over TraCI.
pub struct TraciSimulation {
    process: SumoProcess,
    backlog: Backlog,
    /// With [`Simulation::follow_route_files`]: the vehicles that departed in the last step,
    /// subscribed to with the next.
    follow: Option<Vec<String>>,
}

/// Passes a step's samples on and keeps the ids of the vehicles that departed in it.
struct Departures<'a> {
    sink: &'a mut dyn VehicleSink,
    departed: &'a mut Vec<String>,
}

impl VehicleSink for Departures<'_> {
    fn vehicle(&mut self, id: &str, lane: &str, position: f64, speed: f64) {
        self.sink.vehicle(id, lane, position, speed);
    }

    fn arrived(&mut self, id: &str) {
        self.sink.arrived(id);
    }

    fn departed(&mut self, id: &str) {
        self.departed.push(id.to_owned());
        self.sink.departed(id);
    }
}

impl TraciSimulation {
    pub fn start(install: &SumoInstall, net: &Path, seed: u64, config: &SumoConfig) -> Result<Self, SimError> {
        Self::start_binary(install, &install.sumo(), net, seed, config, &[])
    }

    /// Starts `binary` (`sumo` or `sumo-gui` of `install`) with the grid's arguments followed
    /// by `extra` (options of that binary only, such as sumo-gui's `--start`).
    pub fn start_binary(
        install: &SumoInstall,
        binary: &Path,
        net: &Path,
        seed: u64,
        config: &SumoConfig,
        extra: &[String],
    ) -> Result<Self, SimError> {
        let mut args = sumo_args(net, seed, i64::from(config.time_to_teleport_s), &config.extra_args);
        args.extend(extra.iter().cloned());
        Self::launch(install, binary, args, config)
    }

    /// Starts `binary` of `install` with exactly `args` (the network and every option; TraCI's
    /// port is added) and `config`'s timeouts.
    pub fn launch(
        install: &SumoInstall,
        binary: &Path,
        args: Vec<String>,
        config: &SumoConfig,
    ) -> Result<Self, SimError> {
        let options = LaunchOptions {
            binary: binary.to_path_buf(),
            home: install.home.clone(),
            args,
            connect_timeout: Duration::from_secs_f64(config.connect_timeout_s),
            reply_timeout: Duration::from_secs_f64(config.reply_timeout_s),
        };
        let mut process = SumoProcess::launch(&options)?;
        process.client.subscribe_simulation().map_err(|e| process.explain(e))?;
        Ok(Self { process, backlog: Backlog::default(), follow: None })
    }

    /// The TraCI client, for commands beyond the [`Simulation`] trait (sumo-gui's view, points
    /// of interest); what it queues goes with the next step.
    pub fn client(&mut self) -> &mut crate::traci::Client {
        &mut self.process.client
    }

    /// Adds SUMO's exit status and last error output to a client error.
    pub fn explain(&mut self, error: TraciError) -> TraciError {
        self.process.explain(error)
    }
}

impl Simulation for TraciSimulation {
    fn add_route(&mut self, id: &str, edges: &[&str]) -> Result<(), SimError> {
        self.process.client.queue_add_route(id, edges);
        Ok(())
    }

    fn add_vehicle(&mut self, id: &str, route: &str) -> Result<(), SimError> {
        self.process.client.queue_add_vehicle(id, route, "best", "max");
        self.backlog.added();
        Ok(())
    }

    fn add_departure(&mut self, d: &Departure<'_>) -> Result<(), SimError> {
        self.process.client.queue_add_departure(d);
        Ok(())
    }

    fn follow_route_files(&mut self) -> Result<(), SimError> {
        let process = &mut self.process;
        process.client.subscribe_departures().map_err(|e| process.explain(e))?;
        self.follow.get_or_insert_with(Vec::new);
        Ok(())
    }

    fn set_signal_state(&mut self, tls: &str, state: &str) -> Result<(), SimError> {
        self.process.client.queue_signal_state(tls, state);
        Ok(())
    }

    fn step(&mut self, sink: &mut dyn VehicleSink) -> Result<SimulationCounts, SimError> {
        let process = &mut self.process;
        let reply = match &mut self.follow {
            Some(departed) => {
                for id in departed.drain(..) {
                    process.client.queue_subscribe_vehicle(&id);
                }
                process.client.step(&mut Departures { sink, departed })
            }
            None => process.client.step(sink),
        };
        let mut counts = reply.map_err(|e| process.explain(e))?;
        self.backlog.stepped(&mut counts);
        Ok(counts)
    }

    fn signal_state(&mut self, tls: &str) -> Result<String, SimError> {
        let process = &mut self.process;
        process.client.signal_state(tls).map_err(|e| process.explain(e).into())
    }

    fn close(self: Box<Self>) -> Result<(), SimError> {
        Ok(self.process.close()?)
    }

    fn describe(&self) -> String {
        format!("traci ({})", self.process.version)
    }

    fn pid(&self) -> Option<u32> {
        Some(self.process.pid())
    }
}
