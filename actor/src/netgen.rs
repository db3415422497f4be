//! Network generation: the grid becomes plain XML (nodes, edges, connections) that SUMO's
//! `netconvert` turns into the `.net.xml` every simulation loads. No `.net.xml` is ever edited by
//! hand. Results are cached under a hash of the plain XML and the netconvert version, so a changed
//! geometry or SUMO version never reuses a stale network.
//!
//! Lanes (index 0 is the rightmost), enforced through explicit connections:
//! lane 0 straight and right, lane 1 straight only, lanes 2–3 left, lane 3 also U-turn.

use crate::config::NetworkConfig;
use crate::grid::{Grid, Side, Turn};
use crate::install::SumoInstall;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Lanes per direction on every road.
pub const LANES: usize = 4;

/// Bumped whenever the generated XML changes meaning, so that old caches are not reused.
const FORMAT_VERSION: u32 = 1;

/// The lane-to-lane connections of one approach: (from lane, turn, to lane).
pub const LANE_CONNECTIONS: [(usize, Turn, usize); 6] = [
    (0, Turn::Straight, 0),
    (0, Turn::Right, 0),
    (1, Turn::Straight, 1),
    (2, Turn::Left, 2),
    (3, Turn::Left, 3),
    (3, Turn::UTurn, 3),
];

#[derive(Debug, thiserror::Error)]
pub enum NetgenError {
    #[error("cannot write network files in {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot run {program}: {source}")]
    Spawn { program: PathBuf, source: std::io::Error },
    #[error("netconvert failed ({status}) on {dir}: {stderr}")]
    Netconvert { status: String, dir: PathBuf, stderr: String },
}

/// Node ids: intersections `J<row>_<col>`, the far ends of outer roads `N<col>`, `E<row>`, …
pub fn intersection_id(row: usize, col: usize) -> String {
    format!("J{row}_{col}")
}

/// The far end of an outer road.
pub fn fringe_id(side: Side, offset: usize) -> String {
    format!("{}{offset}", side.letter())
}

/// Edge ids are `<from node>-<to node>`.
pub fn edge_id(from: &str, to: &str) -> String {
    format!("{from}-{to}")
}

/// The node on `side` of intersection (row, col): a neighbour or an outer road's far end.
pub fn node_on_side(grid: &Grid, row: usize, col: usize, side: Side) -> String {
    match grid.neighbour(row, col, side) {
        Some((r, c)) => intersection_id(r, c),
        None => {
            let offset = if matches!(side, Side::North | Side::South) { col } else { row };
            fringe_id(side, offset)
        }
    }
}

/// The three plain-XML documents netconvert reads.
pub struct PlainXml {
    pub nodes: String,
    pub edges: String,
    pub connections: String,
}

