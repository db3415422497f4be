//! Typed errors of the learner library. The binary wraps them in `anyhow` at the edge. The
//! errors of configs, trajectories, snapshots and checkpoints are the policy library's.

pub use policy::error::{BatchError, CheckpointError, ConfigError, PolicyError, SnapshotError};

/// Any error of the learner library.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// Bad configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Bad rollout data.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// Bad policy snapshot.
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    /// Checkpoint failure.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// An inference or gradient-clipping failure of the policy library.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The loss or gradient norm became NaN or infinite during an update.
    #[error("update {update}: non-finite {what}")]
    NonFinite {
        /// The update's index (0-based).
        update: u64,
        /// Which quantity.
        what: &'static str,
    },
    /// burn refused a model record.
    #[error("model record cannot be applied: {0}")]
    Record(#[from] burn::store::RecordError),
    /// Reading tensor data back from burn failed.
    #[error("tensor read-back failed: {0}")]
    Tensor(String),
    /// The update's threads could not start, or one of them died.
    #[error("gradient threads: {0}")]
    Threads(String),
    /// Writing the run's output failed.
    #[error("cannot write output: {0}")]
    Output(#[from] std::io::Error),
}
