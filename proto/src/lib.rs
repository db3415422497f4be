//! The wire contract between actors, the learner and the scheduler.
//!
//! This crate will hold the protobuf definitions and their generated tonic/prost code (see the
//! service issue). It is the only crate allowed to know wire types: every other crate converts to
//! and from its own domain types at the edge. Until the service lands it holds nothing, on purpose.
