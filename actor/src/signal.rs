//! Signal control: the paper's 8 phases, the 5 s clearance with green carryover, and the state
//! strings SUMO shows, built from the generated network's link indices.
//!
//! On any other network a light's phases are its own program's green phases
//! ([`PhaseTable::from_program`]); [`Signal`] runs either, keyed by [`Phase`] on the grid and by
//! the index of the green phase (`usize`) elsewhere, with the same clearance and minimum green.
//!
//! **Timing.** Decisions are taken once per simulated second, after each step. When a decision
//! picks a phase other than the current one, the next `yellow_s` seconds show yellow on every
//! link that is green now but not in the new phase, the following `all_red_s` seconds show red on
//! them, and links green in both phases (carryover) stay green throughout. Then the new phase is
//! green for at least `min_green_s` seconds. Decisions that fall inside the clearance or that
//! minimum green are ignored: the environment reports them with `can_act = false` (the trajectory's
//! decision mask), and the learner leaves them out of the policy loss.

use crate::config::SignalConfig;
use crate::grid::{Side, Turn};
use crate::network::Intersection;

pub use crate::config::PHASE_COUNT;

/// The 8 phases, in action order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// 0: north and south approaches, straight and right.
    NorthSouthStraightRight,
    /// 1: east and west approaches, straight and right.
    EastWestStraightRight,
    /// 2: north and south approaches, protected left (and U-turn).
    NorthSouthLeft,
    /// 3: east and west approaches, protected left (and U-turn).
    EastWestLeft,
    /// 4–7: every movement of one approach.
    North,
    East,
    South,
    West,
}

impl Phase {
    pub const ALL: [Phase; PHASE_COUNT] = [
        Phase::NorthSouthStraightRight,
        Phase::EastWestStraightRight,
        Phase::NorthSouthLeft,
        Phase::EastWestLeft,
        Phase::North,
        Phase::East,
        Phase::South,
        Phase::West,
    ];

    pub fn from_index(index: usize) -> Option<Phase> {
        Self::ALL.get(index).copied()
    }

    pub fn index(self) -> usize {
        self as usize
    }

    /// A short name for people (sumo-gui's labels, logs).
    pub fn name(self) -> &'static str {
        match self {
            Phase::NorthSouthStraightRight => "N-S straight",
            Phase::EastWestStraightRight => "E-W straight",
            Phase::NorthSouthLeft => "N-S left",
            Phase::EastWestLeft => "E-W left",
            Phase::North => "north all",
            Phase::East => "east all",
            Phase::South => "south all",
            Phase::West => "west all",
        }
    }

    /// Whether this phase gives green to `turn` from `approach`.
    pub fn serves(self, approach: Side, turn: Turn) -> bool {
        let straight_right = matches!(turn, Turn::Straight | Turn::Right);
        let north_south = matches!(approach, Side::North | Side::South);
        match self {
            Phase::NorthSouthStraightRight => north_south && straight_right,
            Phase::EastWestStraightRight => !north_south && straight_right,
            Phase::NorthSouthLeft => north_south && !straight_right,
            Phase::EastWestLeft => !north_south && !straight_right,
            Phase::North => approach == Side::North,
            Phase::East => approach == Side::East,
            Phase::South => approach == Side::South,
            Phase::West => approach == Side::West,
        }
    }
}

/// What a signal's phases are keyed by: the grid's named [`Phase`]s, or the index of a green
/// phase in a [`PhaseTable::from_program`] table.
pub trait PhaseKey: Copy + Eq + std::fmt::Debug {
    /// The phase's row in its [`PhaseTable`].
    fn index(self) -> usize;
}

impl PhaseKey for Phase {
    fn index(self) -> usize {
        Phase::index(self)
    }
}

impl PhaseKey for usize {
    fn index(self) -> usize {
        self
    }
}

