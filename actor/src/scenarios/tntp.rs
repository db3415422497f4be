//! The TNTP tables of the Transportation Networks for Research Core Team
//! (github.com/bstabler/TransportationNetworks): the network, the OD trips and the node
//! coordinates, read with the file and line of every error. Group 8 ([`super::siouxfalls`]) is
//! derived from them.

use super::{ScenarioError, read_file};
use std::path::Path;

/// The TNTP files `actor scenarios siouxfalls` reads from its data folder.
pub const NET_FILE: &str = "SiouxFalls_net.tntp";
pub const TRIPS_FILE: &str = "SiouxFalls_trips.tntp";
pub const NODE_FILE: &str = "SiouxFalls_node.tntp";

/// One directed link.
#[derive(Debug, Clone, PartialEq)]
pub struct Link {
    pub from: u32,
    pub to: u32,
    /// TNTP units (0.01 h).
    pub free_flow_time: f64,
}

/// The TNTP tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Tntp {
    /// Node id, longitude, latitude.
    pub nodes: Vec<(u32, f64, f64)>,
    pub links: Vec<Link>,
    /// Origin zone, destination zone, flow.
    pub trips: Vec<(u32, u32, f64)>,
}

impl Tntp {
    /// Reads the three TNTP files from `dir`.
    pub fn load(dir: &Path) -> Result<Self, ScenarioError> {
        let links = read_net(&dir.join(NET_FILE))?;
        let trips = read_trips(&dir.join(TRIPS_FILE))?;
        let nodes = read_nodes(&dir.join(NODE_FILE))?;
        let known = |id: u32| nodes.iter().any(|n| n.0 == id);
        if let Some(l) = links.iter().find(|l| !known(l.from) || !known(l.to)) {
            return Err(ScenarioError::File {
                path: dir.join(NET_FILE).display().to_string(),
                message: format!("link {}-{} uses a node without coordinates in {NODE_FILE}", l.from, l.to),
            });
        }
        Ok(Self { nodes, links, trips })
    }
}

/// Rows after `<END OF METADATA>` split into fields, with the line number; the metadata as pairs.
type Rows = (Vec<(String, String)>, Vec<(usize, String)>);

fn tntp_rows(path: &Path) -> Result<Rows, ScenarioError> {
    let text = read_file(path)?;
    let mut metadata = Vec::new();
    let mut rows = Vec::new();
    let mut in_body = false;
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('~') {
            continue;
        }
        if !in_body {
            if line.starts_with("<END OF METADATA>") {
                in_body = true;
            } else if let Some(rest) = line.strip_prefix('<')
                && let Some((key, value)) = rest.split_once('>')
            {
                metadata.push((key.trim().to_owned(), value.trim().to_owned()));
            } else {
                return Err(ScenarioError::Line {
                    path: path.display().to_string(),
                    line: i + 1,
                    message: "expected a `<KEY> value` metadata line or <END OF METADATA>".into(),
                });
            }
            continue;
        }
        rows.push((i + 1, line.to_owned()));
    }
    if !in_body {
        return Err(ScenarioError::File {
            path: path.display().to_string(),
            message: "no <END OF METADATA> line".into(),
        });
    }
    Ok((metadata, rows))
}

fn number<T: std::str::FromStr>(path: &Path, line: usize, what: &str, text: &str) -> Result<T, ScenarioError> {
    text.trim().parse::<T>().map_err(|_| ScenarioError::Line {
        path: path.display().to_string(),
        line,
        message: format!("{what} `{}` is not a number", text.trim()),
    })
}

/// `SiouxFalls_net.tntp`: one link per row, `init term capacity length free_flow_time … ;`.
pub fn read_net(path: &Path) -> Result<Vec<Link>, ScenarioError> {
    let (metadata, rows) = tntp_rows(path)?;
    let mut links = Vec::with_capacity(rows.len());
    for (line, row) in rows {
        let fields: Vec<&str> = row.trim_end_matches(';').split_whitespace().collect();
        if fields.len() < 5 {
            return Err(ScenarioError::Line {
                path: path.display().to_string(),
                line,
                message: format!(
                    "a link row needs init, term, capacity, length and free-flow time; found {} fields",
                    fields.len()
                ),
            });
        }
        let free_flow_time: f64 = number(path, line, "free-flow time", fields[4])?;
        if !(free_flow_time.is_finite() && free_flow_time >= 0.0) {
            return Err(ScenarioError::Line {
                path: path.display().to_string(),
                line,
                message: format!("free-flow time {free_flow_time} is not finite and non-negative"),
            });
        }
        links.push(Link {
            from: number(path, line, "init node", fields[0])?,
            to: number(path, line, "term node", fields[1])?,
            free_flow_time,
        });
    }
    if let Some((_, declared)) = metadata.iter().find(|(k, _)| k == "NUMBER OF LINKS")
        && declared.parse::<usize>().ok() != Some(links.len())
    {
        return Err(ScenarioError::File {
            path: path.display().to_string(),
            message: format!("<NUMBER OF LINKS> says {declared}, the file has {} links", links.len()),
        });
    }
    Ok(links)
}

