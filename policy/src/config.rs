//! The shared network's configuration: sizes, the critic's input and initialisation, one field
//! each. A plain serde type read from and written to TOML (and embedded in policy snapshots);
//! [`ModelConfig::validate`] checks ranges once, so the rest of the code can rely on them.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// What the critic (value network) sees. The actor always sees only the local observation (CTDE).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CriticInput {
    /// Centralised critic: the agent's own observation concatenated with the mean of all agents'
    /// observations at the same step of the same environment, `[o_i ‖ mean_j o_j]`.
    Centralized,
    /// Local critic: the agent's own observation only, like the actor.
    Local,
    /// Joint critic: the agent's own observation followed by every agent's observation in agent
    /// order, `[o_i ‖ o_1 ‖ … ‖ o_N]`, for a fixed number of agents N (`joint_agents`).
    Joint,
}

impl CriticInput {
    /// The name used in TOML and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Centralized => "centralized",
            Self::Local => "local",
            Self::Joint => "joint",
        }
    }
}

/// Which network the actor is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// An MLP over a fixed observation (the grid's 79 features): parameters depend on
    /// `obs_dim` and `action_count`.
    #[default]
    Mlp,
    /// Phase competition over movement embeddings (after FRAP and MPLight), on the padded
    /// per-movement layout of [`crate::layout`]: every movement is embedded by one shared layer,
    /// a phase's score is one shared MLP of the sum of its served movements' embeddings and its
    /// own features, and padded phases are masked. No parameter depends on a light's movement or
    /// phase count, so one checkpoint acts on lights of any shape.
    PhaseCompetition,
}

/// Sizes and initialisation of the shared actor–critic network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Length of one agent's local observation vector (79 for the traffic grid).
    pub obs_dim: usize,
    /// Number of discrete actions (8 signal phases for the traffic grid).
    pub action_count: usize,
    /// Widths of the actor's hidden layers (tanh after each).
    pub actor_hidden: Vec<usize>,
    /// Widths of the critic's hidden layers (tanh after each).
    pub critic_hidden: Vec<usize>,
    /// What the critic sees: `centralized` (own ‖ mean of all agents) or `local` (own only).
    pub critic: CriticInput,
    /// Agents per environment the joint critic is built for (read only when `critic = "joint"`).
    pub joint_agents: usize,
    /// Gain of the orthogonal initialisation of hidden layers (CleanRL: √2).
    pub hidden_init_gain: f64,
    /// Gain of the orthogonal initialisation of the actor's output layer (CleanRL: 0.01).
    pub actor_output_init_gain: f64,
    /// Gain of the orthogonal initialisation of the critic's output layer (CleanRL: 1.0).
    pub critic_output_init_gain: f64,
    /// Initial probability of the last action, set through its output bias (the other actions
    /// share the rest evenly). With the actor's keep/switch encoding the last action is "keep the
    /// current phase", so a new policy holds its green instead of switching 7 times in 8. None:
    /// every output bias is zero (a uniform initial policy, CleanRL's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_last_action_prob: Option<f64>,
    /// The actor's network (`mlp`, the default, or `phase-competition`).
    #[serde(default, skip_serializing_if = "is_mlp")]
    pub architecture: Architecture,
    /// With `phase-competition`: movements per light in the padded layout (`obs_dim` and
    /// `action_count` then follow from it and `action_count`, the padded phase count).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub movements: usize,
    /// With `phase-competition`: width of a movement's embedding.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub embedding: usize,
}

fn is_mlp(architecture: &Architecture) -> bool {
    *architecture == Architecture::Mlp
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            obs_dim: 79,
            action_count: 8,
            actor_hidden: vec![64, 64],
            critic_hidden: vec![64, 64],
            critic: CriticInput::Centralized,
            joint_agents: 9,
            hidden_init_gain: std::f64::consts::SQRT_2,
            actor_output_init_gain: 0.01,
            critic_output_init_gain: 1.0,
            initial_last_action_prob: None,
            architecture: Architecture::Mlp,
            movements: 0,
            embedding: 0,
        }
    }
}

