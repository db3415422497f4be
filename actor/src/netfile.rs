//! Any SUMO network read from its `.net.xml`: the normal lanes and edges, and for each traffic
//! light its program, the connections each of its link indices controls, and which links
//! conflict, from the junctions' own request tables.
//!
//! The grid's [`crate::network`] knows what `netgen` wrote; this module assumes nothing about the
//! shape of a junction, so a city's net from netconvert, a RESCO scenario or a hand-built
//! T-junction read the same way.
//!
//! **Links and conflicts.** A traffic light's link index `k` is character `k` of its state
//! string; the connections that carry `tl="ID" linkIndex="k"` are what it controls (usually one,
//! a joined light may give several the same index). SUMO's conflict matrix is per junction and
//! indexed by the junction's own link order, which is not the light's: a connection's junction
//! index is the position, in its junction's `intLanes`, of the last internal lane on its way
//! through (the `via` lane, followed along internal connections past an internal junction). Two
//! link indices are **foes** when some pair of their connections is (`<request foes>`), and they
//! **conflict** when some such pair has neither yielding to the other (`<request response>`):
//! conflicting links must never be green together, while foes that yield (a permissive left
//! behind the oncoming straight, a merge) may, as SUMO's own programs show them.
//!
//! Errors name the file and the line (and the id) of what is wrong.

use crate::network::Attrs;
use quick_xml::events::Event;
use rustc_hash::FxHashMap;
use std::path::{Path, PathBuf};

pub type LaneId = usize;
pub type EdgeId = usize;

#[derive(Debug, thiserror::Error)]
pub enum NetFileError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Xml { path: PathBuf, line: usize, message: String },
    #[error("{path}: {message}")]
    Content { path: PathBuf, message: String },
    #[error("{path}:{line}: traffic light {id}: {message}")]
    Light { path: PathBuf, line: usize, id: String, message: String },
}

#[derive(Debug, Clone)]
pub struct NetLane {
    pub id: String,
    pub edge: EdgeId,
    /// 0 is the rightmost lane.
    pub index: usize,
    /// Metres.
    pub length: f64,
    /// The speed limit, m/s.
    pub speed: f64,
}

#[derive(Debug, Clone)]
pub struct NetEdge {
    pub id: String,
    /// Junction ids at either end.
    pub from: String,
    pub to: String,
    /// Lanes by index (rightmost first).
    pub lanes: Vec<LaneId>,
}

/// One connection a traffic light controls.
#[derive(Debug, Clone, PartialEq)]
pub struct Connection {
    /// The incoming normal lane (`None` for a pedestrian crossing's link).
    pub from_lane: Option<LaneId>,
    /// The outgoing normal lane (`None` for a pedestrian crossing's link).
    pub to_lane: Option<LaneId>,
    /// SUMO's direction: `s`, `r`, `l`, `t` (U-turn), `R`, `L` (partial turns).
    pub dir: char,
    /// The junction whose request table holds it, and its index there.
    pub junction: String,
    pub request: usize,
    /// The internal lanes a vehicle crosses the junction on: `via`, then each internal lane
    /// after an internal junction (where a left turner waits for a gap). Empty without `via`.
    pub internal: Vec<String>,
}

/// One phase of a light's program as the net writes it.
#[derive(Debug, Clone, PartialEq)]
pub struct ProgramPhase {
    pub duration_s: f64,
    pub state: String,
}

impl ProgramPhase {
    /// A green phase: some link green (`G` or `g`) and none yellow (`y`, `Y`) or red-yellow (`u`).
    pub fn is_green(&self) -> bool {
        self.state.bytes().any(|c| c == b'G' || c == b'g')
            && !self.state.bytes().any(|c| matches!(c, b'y' | b'Y' | b'u'))
    }
}