/// `SiouxFalls_trips.tntp`: `Origin i` lines, then `j : flow;` entries; checked against
/// `<TOTAL OD FLOW>`.
pub fn read_trips(path: &Path) -> Result<Vec<(u32, u32, f64)>, ScenarioError> {
    let (metadata, rows) = tntp_rows(path)?;
    let name = path.display().to_string();
    let mut trips = Vec::new();
    let mut origin: Option<u32> = None;
    for (line, row) in rows {
        let text = &row;
        if let Some(rest) = text.strip_prefix("Origin") {
            origin = Some(number(path, line, "origin", rest)?);
            continue;
        }
        let o = origin.ok_or_else(|| ScenarioError::Line {
            path: name.clone(),
            line,
            message: "an OD entry before any `Origin` line".into(),
        })?;
        for entry in text.split(';').map(str::trim).filter(|e| !e.is_empty()) {
            let (d, flow) = entry.split_once(':').ok_or_else(|| ScenarioError::Line {
                path: name.clone(),
                line,
                message: format!("`{entry}` is not `destination : flow`"),
            })?;
            let flow: f64 = number(path, line, "flow", flow)?;
            if !(flow.is_finite() && flow >= 0.0) {
                return Err(ScenarioError::Line { path: name, line, message: format!("flow {flow} is negative") });
            }
            trips.push((o, number(path, line, "destination", d)?, flow));
        }
    }
    let total: f64 = trips.iter().map(|t| t.2).sum();
    if let Some((_, declared)) = metadata.iter().find(|(k, _)| k == "TOTAL OD FLOW") {
        let declared: f64 = declared.parse().map_err(|_| ScenarioError::File {
            path: name.clone(),
            message: format!("<TOTAL OD FLOW> `{declared}` is not a number"),
        })?;
        if (declared - total).abs() > 1e-6 * declared.abs().max(1.0) {
            return Err(ScenarioError::File {
                path: name,
                message: format!("the OD flows sum to {total}, <TOTAL OD FLOW> says {declared}"),
            });
        }
    }
    Ok(trips)
}

/// `SiouxFalls_node.tntp`: a `Node X Y ;` header, then `id longitude latitude ;`.
pub fn read_nodes(path: &Path) -> Result<Vec<(u32, f64, f64)>, ScenarioError> {
    let text = read_file(path)?;
    let name = path.display().to_string();
    let mut nodes = Vec::new();
    let mut header_seen = false;
    for (i, raw) in text.lines().enumerate() {
        let fields: Vec<&str> = raw.trim().trim_end_matches(';').split_whitespace().collect();
        if fields.is_empty() {
            continue;
        }
        if !header_seen {
            header_seen = true;
            if fields.len() < 3 || !fields[0].eq_ignore_ascii_case("node") {
                return Err(ScenarioError::Line {
                    path: name,
                    line: i + 1,
                    message: "expected the header `Node X Y ;`".into(),
                });
            }
            continue;
        }
        if fields.len() < 3 {
            return Err(ScenarioError::Line {
                path: name,
                line: i + 1,
                message: "a node row needs id, X and Y".into(),
            });
        }
        let (lon, lat): (f64, f64) = (number(path, i + 1, "X", fields[1])?, number(path, i + 1, "Y", fields[2])?);
        if !(-180.0..=180.0).contains(&lon) || !(-90.0..=90.0).contains(&lat) {
            return Err(ScenarioError::Line {
                path: name,
                line: i + 1,
                message: format!("({lon}, {lat}) is not a longitude/latitude pair"),
            });
        }
        nodes.push((number(path, i + 1, "node id", fields[0])?, lon, lat));
    }
    Ok(nodes)
}
