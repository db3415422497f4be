//! Typed errors of the scheduler library. The binary wraps them in `anyhow`; the gRPC layer turns
//! them into `tonic::Status` at the edge.

use std::path::PathBuf;

/// A setting that cannot be used, or a config file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A field holds a value outside its valid range.
    #[error("config field `{field}` is invalid: {reason}")]
    Invalid {
        /// The field as written in the TOML file.
        field: &'static str,
        /// Why it was refused.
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
    /// The TOML does not parse into the config (the message names the field and line).
    #[error("cannot parse config {path}: {source}")]
    Parse {
        /// The file.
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

/// Failures of the estimator: training, inference and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum EstimatorError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A context does not have `context_dim` finite values.
    #[error("context has {actual} values, expected {expected}")]
    ContextShape {
        /// Values given.
        actual: usize,
        /// `context_dim`.
        expected: usize,
    },
    /// The loss or the gradient became NaN or infinite.
    #[error("iteration {iteration}: the {what} is not finite")]
    NonFinite {
        /// The iteration that failed.
        iteration: u64,
        /// "loss" or "gradient norm".
        what: &'static str,
    },
    /// A tensor could not be read back.
    #[error("tensor read-back: {0}")]
    Tensor(String),
    /// The policy library's shared training helpers (gradient clipping, checkpoint folders) failed.
    #[error(transparent)]
    Policy(#[from] policy::PolicyError),
    /// A checkpoint file cannot be read or written.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A checkpoint file has the wrong content.
    #[error("checkpoint {path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A burnpack record cannot be encoded or decoded.
    #[error("checkpoint {path}: {source}")]
    Record {
        /// The file.
        path: PathBuf,
        /// burn's error.
        #[source]
        source: burn::store::RecordError,
    },
}
