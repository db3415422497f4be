//! The rollout data the learner consumes: plain domain types, free of any transport.
//!
//! A [`Trajectory`] is a chunk of `T` consecutive steps of one environment with `N` agents
//! (intersections). Arrays are row-major: per-sample arrays are `[T, N]`, observations
//! `[T, N, obs_dim]`. Steps may span several episodes: `terminated[t]` / `truncated[t]` say that
//! the transition out of step `t` ended an episode, and the next step starts a new one.
//! A gRPC or shared-memory transport fills these structs; the learner never sees wire types.

use crate::config::ModelConfig;
use crate::error::BatchError;

/// The observations that follow a truncated step, needed to bootstrap its value.
#[derive(Debug, Clone, PartialEq)]
pub struct FinalObservation {
    /// Index of the truncated step within the trajectory.
    pub step: usize,
    /// The N agents' observations after the step, `[N, obs_dim]`.
    pub observations: Vec<f32>,
}

/// `T` steps of one environment with `N` agents.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    /// Agents per step, N (9 for the 3×3 grid).
    pub num_agents: usize,
    /// Length of one agent's observation.
    pub obs_dim: usize,
    /// `o_t^i`, `[T, N, obs_dim]`.
    pub observations: Vec<f32>,
    /// `a_t^i`, `[T, N]`.
    pub actions: Vec<u32>,
    /// An expert controller's action in the same state (max-pressure run alongside, for
    /// behaviour cloning), `[T, N]`; empty when no expert ran.
    pub expert_actions: Vec<u32>,
    /// The actions are the expert's (a demonstration), not sampled from the policy: the update
    /// clones them and leaves them out of the PPO surrogate.
    pub demonstration: bool,
    /// `log π_behaviour(a_t^i | o_t^i)`, recorded when the action was chosen, `[T, N]`.
    pub behaviour_log_probs: Vec<f32>,
    /// The behaviour critic's value of the step, `[T, N]`.
    pub values: Vec<f32>,
    /// Team reward `r_t = Σ_i r_t^i`, shared by every agent of the step, `[T]`.
    pub team_rewards: Vec<f32>,
    /// Each agent's own training reward `r_t^i` (local or neighbourhood sharing), `[T, N]`;
    /// empty when every agent trains on the team reward.
    pub agent_rewards: Vec<f32>,
    /// The episode reached a terminal state after step t (no bootstrap), `[T]`.
    pub terminated: Vec<bool>,
    /// The episode was cut off by a time limit after step t (bootstrap from the final
    /// observation), `[T]`. A step that is both terminated and truncated counts as terminated.
    pub truncated: Vec<bool>,
    /// The agent could choose its action (false during a clearance interval), `[T, N]`.
    pub can_act: Vec<bool>,
    /// Version of the policy that chose step t's actions, `[T]`.
    pub policy_versions: Vec<u64>,
    /// One entry per truncated step (in any order).
    pub final_observations: Vec<FinalObservation>,
    /// The N agents' observations after the last step, `[N, obs_dim]`; may be empty when the last
    /// step ended an episode.
    pub next_observations: Vec<f32>,
}

impl Trajectory {
    /// An empty trajectory for `num_agents` agents with `obs_dim`-long observations.
    pub fn new(num_agents: usize, obs_dim: usize) -> Self {
        Self { num_agents, obs_dim, ..Self::default() }
    }

    /// Number of steps T.
    pub fn len(&self) -> usize {
        self.team_rewards.len()
    }

    /// Whether the trajectory has no step.
    pub fn is_empty(&self) -> bool {
        self.team_rewards.is_empty()
    }

    /// Whether the last step ended an episode (then `next_observations` is not needed).
    pub fn ends_episode(&self) -> bool {
        match (self.terminated.last(), self.truncated.last()) {
            (Some(&term), Some(&trunc)) => term || trunc,
            _ => false,
        }
    }

