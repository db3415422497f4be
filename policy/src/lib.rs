//! The shared traffic-signal policy, everything needed to act with it and nothing of its training:
//! the actor needs this crate (with `proto` and the service plumbing) and never the trainer.
//!
//! Modules, in data-flow order:
//! - [`config`]: the model's sizes, critic input and initialisation.
//! - [`rng`]: a seedable RNG whose state is saved in checkpoints.
//! - [`layout`]: the padded per-movement observation of a light of any shape.
//! - [`model`]: the shared actor (local observation → phase logits) and the critic (local,
//!   centralised or joint input).
//! - [`inference`]: the network without autodiff for actors, loaded from versioned snapshot bytes.
//! - [`rollout`]: the trajectories actors produce and the learner consumes (plain domain types).
//! - [`grad`]: global gradient-norm clipping (the learner's PPO and the scheduler's estimator).
//! - [`checkpoint`]: atomic checkpoint folders.
//! - [`error`]: the typed errors of all of the above.

pub mod checkpoint;
pub mod config;
pub mod error;
pub mod grad;
pub mod inference;
pub mod layout;
pub mod model;
pub mod rng;
pub mod rollout;

pub use error::PolicyError;
