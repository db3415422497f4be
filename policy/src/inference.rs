//! The inference path actors use: the shared network without autodiff, loaded from the versioned
//! bytes the learner publishes, acting for all agents of an environment step in one call.

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use burn::tensor::activation::log_softmax;

use crate::config::ModelConfig;
use crate::error::{PolicyError, SnapshotError};
use crate::model::{ActorCritic, critic_inputs};
use crate::rng::Rng;

/// Magic bytes at the start of [`PolicySnapshot::bytes`] (format version 1).
const SNAPSHOT_MAGIC: &[u8; 8] = b"PPOSNAP1";
/// Magic bytes at the start of an encoded snapshot (version and weights in one buffer).
const WIRE_MAGIC: &[u8; 8] = b"PPOWIRE1";

/// A policy as the learner publishes it.
///
/// `bytes` is self-describing: magic, the model config as JSON (length-prefixed, little-endian
/// u32), then the network's parameters as a burnpack record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicySnapshot {
    /// The learner's policy version the weights belong to.
    pub version: u64,
    /// Model config and weights, see the type's doc.
    pub bytes: Vec<u8>,
}

impl PolicySnapshot {
    /// One buffer holding the version and the bytes (magic, version as little-endian u64, bytes).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + self.bytes.len());
        out.extend_from_slice(WIRE_MAGIC);
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.bytes);
        out
    }

    /// Inverse of [`PolicySnapshot::encode`].
    pub fn decode(buffer: &[u8]) -> Result<Self, SnapshotError> {
        let rest = buffer.strip_prefix(WIRE_MAGIC.as_slice()).ok_or(SnapshotError::BadMagic)?;
        let (version, bytes) = rest.split_at_checked(8).ok_or(SnapshotError::Truncated("version"))?;
        let mut word = [0u8; 8];
        word.copy_from_slice(version);
        Ok(Self { version: u64::from_le_bytes(word), bytes: bytes.to_vec() })
    }
}

/// How actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ActionMode {
    /// Sample from π_θ(·|o) (training rollouts).
    Stochastic,
    /// The most probable action (evaluation).
    Deterministic,
}

/// The result of one inference call, one entry per agent.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Decisions {
    /// Chosen actions.
    pub actions: Vec<u32>,
    /// `log π(action | o)` of the chosen actions (the behaviour log-probs to send back).
    pub log_probs: Vec<f32>,
    /// Critic values.
    pub values: Vec<f32>,
}

/// The network for inference, with the version of the weights it holds.
#[derive(Debug, Clone)]
pub struct Policy {
    model: ActorCritic,
    config: ModelConfig,
    version: u64,
    device: Device,
}

impl Policy {
    /// Wraps a network that has no autodiff (for example `learner_model.valid()`).
    pub fn new(model: ActorCritic, config: ModelConfig, version: u64) -> Self {
        Self { model, config, version, device: Device::flex() }
    }

