//! The environment: one SUMO simulation of the grid, stepped one simulated second at a time.
//!
//! Each [`Environment::step`] takes one decision per intersection (a phase, or `None` to keep
//! the current one), applies those it can (see `signal`: decisions in a clearance or its minimum
//! green are ignored and reported in `applied`), inserts this second's Poisson arrivals, advances
//! SUMO by one second, and returns the new observations, rewards, decision mask and metrics.
//!
//! Episodes end only on a time horizon, which the caller sets: traffic never *terminates*, so
//! every episode end is a *truncation* and the learner bootstraps from the final observation.

use crate::config::{ActorConfig, Backend, PressureReference};
use crate::demand::{Arrival, DemandGenerator, OdMatrix, Routes};
use crate::grid::Grid;
use crate::install::SumoInstall;
use crate::libsumo::LibsumoSimulation;
use crate::metrics::StepMetrics;
use crate::netgen;
use crate::network::Network;
use crate::observation;
use crate::signal::{Phase, PhaseTable, Signal};
use crate::sim::{SimError, Simulation, TraciSimulation};
use crate::traffic::{Traffic, TrafficError};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Install(#[from] crate::install::NotFound),
    #[error(transparent)]
    Netgen(#[from] crate::netgen::NetgenError),
    #[error(transparent)]
    Network(#[from] crate::network::NetworkError),
    #[error(transparent)]
    Demand(#[from] crate::demand::DemandError),
    #[error("SUMO failed at t = {time} s: {source}")]
    Sim { time: f64, source: SimError },
    #[error("at t = {time} s: {source}")]
    Traffic { time: f64, source: TrafficError },
    #[error("expected {expected} decisions (one per intersection), got {got}")]
    Decisions { expected: usize, got: usize },
}

/// Everything that stays the same across episodes: the network, its phases, SUMO's location.
pub struct World {
    pub config: ActorConfig,
    pub install: SumoInstall,
    pub network: Arc<Network>,
    pub phases: Vec<PhaseTable>,
}

impl World {
    /// This world with its configuration changed by `change` (SUMO options, timeouts), sharing
    /// the network, phases and installation: no netconvert, nothing read again.
    pub fn with_config(&self, change: impl FnOnce(&mut ActorConfig)) -> Arc<Self> {
        let mut config = self.config.clone();
        change(&mut config);
        Arc::new(World {
            config,
            install: self.install.clone(),
            network: self.network.clone(),
            phases: self.phases.clone(),
        })
    }

    /// Finds SUMO, generates (or reuses) the network and reads it back.
    pub fn build(config: ActorConfig) -> Result<Arc<Self>, EnvError> {
        config.validate()?;
        let install = SumoInstall::locate(config.sumo.home.as_deref())?;
        let grid = Grid::from_config(&config.network).map_err(crate::config::ConfigError::from)?;
        let net_file = netgen::build_network(&grid, &config.network, &install)?;
        let network = Arc::new(Network::load(&net_file, grid)?);
        let phases = network.intersections.iter().map(PhaseTable::new).collect();
        Ok(Arc::new(Self { config, install, network, phases }))
    }

    pub fn intersections(&self) -> usize {
        self.network.intersections.len()
    }

    /// Features of one intersection's observation (79, or 86 with the one-hot own phase).
    pub fn observation_dim(&self) -> usize {
        self.config.observation.dim()
    }

    /// Actions of the learned policy (8 phases, or 9 with the keep action).
    pub fn action_count(&self) -> usize {
        self.config.signal.actions.count()
    }

    /// The grid's baseline demand (400 veh/h per origin).
    pub fn baseline_demand(&self) -> OdMatrix {
        OdMatrix::baseline(&self.network.grid)
    }
}

/// What one step produced.
#[derive(Debug, Clone, Default)]
pub struct StepOutput {
    /// Row-major intersections × [`World::observation_dim`].
    pub observations: Vec<f32>,
    /// Local reward of each intersection.
    pub rewards: Vec<f32>,
    /// Σ of the local rewards: the team reward every agent's sample carries.
    pub team_reward: f32,
    /// The reward each agent trains on under `reward.sharing` (local or neighbourhood); empty
    /// under the paper's team reward.
    pub agent_rewards: Vec<f32>,
    /// Whether each intersection's decision in this step was applied.
    pub applied: Vec<bool>,
    /// Whether each intersection's next decision will be applied: the decision mask.
    pub can_act: Vec<bool>,
    pub metrics: StepMetrics,
}

pub struct Environment {
    world: Arc<World>,
    sim: Box<dyn Simulation>,
    signals: Vec<Signal>,
    shown: Vec<String>,
    demand: DemandGenerator,
    traffic: Traffic,
    arrivals: Vec<Arrival>,
    routes: Vec<Arc<[usize]>>,
    output: StepOutput,
    time: f64,
    totals: (u64, u64, u64),
    /// Wall time spent inside the backend's `step` (SUMO plus the round trip).
    backend_wall: std::time::Duration,
    /// Turn ratios of the current demand, when observations carry the phases' pressures.
    turn_ratios: Option<Vec<[f64; 4]>>,
}

impl Environment {
    /// Starts SUMO with the configured backend, `seed` and the demand `matrix`.
    pub fn start(world: Arc<World>, matrix: OdMatrix, seed: u64) -> Result<Self, EnvError> {
        let backend = world.config.sumo.backend;
        Self::start_with(world, backend, matrix, seed)
    }

    /// Starts SUMO with the given backend.
    pub fn start_with(world: Arc<World>, backend: Backend, matrix: OdMatrix, seed: u64) -> Result<Self, EnvError> {
        matrix.validate(&world.network.grid)?;
        let (install, net, config) = (&world.install, &world.network.net_file, &world.config.sumo);
        let sim: Result<Box<dyn Simulation>, SimError> = match backend {
            Backend::Libsumo => LibsumoSimulation::start(install, net, seed, config).map(|s| Box::new(s) as _),
            Backend::Auto if crate::libsumo::available() => {
                LibsumoSimulation::start(install, net, seed, config).map(|s| Box::new(s) as _)
            }
            Backend::Auto | Backend::Traci => {
                TraciSimulation::start(install, net, seed, config).map(|s| Box::new(s) as _)
            }
        };
        let sim = sim.map_err(|source| EnvError::Sim { time: 0.0, source })?;
        Self::with_simulation(world, sim, matrix, seed)
    }

    /// Uses an already started backend.
    pub fn with_simulation(
        world: Arc<World>,
        sim: Box<dyn Simulation>,
        matrix: OdMatrix,
        seed: u64,
    ) -> Result<Self, EnvError> {
        matrix.validate(&world.network.grid)?;
        let n = world.intersections();
        let signals: Vec<Signal> = world
            .phases
            .iter()
            .map(|t| Signal::new(t.clone(), world.config.signal.clone(), Phase::NorthSouthStraightRight))
            .collect();
        let demand = DemandGenerator::new(Routes::new(&world.network), matrix, seed);
        let traffic = Traffic::new(world.network.clone(), world.config.observation.halting_speed_mps);
        let turn_ratios =
            world.config.observation.pressure_features.then(|| crate::controller::turn_ratios(&world.network, &demand));
        let mut env = Self {
            sim,
            signals,
            shown: vec![String::new(); n],
            demand,
            traffic,
            arrivals: Vec::new(),
            routes: Vec::new(),
            output: StepOutput {
                observations: vec![0.0; n * world.observation_dim()],
                rewards: vec![0.0; n],
                applied: vec![false; n],
                can_act: vec![true; n],
                ..Default::default()
            },
            world,
            time: 0.0,
            totals: (0, 0, 0),
            backend_wall: std::time::Duration::ZERO,
            turn_ratios,
        };
        env.refresh_observation(0);
        Ok(env)
    }

    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The latest observations, rewards and mask (after `start`, those of t = 0).
    pub fn output(&self) -> &StepOutput {
        &self.output
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    /// Wall time spent so far inside the backend's step: SUMO's own work plus the exchange.
    pub fn backend_wall(&self) -> std::time::Duration {
        self.backend_wall
    }

    /// Process id of the SUMO child, if the backend runs SUMO as a process.
    pub fn backend_pid(&self) -> Option<u32> {
        self.sim.pid()
    }

    /// The backend's description (kind and SUMO version).
    pub fn backend(&self) -> String {
        self.sim.describe()
    }

    pub fn signals(&self) -> &[Signal] {
        &self.signals
    }

    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    pub fn demand(&self) -> &DemandGenerator {
        &self.demand
    }

    /// Applies a new OD matrix from the next second on, without restarting SUMO.
    pub fn set_demand(&mut self, matrix: OdMatrix) -> Result<(), EnvError> {
        matrix.validate(&self.world.network.grid)?;
        self.demand.set_matrix(matrix);
        if self.turn_ratios.is_some() {
            self.turn_ratios = Some(crate::controller::turn_ratios(&self.world.network, &self.demand));
        }
        Ok(())
    }

    /// The signal state SUMO shows now at intersection `j` (a check; costs a round trip).
    pub fn shown_signal_state(&mut self, j: usize) -> Result<String, EnvError> {
        let id = &self.world.network.intersections[j].id;
        self.sim.signal_state(id).map_err(|source| EnvError::Sim { time: self.time, source })
    }

    /// One simulated second; see the module documentation.
    pub fn step(&mut self, decisions: &[Option<Phase>]) -> Result<&StepOutput, EnvError> {
        let n = self.signals.len();
        if decisions.len() != n {
            return Err(EnvError::Decisions { expected: n, got: decisions.len() });
        }
        let time = self.time;
        let sim_err = |source| EnvError::Sim { time, source };
        for (j, decision) in decisions.iter().enumerate() {
            self.output.applied[j] = match decision {
                Some(phase) => self.signals[j].decide(*phase),
                None => self.signals[j].can_act(),
            };
            let state = self.signals[j].state();
            if state != self.shown[j] {
                self.sim.set_signal_state(&self.world.network.intersections[j].id, &state).map_err(sim_err)?;
                self.shown[j] = state;
            }
        }
        self.demand.arrivals(1.0, &mut self.arrivals);
        let network = self.world.network.clone();
        for a in &self.arrivals {
            if a.new_route {
                let edges = self.demand.route_edges(a.route);
                let ids: Vec<&str> = edges.iter().map(|&e| network.edges[e].id.as_str()).collect();
                self.sim.add_route(&format!("r{}", a.route), &ids).map_err(sim_err)?;
                self.routes.push(Arc::from(edges));
            }
            self.traffic.register(a.vehicle, a.origin, a.destination, self.routes[a.route].clone());
            self.sim.add_vehicle(&format!("v{}", a.vehicle), &format!("r{}", a.route)).map_err(sim_err)?;
        }
        self.traffic.begin_step();
        let started = std::time::Instant::now();
        let counts = self.sim.step(&mut self.traffic).map_err(sim_err)?;
        self.backend_wall += started.elapsed();
        self.traffic.end_step().map_err(|source| EnvError::Traffic { time, source })?;
        for s in &mut self.signals {
            s.advance();
        }
        self.time = counts.time;
        self.totals.0 += counts.departed as u64;
        self.totals.1 += counts.arrived as u64;
        self.totals.2 += counts.teleports as u64;
        self.refresh_observation(counts.pending);
        let totals = self.traffic.totals();
        let m = &mut self.output.metrics;
        m.time = counts.time;
        m.queue = totals.halting;
        m.running = totals.running;
        m.mean_speed = (totals.running > 0).then(|| totals.speed_sum / totals.running as f64);
        m.waiting_s = totals.halting as f64;
        (m.inserted, m.arrived, m.teleports) = self.totals;
        m.collisions += u64::from(counts.colliding.div_ceil(2));
        m.pending = counts.pending;
        let trips = self.traffic.trips();
        (m.trips, m.travel_time_s) = (trips.trips, trips.travel_time_s);
        observation::context(&network, &self.traffic, network_speed(&self.world), &mut m.intersections);
        Ok(&self.output)
    }

    /// The observations, rewards and decision mask after a step that leaves `pending` vehicles
    /// waiting to enter.
    fn refresh_observation(&mut self, pending: u32) {
        let w = &self.world;
        observation::observe(
            &w.network,
            &self.traffic,
            &self.signals,
            &w.config.observation,
            &w.config.reward,
            network_speed(w),
            &mut self.output.observations,
            &mut self.output.rewards,
        );
        let out = &mut self.output;
        observation::share_rewards(&w.network, &w.config.reward, pending, &mut out.rewards, &mut out.agent_rewards);
        out.team_reward = out.rewards.iter().sum();
        if let Some(ratios) = &self.turn_ratios {
            let (dim, base) = (w.config.observation.dim(), w.config.observation.base_dim());
            let saturation = w.config.controllers.max_pressure.saturation_flow_vphpl;
            let scale = saturation * w.config.observation.pressure_scale_vehicles;
            for j in 0..self.signals.len() {
                let pressures = crate::controller::phase_pressures(&w.network, &self.traffic, ratios, saturation, j);
                let reference = match w.config.observation.pressure_reference {
                    PressureReference::Zero => 0.0,
                    PressureReference::Max => pressures.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                };
                for (slot, p) in self.output.observations[j * dim + base..(j + 1) * dim].iter_mut().zip(pressures) {
                    *slot = ((p - reference) / scale).tanh() as f32;
                }
            }
        }
        for (mask, s) in self.output.can_act.iter_mut().zip(&self.signals) {
            *mask = s.can_act();
        }
    }

    /// Ends the simulation cleanly.
    pub fn close(self) -> Result<(), EnvError> {
        let time = self.time;
        self.sim.close().map_err(|source| EnvError::Sim { time, source })
    }
}

fn network_speed(world: &World) -> f64 {
    world.config.network.speed_limit_mps
}
