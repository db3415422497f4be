//! The synthetic groups 0–6, rebuilt deterministically from `configs/scenarios/generate.toml`
//! (the patterns are defined in the [module documentation](super)), and the generator that also
//! writes the group-7 stand-in.

use super::{DECIMALS, GROUPS, GeneratedGroup, ScenarioError, TOTAL_VEH_H, labels, normalize, read_file, standin};
use crate::demand::OdMatrix;
use crate::grid::{Grid, OuterRoad, Side};
use crate::rng::SplitMix64;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Ids of the synthetic groups.
pub const SYNTHETIC_GROUPS: std::ops::Range<usize> = 0..7;

/// A compass direction in grid terms (north = decreasing row, east = increasing column).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Direction {
    North,
    NorthEast,
    East,
    SouthEast,
    South,
    SouthWest,
    West,
    NorthWest,
}

impl Direction {
    /// Unit vector in grid units (row, col).
    pub fn vector(self) -> [f64; 2] {
        let d = std::f64::consts::FRAC_1_SQRT_2;
        match self {
            Direction::North => [-1.0, 0.0],
            Direction::NorthEast => [-d, d],
            Direction::East => [0.0, 1.0],
            Direction::SouthEast => [d, d],
            Direction::South => [1.0, 0.0],
            Direction::SouthWest => [d, -d],
            Direction::West => [0.0, -1.0],
            Direction::NorthWest => [-d, -d],
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Direction::North => "north",
            Direction::NorthEast => "north-east",
            Direction::East => "east",
            Direction::SouthEast => "south-east",
            Direction::South => "south",
            Direction::SouthWest => "south-west",
            Direction::West => "west",
            Direction::NorthWest => "north-west",
        }
    }
}

/// The spatial structure of a synthetic group (see the module documentation of `scenarios`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Pattern {
    /// `f = 1`.
    Uniform,
    /// `f = 1 + strength·p(o, d)`: toward the central area.
    Inbound { strength: f64 },
    /// `f = 1 + strength·(1 − p(o, d))`: away from the central area.
    Outbound { strength: f64 },
    /// `f = 1 + strength·a(o, d)` between two directions, with membership sharpness `s`.
    Axis { ends: [Direction; 2], strength: f64, sharpness: f64 },
}

impl Pattern {
    fn describe(&self) -> String {
        match self {
            Pattern::Uniform => "uniform, f = 1".into(),
            Pattern::Inbound { strength } => format!("inbound, f = 1 + {strength}·p(o, d)"),
            Pattern::Outbound { strength } => format!("outbound, f = 1 + {strength}·(1 - p(o, d))"),
            Pattern::Axis { ends, strength, sharpness } => format!(
                "axis {}-{}, f = 1 + {strength}·a(o, d), membership sharpness s = {sharpness}",
                ends[0].name(),
                ends[1].name()
            ),
        }
    }
}

/// One synthetic group's parameters.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticGroup {
    pub id: usize,
    pub name: String,
    /// ε: each weight is multiplied by `1 + ε·(2u − 1)`; in [0, 1).
    pub perturbation: f64,
    pub pattern: Pattern,
}

/// Where group 7 comes from.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "source", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Group7 {
    /// The OpenStreetMap stand-in, built from this parameter file (relative to generate.toml).
    Standin { file: PathBuf },
    /// `group-7.csv` was made by `actor scenarios pneuma` from real files: leave it alone.
    External,
}

/// `generate.toml`: everything `actor scenarios generate` needs.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorConfig {
    /// Total of every group, veh/h.
    pub total_veh_h: f64,
    /// Decimals of the written rates.
    pub decimals: u32,
    /// Seed of the perturbations (stream = group id).
    pub seed: u64,
    pub group7: Group7,
    pub group: Vec<SyntheticGroup>,
}

