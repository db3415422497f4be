//! Demand: OD matrices over the outer roads, shortest-path routes, and Poisson arrivals that the
//! environment inserts through the backend while the simulation runs (so the demand can change
//! at any second, as the scheduler's mixtures do every 600 s).
//!
//! Routes follow shortest paths in edge count; when several paths tie, each vehicle draws one
//! uniformly at random among all of them (counted exactly, never enumerated). Arrivals are
//! Poisson per OD pair per second.

use crate::grid::Grid;
use crate::network::{EdgeId, Network};
use crate::rng::SplitMix64;
use rustc_hash::FxHashMap;
use std::path::Path;

/// An OD matrix file or value that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DemandError {
    #[error("cannot read OD matrix {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Line { path: String, line: usize, message: String },
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("OD matrix row {origin}, column {destination}: {message}")]
    Value { origin: String, destination: String, message: String },
    #[error("OD matrix has {rows} × {cols} entries, the grid has {expected} outer roads")]
    Shape { rows: usize, cols: usize, expected: usize },
}

/// Trips per hour between outer roads: `rates[o][d]` veh/h from road o to road d, in the
/// grid's outer-road order (see `grid`).
#[derive(Debug, Clone, PartialEq)]
pub struct OdMatrix {
    pub labels: Vec<String>,
    pub rates: Vec<Vec<f64>>,
}

impl OdMatrix {
    /// The paper's baseline: `per_origin` veh/h from every origin, destinations uniform over the others.
    pub fn uniform(grid: &Grid, per_origin: f64) -> Self {
        let n = grid.outer.len();
        let each = if n > 1 { per_origin / (n - 1) as f64 } else { 0.0 };
        let rates = (0..n).map(|o| (0..n).map(|d| if o == d { 0.0 } else { each }).collect()).collect();
        Self { labels: grid.outer.iter().map(|r| r.label()).collect(), rates }
    }

    /// The paper's baseline demand: 400 veh/h per origin, 4800 veh/h on the 3 × 3 grid.
    pub fn baseline(grid: &Grid) -> Self {
        Self::uniform(grid, 400.0)
    }

    pub fn total(&self) -> f64 {
        self.rates.iter().flatten().sum()
    }

    /// Checks shape, finiteness and signs; errors name the row and column.
    pub fn validate(&self, grid: &Grid) -> Result<(), DemandError> {
        let expected = grid.outer.len();
        let cols = self.rates.iter().map(Vec::len).find(|&c| c != expected).unwrap_or(expected);
        if self.rates.len() != expected || cols != expected || self.labels.len() != expected {
            return Err(DemandError::Shape { rows: self.rates.len(), cols, expected });
        }
        for (o, row) in self.rates.iter().enumerate() {
            for (d, &v) in row.iter().enumerate() {
                if !v.is_finite() || v < 0.0 {
                    return Err(DemandError::Value {
                        origin: self.labels[o].clone(),
                        destination: self.labels[d].clone(),
                        message: format!("{v} is not a finite, non-negative rate"),
                    });
                }
            }
        }
        Ok(())
    }