/// For one intersection, which links each phase turns green and what each link shows then.
#[derive(Debug, Clone)]
pub struct PhaseTable {
    /// `green[p][k]`: link k is green in phase p.
    pub green: Vec<Vec<bool>>,
    /// `shown[p]`: the state string of phase p with no clearance. On the grid `G` and `r`; from
    /// a program, the program's own characters (`g` for a green that yields, `s`, `O`, …).
    pub shown: Vec<Vec<u8>>,
}

impl PhaseTable {
    pub fn new(intersection: &Intersection) -> Self {
        let green: Vec<Vec<bool>> = Phase::ALL
            .iter()
            .map(|p| intersection.links.iter().map(|l| p.serves(l.approach, l.turn)).collect())
            .collect();
        let shown = green.iter().map(|row| row.iter().map(|&g| if g { b'G' } else { b'r' }).collect()).collect();
        Self { green, shown }
    }

    /// A table whose phases are the given green states of a light's program (see
    /// [`crate::netfile::TrafficLight::green_phases`]), in that order.
    pub fn from_program<'a>(states: impl IntoIterator<Item = &'a str>) -> Self {
        let shown: Vec<Vec<u8>> = states.into_iter().map(|s| s.as_bytes().to_vec()).collect();
        let green = shown.iter().map(|row| row.iter().map(|&c| c == b'G' || c == b'g').collect()).collect();
        Self { green, shown }
    }

    pub fn phase_count(&self) -> usize {
        self.green.len()
    }

    /// The state string of phase `p` with no clearance.
    pub fn green_state<P: PhaseKey>(&self, p: P) -> String {
        String::from_utf8_lossy(&self.shown[p.index()]).into_owned()
    }

    /// The state string during the clearance from `from` to `to`: links green in both stay
    /// green as `from` shows them (carryover), links losing their green show `y` during the
    /// yellow part and `r` after, and every other link is red, except a non-green signal that
    /// both phases show alike (a program's `s` or `O`), which keeps it.
    pub fn clearance_state<P: PhaseKey>(&self, from: P, to: P, yellow: bool) -> String {
        let (old, new) = (&self.green[from.index()], &self.green[to.index()]);
        let (was_shown, will_show) = (&self.shown[from.index()], &self.shown[to.index()]);
        old.iter()
            .zip(new)
            .enumerate()
            .map(|(k, (&was, &will))| match (was, will) {
                (true, true) => was_shown[k] as char,
                (true, false) if yellow => 'y',
                (false, false) if was_shown[k] == will_show[k] && was_shown[k] != b'r' => was_shown[k] as char,
                _ => 'r',
            })
            .collect()
    }
}

/// Where one intersection's signal is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interval<P = Phase> {
    /// Showing `phase`, for `elapsed` seconds so far.
    Green { phase: P, elapsed: u32 },
    /// Switching from `from` to `to`; `elapsed` seconds of the clearance shown so far.
    Clearance { from: P, to: P, elapsed: u32 },
}

/// The signal of one intersection, advanced once per simulated second.
#[derive(Debug, Clone)]
pub struct Signal<P: PhaseKey = Phase> {
    table: PhaseTable,
    timing: SignalConfig,
    interval: Interval<P>,
    /// Seconds since the last phase change began (the start of its clearance).
    since_change: u32,
}

impl<P: PhaseKey> Signal<P> {
    /// A signal showing `phase` from t = 0; like every green, it lasts at least `min_green_s`.
    pub fn new(table: PhaseTable, timing: SignalConfig, phase: P) -> Self {
        Self { table, timing, interval: Interval::Green { phase, elapsed: 0 }, since_change: 0 }
    }

    pub fn interval(&self) -> Interval<P> {
        self.interval
    }

    /// The phase shown now, or the one being switched to during a clearance.
    pub fn phase(&self) -> P {
        match self.interval {
            Interval::Green { phase, .. } => phase,
            Interval::Clearance { to, .. } => to,
        }
    }

    pub fn in_clearance(&self) -> bool {
        matches!(self.interval, Interval::Clearance { .. })
    }

    pub fn since_change(&self) -> u32 {
        self.since_change
    }