#[derive(Debug, Clone)]
pub struct TrafficLight {
    pub id: String,
    pub program_id: String,
    /// The line of its `tlLogic` element.
    pub line: usize,
    /// Every phase of its program, in the net's order (the net's phase indices).
    pub phases: Vec<ProgramPhase>,
    /// By link index (one per state character): the connections it controls; empty for an
    /// index no connection uses.
    pub links: Vec<Vec<Connection>>,
    /// `foes[a][b]`: some connection of link a crosses or merges with one of link b.
    pub foes: Vec<Vec<bool>>,
    /// `conflicts[a][b]`: a foe pair where neither yields to the other; never green together.
    pub conflicts: Vec<Vec<bool>>,
    /// Where it stands: the mean of its junctions' `x`, `y` (net coordinates, m).
    pub position: (f64, f64),
}

impl TrafficLight {
    /// The net's indices of the program's green phases (see [`ProgramPhase::is_green`]) that
    /// give green to some vehicle movement, a state that repeats counted once. A phase whose
    /// greens all fall on links no vehicle connection uses (a pedestrian stage, or an index the
    /// net left unconnected) is not a phase a controller may choose: it holds every vehicle at
    /// red, and max-pressure, whose other phases all score below zero under spillback, would
    /// pick it and stop the junction (ingolstadt21's `cluster_1427494838_273472399` has one).
    pub fn green_phases(&self) -> Vec<usize> {
        let mut out: Vec<usize> = Vec::new();
        for (k, p) in self.phases.iter().enumerate() {
            if p.is_green() && self.serves_a_vehicle(&p.state) && !out.iter().any(|&q| self.phases[q].state == p.state)
            {
                out.push(k);
            }
        }
        out
    }

    /// Green phases of the program that give green to no vehicle movement (see
    /// [`Self::green_phases`]), by the net's index.
    pub fn vehicle_free_greens(&self) -> Vec<usize> {
        (0..self.phases.len())
            .filter(|&k| self.phases[k].is_green() && !self.serves_a_vehicle(&self.phases[k].state))
            .collect()
    }

    /// Some link green (`G`, `g`) in `state` carries a vehicle connection.
    fn serves_a_vehicle(&self, state: &str) -> bool {
        state.bytes().enumerate().any(|(i, c)| {
            (c == b'G' || c == b'g')
                && self.links.get(i).is_some_and(|cs| cs.iter().any(|c| c.from_lane.is_some() && c.to_lane.is_some()))
        })
    }

    /// The first pair of conflicting links both green in `state`, if any.
    pub fn conflict_in(&self, state: &str) -> Option<(usize, usize)> {
        let green: Vec<bool> = state.bytes().map(|c| c == b'G' || c == b'g').collect();
        for a in 0..green.len().min(self.conflicts.len()) {
            for b in a + 1..green.len().min(self.conflicts.len()) {
                if green[a] && green[b] && self.conflicts[a][b] {
                    return Some((a, b));
                }
            }
        }
        None
    }
}

#[derive(Debug, Clone)]
pub struct NetFile {
    pub path: PathBuf,
    pub lanes: Vec<NetLane>,
    pub edges: Vec<NetEdge>,
    /// In the net's order of `tlLogic` elements.
    pub lights: Vec<TrafficLight>,
    /// `feeders[l]`: the lanes that flow into lane l through a junction no light controls (the
    /// approach to a light continues upstream along them).
    pub feeders: Vec<Vec<LaneId>>,
    lane_by_id: FxHashMap<String, LaneId>,
    edge_by_id: FxHashMap<String, EdgeId>,
}

