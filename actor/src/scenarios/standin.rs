//! The group-7 stand-in. pNEUMA may not be redistributed, so until the pipeline in [`super::pneuma`]
//! is run on real files, group 7 is built from what OpenStreetMap says about the roads where
//! traffic enters and leaves the Athens block: each outer road's weight is the sum over its real
//! OSM edges of `lanes × lane_weight[highway class]` (so the avenues carry far more than the side
//! streets), and
//!
//! `λ(o, d) = A_o · B_d / Σ_{d' ≠ o} B_d'`
//!
//! (every origin sends in proportion to its entry weight `A_o` and chooses among the other roads
//! in proportion to their exit weights `B_d`), normalized to 5000 veh/h. With `respect_one_way =
//! false` both `A` and `B` use the lanes of both directions, as the grid is a two-way
//! idealisation; with `true`, entries use only the edges toward the block and exits only those
//! away from it, as on the real one-way avenues. The table of edges is
//! `configs/scenarios/pneuma-standin.toml`.

use super::GeneratedGroup;
use super::{GROUPS, ScenarioError, labels, normalize, read_file};
use crate::demand::OdMatrix;
use crate::grid::Grid;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// The group the stand-in takes the place of.
pub const GROUP: usize = 7;

/// Whether an OSM edge runs toward the block or away from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EdgeDirection {
    In,
    Out,
}

/// One directed OSM edge at the border of the block.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OsmEdge {
    pub direction: EdgeDirection,
    /// OSM node ids of the edge's ends.
    pub from: u64,
    pub to: u64,
    /// OSM way id.
    pub way: u64,
    pub name: String,
    /// OSM `highway` class.
    pub highway: String,
    /// OSM `lanes`; `default_lanes` when OSM has none.
    pub lanes: Option<u32>,
}

/// One outer road and the OSM edges that stand for it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandinRoad {
    /// Outer-road label (`N0` …).
    pub road: String,
    pub street: String,
    pub edges: Vec<OsmEdge>,
}

/// `pneuma-standin.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandinConfig {
    pub respect_one_way: bool,
    pub default_lanes: u32,
    /// Relative weight of one lane of each OSM highway class.
    pub lane_weight: BTreeMap<String, f64>,
    pub road: Vec<StandinRoad>,
}

impl StandinConfig {
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = read_file(path)?;
        toml::from_str(&text)
            .map_err(|e| ScenarioError::File { path: path.display().to_string(), message: e.to_string() })
    }

    /// Entry and exit weight of every outer road, in the grid's order.
    pub fn weights(&self, grid: &Grid, file: &str) -> Result<Vec<[f64; 2]>, ScenarioError> {
        let err = |message: String| ScenarioError::File { path: file.to_owned(), message };
        let labels = labels(grid);
        let mut out: Vec<Option<[f64; 2]>> = vec![None; labels.len()];
        for road in &self.road {
            let k = labels.iter().position(|l| *l == road.road).ok_or_else(|| {
                err(format!("road `{}` is not an outer road of the grid ({})", road.road, labels.join(", ")))
            })?;
            let (mut entry, mut exit) = (0.0, 0.0);
            for e in &road.edges {
                let w = self.lane_weight.get(&e.highway).ok_or_else(|| {
                    err(format!(
                        "road {}: OSM way {} has highway class `{}`, which has no lane_weight",
                        road.road, e.way, e.highway
                    ))
                })?;
                if !(w.is_finite() && *w >= 0.0) {
                    return Err(err(format!("lane_weight.{} = {w} is not finite and non-negative", e.highway)));
                }
                let v = f64::from(e.lanes.unwrap_or(self.default_lanes)) * w;
                match e.direction {
                    EdgeDirection::In => entry += v,
                    EdgeDirection::Out => exit += v,
                }
            }
            let pair = if self.respect_one_way { [entry, exit] } else { [entry + exit, entry + exit] };
            if out[k].replace(pair).is_some() {
                return Err(err(format!("road {} is listed twice", road.road)));
            }
        }
        out.iter()
            .zip(&labels)
            .map(|(w, l)| {
                w.ok_or_else(|| err(format!("road {l} is missing (list it with `edges = []` if it has none)")))
            })
            .collect()
    }
}

/// Builds group 7 from the stand-in table; `file` is the name the header cites.
pub fn build(
    config: &StandinConfig,
    grid: &Grid,
    total: f64,
    decimals: u32,
    file: &str,
) -> Result<GeneratedGroup, ScenarioError> {
    let w = config.weights(grid, file)?;
    let n = w.len();
    let mut rates = vec![vec![0.0; n]; n];
    for (o, row) in rates.iter_mut().enumerate() {
        let others: f64 = (0..n).filter(|&d| d != o).map(|d| w[d][1]).sum();
        if others <= 0.0 {
            continue;
        }
        for (d, v) in row.iter_mut().enumerate() {
            if d != o {
                *v = w[o][0] * w[d][1] / others;
            }
        }
    }
    let rates = normalize(&rates, total, decimals, &format!("group {GROUP} stand-in ({file})"))?;
    let labels = labels(grid);
    let table: Vec<String> = config
        .road
        .iter()
        .filter_map(|r| {
            let k = labels.iter().position(|l| *l == r.road)?;
            Some(format!("{} {:.2}/{:.2} ({})", r.road, w[k][0], w[k][1], r.street))
        })
        .collect();
    let comments = vec![
        format!(
            "Demand group {GROUP} of {GROUPS}: pNEUMA-based pattern - STAND-IN (a training group). veh/h, rows = origins, columns = destinations."
        ),
        "No pNEUMA data is in this repository (its terms forbid redistribution). This stand-in weights where traffic".into(),
        format!("enters and leaves the Athens block by OpenStreetMap road class and lanes ({file}; data (c) OpenStreetMap"),
        "contributors, ODbL 1.0): lambda(o, d) = A_o * B_d / sum over d' != o of B_d'; see actor/src/scenarios/standin.rs.".into(),
        format!(
            "respect_one_way = {}; entry/exit weight (lanes x lane weight) per road: {}.",
            config.respect_one_way,
            table.join("; ")
        ),
        "To use real data: `actor scenarios pneuma FILES... --out configs/scenarios/group-7.csv`, then set".into(),
        "[group7] source = \"external\" in configs/scenarios/generate.toml.".into(),
        format!("Normalized to {total} veh/h, rounded to {decimals} decimals by largest remainders; zero diagonal."),
    ];
    Ok(GeneratedGroup { id: GROUP, matrix: OdMatrix { labels, rates }, comments })
}