    /// Seconds of green shown so far in the current phase (0 during a clearance).
    pub fn green_elapsed(&self) -> u32 {
        match self.interval {
            Interval::Green { elapsed, .. } => elapsed,
            Interval::Clearance { .. } => 0,
        }
    }

    /// Whether a decision taken now would be applied (not in a clearance nor its minimum green).
    pub fn can_act(&self) -> bool {
        matches!(self.interval, Interval::Green { elapsed, .. } if elapsed >= self.timing.min_green_s)
    }

    /// Applies a decision; returns whether it was applied (see [`Signal::can_act`]).
    pub fn decide(&mut self, phase: P) -> bool {
        if !self.can_act() {
            return false;
        }
        if let Interval::Green { phase: current, .. } = self.interval
            && current != phase
        {
            self.interval = Interval::Clearance { from: current, to: phase, elapsed: 0 };
            self.since_change = 0;
        }
        true
    }

    /// The state string for the coming second.
    pub fn state(&self) -> String {
        match self.interval {
            Interval::Green { phase, .. } => self.table.green_state(phase),
            Interval::Clearance { from, to, elapsed } => {
                self.table.clearance_state(from, to, elapsed < self.timing.yellow_s)
            }
        }
    }

    /// Moves the clock on by the one second that was just simulated.
    pub fn advance(&mut self) {
        self.advance_clearing(|_| false);
    }

    /// As [`Signal::advance`], with `inside(k)` telling whether a vehicle of link `k` is still
    /// inside the junction after that second. Once the yellow and all-red are over, a clearance
    /// whose losing links (green in the phase left, not in the next) hold a vehicle inside stays
    /// red on them, for at most `clearance_extension_s` more seconds: a left turner waiting in the
    /// junction for a gap gets out before the crossing stream is let in.
    pub fn advance_clearing(&mut self, inside: impl Fn(usize) -> bool) {
        self.since_change = self.since_change.saturating_add(1);
        let fixed = self.timing.yellow_s + self.timing.all_red_s;
        self.interval = match self.interval {
            Interval::Green { phase, elapsed } => Interval::Green { phase, elapsed: elapsed.saturating_add(1) },
            Interval::Clearance { from, to, elapsed } if elapsed + 1 >= fixed => {
                let held =
                    elapsed + 1 < fixed + self.timing.clearance_extension_s && self.losing(from, to).any(&inside);
                if held {
                    Interval::Clearance { from, to, elapsed: elapsed + 1 }
                } else {
                    Interval::Green { phase: to, elapsed: 0 }
                }
            }
            Interval::Clearance { from, to, elapsed } => Interval::Clearance { from, to, elapsed: elapsed + 1 },
        };
    }

