//! The demand scenario set: the paper's nine OD demand groups over the grid's outer roads
//! (§3.1, §4.2 and the results' numbering), stored as CSV files under `configs/scenarios/`, the
//! tools that rebuild them, and their mixtures.
//!
//! | group | pattern | made by | role |
//! |---|---|---|---|
//! | 0 | nearly uniform | [`synthetic`] | training |
//! | 1 | inbound: toward the central area | [`synthetic`] | training |
//! | 2 | outbound: away from the central area | [`synthetic`] | training |
//! | 3 | north–south corridor | [`synthetic`] | training |
//! | 4 | east–west corridor | [`synthetic`] | training |
//! | 5 | cross-town diagonal, north-west ↔ south-east | [`synthetic`] | training |
//! | 6 | cross-town diagonal, north-east ↔ south-west | [`synthetic`] | training |
//! | 7 | pNEUMA-based (a documented OpenStreetMap stand-in until real files are run) | [`standin`], [`pneuma`] | training |
//! | 8 | Sioux Falls subnetwork | [`siouxfalls`] | **evaluation only, never trained on or mixed** |
//!
//! Every group is a 12 × 12 matrix in veh/h (rows origins, columns destinations, in the grid's
//! outer-road order `N0 N1 N2 E0 E1 E2 S0 S1 S2 W0 W1 W2`, see [`crate::grid`]) with a zero
//! diagonal, a total of [`TOTAL_VEH_H`] veh/h, and a `#` header saying how it was made. Totals are
//! exact as written: [`normalize`] rounds to [`DECIMALS`] decimals by largest remainders.
//!
//! # Definitions over outer roads
//! An OD pair runs from the inbound edge of one outer road to the outbound edge of another, so
//! every pattern is a weight `f(o, d) > 0` on the off-diagonal pairs, scaled to the total.
//! Positions are in *grid units* `(row, col)`: intersection (r, c) sits at (r, c), and outer
//! road `N_c` has its far end (its *stub*) at (−1, c), `S_c` at (rows, c), `W_r` at (r, −1) and
//! `E_r` at (r, cols). The grid's centre is ((rows − 1)/2, (cols − 1)/2), i.e. (1, 1).
//!
//! - **Central area**: the interior intersections (neither in the first or last row nor in the
//!   first or last column) — on the 3 × 3 grid the central intersection (1, 1), where the two
//!   middle roads of each axis cross. Trips cannot start or end there (OD is over outer roads),
//!   so "toward" and "away" are about where routes go.
//! - `p(o, d)`: the share of the shortest routes from `o` to `d` (shortest in edge count, ties
//!   equally likely, exactly as [`crate::demand::Routes`] draws them; on the grid these are the
//!   monotone lattice paths from the entry intersection of `o` to the exit intersection of `d`)
//!   that pass through the central area. E.g. `N1→S1` and `W1→E1`: 1; `N0→S2`: 4/6; `N1→E1`:
//!   1/2; `N0→S0`, `N0→E0` and every pair on one side: 0.
//! - **Inbound** (group 1): flow concentrated toward the central area, `f = 1 + κ·p(o, d)`.
//! - **Outbound** (group 2): flow concentrated away from it, on routes around the perimeter,
//!   `f = 1 + κ·(1 − p(o, d))`.
//! - **Membership** of a road in a compass direction `D` (a unit vector in grid units, north =
//!   (−1, 0), east = (0, 1), north-east = (−1, 1)/√2, …): `m_D(r) = max(0, cos ∠(stub(r) −
//!   centre, D))^s`, with sharpness `s`. With `s = 2`, `m_north` is 1 for `N1`, 0.8 for `N0` and
//!   `N2`, 0.2 for `W0` and `E0`, 0 for the rest.
//! - **Axis patterns** between two opposite directions `A` and `B`: `a(o, d) = m_A(o)·m_B(d) +
//!   m_B(o)·m_A(d)`, scaled so that its largest value is 1, and `f = 1 + κ·a(o, d)`. The
//!   north–south corridor (group 3) is the axis north–south, the east–west corridor (group 4)
//!   east–west, and the two cross-town diagonals (groups 5 and 6) north-west–south-east and
//!   north-east–south-west. For north-west–south-east with `s = 2`, trips between the two corner
//!   roads at one corner (`N0`, `W0`) and those at the opposite corner (`S2`, `E2`) have `a = 1`,
//!   `N1→S1` has 0.31 and `N2→S0` 0.01.
//! - **Perturbation**: each weight is multiplied by `1 + ε·(2u − 1)` with `u` uniform in [0, 1)
//!   from [`crate::rng::SplitMix64::stream`]`(seed, group)`, drawn row by row over the
//!   off-diagonal pairs; `ε < 1` keeps every rate positive.
//!
//! The parameters (κ, s, ε and the seed) are in `configs/scenarios/generate.toml`;
//! `actor scenarios generate` rebuilds groups 0–7 from it byte for byte.
//!
//! # Mixtures
//! [`mix()`] forms `λ_mix(w) = Σ_k w_k λ^(k)` over the eight training groups 0–7, with `w`
//! validated (exactly eight finite, non-negative weights summing to 1 within [`SUM_TOLERANCE`]).
//! The environment applies a mixture from the next second with `Environment::set_demand`.
//!
//! # Modules
//! - [`synthetic`]: the generator of groups 0–6 and its parameter file.
//! - [`standin`]: the group-7 stand-in from OpenStreetMap road classes and lane counts.
//! - [`pneuma`]: the pNEUMA trajectory loader and OD counter that replaces the stand-in.
//! - [`study_area`]: the Athens block's projection and the fractional grid coordinates of a point.
//! - [`tntp`]: the readers of the TNTP tables (network, trips, node coordinates).
//! - [`siouxfalls`]: the derivation of group 8 from a 3 × 3 subnetwork of those tables.
//! - [`mix`](mod@mix): mixtures of the training groups.
//! - [`cli`]: the `actor scenarios …` subcommands.