impl NetFile {
    /// Reads `path`. A net without any traffic light is an error: there is nothing to control.
    pub fn load(path: &Path) -> Result<Self, NetFileError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| NetFileError::Read { path: path.to_owned(), source })?;
        Self::parse(path, &text)
    }

    pub fn lane(&self, id: &str) -> Option<LaneId> {
        self.lane_by_id.get(id).copied()
    }

    pub fn edge(&self, id: &str) -> Option<EdgeId> {
        self.edge_by_id.get(id).copied()
    }

    pub fn light(&self, id: &str) -> Option<&TrafficLight> {
        self.lights.iter().find(|l| l.id == id)
    }

    /// The lights `ids` names, in that order, or every light when `ids` is empty; an id that is
    /// not a traffic light of the net is an error naming it.
    pub fn select(&self, ids: &[String]) -> Result<Vec<&TrafficLight>, NetFileError> {
        if ids.is_empty() {
            return Ok(self.lights.iter().collect());
        }
        ids.iter()
            .map(|id| {
                self.light(id).ok_or_else(|| {
                    let known: Vec<&str> = self.lights.iter().take(8).map(|l| l.id.as_str()).collect();
                    let more = if self.lights.len() > 8 { ", …" } else { "" };
                    NetFileError::Content {
                        path: self.path.clone(),
                        message: format!(
                            "light {id} is not a traffic light of this net (it has {}: {}{more})",
                            self.lights.len(),
                            known.join(", ")
                        ),
                    }
                })
            })
            .collect()
    }

    fn parse(path: &Path, text: &str) -> Result<Self, NetFileError> {
        let raw = read_raw(path, text)?;
        let content = |message: String| NetFileError::Content { path: path.to_owned(), message };
        let mut lanes = Vec::new();
        let mut edges = Vec::new();
        let mut lane_by_id = FxHashMap::default();
        let mut edge_by_id = FxHashMap::default();
        for e in raw.edges {
            let edge = edges.len();
            let mut by_index = vec![usize::MAX; e.lanes.len()];
            for l in e.lanes {
                if l.index >= by_index.len() || by_index[l.index] != usize::MAX {
                    return Err(NetFileError::Xml {
                        path: path.to_owned(),
                        line: l.line,
                        message: format!("lane {} of edge {} has index {} twice or out of range", l.id, e.id, l.index),
                    });
                }
                by_index[l.index] = lanes.len();
                lane_by_id.insert(l.id.clone(), lanes.len());
                lanes.push(NetLane { id: l.id, edge, index: l.index, length: l.length, speed: l.speed });
            }
            edge_by_id.insert(e.id.clone(), edge);
            edges.push(NetEdge { id: e.id, from: e.from, to: e.to, lanes: by_index });
        }
        if raw.logics.is_empty() {
            return Err(content(
                "the net has no traffic lights (no tlLogic element): there is nothing to control".into(),
            ));
        }
        // The junction index of an internal lane: its position in its junction's intLanes.
        let mut request_of: FxHashMap<&str, (&str, usize)> = FxHashMap::default();
        for j in &raw.junctions {
            for (k, lane) in j.int_lanes.iter().enumerate() {
                request_of.insert(lane.as_str(), (j.id.as_str(), k));
            }
        }
        let junction_by_id: FxHashMap<&str, &RawJunction> = raw.junctions.iter().map(|j| (j.id.as_str(), j)).collect();
        let mut lights = Vec::new();
        for logic in raw.logics {
            let light_err = |line: usize, message: String| NetFileError::Light {
                path: path.to_owned(),
                line,
                id: logic.id.clone(),
                message,
            };
            let n = logic.phases.first().map_or(0, |p| p.state.len());
            if n == 0 {
                return Err(light_err(logic.line, "its program has no phases".into()));
            }
            if let Some(p) = logic.phases.iter().find(|p| p.state.len() != n) {
                return Err(light_err(
                    p.line,
                    format!("phase state {} has {} links, the first has {n}", p.state, p.state.len()),
                ));
            }
            let phases: Vec<ProgramPhase> =
                logic.phases.iter().map(|p| ProgramPhase { duration_s: p.duration, state: p.state.clone() }).collect();
            let mut links: Vec<Vec<Connection>> = vec![Vec::new(); n];
            for c in raw.connections.iter().filter(|c| c.tl.as_deref() == Some(logic.id.as_str())) {
                let Some(k) = c.link_index.filter(|&k| k < n) else {
                    return Err(NetFileError::Xml {
                        path: path.to_owned(),
                        line: c.line,
                        message: format!(
                            "connection {}_{} -> {} of light {} has linkIndex {:?}, its program has {n} links",
                            c.from, c.from_lane, c.to, logic.id, c.link_index
                        ),
                    });
                };
                // The internal lane the junction's request is about: via (or the crossing's
                // own lane), followed past internal junctions.
                let mut lane = c.via.clone().unwrap_or_else(|| format!("{}_{}", c.from, c.from_lane));
                let mut hops = 0;
                while !request_of.contains_key(lane.as_str()) {
                    match raw.internal_next.get(&lane) {
                        Some(next) if hops < 8 => {
                            lane = next.clone();
                            hops += 1;
                        }
                        _ => {
                            return Err(NetFileError::Xml {
                                path: path.to_owned(),
                                line: c.line,
                                message: format!(
                                    "connection {}_{} -> {} of light {}: no junction lists its internal lane {lane}",
                                    c.from, c.from_lane, c.to, logic.id
                                ),
                            });
                        }
                    }
                }
                let (junction, request) = request_of[lane.as_str()];
                let mut internal: Vec<String> = c.via.iter().cloned().collect();
                while let Some(next) = internal.last().and_then(|l| raw.internal_next.get(l))
                    && internal.len() < 8
                {
                    internal.push(next.clone());
                }
                links[k].push(Connection {
                    from_lane: lane_by_id.get(&format!("{}_{}", c.from, c.from_lane)).copied(),
                    to_lane: lane_by_id.get(&format!("{}_{}", c.to, c.to_lane)).copied(),
                    dir: c.dir,
                    junction: junction.to_owned(),
                    request,
                    internal,
                });
            }
            let mut foes = vec![vec![false; n]; n];
            let mut conflicts = vec![vec![false; n]; n];
            for a in 0..n {
                for b in 0..n {
                    for ca in &links[a] {
                        for cb in links[b].iter().filter(|cb| cb.junction == ca.junction) {
                            let j = junction_by_id[ca.junction.as_str()];
                            let (Some(ra), Some(rb)) = (j.request(ca.request), j.request(cb.request)) else {
                                return Err(content(format!(
                                    "junction {} has no request for its links {} and {}",
                                    j.id, ca.request, cb.request
                                )));
                            };
                            if bit(&ra.foes, cb.request) {
                                foes[a][b] = true;
                                if !bit(&ra.response, cb.request) && !bit(&rb.response, ca.request) {
                                    conflicts[a][b] = true;
                                }
                            }
                        }
                    }
                }
            }
            // SUMO's foes are symmetric; keep ours so whichever side a file wrote.
            for a in 0..n {
                for b in 0..n {
                    foes[a][b] |= foes[b][a];
                    conflicts[a][b] |= conflicts[b][a];
                }
            }
            let mut junctions: Vec<&str> = links.iter().flatten().map(|c| c.junction.as_str()).collect();
            junctions.sort_unstable();
            junctions.dedup();
            let n_junctions = junctions.len().max(1) as f64;
            let position = junctions.iter().fold((0.0, 0.0), |(x, y), id| {
                let j = junction_by_id[id];
                (x + j.x / n_junctions, y + j.y / n_junctions)
            });
            lights.push(TrafficLight {
                position,
                id: logic.id,
                program_id: logic.program_id,
                line: logic.line,
                phases,
                links,
                foes,
                conflicts,
            });
        }
        let mut feeders = vec![Vec::new(); lanes.len()];
        for (from, to) in &raw.unsignalized {
            if let (Some(&f), Some(&t)) = (lane_by_id.get(from), lane_by_id.get(to))
                && !feeders[t].contains(&f)
            {
                feeders[t].push(f);
            }
        }
        Ok(Self { path: path.to_owned(), lanes, edges, lights, feeders, lane_by_id, edge_by_id })
    }
}