/// Writes the plain XML for `grid`.
pub fn plain_xml(grid: &Grid, config: &NetworkConfig) -> PlainXml {
    let mut nodes = String::from("<nodes>\n");
    let mut edges = String::from("<edges>\n");
    let mut connections = String::from("<connections>\n");
    for r in 0..grid.rows {
        for c in 0..grid.cols {
            let [x, y] = grid.positions[grid.index(r, c)];
            let radius = config.junction_radius_m;
            let _ = writeln!(
                nodes,
                r#"    <node id="{}" x="{x:.3}" y="{y:.3}" type="traffic_light" radius="{radius}"/>"#,
                intersection_id(r, c)
            );
        }
    }
    for road in &grid.outer {
        let [x, y] = grid.positions[grid.index(road.row, road.col)];
        let [dx, dy] = grid.direction(road.side);
        let (fx, fy) = (x + dx * config.outer_length_m, y + dy * config.outer_length_m);
        let _ = writeln!(
            nodes,
            r#"    <node id="{}" x="{fx:.3}" y="{fy:.3}" type="priority"/>"#,
            fringe_id(road.side, road.offset)
        );
    }
    let speed = config.speed_limit_mps;
    let mut add_edge = |from: &str, to: &str| {
        let _ = writeln!(
            edges,
            r#"    <edge id="{}" from="{from}" to="{to}" numLanes="{LANES}" speed="{speed}" priority="1"/>"#,
            edge_id(from, to)
        );
    };
    for r in 0..grid.rows {
        for c in 0..grid.cols {
            let here = intersection_id(r, c);
            for side in Side::ALL {
                // Each intersection writes its incoming edges; every edge ends at exactly one node
                // that is an intersection or a fringe node, so outbound outer edges come from here.
                let there = node_on_side(grid, r, c, side);
                add_edge(&there, &here);
                if grid.neighbour(r, c, side).is_none() {
                    add_edge(&here, &there);
                }
            }
            for approach in Side::ALL {
                let from = edge_id(&node_on_side(grid, r, c, approach), &here);
                for (from_lane, turn, to_lane) in LANE_CONNECTIONS {
                    let to = edge_id(&here, &node_on_side(grid, r, c, approach.exit_for(turn)));
                    let _ = writeln!(
                        connections,
                        r#"    <connection from="{from}" to="{to}" fromLane="{from_lane}" toLane="{to_lane}"/>"#
                    );
                }
            }
        }
    }
    nodes.push_str("</nodes>\n");
    edges.push_str("</edges>\n");
    connections.push_str("</connections>\n");
    PlainXml { nodes, edges, connections }
}

/// FNV-1a, 64 bit: a stable hash for cache keys (not for security).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Returns the path of the generated `.net.xml`, running netconvert only on a cache miss.
pub fn build_network(grid: &Grid, config: &NetworkConfig, sumo: &SumoInstall) -> Result<PathBuf, NetgenError> {
    let xml = plain_xml(grid, config);
    let netconvert = sumo.netconvert();
    let version = Command::new(&netconvert)
        .arg("--version")
        .output()
        .map_err(|source| NetgenError::Spawn { program: netconvert.clone(), source })?;
    let version = String::from_utf8_lossy(&version.stdout).lines().next().unwrap_or("").to_owned();
    let key = format!("v{FORMAT_VERSION}\n{version}\n{}{}{}", xml.nodes, xml.edges, xml.connections);
    let dir = config.cache_dir.join(format!("grid-{}x{}-{:016x}", grid.rows, grid.cols, fnv1a(key.as_bytes())));
    let net = dir.join("grid.net.xml");
    if net.is_file() {
        return Ok(net);
    }
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| NetgenError::Io { path, source }
    };
    // Unique per process and call, so that concurrent builders never share a scratch folder.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = config.cache_dir.join(format!(".tmp-{}-{call}-{:x}", std::process::id(), fnv1a(key.as_bytes())));
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    for (name, text) in [("grid.nod.xml", &xml.nodes), ("grid.edg.xml", &xml.edges), ("grid.con.xml", &xml.connections)]
    {
        std::fs::write(tmp.join(name), text).map_err(io(&tmp))?;
    }
    let output = Command::new(&netconvert)
        .current_dir(&tmp)
        .env("SUMO_HOME", &sumo.home)
        .args(["--node-files", "grid.nod.xml", "--edge-files", "grid.edg.xml", "--connection-files", "grid.con.xml"])
        .args(["--no-turnarounds", "--tls.default-type", "static", "--no-warnings", "true"])
        .args(["--output-file", "grid.net.xml"])
        .output()
        .map_err(|source| NetgenError::Spawn { program: netconvert.clone(), source })?;
    if !output.status.success() || !tmp.join("grid.net.xml").is_file() {
        return Err(NetgenError::Netconvert {
            status: output.status.to_string(),
            dir: tmp,
            stderr: String::from_utf8_lossy(&output.stderr).into_owned(),
        });
    }
    // Another process may have finished the same network first; either copy is the same.
    match std::fs::rename(&tmp, &dir) {
        Ok(()) => {}
        Err(_) if net.is_file() => {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        Err(source) => return Err(NetgenError::Io { path: dir, source }),
    }
    Ok(net)
}