impl ModelConfig {
    /// A phase-competition model for lights of up to `movements` movements and `phases` phases
    /// (the other fields as the default's: hidden widths 64, 64; centralised critic).
    pub fn phase_competition(movements: usize, phases: usize) -> Self {
        let layout = crate::layout::Layout { movements, phases };
        Self {
            architecture: Architecture::PhaseCompetition,
            obs_dim: layout.obs_dim(),
            action_count: phases,
            movements,
            embedding: 32,
            ..Self::default()
        }
    }

    /// The padded layout a phase-competition model reads (none for an MLP).
    pub fn layout(&self) -> Option<crate::layout::Layout> {
        (self.architecture == Architecture::PhaseCompetition)
            .then_some(crate::layout::Layout { movements: self.movements, phases: self.action_count })
    }

    /// Width of the critic's input for this configuration.
    pub fn critic_input_dim(&self) -> usize {
        match self.critic {
            CriticInput::Centralized => 2 * self.obs_dim,
            CriticInput::Local => self.obs_dim,
            CriticInput::Joint => (1 + self.joint_agents) * self.obs_dim,
        }
    }

    /// Whether the critic can be fed environments of `agents` agents (only the joint critic
    /// needs a fixed count).
    pub fn accepts_agents(&self, agents: usize) -> bool {
        self.critic != CriticInput::Joint || agents == self.joint_agents
    }

    /// Checks that every size is usable.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.obs_dim == 0 {
            return Err(invalid("model.obs_dim", "must be positive"));
        }
        if self.action_count < 2 {
            return Err(invalid("model.action_count", "must be at least 2"));
        }
        if self.actor_hidden.contains(&0) {
            return Err(invalid("model.actor_hidden", "layer widths must be positive"));
        }
        if self.critic_hidden.contains(&0) {
            return Err(invalid("model.critic_hidden", "layer widths must be positive"));
        }
        if self.critic == CriticInput::Joint && self.joint_agents == 0 {
            return Err(invalid("model.joint_agents", "must be positive for the joint critic"));
        }
        for (field, gain) in [
            ("model.hidden_init_gain", self.hidden_init_gain),
            ("model.actor_output_init_gain", self.actor_output_init_gain),
            ("model.critic_output_init_gain", self.critic_output_init_gain),
        ] {
            if !(gain.is_finite() && gain > 0.0) {
                return Err(invalid(field, "must be a positive finite number"));
            }
        }
        if let Some(p) = self.initial_last_action_prob
            && !(p > 0.0 && p < 1.0)
        {
            return Err(invalid("model.initial_last_action_prob", "must be in (0, 1)"));
        }
        if let Some(layout) = self.layout() {
            if self.movements == 0 {
                return Err(invalid("model.movements", "must be positive for the phase-competition policy"));
            }
            if self.embedding == 0 {
                return Err(invalid("model.embedding", "must be positive for the phase-competition policy"));
            }
            if self.obs_dim != layout.obs_dim() {
                return Err(ConfigError::invalid(
                    "model.obs_dim",
                    format!(
                        "is {}, but {} movements and {} phases lay out {} features",
                        self.obs_dim,
                        self.movements,
                        self.action_count,
                        layout.obs_dim()
                    ),
                ));
            }
            if self.critic == CriticInput::Joint {
                return Err(invalid("model.critic", "the phase-competition policy has a local or centralized critic"));
            }
            if self.initial_last_action_prob.is_some() {
                return Err(invalid(
                    "model.initial_last_action_prob",
                    "the phase-competition policy has no keep action to bias",
                ));
            }
        }
        Ok(())
    }

    /// The output bias of the last action that gives it probability `p` under otherwise zero
    /// logits: `e^b / (e^b + K − 1) = p`.
    pub fn last_action_bias(&self) -> Option<f32> {
        self.initial_last_action_prob.map(|p| (p * (self.action_count - 1) as f64 / (1.0 - p)).ln() as f32)
    }
}

/// A [`ConfigError::Invalid`] for `field`.
pub fn invalid(field: &'static str, reason: &str) -> ConfigError {
    ConfigError::Invalid { field, reason: reason.to_owned() }
}
