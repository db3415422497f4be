//! Group 8, for evaluation only: the demand that the Sioux Falls OD table (TNTP; LeBlanc et al.
//! 1975) puts on a 3 × 3 subnetwork of the Sioux Falls graph.
//!
//! **Subnetwork** (`configs/siouxfalls/subarea.toml`). By the node coordinates (TNTP
//! `SiouxFalls_node.tntp`, longitude and latitude), the nodes 11 10 16 / 14 15 19 / 23 22 20 form
//! the closest match to our grid: three rows (north to south) and three columns (west to east)
//! in which every pair of neighbours is joined both ways, directly or, for 16–19, through node 17
//! half-way along the east column (a *mid-block* node; its link to 10 stays inside the area).
//!
//! **Boundary.** The subarea is those ten nodes. Every link between a node inside and a node
//! outside feeds one outer road: among the outer roads of the inside node's intersection (for a
//! mid-block node, of both its intersections), the one whose outward direction (grid north, east,
//! south or west, from the nine nodes' mean row and column vectors) is closest to the bearing of
//! the link. An intersection in the middle has no outer road; a boundary link there is an error.
//!
//! **Trips.** Every OD flow follows all its shortest paths by free-flow time, split equally among
//! ties. Each maximal run of a path's nodes inside the subarea is one trip, from the outer road of
//! the link by which it enters to that of the link by which it leaves. A trip that starts at a
//! zone inside the subarea enters by the outer road nearest to that zone in grid units (stubs as
//! in the [module documentation](super); a mid-block node sits half-way between its
//! intersections), other than the road it leaves by, split equally among ties; a trip that ends
//! inside leaves likewise by the nearest road other than the one it entered by. (Without the
//! exception, the many trips between zone 10 and the north would be U-turns at N1.) The resulting
//! flows are normalized to 5000 veh/h.

use super::GeneratedGroup;
use super::synthetic::stub;
use super::{GROUPS, ScenarioError, labels, normalize, read_file};
use crate::demand::OdMatrix;
use crate::grid::{Grid, Side};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub use super::tntp::{Link, NET_FILE, NODE_FILE, TRIPS_FILE, Tntp, read_net, read_nodes, read_trips};

/// The group this module derives.
pub const GROUP: usize = 8;
/// The subarea file beside the TNTP tables.
pub const SUBAREA_FILE: &str = "subarea.toml";

/// A node inside the subarea on the link between two neighbouring intersections.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MidBlock {
    pub node: u32,
    pub between: [u32; 2],
}

/// `subarea.toml`: which Sioux Falls nodes stand for our intersections.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Subarea {
    /// `grid[row][col]`, rows from north to south, columns from west to east.
    pub grid: Vec<Vec<u32>>,
    #[serde(default)]
    pub mid_block: Vec<MidBlock>,
}

impl Subarea {
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        toml::from_str(&read_file(path)?)
            .map_err(|e| ScenarioError::File { path: path.display().to_string(), message: e.to_string() })
    }
}

/// A boundary link and the outer road it feeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Feeder {
    pub inside: u32,
    pub outside: u32,
    pub road: String,
}

/// The outer roads a trip that starts or ends at an inside zone is given (when no road is
/// excluded), with shares.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ZoneRoads {
    pub zone: u32,
    pub roads: Vec<(String, f64)>,
}

/// Group 8 and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct Derivation {
    pub group: GeneratedGroup,
    pub feeders: Vec<Feeder>,
    pub zones: Vec<ZoneRoads>,
    /// All OD flow in the table, the part whose paths touch the subarea, and the part dropped
    /// because a pass would enter and leave by the same road.
    pub total_flow: f64,
    pub touching_flow: f64,
    pub dropped_flow: f64,
}

/// The TNTP graph: node ids in table order and each node's outgoing links by free-flow time.
struct Graph {
    ids: Vec<u32>,
    adjacency: Vec<Vec<(usize, f64)>>,
}

