//! The service plumbing every process of the system shares (learner, actor, scheduler, launcher):
//! one implementation of each, so that every process authenticates, encrypts, exposes metrics,
//! stops and moves trajectories the same way.
//!
//! - [`auth`]: the bearer token, its server check and its client interceptor.
//! - [`tls`]: the server builder and the client endpoint (`https://`, CA file, domain).
//! - [`metrics`]: Prometheus text exposition and its HTTP endpoint.
//! - [`server`]: serving a tonic router until a stop signal, with a grace period.
//! - [`alloc`]: the glibc heap setting of processes that move megabyte chunks.
//! - [`convert`]: the trajectory chunk and its conversions to and from the wire and shm frames.
//! - [`shm`]: the same-host iceoryx2 service and the actor's sender.
//! - [`describe`]: what the learner's `Describe` RPC says about a scenario (actor → JSON → learner).
//! - [`events`]: the JSON lines processes exchange (rollout records, …), typed for both sides.
//! - [`process`]: child processes (parent-death signal, terminate, reap), the stop signals and
//!   random tokens.
//! - [`overrides`]: `KEY=VALUE` overrides of TOML tables.
//! - [`tensorboard`]: TensorBoard's event files (scalars as a run trains), written and read back.
//! - [`window`]: the window report the actor sends and the scheduler reads, and its wire form.

pub mod alloc;
pub mod auth;
pub mod convert;
pub mod describe;
pub mod events;
pub mod metrics;
pub mod overrides;
pub mod process;
pub mod server;
pub mod shm;
pub mod tensorboard;
pub mod tls;
pub mod window;
