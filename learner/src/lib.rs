//! The PPO learner. See the learner issue.