pub mod cli;
pub mod mix;
pub mod pneuma;
pub mod siouxfalls;
pub mod standin;
pub mod study_area;
pub mod synthetic;
pub mod tntp;

pub use mix::{MixError, SUM_TOLERANCE, mix};

use crate::demand::{DemandError, OdMatrix};
use crate::grid::Grid;
use std::path::{Path, PathBuf};

/// Number of demand groups: 0–7 for training, 8 for evaluation.
pub const GROUPS: usize = 9;
/// Groups 0–7 are the training set that mixtures are formed over.
pub const TRAINING_GROUPS: usize = 8;
/// The Sioux Falls group, used only for evaluation.
pub const EVALUATION_GROUP: usize = 8;
/// Total demand of every group, veh/h (paper §4.2).
pub const TOTAL_VEH_H: f64 = 5000.0;
/// Decimals of every committed rate: steps of 0.001 veh/h.
pub const DECIMALS: u32 = 3;

/// A scenario file, parameter or input that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
    /// A line of an input file (a pNEUMA or TNTP table) that cannot be used.
    #[error("{path}:{line}: {message}")]
    Line { path: String, line: usize, message: String },
    /// A whole file, or a parameter in it, that cannot be used.
    #[error("{path}: {message}")]
    File { path: String, message: String },
    /// Values that cannot be turned into a demand (e.g. nothing to normalize).
    #[error("{context}: {message}")]
    Invalid { context: String, message: String },
    #[error(transparent)]
    Grid(#[from] crate::grid::GridError),
    #[error(transparent)]
    Demand(#[from] DemandError),
    #[error(transparent)]
    Mix(#[from] MixError),
}

/// The file name of group `k` inside the scenarios folder.
pub fn group_file_name(k: usize) -> String {
    format!("group-{k}.csv")
}

/// The default folder of the committed groups, relative to the project root.
pub fn default_dir() -> PathBuf {
    PathBuf::from("configs/scenarios")
}

/// The nine committed groups.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioSet {
    /// Groups 0–8 in order.
    pub groups: Vec<OdMatrix>,
}

impl ScenarioSet {
    /// Reads `group-0.csv` … `group-8.csv` from `dir` and checks each against the grid.
    pub fn load(dir: &Path, grid: &Grid) -> Result<Self, ScenarioError> {
        let groups = (0..GROUPS)
            .map(|k| {
                let m = OdMatrix::load(&dir.join(group_file_name(k)), grid)?;
                m.validate(grid)?;
                Ok(m)
            })
            .collect::<Result<Vec<_>, ScenarioError>>()?;
        Ok(Self { groups })
    }

    /// Groups 0–7, the ones mixtures are formed over.
    pub fn training(&self) -> &[OdMatrix] {
        &self.groups[..TRAINING_GROUPS]
    }

    /// Group 8 (Sioux Falls), for evaluation only.
    pub fn evaluation(&self) -> &OdMatrix {
        &self.groups[EVALUATION_GROUP]
    }

    /// `λ_mix(w) = Σ_k w_k λ^(k)` over the training groups; see [`mix()`].
    pub fn mix(&self, weights: &[f64]) -> Result<OdMatrix, MixError> {
        mix(self.training(), weights)
    }
}

/// Scales non-negative `rates` to `total` and rounds them to `decimals` decimals so that the
/// rounded values sum to exactly `total` (largest remainders; ties go to the earlier entry in
/// row-major order). Zero entries stay zero.
pub fn normalize(rates: &[Vec<f64>], total: f64, decimals: u32, context: &str) -> Result<Vec<Vec<f64>>, ScenarioError> {
    let invalid = |message: String| ScenarioError::Invalid { context: context.to_owned(), message };
    if decimals > 6 {
        return Err(invalid(format!("{decimals} decimals is more than the 6 an OD file holds")));
    }
    let scale = 10f64.powi(decimals as i32);
    let units = (total * scale).round();
    if !(units.is_finite() && units > 0.0 && units < 2f64.powi(52)) {
        return Err(invalid(format!("total {total} veh/h cannot be split into steps of 10^-{decimals}")));
    }
    let mut sum = 0.0;
    for (o, row) in rates.iter().enumerate() {
        for (d, &v) in row.iter().enumerate() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(format!("rate ({o}, {d}) = {v} is not finite and non-negative")));
            }
            sum += v;
        }
    }
    if sum <= 0.0 {
        return Err(invalid("every rate is zero: there is nothing to normalize".into()));
    }
    // Floors of the exact shares, then one more unit to the largest remainders.
    let mut floors: Vec<Vec<u64>> = Vec::with_capacity(rates.len());
    let mut remainders: Vec<(f64, usize, usize)> = Vec::new();
    let mut assigned: u64 = 0;
    for (o, row) in rates.iter().enumerate() {
        let mut out = Vec::with_capacity(row.len());
        for (d, &v) in row.iter().enumerate() {
            let exact = v / sum * units;
            let floor = exact.floor();
            out.push(floor as u64);
            assigned += floor as u64;
            if v > 0.0 {
                remainders.push((exact - floor, o, d));
            }
        }
        floors.push(out);
    }
    // Stable sort: equal remainders keep row-major order.
    remainders.sort_by(|a, b| b.0.total_cmp(&a.0));
    let target = units as u64;
    if assigned <= target {
        for &(_, o, d) in remainders.iter().take((target - assigned) as usize) {
            floors[o][d] += 1;
        }
    } else {
        // Only rounding in `exact` can push the floors past the total; take the excess back
        // from the smallest remainders.
        let excess = (assigned - target) as usize;
        let picks: Vec<(usize, usize)> = remainders
            .iter()
            .rev()
            .filter(|&&(_, o, d)| floors[o][d] > 0)
            .take(excess)
            .map(|&(_, o, d)| (o, d))
            .collect();
        for (o, d) in picks {
            floors[o][d] -= 1;
        }
    }
    Ok(floors.iter().map(|row| row.iter().map(|&u| u as f64 / scale).collect()).collect())
}

