use super::Controller;
use crate::config::PlanEntry;
use crate::env::Environment;
use crate::signal::{Interval, Phase};

/// Fixed cycles: each intersection runs its plan's phases in order, each for its green time
/// followed by the clearance; all plans start together at t = 0.
#[derive(Debug, Clone)]
pub struct FixedTime {
    plans: Vec<Vec<PlanEntry>>,
    position: Vec<usize>,
}

impl FixedTime {
    /// One plan per intersection.
    pub fn new(plans: Vec<Vec<PlanEntry>>) -> Self {
        let position = vec![0; plans.len()];
        Self { plans, position }
    }

    /// The same plan at every one of `n` intersections.
    pub fn uniform(plan: &[PlanEntry], n: usize) -> Self {
        Self::new(vec![plan.to_vec(); n])
    }

    pub fn plans(&self) -> &[Vec<PlanEntry>] {
        &self.plans
    }
}

impl Controller for FixedTime {
    fn decide(&mut self, env: &Environment, decisions: &mut [Option<Phase>]) {
        for (j, signal) in env.signals().iter().enumerate() {
            let plan = &self.plans[j];
            let pos = &mut self.position[j];
            decisions[j] = None;
            if let Interval::Green { phase, elapsed } = signal.interval() {
                if phase.index() == plan[*pos].phase && elapsed >= plan[*pos].green_s {
                    *pos = (*pos + 1) % plan.len();
                }
                // Plan phases are validated to be 0..8.
                decisions[j] = Phase::from_index(plan[*pos].phase);
            }
        }
    }
}
