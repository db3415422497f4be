//! The PPO learner: trains the shared traffic-signal policy from actors' trajectories (burn, CPU).
//!
//! Modules, in data-flow order:
//! The network, its config, inference, the trajectories and the RNG are the `policy` crate's.
//!
//! - [`config`]: every PPO hyperparameter, one field each.
//! - [`gae`]: advantages with terminated and truncated kept apart.
//! - [`losses`]: the PPO loss terms as small functions.
//! - [`backprop`]: the minibatch loss's gradient by hand, over row blocks on several threads.
//! - [`ppo`]: the update (stale-data filter, GAE, epochs × minibatches, global gradient clipping,
//!   Adam, diagnostics).
//! - [`checkpoint`]: atomic checkpoints and exact resume.
//! - [`cartpole`]: CartPole-v1 and a vectorised PPO driver used to check the learner against
//!   CleanRL's published curve.
//! - [`bench`]: update and inference timings on a paper-sized batch.
//! - [`cli`]: the `learner` binary's commands.
//!
//! The learner knows nothing about SUMO: it sees observations, actions, rewards and flags.

pub mod backprop;
pub mod bench;
pub mod cartpole;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod error;
pub mod gae;
pub mod losses;
pub mod ppo;
pub mod service;

pub use cli::{Cli, run};
pub use error::LearnerError;