    /// Loads a policy from a snapshot the learner published.
    pub fn from_snapshot(snapshot: &PolicySnapshot) -> Result<Self, SnapshotError> {
        let rest = snapshot.bytes.strip_prefix(SNAPSHOT_MAGIC.as_slice()).ok_or(SnapshotError::BadMagic)?;
        let (len, rest) = rest.split_at_checked(4).ok_or(SnapshotError::Truncated("config length"))?;
        let mut word = [0u8; 4];
        word.copy_from_slice(len);
        let len = u32::from_le_bytes(word) as usize;
        let (config_json, weights) = rest.split_at_checked(len).ok_or(SnapshotError::Truncated("config"))?;
        let config: ModelConfig = serde_json::from_slice(config_json)?;
        config.validate()?;
        let device = Device::flex();
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(weights.to_vec()))?;
        // The initial weights are replaced by the record, so their RNG stream does not matter.
        let model = config.init(&device, &mut Rng::seed_from_u64(0)).try_load_record(record)?;
        Ok(Self { model, config, version: snapshot.version, device })
    }

    /// Serialises the policy (config and weights) as a snapshot.
    pub fn snapshot(&self) -> Result<PolicySnapshot, SnapshotError> {
        let config_json = serde_json::to_vec(&self.config)?;
        let weights = self.model.clone().into_record().into_bytes()?;
        let mut bytes = Vec::with_capacity(12 + config_json.len() + weights.len());
        bytes.extend_from_slice(SNAPSHOT_MAGIC);
        // Model configs are a few hundred bytes; u32 cannot overflow.
        bytes.extend_from_slice(&(config_json.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&config_json);
        bytes.extend_from_slice(&weights);
        Ok(PolicySnapshot { version: self.version, bytes })
    }

    /// The version of the weights.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The network.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// Acts for every agent of `observations`, `[groups, agents, obs_dim]` row-major (a group is
    /// one environment step; the centralised critic averages within a group).
    ///
    /// `rng` is only drawn from in [`ActionMode::Stochastic`].
    pub fn act(
        &self,
        observations: &[f32],
        agents: usize,
        mode: ActionMode,
        rng: &mut Rng,
    ) -> Result<Decisions, PolicyError> {
        let obs_dim = self.config.obs_dim;
        let actions = self.config.action_count;
        if agents == 0
            || !self.config.accepts_agents(agents)
            || observations.is_empty()
            || !observations.len().is_multiple_of(agents * obs_dim)
        {
            return Err(PolicyError::ObservationShape { actual: observations.len(), agents, obs_dim });
        }
        let rows = observations.len() / obs_dim;
        let critic_in = critic_inputs(self.config.critic, observations, agents, obs_dim);
        let obs = Tensor::<2>::from_data(TensorData::new(observations.to_vec(), [rows, obs_dim]), &self.device);
        let critic_in =
            Tensor::<2>::from_data(TensorData::new(critic_in, [rows, self.config.critic_input_dim()]), &self.device);
        let log_probs = log_softmax(self.model.logits(obs), 1); // [rows, A]
        let values = self.model.values(critic_in); // [rows]
        let read = |t: TensorData| t.try_into_vec::<f32>().map_err(|e| PolicyError::Tensor(format!("{e:?}")));
        let log_probs = read(log_probs.into_data())?;
        let values = read(values.into_data())?;

        let mut decisions =
            Decisions { actions: Vec::with_capacity(rows), log_probs: Vec::with_capacity(rows), values };
        let mut probs = vec![0.0f32; actions];
        for row in log_probs.chunks_exact(actions) {
            let action = match mode {
                ActionMode::Deterministic => argmax(row),
                ActionMode::Stochastic => {
                    for (p, &lp) in probs.iter_mut().zip(row) {
                        *p = lp.exp();
                    }
                    rng.categorical(&probs)
                }
            };
            decisions.actions.push(action as u32);
            decisions.log_probs.push(row[action]);
        }
        Ok(decisions)
    }
}

/// Index of the largest value (the first one on ties).
fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in row.iter().enumerate() {
        if x > row[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_round_trip_gives_identical_outputs() {
        let config = ModelConfig::default();
        let model = config.init(&Device::flex(), &mut Rng::seed_from_u64(11));
        let policy = Policy::new(model, config.clone(), 42);
        let wire = policy.snapshot().expect("snapshot").encode();
        let snapshot = PolicySnapshot::decode(&wire).expect("decode");
        assert_eq!(snapshot.version, 42);
        let loaded = Policy::from_snapshot(&snapshot).expect("load");
        let mut rng = Rng::seed_from_u64(3);
        let obs: Vec<f32> = (0..9 * config.obs_dim).map(|_| rng.normal() as f32).collect();
        let a = policy.act(&obs, 9, ActionMode::Deterministic, &mut rng).expect("act");
        let b = loaded.act(&obs, 9, ActionMode::Deterministic, &mut rng).expect("act");
        assert_eq!(a, b);
        assert_eq!(a.actions.len(), 9);
        let (mut r1, mut r2) = (Rng::seed_from_u64(5), Rng::seed_from_u64(5));
        let a = policy.act(&obs, 9, ActionMode::Stochastic, &mut r1).expect("act");
        let b = loaded.act(&obs, 9, ActionMode::Stochastic, &mut r2).expect("act");
        assert_eq!(a, b);
    }

    #[test]
    fn bad_snapshots_are_refused() {
        assert!(matches!(PolicySnapshot::decode(b"nonsense"), Err(SnapshotError::BadMagic)));
        let bad = PolicySnapshot { version: 1, bytes: b"PPOSNAP1\xff\xff".to_vec() };
        assert!(matches!(Policy::from_snapshot(&bad), Err(SnapshotError::Truncated(_))));
    }

    #[test]
    fn wrong_observation_sizes_are_refused() {
        let config = ModelConfig::default();
        let policy = Policy::new(config.init(&Device::flex(), &mut Rng::seed_from_u64(1)), config, 0);
        let err = policy.act(&[0.0; 10], 9, ActionMode::Deterministic, &mut Rng::seed_from_u64(0));
        assert!(matches!(err, Err(PolicyError::ObservationShape { .. })));
    }
}
