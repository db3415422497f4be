//! The scheduler: at every 600 s window boundary it receives an actor's window report and answers
//! with the demand mixture for the next window (fixed, random, or chosen by the contextual-bandit
//! worst-case estimator, CB-WCE, paper §3.2–3.3).
//!
//! Modules, bottom up:
//! - [`special`]: ln Γ and ψ on scalars and tensors (burn has no lgamma).
//! - [`dirichlet`]: the Dirichlet log-density, entropy, mean and Marsaglia–Tsang sampling.
//! - [`config`]: `[scheduler]` and `[estimator]` settings; errors name the field.
//! - [`model`]: π_ψ(w | s), the MLP with the softplus concentration head (no training code).
//! - [`estimator`]: the replay buffer, reward normalisation and the policy-gradient iteration.
//! - [`checkpoint`]: atomic estimator checkpoints, exact resume, and `training.csv`.
//! - [`service`]: the gRPC `Scheduler` service (decisions → tuples, modes, status) and `serve`.
//! - [`cli`]: the `scheduler` binary's commands.
//!
//! The scheduler knows nothing about SUMO: it sees contexts, mixtures and waiting times.

pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod dirichlet;
pub mod error;
pub mod estimator;
pub mod model;
pub mod service;
pub mod special;
