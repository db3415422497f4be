//! The PPO learner: trains the shared traffic-signal policy from actors' trajectories (burn, CPU).
//!
//! Modules, in data-flow order:
//! - [`config`]: every model and PPO hyperparameter, one field each.
//! - [`rng`]: a seedable RNG whose state is saved in checkpoints.
//! - [`model`]: the shared actor (local observation → phase logits) and the critic (local or
//!   centralised input); no training dependencies.
//! - [`inference`]: the network without autodiff for actors, loaded from versioned snapshot bytes.
//! - [`rollout`]: the trajectories the learner consumes (plain domain types, no transport).
//! - [`gae`]: advantages with terminated and truncated kept apart.
//! - [`losses`]: the PPO loss terms as small functions.
//! - [`ppo`]: the update (stale-data filter, GAE, epochs × minibatches, global gradient clipping,
//!   Adam, diagnostics).
//! - [`checkpoint`]: atomic checkpoints and exact resume.
//! - [`cartpole`]: CartPole-v1 and a vectorised PPO driver used to check the learner against
//!   CleanRL's published curve.
//! - [`bench`]: update and inference timings on a paper-sized batch.
//! - [`cli`]: the `learner` binary's commands.
//!
//! The learner knows nothing about SUMO: it sees observations, actions, rewards and flags.

pub mod alloc;
pub mod bench;
pub mod cartpole;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod error;
pub mod evaluation;
pub mod gae;
pub mod inference;
pub mod losses;
pub mod model;
pub mod pipeline;
pub mod ppo;
pub mod rng;
pub mod rollout;
pub mod service;

pub use cli::{Cli, run};
pub use error::LearnerError;