    /// Checks every length and value the learner relies on.
    pub fn validate(&self, index: usize, model: &ModelConfig) -> Result<(), BatchError> {
        let (obs_dim, action_count) = (model.obs_dim, model.action_count);
        let steps = self.len();
        let n = self.num_agents;
        if self.obs_dim != obs_dim {
            return Err(BatchError::Shape {
                trajectory: index,
                what: format!("obs_dim {} differs from the model's {obs_dim}", self.obs_dim),
            });
        }
        if n == 0 {
            return Err(BatchError::Shape { trajectory: index, what: "num_agents is 0".to_owned() });
        }
        if !model.accepts_agents(n) {
            return Err(BatchError::Shape {
                trajectory: index,
                what: format!("{n} agents, but the joint critic is built for {}", model.joint_agents),
            });
        }
        let check = |field: &'static str, actual: usize, expected: usize| {
            if actual == expected {
                Ok(())
            } else {
                Err(BatchError::Length { trajectory: index, field, actual, expected })
            }
        };
        check("observations", self.observations.len(), steps * n * obs_dim)?;
        check("actions", self.actions.len(), steps * n)?;
        if !self.expert_actions.is_empty() || self.demonstration {
            check("expert_actions", self.expert_actions.len(), steps * n)?;
        }
        check("behaviour_log_probs", self.behaviour_log_probs.len(), steps * n)?;
        check("values", self.values.len(), steps * n)?;
        if !self.agent_rewards.is_empty() {
            check("agent_rewards", self.agent_rewards.len(), steps * n)?;
        }
        check("terminated", self.terminated.len(), steps)?;
        check("truncated", self.truncated.len(), steps)?;
        check("can_act", self.can_act.len(), steps * n)?;
        check("policy_versions", self.policy_versions.len(), steps)?;
        if !self.ends_episode() {
            check("next_observations", self.next_observations.len(), n * obs_dim)?;
        }
        for fin in &self.final_observations {
            check("final_observations[].observations", fin.observations.len(), n * obs_dim)?;
        }
        for t in 0..steps {
            if self.truncated[t] && !self.terminated[t] && !self.final_observations.iter().any(|f| f.step == t) {
                return Err(BatchError::MissingFinalObservation { trajectory: index, step: t });
            }
        }
        if let Some(&action) = self.actions.iter().chain(&self.expert_actions).find(|&&a| a as usize >= action_count) {
            return Err(BatchError::ActionOutOfRange { trajectory: index, action, action_count });
        }
        let finite = |field: &'static str, xs: &[f32]| {
            if xs.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(BatchError::NonFinite { trajectory: index, field })
            }
        };
        finite("observations", &self.observations)?;
        finite("behaviour_log_probs", &self.behaviour_log_probs)?;
        finite("values", &self.values)?;
        finite("team_rewards", &self.team_rewards)?;
        finite("agent_rewards", &self.agent_rewards)?;
        finite("next_observations", &self.next_observations)?;
        for fin in &self.final_observations {
            finite("final_observations[].observations", &fin.observations)?;
        }
        Ok(())
    }
}

/// The trajectories of one PPO update (the paper: 10 rollouts of 900 steps with 9 agents).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RolloutBatch {
    /// The chunks, possibly from different actors and policy versions.
    pub trajectories: Vec<Trajectory>,
}

impl RolloutBatch {
    /// Total number of (step, agent) samples.
    pub fn num_samples(&self) -> usize {
        self.trajectories.iter().map(|t| t.len() * t.num_agents).sum()
    }

    /// A 64-bit digest of everything the update reads, trajectory by trajectory in batch order:
    /// shapes, every array's length and bits (floats by their bit patterns), final observations.
    /// Equal batches have equal digests on every platform; it is no cryptographic hash.
    pub fn digest(&self) -> u64 {
        let mut h = Digest::new();
        h.word(self.trajectories.len() as u64);
        for t in &self.trajectories {
            h.word(t.num_agents as u64);
            h.word(t.obs_dim as u64);
            h.floats(&t.observations);
            h.words(t.actions.iter().map(|&a| u64::from(a)), t.actions.len());
            h.words(t.expert_actions.iter().map(|&a| u64::from(a)), t.expert_actions.len());
            h.word(u64::from(t.demonstration));
            h.floats(&t.behaviour_log_probs);
            h.floats(&t.values);
            h.floats(&t.team_rewards);
            h.floats(&t.agent_rewards);
            for flags in [&t.terminated, &t.truncated, &t.can_act] {
                h.words(flags.iter().map(|&b| u64::from(b)), flags.len());
            }
            h.words(t.policy_versions.iter().copied(), t.policy_versions.len());
            h.word(t.final_observations.len() as u64);
            for f in &t.final_observations {
                h.word(f.step as u64);
                h.floats(&f.observations);
            }
            h.floats(&t.next_observations);
        }
        h.finish()
    }
}

/// FNV-1a over 64-bit words with a final avalanche (SplitMix64's finalizer).
struct Digest(u64);

impl Digest {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }

    fn word(&mut self, w: u64) {
        self.0 = (self.0 ^ w).wrapping_mul(Self::PRIME);
    }

    /// The length, then the items.
    fn words(&mut self, items: impl Iterator<Item = u64>, len: usize) {
        self.word(len as u64);
        for w in items {
            self.word(w);
        }
    }

    fn floats(&mut self, xs: &[f32]) {
        self.word(xs.len() as u64);
        let mut pairs = xs.chunks_exact(2);
        for p in &mut pairs {
            self.word(u64::from(p[0].to_bits()) | (u64::from(p[1].to_bits()) << 32));
        }
        if let [x] = pairs.remainder() {
            self.word(u64::from(x.to_bits()));
        }
    }

    fn finish(self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

#[cfg(test)]
mod digest_tests {
    use super::*;

    #[test]
    fn the_digest_sees_every_bit_and_the_order() {
        let mut a = Trajectory::new(1, 2);
        a.observations = vec![0.5, 0.25];
        a.actions = vec![1];
        a.team_rewards = vec![-1.0];
        let mut b = a.clone();
        b.actions = vec![2];
        let ab = RolloutBatch { trajectories: vec![a.clone(), b.clone()] };
        assert_eq!(ab.digest(), ab.clone().digest());
        assert_ne!(ab.digest(), RolloutBatch { trajectories: vec![b.clone(), a.clone()] }.digest());
        let mut c = a.clone();
        c.observations[1] = f32::from_bits(0.25f32.to_bits() + 1);
        assert_ne!(RolloutBatch { trajectories: vec![a] }.digest(), RolloutBatch { trajectories: vec![c] }.digest());
    }
}