impl GeneratorConfig {
    /// Reads and validates the parameter file; a relative `group7.file` becomes relative to it.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let name = path.display().to_string();
        let text = read_file(path)?;
        let mut config: GeneratorConfig =
            toml::from_str(&text).map_err(|e| ScenarioError::File { path: name.clone(), message: e.to_string() })?;
        if let Group7::Standin { file } = &mut config.group7
            && file.is_relative()
        {
            *file = path.parent().unwrap_or(Path::new(".")).join(&*file);
        }
        config.validate().map_err(|message| ScenarioError::File { path: name, message })?;
        Ok(config)
    }

    fn validate(&self) -> Result<(), String> {
        if self.total_veh_h != TOTAL_VEH_H {
            return Err(format!("total_veh_h must be {TOTAL_VEH_H} (paper §4.2), got {}", self.total_veh_h));
        }
        if self.decimals != DECIMALS {
            return Err(format!("decimals must be {DECIMALS}, got {}", self.decimals));
        }
        let ids: Vec<usize> = self.group.iter().map(|g| g.id).collect();
        if ids != SYNTHETIC_GROUPS.collect::<Vec<_>>() {
            return Err(format!("[[group]] ids must be 0 to 6 in order, got {ids:?}"));
        }
        for g in &self.group {
            let field = |message: String| format!("group {}: {message}", g.id);
            if !(g.perturbation.is_finite() && (0.0..1.0).contains(&g.perturbation)) {
                return Err(field(format!("perturbation must be in [0, 1), got {}", g.perturbation)));
            }
            let strength = match &g.pattern {
                Pattern::Uniform => 0.0,
                Pattern::Inbound { strength } | Pattern::Outbound { strength } => *strength,
                Pattern::Axis { ends, strength, sharpness } => {
                    if ends[0] == ends[1] {
                        return Err(field("the two ends of an axis must differ".into()));
                    }
                    if !(sharpness.is_finite() && *sharpness > 0.0) {
                        return Err(field(format!("sharpness must be a finite number above 0, got {sharpness}")));
                    }
                    *strength
                }
            };
            if !(strength.is_finite() && strength >= 0.0) {
                return Err(field(format!("strength must be finite and non-negative, got {strength}")));
            }
        }
        Ok(())
    }
}

/// Builds groups 0–6 and, unless group 7 is external, the group-7 stand-in. `params` is the
/// name the headers cite for the parameter file.
pub fn generate(config: &GeneratorConfig, grid: &Grid, params: &str) -> Result<Vec<GeneratedGroup>, ScenarioError> {
    let mut out = Vec::new();
    for g in &config.group {
        let weights = pattern_weights(grid, &g.pattern, &format!("group {}", g.id))?;
        let rates = perturb(weights, g.perturbation, config.seed, g.id as u64);
        let rates = normalize(&rates, config.total_veh_h, config.decimals, &format!("group {}", g.id))?;
        let comments = vec![
            format!(
                "Demand group {} of {GROUPS}: {} (synthetic; a training group). veh/h, rows = origins, columns = destinations.",
                g.id, g.name
            ),
            format!(
                "Made by `actor scenarios generate` from {params}; the definitions are in actor/src/scenarios/mod.rs."
            ),
            format!("Pattern: {}.", g.pattern.describe()),
            format!(
                "Perturbation: each weight times 1 + {}·(2u - 1), u uniform from SplitMix64::stream(seed {}, stream {}), row by row.",
                g.perturbation, config.seed, g.id
            ),
            format!(
                "Normalized to {} veh/h, rounded to {} decimals by largest remainders; zero diagonal.",
                config.total_veh_h, config.decimals
            ),
        ];
        out.push(GeneratedGroup { id: g.id, matrix: OdMatrix { labels: labels(grid), rates }, comments });
    }
    if let Group7::Standin { file } = &config.group7 {
        let standin = standin::StandinConfig::load(file)?;
        let name = file.file_name().map_or_else(|| file.display().to_string(), |n| n.to_string_lossy().into_owned());
        out.push(standin::build(&standin, grid, config.total_veh_h, config.decimals, &name)?);
    }
    Ok(out)
}

/// Writes each group to `dir/group-K.csv`; returns the paths written.
pub fn write_groups(dir: &Path, groups: &[GeneratedGroup]) -> Result<Vec<PathBuf>, ScenarioError> {
    groups
        .iter()
        .map(|g| {
            let path = dir.join(super::group_file_name(g.id));
            super::write_file(&path, &g.to_csv())?;
            Ok(path)
        })
        .collect()
}

