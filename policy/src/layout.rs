//! The observation layout of a light of any shape, as the phase-competition policy reads it
//! (`model.architecture = "phase-competition"`): one fixed-length vector per light, padded to
//! `movements` movements and `phases` phases, so that lights of different shapes share one batch.
//! The policy's parameters depend on none of the two counts (see [`crate::model`]); the padding
//! only fixes the vector's length.
//!
//! The vector is, in order:
//! 1. `movements` blocks of [`MOVEMENT_FEATURES`], one per movement (incoming lane → outgoing
//!    lane) of the light, then zero blocks: [`MOVEMENT_FEATURE_NAMES`];
//! 2. `phases` blocks of [`PHASE_FEATURES`] followed by `movements` serve flags (1 when the phase
//!    gives the movement green), one block per green phase of the light, then zero blocks:
//!    [`PHASE_FEATURE_NAMES`].
//!
//! A movement or phase whose `valid` feature is 0 is padding: the policy never picks a padded
//! phase and pools over valid movements only.

/// Features per movement.
pub const MOVEMENT_FEATURES: usize = 6;
/// Their names, in order (the unit or the scale in brackets).
pub const MOVEMENT_FEATURE_NAMES: [&str; MOVEMENT_FEATURES] = [
    "valid",
    "queue (halting vehicles within the range on the incoming approach, /10)",
    "approaching (moving vehicles within the range on the incoming approach, /10)",
    "speed (mean speed of those vehicles over the lane's speed limit; 1 when none)",
    "downstream queue (halting vehicles on the outgoing lane within the range, /10)",
    "downstream occupancy (vehicles on the outgoing lane per 7.5 m of it)",
];
/// Features per phase, before its serve flags.
pub const PHASE_FEATURES: usize = 4;
/// Their names, in order.
pub const PHASE_FEATURE_NAMES: [&str; PHASE_FEATURES] = [
    "valid",
    "current (1 for the phase the light shows or is clearing to)",
    "time in phase (seconds the current phase has shown green /60; 0 for the others)",
    "clearance (1 while the light is in a clearance; the same on every phase)",
];

/// Index of the `valid` feature in a movement block and in a phase block.
pub const VALID: usize = 0;

/// The padded sizes of one light's observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// Movements per light (padded).
    pub movements: usize,
    /// Phases per light (padded): the action count.
    pub phases: usize,
}

impl Layout {
    /// Length of the movement part.
    pub fn movement_len(&self) -> usize {
        self.movements * MOVEMENT_FEATURES
    }

    /// Length of one phase block (features and serve flags).
    pub fn phase_block(&self) -> usize {
        PHASE_FEATURES + self.movements
    }

    /// Length of one light's observation.
    pub fn obs_dim(&self) -> usize {
        self.movement_len() + self.phases * self.phase_block()
    }

    /// Offset of movement `m`'s block.
    pub fn movement(&self, m: usize) -> usize {
        m * MOVEMENT_FEATURES
    }

    /// Offset of phase `p`'s block.
    pub fn phase(&self, p: usize) -> usize {
        self.movement_len() + p * self.phase_block()
    }

    /// Every feature's name in order, movement by movement then phase by phase (`m3.queue`,
    /// `p1.serves.m3`), for a client that must build the vector itself.
    pub fn feature_names(&self) -> Vec<String> {
        let short = |name: &str| name.split(" (").next().unwrap_or(name).replace(' ', "_");
        let mut names = Vec::with_capacity(self.obs_dim());
        for m in 0..self.movements {
            names.extend(MOVEMENT_FEATURE_NAMES.iter().map(|n| format!("m{m}.{}", short(n))));
        }
        for p in 0..self.phases {
            names.extend(PHASE_FEATURE_NAMES.iter().map(|n| format!("p{p}.{}", short(n))));
            names.extend((0..self.movements).map(|m| format!("p{p}.serves.m{m}")));
        }
        names
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_names_every_feature_once_in_order() {
        let layout = Layout { movements: 3, phases: 2 };
        let names = layout.feature_names();
        assert_eq!(names.len(), layout.obs_dim());
        assert_eq!(layout.obs_dim(), 3 * 6 + 2 * (4 + 3));
        assert_eq!(names[layout.movement(1) + 1], "m1.queue");
        assert_eq!(names[layout.phase(1) + VALID], "p1.valid");
        assert_eq!(names[layout.phase(1) + PHASE_FEATURES + 2], "p1.serves.m2");
        let unique: std::collections::HashSet<_> = names.iter().collect();
        assert_eq!(unique.len(), names.len());
    }
}