impl Graph {
    fn new(tntp: &Tntp, name: &str) -> Result<Self, ScenarioError> {
        let ids: Vec<u32> = tntp.nodes.iter().map(|n| n.0).collect();
        let mut graph = Self { adjacency: vec![Vec::new(); ids.len()], ids };
        for l in &tntp.links {
            let (from, to) = (graph.index(l.from, name)?, graph.index(l.to, name)?);
            graph.adjacency[from].push((to, l.free_flow_time));
        }
        Ok(graph)
    }

    fn len(&self) -> usize {
        self.ids.len()
    }

    fn index(&self, id: u32, name: &str) -> Result<usize, ScenarioError> {
        self.ids.iter().position(|&x| x == id).ok_or_else(|| error(name, format!("node {id} is not in the network")))
    }

    /// Whether `a` and `b` are joined both ways.
    fn linked(&self, a: usize, b: usize) -> bool {
        self.adjacency[a].iter().any(|&(x, _)| x == b) && self.adjacency[b].iter().any(|&(x, _)| x == a)
    }
}

/// An error in the subarea file `name`.
fn error(name: &str, message: String) -> ScenarioError {
    ScenarioError::File { path: name.to_owned(), message }
}

/// The subarea resolved against the graph.
struct Area {
    /// Node index → fractional grid position (row, col), for nodes inside.
    cell: Vec<Option<[f64; 2]>>,
    /// Node index → the intersections (row, col) whose outer roads it may feed.
    home: Vec<Vec<(usize, usize)>>,
    /// `at[row][col]`: the node index of each intersection.
    at: Vec<Vec<usize>>,
}

impl Area {
    fn inside(&self, k: usize) -> bool {
        self.cell[k].is_some()
    }

    /// The outer roads nearest to inside node `k` in grid units, other than `exclude`, with
    /// equal shares among ties (none for a node outside). `stubs` are the roads' grid positions.
    fn nearest(&self, stubs: &[[f64; 2]], k: usize, exclude: Option<usize>) -> Vec<(usize, f64)> {
        let Some(p) = self.cell[k] else { return Vec::new() };
        let d: Vec<(usize, f64)> = stubs
            .iter()
            .enumerate()
            .filter(|&(r, _)| Some(r) != exclude)
            .map(|(r, s)| (r, (s[0] - p[0]).hypot(s[1] - p[1])))
            .collect();
        let min = d.iter().map(|x| x.1).fold(f64::INFINITY, f64::min);
        let best: Vec<usize> = d.iter().filter(|x| x.1 - min < 1e-9).map(|x| x.0).collect();
        let share = 1.0 / best.len() as f64;
        best.into_iter().map(|r| (r, share)).collect()
    }
}

/// Derives group 8 from the TNTP tables and `subarea.toml` in `dir`.
pub fn derive(dir: &Path, grid: &Grid) -> Result<Derivation, ScenarioError> {
    let tntp = Tntp::load(dir)?;
    let subarea_path = dir.join(SUBAREA_FILE);
    let subarea = Subarea::load(&subarea_path)?;
    derive_from(&tntp, &subarea, &subarea_path.display().to_string(), grid)
}

