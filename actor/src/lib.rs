//! The actor: everything needed to drive one SUMO simulation of the signalized grid exactly as
//! the paper specifies, and nothing about training.
//!
//! Layers, from the bottom up:
//! - [`rng`]: a small seedable generator, so that demand is reproducible forever.
//! - [`config`]: the raw, validated configuration read from TOML.
//! - [`install`]: finding SUMO (`SUMO_HOME`, `PATH` or the project's `.venv`).
//! - [`grid`]: grid geometry (Athens coordinates or a regular spacing) and the outer-edge order.
//! - [`netgen`]: writes the plain node/edge/connection XML and runs `netconvert`, with a cache.
//! - [`network`]: the generated net read back: lanes, edges, intersections, links and conflicts.
//! - [`netfile`]: any SUMO net read back: lanes, edges, each light's program, links and conflicts.
//! - [`network_scenario`]: a scenario from files (net, route files, window, controlled lights), checked.
//! - [`netenv`]: the environment of such a scenario, and fixed-time, max-pressure and greedy on it.
//! - [`network_cli`]: `actor network check|evaluate` on any such scenario.
//! - [`route_groups`]: a scenario's derived demand groups, mixed per window for the scheduler.
//! - [`resco`]: the RESCO benchmark's eight scenarios: where their files are and RESCO's protocol.
//! - [`traci`]: a pure-Rust TraCI client (framing, typed commands, the SUMO child process).
//! - [`sim`]: the one trait through which the environment talks to SUMO, and its TraCI backend.
//! - [`libsumo`]: the in-process backend over SUMO's C++ library, when the build found it.
//! - [`signal`]: the 8 phases, clearance with green carryover, and the signal state strings.
//! - [`demand`]: OD matrices, shortest-path routes and Poisson arrivals injected at run time.
//! - [`traffic`]: per-step vehicle table and lane statistics computed from the backend's samples.
//! - [`observation`]: the 79 features per intersection and the speed-minus-queue reward.
//! - [`metrics`]: network metrics every second and their horizon summary.
//! - [`delay`]: SUMO's tripinfo read back and RESCO's delay metric (trips, unfinished, never inserted).
//! - [`env`]: the environment that ties the above together, one step per simulated second.
//! - [`controller`]: fixed-time, Webster and max-pressure baselines over the same phases.
//! - [`supervise`]: restarts an actor process that died (e.g. a fatal abort inside libsumo).
//! - [`run`]: the `simulate` and `bench` jobs behind the CLI.
//! - [`worker`]: `train-worker`: episodes with the learner's policy, streamed to it over gRPC.
//! - [`watch`]: `actor watch`: an evaluation rollout shown in sumo-gui, with its phases and screenshots.
//! - [`scenarios`]: the nine demand groups (synthetic, pNEUMA-based, Sioux Falls), their tools and mixtures.

pub mod config;
pub mod controller;
pub mod delay;
pub mod demand;
pub mod derive;
pub mod describe;
pub mod env;
pub mod evaluate;
pub mod grid;
pub mod install;
pub mod libsumo;
pub mod metrics;
pub mod netenv;
pub mod netfile;
pub mod netgen;
pub mod network;
pub mod network_cli;
pub mod network_scenario;
pub mod observation;
pub mod resco;
pub mod rng;
pub mod route_groups;
pub mod run;
pub mod scenarios;
pub mod signal;
pub mod sim;
pub mod supervise;
pub mod traci;
pub mod traffic;
pub mod watch;
pub mod worker;
