//! What the learner's `Describe` RPC says about a scenario: the lights, their movements in the
//! observation's order and their phases. The actor writes it (`actor describe`, `actor network
//! describe`) as JSON, the learner reads it (`--describe FILE`) and serves it beside its model's
//! own facts ([`to_wire`]).

use policy::config::{Architecture, ModelConfig};
use proto::v1;
use serde::{Deserialize, Serialize};

/// One scenario as its actors see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioDescription {
    /// The scenario's name.
    pub name: String,
    /// The observation's feature names, when the scenario fixes them (the grid's MLP); empty
    /// when the policy's layout does (phase competition).
    #[serde(default)]
    pub feature_names: Vec<String>,
    /// Its lights, in the order the actor acts for them.
    pub lights: Vec<LightDescription>,
}

/// One light.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightDescription {
    pub id: String,
    /// Its movements in the observation's order.
    pub movements: Vec<String>,
    /// Its phases by action index.
    pub phases: Vec<PhaseDescription>,
}

/// One action of a light.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseDescription {
    pub action: u32,
    /// The phase's index in the net's program; none for the grid's phases and the keep action.
    pub net_phase_index: Option<u32>,
    pub state: String,
    pub name: String,
    /// The movements (indices into the light's `movements`) the phase gives green: what the
    /// observation's `p<j>.serves.m<i>` flags hold. Empty for the grid (its layout is fixed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub serves: Vec<u32>,
}

/// Why a description file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DescribeError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: std::path::PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

impl ScenarioDescription {
    /// Reads a description the actor wrote.
    pub fn load(path: &std::path::Path) -> Result<Self, DescribeError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| DescribeError::Read { path: path.to_owned(), source })?;
        serde_json::from_str(&text).map_err(|source| DescribeError::Parse { path: path.to_owned(), source })
    }
}

/// The `Describe` reply for `model` at `version` with the described `scenarios`: a
/// phase-competition model names its own layout's features; an MLP takes the first described
/// scenario's names that match its length.
pub fn to_wire(model: &ModelConfig, version: u64, scenarios: &[ScenarioDescription]) -> v1::PolicyDescription {
    let feature_names = match model.layout() {
        Some(layout) => layout.feature_names(),
        None => scenarios
            .iter()
            .map(|s| &s.feature_names)
            .find(|names| names.len() == model.obs_dim)
            .cloned()
            .unwrap_or_default(),
    };
    v1::PolicyDescription {
        policy_version: version,
        architecture: match model.architecture {
            Architecture::Mlp => "mlp",
            Architecture::PhaseCompetition => "phase-competition",
        }
        .to_owned(),
        obs_dim: model.obs_dim as u32,
        action_count: model.action_count as u32,
        feature_names,
        movements: model.layout().map_or(0, |l| l.movements as u32),
        scenarios: scenarios
            .iter()
            .map(|s| v1::ScenarioDescription {
                name: s.name.clone(),
                lights: s
                    .lights
                    .iter()
                    .map(|l| v1::LightDescription {
                        id: l.id.clone(),
                        movements: l.movements.clone(),
                        phases: l
                            .phases
                            .iter()
                            .map(|p| v1::PhaseDescription {
                                action: p.action,
                                net_phase_index: p.net_phase_index.map_or(-1, |i| i as i32),
                                state: p.state.clone(),
                                name: p.name.clone(),
                                serves: p.serves.clone(),
                            })
                            .collect(),
                    })
                    .collect(),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_phase_competition_model_names_its_layout_and_an_mlp_takes_the_scenarios_names() {
        let scenario = ScenarioDescription {
            name: "tee".into(),
            feature_names: vec![],
            lights: vec![LightDescription {
                id: "C".into(),
                movements: vec!["in0_0>out1_0".into()],
                phases: vec![PhaseDescription {
                    action: 0,
                    net_phase_index: Some(2),
                    state: "GGr".into(),
                    name: "phase 2".into(),
                    serves: vec![0, 2],
                }],
            }],
        };
        let model = ModelConfig::phase_competition(3, 2);
        let reply = to_wire(&model, 7, std::slice::from_ref(&scenario));
        assert_eq!(reply.architecture, "phase-competition");
        assert_eq!(reply.feature_names.len(), model.obs_dim);
        assert_eq!(
            (reply.obs_dim, reply.action_count, reply.movements, reply.policy_version),
            (model.obs_dim as u32, 2, 3, 7)
        );
        assert_eq!(reply.scenarios[0].lights[0].phases[0].net_phase_index, 2);
        let text = serde_json::to_string(&scenario).expect("JSON");
        assert_eq!(serde_json::from_str::<ScenarioDescription>(&text).expect("back"), scenario);

        let grid = ScenarioDescription { name: "grid".into(), feature_names: vec!["f".into(); 79], lights: vec![] };
        let reply = to_wire(&ModelConfig::default(), 1, &[grid]);
        assert_eq!((reply.architecture.as_str(), reply.feature_names.len(), reply.movements), ("mlp", 79, 0));
        assert!(to_wire(&ModelConfig::default(), 1, &[]).feature_names.is_empty());
    }
}