/// Derives group 8 from already read tables; `subarea_name` is cited in errors.
///
/// In five steps: the subarea on the graph (`resolve_area`), the grid's axes on the map
/// (`GridAxes::new`), the outer road of every boundary link (`feeders`), the roads of the inside
/// zones (`Area::nearest`), and the assignment of every OD flow (`assign`).
pub fn derive_from(
    tntp: &Tntp,
    subarea: &Subarea,
    subarea_name: &str,
    grid: &Grid,
) -> Result<Derivation, ScenarioError> {
    let graph = Graph::new(tntp, subarea_name)?;
    let area = resolve_area(&graph, subarea, subarea_name, grid)?;
    let axes = GridAxes::new(tntp, &area, grid);
    let labels = labels(grid);
    let (feeds, feeders) = feeders(tntp, &graph, &area, &axes, grid, &labels, subarea_name)?;
    let stubs: Vec<[f64; 2]> = grid.outer.iter().map(|r| stub(r, grid.rows, grid.cols)).collect();
    let zones: Vec<ZoneRoads> = (0..graph.len())
        .filter(|&k| area.inside(k))
        .map(|k| ZoneRoads {
            zone: graph.ids[k],
            roads: area.nearest(&stubs, k, None).into_iter().map(|(r, s)| (labels[r].clone(), s)).collect(),
        })
        .collect();
    let flows = assign(tntp, &graph, &area, &feeds, &stubs, subarea_name)?;
    let rates = normalize(&flows.matrix, super::TOTAL_VEH_H, super::DECIMALS, "Sioux Falls group")?;
    let comments = comments(subarea, &feeders, &flows);
    Ok(Derivation {
        group: GeneratedGroup { id: GROUP, matrix: OdMatrix { labels, rates }, comments },
        feeders,
        zones,
        total_flow: flows.total,
        touching_flow: flows.touching,
        dropped_flow: flows.dropped,
    })
}

/// Step 1: the subarea's shape, its intersections and mid-block nodes on the graph, and the
/// check that grid neighbours are linked both ways (directly or through a mid-block node).
fn resolve_area(graph: &Graph, subarea: &Subarea, name: &str, grid: &Grid) -> Result<Area, ScenarioError> {
    let err = |message: String| error(name, message);
    if subarea.grid.len() != grid.rows || subarea.grid.iter().any(|r| r.len() != grid.cols) {
        return Err(err(format!("`grid` must be {} rows of {} nodes, like the configured grid", grid.rows, grid.cols)));
    }
    let n = graph.len();
    let mut area =
        Area { cell: vec![None; n], home: vec![Vec::new(); n], at: vec![vec![0usize; grid.cols]; grid.rows] };
    for (r, row) in subarea.grid.iter().enumerate() {
        for (c, &id) in row.iter().enumerate() {
            let k = graph.index(id, name)?;
            if area.cell[k].replace([r as f64, c as f64]).is_some() {
                return Err(err(format!("node {id} appears twice")));
            }
            area.home[k].push((r, c));
            area.at[r][c] = k;
        }
    }
    let at = area.at.clone();
    let cell_of =
        |k: usize| (0..grid.rows).flat_map(|r| (0..grid.cols).map(move |c| (r, c))).find(|&(r, c)| at[r][c] == k);
    // Mid-block nodes as (node, one intersection, the other).
    let mut mids: Vec<(usize, usize, usize)> = Vec::new();
    for m in &subarea.mid_block {
        let k = graph.index(m.node, name)?;
        let (a, b) = (graph.index(m.between[0], name)?, graph.index(m.between[1], name)?);
        let (ca, cb) = match (cell_of(a), cell_of(b)) {
            (Some(ca), Some(cb)) if ca.0.abs_diff(cb.0) + ca.1.abs_diff(cb.1) == 1 => (ca, cb),
            _ => {
                return Err(err(format!(
                    "mid-block node {}: {:?} are not neighbouring intersections",
                    m.node, m.between
                )));
            }
        };
        if !graph.linked(a, k) || !graph.linked(k, b) {
            return Err(err(format!(
                "mid-block node {} is not linked both ways to {} and {}",
                m.node, m.between[0], m.between[1]
            )));
        }
        if area.cell[k].replace([(ca.0 + cb.0) as f64 / 2.0, (ca.1 + cb.1) as f64 / 2.0]).is_some() {
            return Err(err(format!("node {} is an intersection or listed twice", m.node)));
        }
        area.home[k] = vec![ca, cb];
        mids.push((k, a, b));
    }
    for r in 0..grid.rows {
        for c in 0..grid.cols {
            for (r2, c2) in [(r + 1, c), (r, c + 1)] {
                if r2 >= grid.rows || c2 >= grid.cols {
                    continue;
                }
                let (a, b) = (at[r][c], at[r2][c2]);
                let via = mids.iter().any(|&(_, x, y)| (x, y) == (a, b) || (x, y) == (b, a));
                if !graph.linked(a, b) && !via {
                    return Err(err(format!(
                        "intersections {} and {} are neighbours in the grid but not linked both ways (directly or by a mid-block node)",
                        graph.ids[a], graph.ids[b]
                    )));
                }
            }
        }
    }
    Ok(area)
}

