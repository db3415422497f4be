//! `actor describe` and `actor network describe`: the scenario as the learner's `Describe` RPC
//! reports it ([`plumbing::describe`]): each light's movements in the observation's order and
//! its phases with their action index, the net's phase index and the state string.

use crate::config::ObservationConfig;
use crate::env::World;
use crate::grid::Side;
use crate::netenv::NetWorld;
use crate::signal::{PHASE_COUNT, Phase};
use plumbing::describe::{LightDescription, PhaseDescription, ScenarioDescription};

/// The grid's traffic features per movement, in the observation's order.
const MOVEMENT_FEATURES: [&str; 8] = [
    "movement_id",
    "closest_distance",
    "closest_speed",
    "second_distance",
    "second_speed",
    "density",
    "mean_speed",
    "queue",
];
/// The grid's two aggregated movements per approach.
const GRID_MOVEMENTS: [&str; 2] = ["SR", "LT"];

/// The names of the grid's observation features under `observation`, in order (79 for the
/// paper's, 86 with the one-hot own phase, 8 more with the pressure features).
pub fn grid_feature_names(observation: &ObservationConfig) -> Vec<String> {
    let mut names = Vec::with_capacity(observation.dim());
    for side in Side::ALL {
        for movement in GRID_MOVEMENTS {
            names.extend(MOVEMENT_FEATURES.iter().map(|f| format!("{}.{movement}.{f}", side.letter())));
        }
    }
    names.push("own.since_change".into());
    match observation.phase_encoding {
        crate::config::PhaseEncoding::Ordinal => names.push("own.phase".into()),
        crate::config::PhaseEncoding::OneHot => names.extend(Phase::ALL.iter().map(|p| format!("own.is_{}", p.name()))),
    }
    names.push("own.clearance".into());
    for side in Side::ALL {
        names.extend(["since_change", "phase", "clearance"].iter().map(|f| format!("{}_neighbour.{f}", side.letter())));
    }
    if observation.pressure_features {
        names.extend(Phase::ALL.iter().map(|p| format!("pressure.{}", p.name())));
    }
    names
}

/// The grid's description: nine intersections, their eight phases (and the keep action).
pub fn grid(world: &World) -> ScenarioDescription {
    let keep = world.action_count() > PHASE_COUNT;
    let lights = world
        .network
        .intersections
        .iter()
        .zip(&world.phases)
        .map(|(j, table)| {
            let mut phases: Vec<PhaseDescription> = Phase::ALL
                .iter()
                .map(|&p| PhaseDescription {
                    action: p.index() as u32,
                    net_phase_index: None,
                    state: table.green_state(p),
                    name: p.name().to_owned(),
                    serves: Vec::new(),
                })
                .collect();
            if keep {
                phases.push(PhaseDescription {
                    action: PHASE_COUNT as u32,
                    net_phase_index: None,
                    state: String::new(),
                    name: "keep".into(),
                    serves: Vec::new(),
                });
            }
            LightDescription {
                id: j.id.clone(),
                movements: Side::ALL
                    .iter()
                    .flat_map(|s| GRID_MOVEMENTS.iter().map(move |m| format!("{}.{m}", s.letter())))
                    .collect(),
                phases,
            }
        })
        .collect();
    ScenarioDescription { name: "grid".into(), feature_names: grid_feature_names(&world.config.observation), lights }
}

/// A scenario from files: per controlled light its movements (`from_lane>to_lane`) and its green
/// phases with the net's phase indices.
pub fn network(world: &NetWorld) -> ScenarioDescription {
    let net = &world.scenario.net;
    let lights = world
        .lights
        .iter()
        .enumerate()
        .map(|(j, light)| LightDescription {
            id: light.id.clone(),
            movements: light
                .movements
                .iter()
                .map(|m| format!("{}>{}", net.lanes[m.from_lane].id, net.lanes[m.to_lane].id))
                .collect(),
            phases: world.scenario.green_phases[j]
                .iter()
                .enumerate()
                .map(|(action, &index)| PhaseDescription {
                    action: action as u32,
                    net_phase_index: Some(index as u32),
                    state: light.table.green_state(action),
                    name: format!("phase {index}"),
                    serves: light.serves[action]
                        .iter()
                        .enumerate()
                        .filter(|(_, served)| **served)
                        .map(|(m, _)| m as u32)
                        .collect(),
                })
                .collect(),
        })
        .collect();
    ScenarioDescription { name: world.name.clone(), feature_names: Vec::new(), lights }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_names_every_feature_of_every_observation_option_once() {
        for one_hot in [false, true] {
            for pressure in [false, true] {
                let observation = ObservationConfig {
                    phase_encoding: if one_hot {
                        crate::config::PhaseEncoding::OneHot
                    } else {
                        crate::config::PhaseEncoding::Ordinal
                    },
                    pressure_features: pressure,
                    ..ObservationConfig::default()
                };
                let names = grid_feature_names(&observation);
                assert_eq!(names.len(), observation.dim(), "one-hot {one_hot}, pressure {pressure}");
                let unique: std::collections::HashSet<_> = names.iter().collect();
                assert_eq!(unique.len(), names.len());
            }
        }
        assert_eq!(grid_feature_names(&ObservationConfig::default())[7], "N.SR.queue");
    }
}
