//! Typed errors of the scheduler library. The binary wraps them in `anyhow`; the gRPC layer turns
//! them into `tonic::Status` at the edge.

use std::path::PathBuf;

/// A setting that cannot be used, or a config file that cannot be read: the one config error
/// of every crate, from `policy`.
pub use policy::error::ConfigError;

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