/// Step 2: node positions on the tangent plane at the centroid of the intersections, and the
/// grid's north and east as unit vectors there (the mean of the row and column steps).
struct GridAxes {
    pos: Vec<[f64; 2]>,
    north: [f64; 2],
    east: [f64; 2],
}

fn unit(v: [f64; 2]) -> [f64; 2] {
    let len = v[0].hypot(v[1]);
    [v[0] / len, v[1] / len]
}

impl GridAxes {
    fn new(tntp: &Tntp, area: &Area, grid: &Grid) -> Self {
        let lon_lat: Vec<[f64; 2]> = tntp.nodes.iter().map(|&(_, x, y)| [x, y]).collect();
        let at = &area.at;
        let corners: Vec<usize> = at.iter().flatten().copied().collect();
        let lat0 = corners.iter().map(|&k| lon_lat[k][1]).sum::<f64>() / corners.len() as f64;
        let lon0 = corners.iter().map(|&k| lon_lat[k][0]).sum::<f64>() / corners.len() as f64;
        let pos: Vec<[f64; 2]> =
            lon_lat.iter().map(|p| [(p[0] - lon0) * lat0.to_radians().cos(), p[1] - lat0]).collect();
        let (mut north, mut east) = ([0.0; 2], [0.0; 2]);
        for r in 0..grid.rows {
            for c in 0..grid.cols {
                if r > 0 {
                    let (a, b) = (pos[at[r][c]], pos[at[r - 1][c]]);
                    north = [north[0] + b[0] - a[0], north[1] + b[1] - a[1]];
                }
                if c + 1 < grid.cols {
                    let (a, b) = (pos[at[r][c]], pos[at[r][c + 1]]);
                    east = [east[0] + b[0] - a[0], east[1] + b[1] - a[1]];
                }
            }
        }
        Self { pos, north: unit(north), east: unit(east) }
    }

    /// The outward direction of an outer road on `side`.
    fn outward(&self, side: Side) -> [f64; 2] {
        let (north, east) = (self.north, self.east);
        match side {
            Side::North => north,
            Side::South => [-north[0], -north[1]],
            Side::East => east,
            Side::West => [-east[0], -east[1]],
        }
    }
}

/// `feeds[a][b]`: the outer road (index into `grid.outer`) that the boundary link a → b feeds.
type Feeds = Vec<Vec<Option<usize>>>;

/// Step 3: the outer road each boundary link feeds, the one of its inside node's intersections
/// whose outward direction is closest to the link's bearing; and the feeders as listed.
fn feeders(
    tntp: &Tntp,
    graph: &Graph,
    area: &Area,
    axes: &GridAxes,
    grid: &Grid,
    labels: &[String],
    name: &str,
) -> Result<(Feeds, Vec<Feeder>), ScenarioError> {
    let n = graph.len();
    let pos = &axes.pos;
    let mut feeds = vec![vec![None; n]; n];
    let mut listed = Vec::new();
    for l in &tntp.links {
        let (a, b) = (graph.index(l.from, name)?, graph.index(l.to, name)?);
        let (inside, outside) = match (area.inside(a), area.inside(b)) {
            (true, false) => (a, b),
            (false, true) => (b, a),
            _ => continue,
        };
        let dir = unit([pos[outside][0] - pos[inside][0], pos[outside][1] - pos[inside][1]]);
        let mut best: Option<(f64, usize)> = None;
        for (k, road) in grid.outer.iter().enumerate() {
            if area.home[inside].contains(&(road.row, road.col)) {
                let o = axes.outward(road.side);
                let score = o[0] * dir[0] + o[1] * dir[1];
                if best.is_none_or(|(s, _)| score > s + 1e-12) {
                    best = Some((score, k));
                }
            }
        }
        let (_, road) = best.ok_or_else(|| {
            error(
                name,
                format!(
                    "link {}-{} leaves the subarea from {}, which has no outer road",
                    l.from, l.to, graph.ids[inside]
                ),
            )
        })?;
        feeds[a][b] = Some(road);
        if inside == a {
            listed.push((road, graph.ids[inside], graph.ids[outside]));
        }
    }
    listed.sort_unstable();
    let feeders = listed
        .into_iter()
        .map(|(road, inside, outside)| Feeder { inside, outside, road: labels[road].clone() })
        .collect();
    Ok((feeds, feeders))
}