/// Far end of an outer road in grid units (row, col).
pub fn stub(road: &OuterRoad, rows: usize, cols: usize) -> [f64; 2] {
    let (r, c) = (road.row as f64, road.col as f64);
    match road.side {
        Side::North => [-1.0, c],
        Side::South => [rows as f64, c],
        Side::West => [r, -1.0],
        Side::East => [r, cols as f64],
    }
}

/// Membership `m_D(road) = max(0, cos ∠(stub − centre, D))^s`.
pub fn membership(grid: &Grid, road: &OuterRoad, direction: Direction, sharpness: f64) -> f64 {
    let s = stub(road, grid.rows, grid.cols);
    let v = [s[0] - (grid.rows as f64 - 1.0) / 2.0, s[1] - (grid.cols as f64 - 1.0) / 2.0];
    let dir = direction.vector();
    let cos = (v[0] * dir[0] + v[1] * dir[1]) / v[0].hypot(v[1]);
    cos.max(0.0).powf(sharpness)
}

/// Share of the monotone lattice paths from intersection `a` to `b` (the shortest routes in
/// edge count) that pass through the central area (an interior intersection).
pub fn central_share(grid: &Grid, a: (usize, usize), b: (usize, usize)) -> f64 {
    let interior = |r: usize, c: usize| r > 0 && r + 1 < grid.rows && c > 0 && c + 1 < grid.cols;
    let (dr, dc) = (a.0.abs_diff(b.0), a.1.abs_diff(b.1));
    let cell = |i: usize, j: usize| {
        let r = if b.0 >= a.0 { a.0 + i } else { a.0 - i };
        let c = if b.1 >= a.1 { a.1 + j } else { a.1 - j };
        (r, c)
    };
    let mut all = vec![vec![0.0f64; dc + 1]; dr + 1];
    let mut avoiding = vec![vec![0.0f64; dc + 1]; dr + 1];
    for i in 0..=dr {
        for j in 0..=dc {
            let (from_all, from_avoid) = if i == 0 && j == 0 {
                (1.0, 1.0)
            } else {
                let up = if i > 0 { (all[i - 1][j], avoiding[i - 1][j]) } else { (0.0, 0.0) };
                let left = if j > 0 { (all[i][j - 1], avoiding[i][j - 1]) } else { (0.0, 0.0) };
                (up.0 + left.0, up.1 + left.1)
            };
            let (r, c) = cell(i, j);
            all[i][j] = from_all;
            avoiding[i][j] = if interior(r, c) { 0.0 } else { from_avoid };
        }
    }
    1.0 - avoiding[dr][dc] / all[dr][dc]
}

/// The unperturbed weights `f(o, d)` of a pattern; zero on the diagonal.
pub fn pattern_weights(grid: &Grid, pattern: &Pattern, context: &str) -> Result<Vec<Vec<f64>>, ScenarioError> {
    let roads = &grid.outer;
    let n = roads.len();
    let mut f = vec![vec![0.0; n]; n];
    let pairs = || (0..n).flat_map(move |o| (0..n).filter(move |&d| d != o).map(move |d| (o, d)));
    match pattern {
        Pattern::Uniform => pairs().for_each(|(o, d)| f[o][d] = 1.0),
        Pattern::Inbound { strength } | Pattern::Outbound { strength } => {
            let inbound = matches!(pattern, Pattern::Inbound { .. });
            for (o, d) in pairs() {
                let p = central_share(grid, (roads[o].row, roads[o].col), (roads[d].row, roads[d].col));
                f[o][d] = 1.0 + strength * if inbound { p } else { 1.0 - p };
            }
        }
        Pattern::Axis { ends, strength, sharpness } => {
            let m = |k: usize, e: usize| membership(grid, &roads[k], ends[e], *sharpness);
            let a = |o: usize, d: usize| m(o, 0) * m(d, 1) + m(o, 1) * m(d, 0);
            let max = pairs().map(|(o, d)| a(o, d)).fold(0.0, f64::max);
            if max <= 0.0 {
                return Err(ScenarioError::Invalid {
                    context: context.to_owned(),
                    message: "no OD pair runs between the two ends of the axis".into(),
                });
            }
            for (o, d) in pairs() {
                f[o][d] = 1.0 + strength * a(o, d) / max;
            }
        }
    }
    Ok(f)
}

