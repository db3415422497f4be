//! Orchestration on one host: everything that starts the system's processes and reads what they
//! write. The `launcher` binary's commands are thin wrappers around these modules.
//!
//! - [`launch`]: a learner, N actors and optionally a scheduler, until Ctrl-C or `--updates`.
//! - [`pipeline`]: the paper's three stages (baseline PPO, the CB-WCE, DR-MARL), the evaluation
//!   of every controller on groups 0–8, the report ([`pipeline::report`]) and the traffic
//!   ablation ([`pipeline::ablate`]).
//! - [`soak`]: the chaos soak (`kill -9` of actors, SUMO, the scheduler and the learner while
//!   training, against an undisturbed twin).
//! - [`benchmark`]: `launcher benchmark --suite resco`: the classical controllers on RESCO's
//!   scenarios by RESCO's delay, beside RESCO's published figures (resumable per rollout).
//! - [`evaluation`]: the statistics the report draws from the actors' rollout records.

pub mod benchmark;
pub mod evaluation;
pub mod launch;
pub mod pipeline;
pub mod soak;