/// The assigned flows: the OD matrix over the outer roads before normalization, and the table's
/// total flow, the part that touches the subarea and the part dropped (same road in and out).
struct Flows {
    matrix: Vec<Vec<f64>>,
    total: f64,
    touching: f64,
    dropped: f64,
}

/// Step 5: every OD flow along all its shortest paths (ties split equally); each maximal run of
/// a path inside the subarea is one trip between the roads it enters and leaves by, or the
/// nearest other road for a trip that starts or ends inside.
fn assign(
    tntp: &Tntp,
    graph: &Graph,
    area: &Area,
    feeds: &Feeds,
    stubs: &[[f64; 2]],
    name: &str,
) -> Result<Flows, ScenarioError> {
    let roads = stubs.len();
    let nearest = |k: usize, exclude: Option<usize>| area.nearest(stubs, k, exclude);
    let mut m = vec![vec![0.0; roads]; roads];
    let (mut total, mut touching, mut dropped) = (0.0, 0.0, 0.0);
    for &(o, d, flow) in &tntp.trips {
        total += flow;
        if o == d || flow <= 0.0 {
            continue;
        }
        let (oi, di) = (graph.index(o, name)?, graph.index(d, name)?);
        let paths = shortest_paths(&graph.adjacency, oi, di)
            .ok_or_else(|| error(name, format!("zone {d} cannot be reached from {o}")))?;
        let per_path = flow / paths.len() as f64;
        for path in &paths {
            let inside: Vec<bool> = path.iter().map(|&k| area.inside(k)).collect();
            if inside.iter().any(|&x| x) {
                touching += per_path;
            }
            let mut i = 0;
            while i < path.len() {
                if !inside[i] {
                    i += 1;
                    continue;
                }
                let mut j = i;
                while j + 1 < path.len() && inside[j + 1] {
                    j += 1;
                }
                let entry = (i > 0).then(|| feeds[path[i - 1]][path[i]]).flatten();
                let exit = (j + 1 < path.len()).then(|| feeds[path[j]][path[j + 1]]).flatten();
                match (entry, exit) {
                    (Some(e), Some(x)) if e == x => dropped += per_path,
                    (Some(e), Some(x)) => m[e][x] += per_path,
                    (Some(e), None) => nearest(path[j], Some(e)).iter().for_each(|&(x, s)| m[e][x] += per_path * s),
                    (None, Some(x)) => nearest(path[i], Some(x)).iter().for_each(|&(e, s)| m[e][x] += per_path * s),
                    (None, None) => {
                        for (e, s) in nearest(path[i], None) {
                            for (x, s2) in nearest(path[j], Some(e)) {
                                m[e][x] += per_path * s * s2;
                            }
                        }
                    }
                }
                i = j + 1;
            }
        }
    }
    Ok(Flows { matrix: m, total, touching, dropped })
}