    /// Reads a CSV file: `#` comments, a header `origin,<labels…>`, then one row per origin.
    pub fn load(path: &Path, grid: &Grid) -> Result<Self, DemandError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| DemandError::Read { path: name.clone(), source })?;
        Self::parse(&text, &name, grid)
    }

    pub fn parse(text: &str, name: &str, grid: &Grid) -> Result<Self, DemandError> {
        let labels: Vec<String> = grid.outer.iter().map(|r| r.label()).collect();
        let n = labels.len();
        let mut rates: Vec<Option<Vec<f64>>> = vec![None; n];
        let mut header_seen = false;
        for (line_no, fields) in crate::config::csv_records(text) {
            let err = |message: String| DemandError::Line { path: name.to_owned(), line: line_no, message };
            if !header_seen {
                header_seen = true;
                let expected: Vec<&str> = std::iter::once("origin").chain(labels.iter().map(String::as_str)).collect();
                if fields != expected {
                    return Err(err(format!("header must be `{}`", expected.join(","))));
                }
                continue;
            }
            let origin = labels.iter().position(|l| l == fields[0]).ok_or_else(|| {
                err(format!("row label `{}` is not an outer road ({})", fields[0], labels.join(", ")))
            })?;
            if fields.len() != n + 1 {
                return Err(err(format!("row {} has {} values, expected {n}", fields[0], fields.len() - 1)));
            }
            let mut row = Vec::with_capacity(n);
            for (d, field) in fields[1..].iter().enumerate() {
                match field.parse::<f64>() {
                    Ok(v) if v.is_finite() && v >= 0.0 => row.push(v),
                    _ => {
                        return Err(err(format!(
                            "row {}, column {}: `{field}` is not a finite, non-negative veh/h value",
                            fields[0], labels[d]
                        )));
                    }
                }
            }
            if rates[origin].replace(row).is_some() {
                return Err(err(format!("row {} is given twice", fields[0])));
            }
        }
        if !header_seen {
            return Err(DemandError::File { path: name.to_owned(), message: "no header line".into() });
        }
        let rates = rates
            .into_iter()
            .enumerate()
            .map(|(o, row)| {
                row.ok_or_else(|| DemandError::File {
                    path: name.to_owned(),
                    message: format!("no row for origin {}", labels[o]),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { labels, rates })
    }

    /// The matrix as CSV, in the format [`OdMatrix::parse`] reads.
    pub fn to_csv(&self, comments: &[&str]) -> String {
        let mut out = String::new();
        for c in comments {
            out.push_str(&format!("# {c}\n"));
        }
        out.push_str("origin,");
        out.push_str(&self.labels.join(","));
        out.push('\n');
        for (label, row) in self.labels.iter().zip(&self.rates) {
            out.push_str(label);
            for v in row {
                out.push_str(&format!(",{v:.6}"));
            }
            out.push('\n');
        }
        out
    }
}

/// Shortest paths in edge count from every origin to every destination.
#[derive(Debug, Clone)]
pub struct Routes {
    /// `dist[d][e]`: edges still to travel from edge e to destination road d's outbound edge.
    dist: Vec<Vec<u32>>,
    /// `count[d][e]`: number of shortest paths from edge e to that edge (as f64: exact to 2^53).
    count: Vec<Vec<f64>>,
    next: Vec<Vec<EdgeId>>,
    inbound: Vec<EdgeId>,
    outbound: Vec<EdgeId>,
}

impl Routes {
    pub fn new(network: &Network) -> Self {
        let m = network.edges.len();
        let next: Vec<Vec<EdgeId>> = network.edges.iter().map(|e| e.next.iter().map(|&(_, n)| n).collect()).collect();
        let mut prev = vec![Vec::new(); m];
        for (e, succ) in next.iter().enumerate() {
            for &n in succ {
                prev[n].push(e);
            }
        }
        let mut dist = Vec::new();
        let mut count = Vec::new();
        for &target in &network.outbound {
            let mut d = vec![u32::MAX; m];
            let mut order = vec![target];
            d[target] = 0;
            let mut head = 0;
            while head < order.len() {
                let e = order[head];
                head += 1;
                for &p in &prev[e] {
                    if d[p] == u32::MAX {
                        d[p] = d[e] + 1;
                        order.push(p);
                    }
                }
            }
            let mut c = vec![0.0; m];
            c[target] = 1.0;
            for &e in order.iter().skip(1) {
                c[e] = next[e].iter().filter(|&&n| d[n] != u32::MAX && d[n] + 1 == d[e]).map(|&n| c[n]).sum();
            }
            dist.push(d);
            count.push(c);
        }
        Self { dist, count, next, inbound: network.inbound.clone(), outbound: network.outbound.clone() }
    }

    /// Whether any route leads from origin road `o` to destination road `d`.
    pub fn connected(&self, o: usize, d: usize) -> bool {
        self.dist[d][self.inbound[o]] != u32::MAX
    }

    /// Number of distinct shortest paths from `o` to `d`.
    pub fn path_count(&self, o: usize, d: usize) -> f64 {
        self.count[d][self.inbound[o]]
    }

    /// Draws one shortest path from `o` to `d`, uniformly among all of them.
    pub fn sample(&self, o: usize, d: usize, rng: &mut SplitMix64, path: &mut Vec<EdgeId>) {
        path.clear();
        let (dist, count) = (&self.dist[d], &self.count[d]);
        let mut e = self.inbound[o];
        path.push(e);
        while e != self.outbound[d] {
            let options = self.next[e].iter().copied().filter(|&n| dist[n] != u32::MAX && dist[n] + 1 == dist[e]);
            let mut pick = rng.next_f64() * count[e];
            let mut chosen = None;
            for n in options {
                chosen = Some(n);
                pick -= count[n];
                if pick < 0.0 {
                    break;
                }
            }
            // A connected pair always has a next edge on a shortest path; the caller checks `connected`.
            e = chosen.expect("origin is connected to destination");
            path.push(e);
        }
    }

    /// Expected vehicles per hour on every turn `(from edge, to edge)` under `matrix`, with
    /// ties split uniformly as [`Routes::sample`] does.
    pub fn turn_flows(&self, matrix: &OdMatrix) -> FxHashMap<(EdgeId, EdgeId), f64> {
        let mut flows = FxHashMap::default();
        for (o, row) in matrix.rates.iter().enumerate() {
            for (d, &rate) in row.iter().enumerate() {
                if rate <= 0.0 || !self.connected(o, d) {
                    continue;
                }
                let (dist, count) = (&self.dist[d], &self.count[d]);
                let src = self.inbound[o];
                // Paths from src reaching each edge, layer by layer along the shortest-path DAG.
                let mut layer: FxHashMap<EdgeId, f64> = FxHashMap::default();
                layer.insert(src, 1.0);
                while !layer.is_empty() {
                    let mut next_layer: FxHashMap<EdgeId, f64> = FxHashMap::default();
                    for (&e, &reach) in &layer {
                        for &n in &self.next[e] {
                            if dist[n] != u32::MAX && dist[n] + 1 == dist[e] {
                                let share = reach * count[n] / count[src];
                                *flows.entry((e, n)).or_insert(0.0) += rate * share;
                                *next_layer.entry(n).or_insert(0.0) += reach;
                            }
                        }
                    }
                    layer = next_layer;
                }
            }
        }
        flows
    }
}

/// One vehicle to insert now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Arrival {
    /// Vehicle number; its SUMO id is `v<number>`.
    pub vehicle: u64,
    pub origin: usize,
    pub destination: usize,
    /// Index into [`DemandGenerator::route_edges`].
    pub route: usize,
    /// Whether this route is new and must be added to the simulation first.
    pub new_route: bool,
}

/// Poisson arrivals per OD pair per second.
#[derive(Debug, Clone)]
pub struct DemandGenerator {
    routes: Routes,
    matrix: OdMatrix,
    rng: SplitMix64,
    next_vehicle: u64,
    known: FxHashMap<Vec<EdgeId>, usize>,
    route_edges: Vec<Vec<EdgeId>>,
    scratch: Vec<EdgeId>,
}

impl DemandGenerator {
    pub fn new(routes: Routes, matrix: OdMatrix, seed: u64) -> Self {
        Self {
            routes,
            matrix,
            rng: SplitMix64::stream(seed, 0x00DE_3A4D),
            next_vehicle: 0,
            known: FxHashMap::default(),
            route_edges: Vec::new(),
            scratch: Vec::new(),
        }
    }

    pub fn matrix(&self) -> &OdMatrix {
        &self.matrix
    }

    pub fn routes(&self) -> &Routes {
        &self.routes
    }

    /// Changes the demand from the next second on; vehicles already inserted keep their routes.
    pub fn set_matrix(&mut self, matrix: OdMatrix) {
        self.matrix = matrix;
    }

    /// Edges of route `k`.
    pub fn route_edges(&self, k: usize) -> &[EdgeId] {
        &self.route_edges[k]
    }

    /// Draws the vehicles that arrive during the next `seconds`.
    pub fn arrivals(&mut self, seconds: f64, out: &mut Vec<Arrival>) {
        out.clear();
        for o in 0..self.matrix.rates.len() {
            for d in 0..self.matrix.rates[o].len() {
                let rate = self.matrix.rates[o][d];
                if rate <= 0.0 || !self.routes.connected(o, d) {
                    continue;
                }
                for _ in 0..self.rng.poisson(rate * seconds / 3600.0) {
                    self.routes.sample(o, d, &mut self.rng, &mut self.scratch);
                    let (route, new_route) = match self.known.get(&self.scratch) {
                        Some(&k) => (k, false),
                        None => {
                            let k = self.route_edges.len();
                            self.known.insert(self.scratch.clone(), k);
                            self.route_edges.push(self.scratch.clone());
                            (k, true)
                        }
                    };
                    out.push(Arrival { vehicle: self.next_vehicle, origin: o, destination: d, route, new_route });
                    self.next_vehicle += 1;
                }
            }
        }
    }
}
