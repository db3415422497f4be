//! Classical signal controllers over the same 8 phases and the same clearance rules as the
//! learned policy: the baselines every later comparison uses.
//! - [`FixedTime`]: one cycle from config, the same at every intersection.
//! - [`Webster`]: a fixed plan per intersection, computed from the demand by Webster's formula.
//! - [`MaxPressure`]: Varaiya's (2013) max-pressure, deciding every second.

mod fixed_time;
mod max_pressure;
mod webster;

pub use fixed_time::FixedTime;
pub use max_pressure::{MaxPressure, phase_pressures, turn_ratios};
pub use webster::{Webster, webster_plan};

use crate::env::Environment;
use crate::signal::Phase;

/// Chooses a decision for every intersection before each step.
pub trait Controller {
    /// Fills `decisions` (one per intersection; `None` keeps the current phase).
    fn decide(&mut self, env: &Environment, decisions: &mut [Option<Phase>]);
}

/// The controllers `actor simulate` offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    FixedTime,
    Webster,
    MaxPressure,
}

/// Builds the chosen controller for `env` (Webster reads the env's current demand).
pub fn build(kind: ControllerKind, env: &Environment) -> Box<dyn Controller> {
    let config = &env.world().config;
    match kind {
        ControllerKind::FixedTime => {
            Box::new(FixedTime::uniform(&config.controllers.fixed_time.plan, env.signals().len()))
        }
        ControllerKind::Webster => Box::new(Webster::new(env)),
        ControllerKind::MaxPressure => Box::new(MaxPressure::new(env)),
    }
}