    /// The links green in `from` and not in `to`.
    fn losing(&self, from: P, to: P) -> impl Iterator<Item = usize> + '_ {
        let (old, new) = (&self.table.green[from.index()], &self.table.green[to.index()]);
        old.iter().zip(new).enumerate().filter(|(_, (was, will))| **was && !**will).map(|(k, _)| k)
    }

    /// Whether the links losing their green are held red past the fixed clearance now.
    pub fn clearance_extended(&self) -> bool {
        matches!(self.interval, Interval::Clearance { elapsed, .. }
            if elapsed >= self.timing.yellow_s + self.timing.all_red_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table over the 24 links netgen writes, in netgen's order (approach-major).
    fn table() -> PhaseTable {
        let links: Vec<(Side, Turn)> = Side::ALL
            .iter()
            .flat_map(|&a| crate::netgen::LANE_CONNECTIONS.iter().map(move |&(_, t, _)| (a, t)))
            .collect();
        let green: Vec<Vec<bool>> =
            Phase::ALL.iter().map(|p| links.iter().map(|&(a, t)| p.serves(a, t)).collect()).collect();
        let shown = green.iter().map(|row| row.iter().map(|&g| if g { b'G' } else { b'r' }).collect()).collect();
        PhaseTable { green, shown }
    }

    #[test]
    fn clearance_is_yellow_then_red_with_carryover_green() {
        let timing = SignalConfig { yellow_s: 3, all_red_s: 2, min_green_s: 1, ..SignalConfig::default() };
        let mut s = Signal::new(table(), timing, Phase::North);
        assert!(!s.decide(Phase::East), "the first second of green is its minimum");
        s.advance();
        assert!(s.decide(Phase::NorthSouthStraightRight));
        let mut states = Vec::new();
        for _ in 0..7 {
            states.push(s.state());
            s.advance();
        }
        // North's straight/right links (approach N, link order s, r, s, l, l, t) carry over.
        assert_eq!(&states[0][..6], "GGGyyy");
        assert_eq!(&states[3][..6], "GGGrrr");
        assert_eq!(&states[5][..6], "GGGrrr");
        // South's straight/right turn green only after the 5 s clearance.
        assert_eq!(&states[4][12..18], "rrrrrr");
        assert_eq!(&states[5][12..18], "GGGrrr");
        assert!(states[..5].iter().all(|st| !st[6..12].contains('G')));
    }

    #[test]
    fn decisions_in_clearance_and_min_green_are_ignored() {
        let timing = SignalConfig { yellow_s: 3, all_red_s: 2, min_green_s: 2, ..SignalConfig::default() };
        let mut s = Signal::new(table(), timing, Phase::East);
        s.advance();
        s.advance();
        assert!(s.decide(Phase::West));
        for _ in 0..5 {
            assert!(!s.can_act());
            assert!(!s.decide(Phase::North));
            s.advance();
        }
        assert_eq!(s.interval(), Interval::Green { phase: Phase::West, elapsed: 0 });
        assert!(!s.decide(Phase::North));
        s.advance();
        s.advance();
        assert!(s.decide(Phase::West), "keeping the phase is a decision too");
        assert!(!s.in_clearance());
    }

    #[test]
    fn clearance_is_held_while_a_losing_link_is_inside_up_to_the_extension() {
        let timing = SignalConfig {
            yellow_s: 3,
            all_red_s: 0,
            min_green_s: 1,
            clearance_extension_s: 4,
            ..SignalConfig::default()
        };
        // North → North-South straight: North's left links 3 and 4 lose their green, its
        // straight and right (0–2) carry over.
        let switch = || {
            let mut s = Signal::new(table(), timing.clone(), Phase::North);
            s.advance();
            assert!(s.decide(Phase::NorthSouthStraightRight));
            s
        };
        let seconds_to_green = |inside: &dyn Fn(u32, usize) -> bool| {
            let mut s = switch();
            let mut t = 0;
            while s.in_clearance() {
                assert!(t < 20, "the clearance never ends");
                let now = t;
                s.advance_clearing(|k| inside(now, k));
                t += 1;
            }
            t
        };
        assert_eq!(seconds_to_green(&|_, _| false), 3, "an empty junction: the fixed clearance");
        assert_eq!(seconds_to_green(&|_, k| k < 3), 3, "a carryover link inside does not hold it");
        assert_eq!(seconds_to_green(&|t, k| k == 4 && t < 4), 5, "held until the left turner is out");
        assert_eq!(seconds_to_green(&|_, k| k == 3), 7, "at most 4 s more");

        let mut s = switch();
        for _ in 0..3 {
            s.advance_clearing(|k| k == 3);
        }
        assert!(s.clearance_extended());
        assert_eq!(&s.state()[..6], "GGGrrr", "the losing links show red while held, carryover stays green");
        assert!(!s.can_act(), "no decision is taken while held");

        let plain = SignalConfig { clearance_extension_s: 0, ..timing };
        let mut s = Signal::new(table(), plain, Phase::North);
        s.advance();
        s.decide(Phase::NorthSouthStraightRight);
        for _ in 0..3 {
            s.advance_clearing(|_| true);
        }
        assert!(!s.in_clearance(), "with no extension a full junction changes nothing");
    }
}