/// Multiplies each off-diagonal weight by `1 + ε·(2u − 1)`, drawing `u` row by row.
fn perturb(mut weights: Vec<Vec<f64>>, epsilon: f64, seed: u64, stream: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64::stream(seed, stream);
    for (o, row) in weights.iter_mut().enumerate() {
        for (d, w) in row.iter_mut().enumerate() {
            if o != d {
                *w *= 1.0 + epsilon * (2.0 * rng.next_f64() - 1.0);
            }
        }
    }
    weights
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Geometry, NetworkConfig};

    fn grid() -> Grid {
        let config = NetworkConfig { geometry: Geometry::Regular { spacing_m: 100.0 }, ..Default::default() };
        // A regular 3 × 3 grid is always valid.
        Grid::from_config(&config).unwrap()
    }

    fn index(g: &Grid, label: &str) -> usize {
        g.outer.iter().position(|r| r.label() == label).unwrap()
    }

    #[test]
    fn central_shares_match_the_documented_examples() {
        let g = grid();
        let share = |o: &str, d: &str| {
            let (a, b) = (&g.outer[index(&g, o)], &g.outer[index(&g, d)]);
            central_share(&g, (a.row, a.col), (b.row, b.col))
        };
        assert_eq!(share("N1", "S1"), 1.0);
        assert_eq!(share("W1", "E1"), 1.0);
        assert!((share("N0", "S2") - 4.0 / 6.0).abs() < 1e-12);
        assert_eq!(share("N1", "E1"), 0.5);
        assert_eq!(share("N0", "S0"), 0.0);
        assert_eq!(share("N0", "E0"), 0.0);
        assert_eq!(share("N0", "N2"), 0.0);
    }

    #[test]
    fn memberships_match_the_documented_examples() {
        let g = grid();
        let m = |label: &str| membership(&g, &g.outer[index(&g, label)], Direction::North, 2.0);
        assert!((m("N1") - 1.0).abs() < 1e-12);
        assert!((m("N0") - 0.8).abs() < 1e-12 && (m("N2") - 0.8).abs() < 1e-12);
        assert!((m("W0") - 0.2).abs() < 1e-12 && (m("E0") - 0.2).abs() < 1e-12);
        assert_eq!(m("W1"), 0.0);
        assert_eq!(m("S1"), 0.0);
    }

    #[test]
    fn each_pattern_favours_its_pairs() {
        let g = grid();
        let w = |p: &Pattern, o: &str, d: &str| pattern_weights(&g, p, "t").unwrap()[index(&g, o)][index(&g, d)];
        let inbound = Pattern::Inbound { strength: 4.0 };
        assert!(w(&inbound, "N1", "S1") > w(&inbound, "N0", "W0"));
        let outbound = Pattern::Outbound { strength: 4.0 };
        assert!(w(&outbound, "N1", "S1") < w(&outbound, "N0", "W0"));
        let ns = Pattern::Axis { ends: [Direction::North, Direction::South], strength: 6.0, sharpness: 2.0 };
        assert_eq!(w(&ns, "N1", "S1"), 7.0);
        assert_eq!(w(&ns, "S1", "N1"), 7.0);
        assert!(w(&ns, "W1", "E1") == 1.0);
        let nw = Pattern::Axis { ends: [Direction::NorthWest, Direction::SouthEast], strength: 8.0, sharpness: 4.0 };
        assert!(w(&nw, "N0", "E2") > w(&nw, "N1", "S1"));
        assert!(w(&nw, "N2", "S0") < w(&nw, "N0", "S2"));
        assert!(pattern_weights(&g, &inbound, "t").unwrap().iter().enumerate().all(|(i, r)| r[i] == 0.0));
    }
}