/// Bit `k` of a request string, which SUMO writes with the highest link first.
fn bit(bits: &str, k: usize) -> bool {
    let n = bits.len();
    k < n && bits.as_bytes()[n - 1 - k] == b'1'
}

struct RawLane {
    id: String,
    index: usize,
    length: f64,
    speed: f64,
    line: usize,
}

struct RawEdge {
    id: String,
    from: String,
    to: String,
    lanes: Vec<RawLane>,
}

struct RawRequest {
    index: usize,
    foes: String,
    response: String,
}

struct RawJunction {
    id: String,
    x: f64,
    y: f64,
    int_lanes: Vec<String>,
    requests: Vec<RawRequest>,
}

impl RawJunction {
    fn request(&self, index: usize) -> Option<&RawRequest> {
        self.requests.iter().find(|r| r.index == index)
    }
}

struct RawConnection {
    from: String,
    to: String,
    from_lane: usize,
    to_lane: usize,
    via: Option<String>,
    tl: Option<String>,
    link_index: Option<usize>,
    dir: char,
    line: usize,
}

struct RawPhase {
    duration: f64,
    state: String,
    line: usize,
}

struct RawLogic {
    id: String,
    program_id: String,
    phases: Vec<RawPhase>,
    line: usize,
}

#[derive(Default)]
struct RawNet {
    edges: Vec<RawEdge>,
    junctions: Vec<RawJunction>,
    connections: Vec<RawConnection>,
    /// An internal lane → the internal lane it continues on (past an internal junction).
    internal_next: FxHashMap<String, String>,
    /// Lane → lane connections between normal edges that no traffic light controls.
    unsignalized: Vec<(String, String)>,
    logics: Vec<RawLogic>,
}

