use super::{Controller, FixedTime};
use crate::config::{PlanEntry, SignalConfig, WebsterConfig};
use crate::demand::OdMatrix;
use crate::demand::Routes;
use crate::env::Environment;
use crate::grid::{Side, Turn};
use crate::network::Network;
use crate::signal::Phase;

/// Webster's fixed plan at each intersection, from the demand's expected turning flows.
///
/// Four phases in a cycle: NS straight/right, NS left, EW straight/right, EW left. For each
/// phase the critical flow ratio y is the largest of flow ÷ saturation flow over its lane
/// groups (two lanes each: SR on lanes 0–1, LT on lanes 2–3). With Y = Σ y and the lost time
/// L = 4 × (clearance + start-up lost time), Webster's optimum cycle is C₀ = (1.5 L + 5) / (1 − Y), clamped to the
/// configured range (the maximum when Y ≥ 0.95), and the effective green C₀ − L is split in
/// proportion to y, each green at least `signal.min_green_s` (Webster 1958, Road Research Technical Paper 39).
pub struct Webster {
    inner: FixedTime,
}

impl Webster {
    pub fn new(env: &Environment) -> Self {
        let world = env.world();
        let config = &world.config;
        let plans = webster_plan(
            &world.network,
            env.demand().routes(),
            env.demand().matrix(),
            &config.controllers.webster,
            &config.signal,
        );
        Self { inner: FixedTime::new(plans) }
    }

    pub fn plans(&self) -> &[Vec<PlanEntry>] {
        self.inner.plans()
    }
}

impl Controller for Webster {
    fn decide(&mut self, env: &Environment, decisions: &mut [Option<Phase>]) {
        self.inner.decide(env, decisions)
    }
}

/// The per-intersection plans Webster's method gives for `matrix`.
pub fn webster_plan(
    network: &Network,
    routes: &Routes,
    matrix: &OdMatrix,
    webster: &WebsterConfig,
    signal: &SignalConfig,
) -> Vec<Vec<PlanEntry>> {
    let flows = routes.turn_flows(matrix);
    let phases =
        [Phase::NorthSouthStraightRight, Phase::NorthSouthLeft, Phase::EastWestStraightRight, Phase::EastWestLeft];
    let clearance = (signal.yellow_s + signal.all_red_s) as f64;
    let lost = phases.len() as f64 * (clearance + webster.startup_lost_s);
    let min_green = signal.min_green_s;
    network
        .intersections
        .iter()
        .map(|j| {
            let group_flow = |side: Side, left: bool| -> f64 {
                let edge = &network.edges[j.incoming[side as usize]];
                edge.next
                    .iter()
                    .filter(|(t, _)| matches!(t, Turn::Left | Turn::UTurn) == left)
                    .map(|&(_, to)| flows.get(&(j.incoming[side as usize], to)).copied().unwrap_or(0.0))
                    .sum()
            };
            let capacity = 2.0 * webster.saturation_flow_vphpl;
            let y: Vec<f64> = phases
                .iter()
                .map(|p| {
                    let sides: [Side; 2] = match p {
                        Phase::NorthSouthStraightRight | Phase::NorthSouthLeft => [Side::North, Side::South],
                        _ => [Side::East, Side::West],
                    };
                    let left = matches!(p, Phase::NorthSouthLeft | Phase::EastWestLeft);
                    sides.iter().map(|&s| group_flow(s, left) / capacity).fold(0.0, f64::max)
                })
                .collect();
            let total: f64 = y.iter().sum();
            let cycle = if total >= 0.95 {
                webster.max_cycle_s
            } else {
                ((1.5 * lost + 5.0) / (1.0 - total)).clamp(webster.min_cycle_s, webster.max_cycle_s)
            };
            phases
                .iter()
                .zip(&y)
                .map(|(p, &yi)| {
                    let share = if total > 0.0 { yi / total } else { 1.0 / phases.len() as f64 };
                    // Shown green = effective green + the start-up time it loses.
                    let effective = (cycle - lost) * share;
                    let green = (effective + webster.startup_lost_s).round() as u32;
                    PlanEntry { phase: p.index(), green_s: green.max(min_green) }
                })
                .collect()
        })
        .collect()
}