/// The OD file's comment lines: the source, the subarea and how the flows were assigned.
fn comments(subarea: &Subarea, feeders: &[Feeder], flows: &Flows) -> Vec<String> {
    let &Flows { total, touching, dropped, .. } = flows;
    let grid_text: Vec<String> =
        subarea.grid.iter().map(|r| r.iter().map(u32::to_string).collect::<Vec<_>>().join(" ")).collect();
    let mid_text: Vec<String> =
        subarea.mid_block.iter().map(|m| format!("{} ({}-{})", m.node, m.between[0], m.between[1])).collect();
    let feeder_text: Vec<String> = feeders.iter().map(|f| format!("{} {}-{}", f.road, f.inside, f.outside)).collect();
    vec![
        format!(
            "Demand group {GROUP} of {GROUPS}: Sioux Falls subnetwork - EVALUATION ONLY, never used in training or in mixtures. veh/h, rows = origins, columns = destinations."
        ),
        format!("Derived by `actor scenarios siouxfalls` from {NET_FILE}, {TRIPS_FILE}, {NODE_FILE} and {SUBAREA_FILE} (configs/siouxfalls/):"),
        "TNTP tables of the Transportation Networks for Research Core Team, github.com/bstabler/TransportationNetworks;".into(),
        "original network LeBlanc, Morlok & Pierskalla 1975. Academic research use only; cite the source.".into(),
        format!(
            "Subarea: intersections by row from north {}; mid-block node(s) {}.",
            grid_text.join(" / "),
            if mid_text.is_empty() { "none".to_owned() } else { mid_text.join(", ") }
        ),
        "Each OD flow follows all its shortest paths by free-flow time (ties split equally); each pass through the subarea".into(),
        "is a trip between the outer roads of the boundary links it enters and leaves by (actor/src/scenarios/siouxfalls.rs):".into(),
        format!("  {}.", feeder_text.join(", ")),
        "Trips starting (ending) inside use the outer road nearest their zone other than the one they leave (enter) by.".into(),
        format!(
            "{touching} of {total} trips ({:.1} %) pass through the subarea; {dropped} dropped (same road in and out).",
            100.0 * touching / total
        ),
        format!(
            "Normalized to {} veh/h, rounded to {} decimals by largest remainders; zero diagonal.",
            super::TOTAL_VEH_H,
            super::DECIMALS
        ),
    ]
}

/// Every shortest path from `o` to `d` by link time (Dijkstra, then all tied predecessors), as
/// node sequences in a fixed order; `None` when `d` cannot be reached.
fn shortest_paths(adjacency: &[Vec<(usize, f64)>], o: usize, d: usize) -> Option<Vec<Vec<usize>>> {
    const TIE: f64 = 1e-9;
    let n = adjacency.len();
    let mut dist = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    dist[o] = 0.0;
    for _ in 0..n {
        let u = (0..n).filter(|&k| !done[k] && dist[k].is_finite()).min_by(|&a, &b| dist[a].total_cmp(&dist[b]))?;
        done[u] = true;
        for &(v, t) in &adjacency[u] {
            if dist[u] + t < dist[v] {
                dist[v] = dist[u] + t;
            }
        }
    }
    if !dist[d].is_finite() {
        return None;
    }
    let mut pred: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (u, out) in adjacency.iter().enumerate() {
        for &(v, t) in out {
            if dist[u].is_finite() && (dist[u] + t - dist[v]).abs() <= TIE * dist[v].max(1.0) {
                pred[v].push(u);
            }
        }
    }
    let mut paths = Vec::new();
    let mut stack = vec![(d, vec![d])];
    while let Some((k, suffix)) = stack.pop() {
        if k == o {
            paths.push(suffix.iter().rev().copied().collect());
            continue;
        }
        for &p in pred[k].iter().rev() {
            if !suffix.contains(&p) {
                let mut next = suffix.clone();
                next.push(p);
                stack.push((p, next));
            }
        }
    }
    Some(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_are_all_found() {
        // A square 0-1-3 and 0-2-3 with equal times, plus a slower direct link 0-3.
        let adjacency = vec![vec![(1, 1.0), (2, 1.0), (3, 5.0)], vec![(3, 1.0)], vec![(3, 1.0)], vec![]];
        let paths = shortest_paths(&adjacency, 0, 3).unwrap();
        assert_eq!(paths, vec![vec![0, 1, 3], vec![0, 2, 3]]);
        assert!(shortest_paths(&adjacency, 3, 0).is_none());
    }
}