/// The grid's outer-road labels, in order.
pub(crate) fn labels(grid: &Grid) -> Vec<String> {
    grid.outer.iter().map(|r| r.label()).collect()
}

/// Writes `text` to `path`, creating the folder.
pub(crate) fn write_file(path: &Path, text: &str) -> Result<(), ScenarioError> {
    let err = |source| ScenarioError::Write { path: path.display().to_string(), source };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    std::fs::write(path, text).map_err(err)
}

/// Reads a whole text file.
pub(crate) fn read_file(path: &Path) -> Result<String, ScenarioError> {
    std::fs::read_to_string(path).map_err(|source| ScenarioError::Read { path: path.display().to_string(), source })
}

/// One generated group, ready to be written.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratedGroup {
    pub id: usize,
    pub matrix: OdMatrix,
    /// Header lines (without the leading `# `).
    pub comments: Vec<String>,
}

impl GeneratedGroup {
    /// The file's exact text.
    pub fn to_csv(&self) -> String {
        let comments: Vec<&str> = self.comments.iter().map(String::as_str).collect();
        self.matrix.to_csv(&comments)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_hits_the_total_exactly_and_keeps_zeros() {
        let rates = vec![vec![0.0, 1.0, 1.0], vec![1.0, 0.0, 1.0], vec![1.0, 1.0, 0.0]];
        let out = normalize(&rates, 5000.0, 3, "test").unwrap();
        let units: u64 = out.iter().flatten().map(|v| (v * 1000.0).round() as u64).sum();
        assert_eq!(units, 5_000_000);
        assert!((0..3).all(|i| out[i][i] == 0.0));
        // 5000 / 6 = 833.3333…: four entries get 833.333, the two earliest one unit more.
        assert_eq!(out[0][1], 833.334);
        assert_eq!(out[0][2], 833.334);
        assert_eq!(out[2][1], 833.333);
    }

    #[test]
    fn normalize_rejects_what_cannot_be_scaled() {
        let zero = vec![vec![0.0; 2]; 2];
        assert!(normalize(&zero, 5000.0, 3, "zero").unwrap_err().to_string().contains("nothing to normalize"));
        let negative = vec![vec![0.0, -1.0], vec![1.0, 0.0]];
        assert!(normalize(&negative, 5000.0, 3, "neg").unwrap_err().to_string().contains("(0, 1)"));
        let ok = vec![vec![0.0, 1.0], vec![1.0, 0.0]];
        assert!(normalize(&ok, 5000.0, 7, "dec").is_err());
    }
}
