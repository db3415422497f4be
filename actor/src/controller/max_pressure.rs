use super::Controller;
use crate::config::MaxPressureConfig;
use crate::demand::DemandGenerator;
use crate::env::Environment;
use crate::grid::Turn;
use crate::network::{EdgeKind, Network};
use crate::signal::{PHASE_COUNT, Phase};
use crate::traffic::Traffic;

/// Max-pressure control (P. Varaiya, "Max pressure control of a network of signalized
/// intersections", Transportation Research Part C 36, 2013, 177–195).
///
/// For a movement from incoming edge l to outgoing edge m, its weight is
///     w(l, m) = x(l, m) − Σ_p r(m, p) · x(m, p),
/// where x(l, m) is the number of vehicles on l that will turn onto m (known exactly from each
/// vehicle's route) and r(m, p) are the turning ratios on m from the demand (no downstream term
/// when m leaves the grid). A phase's pressure is Σ c(l, m) · w(l, m) over the movements it
/// serves, with c the saturation flow (lanes serving the movement × saturation flow per lane).
/// Every second, each intersection whose current green has lasted `signal.min_green_s` (the one
/// minimum green of every controller) picks the phase of largest pressure (ties keep the current
/// phase).
pub struct MaxPressure {
    config: MaxPressureConfig,
    /// ratios[e][k]: share of edge e's traffic that takes e.next[k].
    ratios: Vec<[f64; 4]>,
}

impl MaxPressure {
    pub fn new(env: &Environment) -> Self {
        let world = env.world();
        Self {
            config: world.config.controllers.max_pressure.clone(),
            ratios: turn_ratios(&world.network, env.demand()),
        }
    }
}

/// `ratios[e][k]`: the share of edge e's traffic that takes `e.next[k]`, from the demand's turn
/// flows (even shares where the demand sends nothing).
pub fn turn_ratios(network: &Network, demand: &DemandGenerator) -> Vec<[f64; 4]> {
    let flows = demand.routes().turn_flows(demand.matrix());
    network
        .edges
        .iter()
        .enumerate()
        .map(|(e, edge)| {
            let mut r = [0.0; 4];
            for (k, &(_, to)) in edge.next.iter().enumerate() {
                r[k] = flows.get(&(e, to)).copied().unwrap_or(0.0);
            }
            let total: f64 = r.iter().sum();
            if total > 0.0 {
                r.iter_mut().for_each(|x| *x /= total);
            } else if !edge.next.is_empty() {
                r = [1.0 / edge.next.len() as f64; 4];
            }
            r
        })
        .collect()
}

/// Lanes serving each turn (see `netgen::LANE_CONNECTIONS`).
fn lanes_for(turn: Turn) -> f64 {
    match turn {
        Turn::Straight | Turn::Left => 2.0,
        Turn::Right | Turn::UTurn => 1.0,
    }
}

/// The pressure of every phase at intersection `j` (see [`MaxPressure`]), in veh/h of
/// saturation flow × vehicles.
pub fn phase_pressures(
    network: &Network,
    traffic: &Traffic,
    ratios: &[[f64; 4]],
    saturation_flow_vphpl: f64,
    j: usize,
) -> [f64; PHASE_COUNT] {
    let intersection = &network.intersections[j];
    let mut pressures = [0.0; PHASE_COUNT];
    for (slot, phase) in pressures.iter_mut().zip(Phase::ALL) {
        let mut pressure = 0.0;
        for &l in &intersection.incoming {
            let edge = &network.edges[l];
            let Some((_, side)) = edge.downstream else {
                continue;
            };
            let queued = traffic.turns(l);
            for (k, &(turn, m)) in edge.next.iter().enumerate() {
                if !phase.serves(side, turn) {
                    continue;
                }
                let downstream = match network.edges[m].kind {
                    EdgeKind::Outbound(_) => 0.0,
                    _ => {
                        let x = traffic.turns(m);
                        (0..network.edges[m].next.len()).map(|p| ratios[m][p] * x[p] as f64).sum()
                    }
                };
                let weight = queued[k] as f64 - downstream;
                pressure += lanes_for(turn) * saturation_flow_vphpl * weight;
            }
        }
        *slot = pressure;
    }
    pressures
}

impl Controller for MaxPressure {
    fn decide(&mut self, env: &Environment, decisions: &mut [Option<Phase>]) {
        let network = &env.world().network;
        for (j, decision) in decisions.iter_mut().enumerate().take(network.intersections.len()) {
            let signal = &env.signals()[j];
            *decision = None;
            if !signal.can_act() {
                continue;
            }
            let pressures = phase_pressures(network, env.traffic(), &self.ratios, self.config.saturation_flow_vphpl, j);
            let current = signal.phase();
            let mut best = (f64::NEG_INFINITY, current);
            for (phase, &pressure) in Phase::ALL.iter().zip(&pressures) {
                if pressure > best.0 || (pressure == best.0 && *phase == current) {
                    best = (pressure, *phase);
                }
            }
            *decision = Some(best.1);
        }
    }
}