/// Line numbers of byte offsets, counted once per file.
pub(crate) struct Lines(Vec<usize>);

impl Lines {
    pub(crate) fn new(text: &str) -> Self {
        Self(text.bytes().enumerate().filter(|(_, c)| *c == b'\n').map(|(k, _)| k).collect())
    }

    /// The 1-based line of byte `offset`.
    pub(crate) fn line(&self, offset: u64) -> usize {
        self.0.partition_point(|&k| (k as u64) < offset) + 1
    }
}

fn read_raw(path: &Path, text: &str) -> Result<RawNet, NetFileError> {
    let lines = Lines::new(text);
    let mut reader = quick_xml::Reader::from_str(text);
    let mut raw = RawNet::default();
    let mut current_edge: Option<usize> = None;
    let mut current_junction: Option<usize> = None;
    let mut current_logic: Option<usize> = None;
    let mut seen_root = false;
    loop {
        let offset = reader.buffer_position();
        let line = lines.line(offset);
        let xml_err = |message: String| NetFileError::Xml { path: path.to_owned(), line, message };
        let event = reader.read_event().map_err(|e| xml_err(e.to_string()))?;
        match event {
            Event::Start(e) | Event::Empty(e) => {
                let attrs = Attrs::read(&e).map_err(xml_err)?;
                let name = e.name();
                let name = name.as_ref().as_bytes();
                if !seen_root {
                    if name != b"net" {
                        return Err(xml_err(format!(
                            "not a SUMO network: the root element is <{}>, not <net>",
                            String::from_utf8_lossy(name)
                        )));
                    }
                    seen_root = true;
                    continue;
                }
                match name {
                    b"edge" => {
                        current_edge = None;
                        if attrs.get("function").is_none() {
                            raw.edges.push(RawEdge {
                                id: attrs.need("id").map_err(xml_err)?.to_owned(),
                                from: attrs.get("from").unwrap_or("").to_owned(),
                                to: attrs.get("to").unwrap_or("").to_owned(),
                                lanes: Vec::new(),
                            });
                            current_edge = Some(raw.edges.len() - 1);
                        }
                    }
                    b"lane" => {
                        if let Some(k) = current_edge {
                            raw.edges[k].lanes.push(RawLane {
                                id: attrs.need("id").map_err(xml_err)?.to_owned(),
                                index: attrs.number("index").map_err(xml_err)? as usize,
                                length: attrs.number("length").map_err(xml_err)?,
                                speed: attrs.number("speed").map_err(xml_err)?,
                                line,
                            });
                        }
                    }
                    b"junction" => {
                        current_junction = None;
                        if attrs.get("type") != Some("internal") {
                            raw.junctions.push(RawJunction {
                                id: attrs.need("id").map_err(xml_err)?.to_owned(),
                                // Only where sumo-gui labels a light: a junction without
                                // coordinates (netconvert always writes them) sits at 0.
                                x: attrs.get("x").and_then(|v| v.parse().ok()).unwrap_or(0.0),
                                y: attrs.get("y").and_then(|v| v.parse().ok()).unwrap_or(0.0),
                                int_lanes: attrs
                                    .get("intLanes")
                                    .unwrap_or("")
                                    .split_whitespace()
                                    .map(str::to_owned)
                                    .collect(),
                                requests: Vec::new(),
                            });
                            current_junction = Some(raw.junctions.len() - 1);
                        }
                    }
                    b"request" => {
                        if let Some(j) = current_junction {
                            raw.junctions[j].requests.push(RawRequest {
                                index: attrs.number("index").map_err(xml_err)? as usize,
                                foes: attrs.need("foes").map_err(xml_err)?.to_owned(),
                                response: attrs.need("response").map_err(xml_err)?.to_owned(),
                            });
                        }
                    }
                    b"connection" => {
                        let from = attrs.need("from").map_err(xml_err)?.to_owned();
                        let from_lane = attrs.number("fromLane").map_err(xml_err)? as usize;
                        let via = attrs.get("via").map(str::to_owned);
                        if from.starts_with(':')
                            && let Some(v) = &via
                        {
                            raw.internal_next.insert(format!("{from}_{from_lane}"), v.clone());
                        }
                        let tl = attrs.get("tl").map(str::to_owned);
                        let link_index = match (&tl, attrs.get("linkIndex")) {
                            (Some(_), Some(_)) => Some(attrs.number("linkIndex").map_err(xml_err)? as usize),
                            _ => None,
                        };
                        if tl.is_none() && !from.starts_with(':') {
                            let to = attrs.need("to").map_err(xml_err)?;
                            if !to.starts_with(':') {
                                let to_lane = attrs.number("toLane").map_err(xml_err)? as usize;
                                raw.unsignalized.push((format!("{from}_{from_lane}"), format!("{to}_{to_lane}")));
                            }
                        }
                        if tl.is_some() {
                            raw.connections.push(RawConnection {
                                from,
                                to: attrs.need("to").map_err(xml_err)?.to_owned(),
                                from_lane,
                                to_lane: attrs.number("toLane").map_err(xml_err)? as usize,
                                via,
                                tl,
                                link_index,
                                dir: attrs.get("dir").and_then(|d| d.chars().next()).unwrap_or('s'),
                                line,
                            });
                        }
                    }
                    b"tlLogic" => {
                        let id = attrs.need("id").map_err(xml_err)?.to_owned();
                        let program_id = attrs.get("programID").unwrap_or("0").to_owned();
                        current_logic = None;
                        // A second program of the same light is another choice for SUMO's
                        // programs; the first is the one the light starts with and the one read.
                        if !raw.logics.iter().any(|l| l.id == id) {
                            raw.logics.push(RawLogic { id, program_id, phases: Vec::new(), line });
                            current_logic = Some(raw.logics.len() - 1);
                        }
                    }
                    b"phase" => {
                        if let Some(k) = current_logic {
                            raw.logics[k].phases.push(RawPhase {
                                duration: attrs.number("duration").map_err(xml_err)?,
                                state: attrs.need("state").map_err(xml_err)?.to_owned(),
                                line,
                            });
                        }
                    }
                    _ => {}
                }
            }
            Event::End(e) => match e.name().as_ref().as_bytes() {
                b"edge" => current_edge = None,
                b"junction" => current_junction = None,
                b"tlLogic" => current_logic = None,
                _ => {}
            },
            Event::Eof => break,
            _ => {}
        }
    }
    if !seen_root {
        return Err(NetFileError::Content { path: path.to_owned(), message: "empty file: not a SUMO network".into() });
    }
    Ok(raw)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A merge: edges a and b both flow into c through light C, link 0 from b and link 1 from a
    /// (so the light's order is not the junction's). `response1` is request 1's response.
    pub(crate) fn merge_net(response1: &str) -> String {
        format!(
            r#"<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20" junctionCornerDetail="5">
    <edge id=":C_0" function="internal">
        <lane id=":C_0_0" index="0" speed="13.89" length="5.00"/>
    </edge>
    <edge id=":C_1" function="internal">
        <lane id=":C_1_0" index="0" speed="13.89" length="5.00"/>
    </edge>
    <edge id="a" from="A" to="C" priority="1">
        <lane id="a_0" index="0" speed="13.89" length="100.00"/>
    </edge>
    <edge id="b" from="B" to="C" priority="1">
        <lane id="b_0" index="0" speed="13.89" length="100.00"/>
        <lane id="b_1" index="1" speed="13.89" length="100.00"/>
    </edge>
    <edge id="c" from="C" to="D" priority="1">
        <lane id="c_0" index="0" speed="13.89" length="100.00"/>
    </edge>
    <tlLogic id="C" type="static" programID="0" offset="0">
        <phase duration="30" state="Gr"/>
        <phase duration="3"  state="yr"/>
        <phase duration="30" state="rG"/>
        <phase duration="3"  state="ry"/>
        <phase duration="30" state="Gr"/>
    </tlLogic>
    <junction id="C" type="traffic_light" x="0.00" y="0.00" incLanes="a_0 b_0 b_1" intLanes=":C_0_0 :C_1_0">
        <request index="0" response="00" foes="10" cont="0"/>
        <request index="1" response="{response1}" foes="01" cont="0"/>
    </junction>
    <connection from="a" to="c" fromLane="0" toLane="0" via=":C_0_0" tl="C" linkIndex="1" dir="s" state="O"/>
    <connection from="b" to="c" fromLane="1" toLane="0" via=":C_1_0" tl="C" linkIndex="0" dir="l" state="o"/>
    <connection from=":C_0" to="c" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_1" to="c" fromLane="0" toLane="0" dir="l" state="M"/>
</net>
"#
        )
    }

    pub(crate) fn parse(text: &str) -> Result<NetFile, NetFileError> {
        NetFile::parse(Path::new("test.net.xml"), text)
    }

    #[test]
    fn links_map_to_their_junction_requests_and_merging_links_conflict() {
        let net = parse(&merge_net("00")).unwrap();
        assert_eq!(net.lights.len(), 1);
        let light = &net.lights[0];
        assert_eq!(light.id, "C");
        assert_eq!(light.green_phases(), vec![0, 2], "yellow phases and a repeated green are not phases");
        // Light link 0 is b_1 -> c (junction request 1), link 1 is a_0 -> c (request 0).
        assert_eq!(light.links[0].len(), 1);
        assert_eq!(light.links[0][0].request, 1);
        assert_eq!(light.links[0][0].from_lane, net.lane("b_1"));
        assert_eq!(light.links[0][0].to_lane, net.lane("c_0"));
        assert_eq!(light.links[0][0].dir, 'l');
        assert_eq!(light.links[1][0].request, 0);
        assert_eq!(light.links[0][0].internal, [":C_1_0"]);
        assert_eq!(light.links[1][0].internal, [":C_0_0"]);
        assert!(light.foes[0][1] && light.foes[1][0]);
        assert!(light.conflicts[0][1] && light.conflicts[1][0]);
        assert_eq!(light.conflict_in("GG"), Some((0, 1)));
        assert_eq!(light.conflict_in("Gg"), Some((0, 1)), "a permissive green that does not yield still conflicts");
        assert_eq!(light.conflict_in("Gr"), None);
        assert_eq!(net.edges[net.edge("b").unwrap()].lanes.len(), 2);
        assert!(net.edge(":C_0").is_none(), "internal edges are not the net's edges");
    }

    #[test]
    fn a_green_that_serves_no_vehicle_is_not_a_phase() {
        // A third link index no connection uses, green alone in the program's last phase.
        let text = merge_net("00")
            .replace(r#"state="Gr""#, r#"state="Grr""#)
            .replace(r#"state="yr""#, r#"state="yrr""#)
            .replace(r#"state="rG""#, r#"state="rGr""#)
            .replace(r#"state="ry""#, r#"state="ryr""#)
            .replacen(
                r#"<phase duration="30" state="Grr"/>
    </tlLogic>"#,
                r#"<phase duration="30" state="rrG"/>
    </tlLogic>"#,
                1,
            );
        let net = parse(&text).unwrap();
        let light = &net.lights[0];
        assert_eq!(light.phases[4].state, "rrG");
        assert_eq!(light.green_phases(), vec![0, 2], "phase 4 greens only link 2, which no vehicle uses");
        assert_eq!(light.vehicle_free_greens(), vec![4]);
    }

    #[test]
    fn a_foe_that_yields_is_no_conflict() {
        // Request 1 (light link 0) yields to request 0.
        let net = parse(&merge_net("01")).unwrap();
        let light = &net.lights[0];
        assert!(light.foes[0][1]);
        assert!(!light.conflicts[0][1] && !light.conflicts[1][0]);
        assert_eq!(light.conflict_in("gG"), None);
    }

    #[test]
    fn bad_nets_are_refused_naming_the_file_line_and_id() {
        let no_lights = merge_net("00").replace(
            &merge_net("00")
                [merge_net("00").find("    <tlLogic").unwrap()..merge_net("00").find("    <junction").unwrap()],
            "",
        );
        let e = parse(&no_lights).unwrap_err().to_string();
        assert!(e.contains("test.net.xml") && e.contains("no traffic lights"), "{e}");

        let e = parse("<routes/>").unwrap_err().to_string();
        assert!(e.contains("test.net.xml:1") && e.contains("not a SUMO network"), "{e}");

        let e = parse(&merge_net("00").replace("linkIndex=\"1\"", "linkIndex=\"7\"")).unwrap_err().to_string();
        assert!(e.starts_with("test.net.xml:30:") && e.contains("linkIndex Some(7)"), "{e}");

        let e = parse(&merge_net("00").replace("state=\"rG\"", "state=\"rGr\"")).unwrap_err().to_string();
        assert!(e.starts_with("test.net.xml:22: traffic light C") && e.contains("rGr"), "{e}");

        let e = parse(&merge_net("00").replace("<lane id=\"c_0\"", "<lane id=\"c_0\" broken")).unwrap_err().to_string();
        assert!(e.starts_with("test.net.xml:17:"), "{e}");

        let net = parse(&merge_net("00")).unwrap();
        let e = net.select(&["C".into(), "gneJ9".into()]).unwrap_err().to_string();
        assert!(e.contains("light gneJ9 is not a traffic light of this net (it has 1: C)"), "{e}");
        assert_eq!(net.select(&[]).unwrap().len(), 1);
    }

    #[test]
    fn a_link_past_an_internal_junction_lists_both_internal_lanes() {
        // b's left turn waits at an internal junction: :C_1_0, then :C_2_0 on to c.
        let text = merge_net("00").replace(
            r#"<connection from=":C_1" to="c" fromLane="0" toLane="0" dir="l" state="M"/>"#,
            r#"<connection from=":C_1" to="c" fromLane="0" toLane="0" via=":C_2_0" dir="l" state="m"/>
    <connection from=":C_2" to="c" fromLane="0" toLane="0" dir="l" state="M"/>"#,
        );
        let net = parse(&text).unwrap();
        assert_eq!(net.lights[0].links[0][0].internal, [":C_1_0", ":C_2_0"]);
        assert_eq!(net.lights[0].links[1][0].internal, [":C_0_0"]);
    }

    #[test]
    fn line_numbers_are_one_based() {
        let lines = Lines::new("a\nbb\nccc");
        assert_eq!((lines.line(0), lines.line(1), lines.line(2), lines.line(4), lines.line(5)), (1, 1, 2, 2, 3));
    }
}
