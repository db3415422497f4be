//! Typed errors of the policy library: configs, trajectories, snapshots, checkpoints, inference.

use std::path::PathBuf;

use burn::store::RecordError;

/// A configuration value that cannot be used, or a configuration file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A field holds a value outside its valid range.
    #[error("config field `{field}` is invalid: {reason}")]
    Invalid {
        /// The field's name as written in the TOML file.
        field: &'static str,
        /// Why the value was refused.
        reason: String,
    },
    /// The file cannot be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML text does not parse into the config structure.
    #[error("cannot parse config {path}: {source}")]
    Parse {
        /// The file (or a description of the source) that was being parsed.
        path: PathBuf,
        /// The parser's error.
        #[source]
        source: toml::de::Error,
    },
    /// The config could not be written as TOML.
    #[error("cannot serialise config: {0}")]
    Serialize(#[from] toml::ser::Error),
}

impl ConfigError {
    /// A field with a bad value.
    pub fn invalid(field: &'static str, reason: impl Into<String>) -> Self {
        Self::Invalid { field, reason: reason.into() }
    }
}

/// A rollout batch that does not have the shape the learner needs.
#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    /// A per-step or per-sample array has the wrong length.
    #[error("trajectory {trajectory}: `{field}` has {actual} entries, expected {expected}")]
    Length {
        /// Index of the trajectory in the batch.
        trajectory: usize,
        /// The array's field name.
        field: &'static str,
        /// Entries found.
        actual: usize,
        /// Entries expected from the step count, agent count and observation size.
        expected: usize,
    },
    /// A truncated step has no final observation to bootstrap from.
    #[error("trajectory {trajectory}: step {step} is truncated but has no final observation")]
    MissingFinalObservation {
        /// Index of the trajectory in the batch.
        trajectory: usize,
        /// The truncated step.
        step: usize,
    },
    /// An action is not below the model's action count.
    #[error("trajectory {trajectory}: action {action} is out of range (action count {action_count})")]
    ActionOutOfRange {
        /// Index of the trajectory in the batch.
        trajectory: usize,
        /// The offending action.
        action: u32,
        /// The model's number of actions.
        action_count: usize,
    },
    /// A float that must be finite is NaN or infinite.
    #[error("trajectory {trajectory}: `{field}` contains a non-finite value")]
    NonFinite {
        /// Index of the trajectory in the batch.
        trajectory: usize,
        /// The array's field name.
        field: &'static str,
    },
    /// The trajectory's observation size or agent count differs from the model's.
    #[error("trajectory {trajectory}: {what}")]
    Shape {
        /// Index of the trajectory in the batch.
        trajectory: usize,
        /// What does not match.
        what: String,
    },
}

/// A policy snapshot that cannot be decoded.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The bytes do not start with the snapshot magic.
    #[error("not a policy snapshot (bad magic)")]
    BadMagic,
    /// The bytes end before the header says they should.
    #[error("policy snapshot is truncated: {0}")]
    Truncated(&'static str),
    /// The embedded model configuration is not valid JSON for `ModelConfig`.
    #[error("policy snapshot has a bad model config: {0}")]
    Config(#[from] serde_json::Error),
    /// The embedded model configuration is invalid.
    #[error("policy snapshot has an invalid model config: {0}")]
    InvalidConfig(#[from] ConfigError),
    /// The weights do not fit the model the config describes.
    #[error("policy snapshot weights cannot be loaded: {0}")]
    Record(#[from] RecordError),
}

/// A checkpoint that cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file system operation failed.
    #[error("checkpoint I/O on {path}: {source}")]
    Io {
        /// The file or directory involved.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// burn could not write or read a model or optimizer record.
    #[error("checkpoint record {path}: {source}")]
    Record {
        /// The record file.
        path: PathBuf,
        /// burn's error.
        #[source]
        source: RecordError,
    },
    /// A JSON or TOML part of the checkpoint is malformed.
    #[error("checkpoint file {path} is malformed: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Any error of the policy library.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// Bad configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Bad policy snapshot.
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    /// Checkpoint failure.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// An observation batch passed to the inference path has the wrong size.
    #[error(
        "observation batch has {actual} floats for {agents} agents of {obs_dim} features (it must be a non-empty multiple; the joint critic also fixes the agent count)"
    )]
    ObservationShape {
        /// Floats received.
        actual: usize,
        /// Agents per environment.
        agents: usize,
        /// Observation size.
        obs_dim: usize,
    },
    /// The model has a parameter of a rank the gradient clipper does not handle.
    #[error("parameter of rank {0} is not supported by the gradient clipper")]
    UnsupportedParamRank(usize),
    /// Reading tensor data back from burn failed.
    #[error("tensor read-back failed: {0}")]
    Tensor(String),
}
