//! Demand groups derived from a route-file scenario's own routes (issue 29, Deliver 1): each group
//! is the scenario's vehicles under a documented, reproducible list of steps, written as one
//! route file whose header says how it was made.
//!
//! The steps, applied in the order a group lists them:
//! - `volume = f`: every vehicle is kept `⌊f⌋` times and once more with probability `f − ⌊f⌋`
//!   (so `f < 1` thins). A copy after the first departs up to `copy_spread_s` later (uniform)
//!   and is named `<id>#d<k>` (`<id>#<s>d<k>` when the step is the group's step `s` > 0, so
//!   that a second step's copies never take the first one's names).
//! - `sector = "N" | "E" | "S" | "W"` with `sector_factor = k`: a vehicle whose origin (the start
//!   node of its first edge) lies in that compass quarter around the origins' centroid gets `k`
//!   copies (as `volume`), every other one is thinned so that the total stays the same. When no
//!   origin lies in the quarter (a one-junction net), the origin edge whose bearing is nearest
//!   the quarter's middle stands in for it, and the file's header has a note that says which.
//! - `compress = c` (0 < c ≤ 1): departures in the window move toward its middle, `t' = m +
//!   c · (t − m)`: the same vehicles in a peak `c` times as long.
//! - `shift_s = s`: departures move by `s` seconds, clamped into the window.
//! - `reroute = { seed, random_factor }`: every vehicle becomes a trip between its first and its
//!   last edge and SUMO's `duarouter` routes it with edge weights randomised by
//!   `random_factor` (`--weights.random-factor`) under `seed`: other turns between the same
//!   origins and destinations.
//!
//! The scenario's routes are group 0 (no steps). Every draw comes from the group's seed, so the
//! same spec and files give the same groups, byte for byte.

use crate::netfile::Lines;
use crate::network::Attrs;
use crate::rng::SplitMix64 as Rng;
use quick_xml::events::Event;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Why groups could not be derived; every variant names the file (and line) at fault.
#[derive(Debug, thiserror::Error)]
pub enum DeriveError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Routes { path: PathBuf, line: usize, message: String },
    #[error("{path}: {message}")]
    Spec { path: PathBuf, message: String },
    #[error("group {group}: {message}")]
    Step { group: String, message: String },
    #[error("duarouter for group {group} failed ({status}): {stderr}")]
    Duarouter { group: String, status: String, stderr: String },
}

/// The groups to make: `[[group]]` tables in a TOML file (`configs/network/groups.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeriveSpec {
    /// The groups, training ones first.
    #[serde(rename = "group")]
    pub groups: Vec<GroupSpec>,
}

/// One group: a name, its set and its steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupSpec {
    pub name: String,
    /// `training` or `evaluation` (never trained or selected on).
    pub set: GroupSet,
    /// The seed of every draw of this group.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub steps: Vec<Step>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GroupSet {
    Training,
    Evaluation,
}

/// One transformation (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum Step {
    Volume {
        factor: f64,
        #[serde(default = "default_spread")]
        copy_spread_s: f64,
    },
    Sector {
        sector: Sector,
        factor: f64,
        #[serde(default = "default_spread")]
        copy_spread_s: f64,
    },
    Compress {
        factor: f64,
    },
    Shift {
        seconds: f64,
    },
    Reroute {
        seed: u64,
        random_factor: f64,
    },
}

fn default_spread() -> f64 {
    60.0
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sector {
    N,
    E,
    S,
    W,
}

impl Step {
    /// The step as its header line says it.
    pub fn describe(&self) -> String {
        match self {
            Step::Volume { factor, copy_spread_s } => {
                format!("volume ×{factor} (copies up to {copy_spread_s} s later)")
            }
            Step::Sector { sector, factor, .. } => {
                format!("origins in the {sector:?} quarter ×{factor}, the others thinned to keep the total")
            }
            Step::Compress { factor } => format!("departures compressed ×{factor} toward the window's middle"),
            Step::Shift { seconds } => format!("departures shifted by {seconds} s (clamped into the window)"),
            Step::Reroute { seed, random_factor } => {
                format!("rerouted by duarouter (weights.random-factor {random_factor}, seed {seed})")
            }
        }
    }
}

impl DeriveSpec {
    pub fn load(path: &Path) -> Result<Self, DeriveError> {
        let text = std::fs::read_to_string(path).map_err(|source| DeriveError::Read { path: path.into(), source })?;
        let spec: Self =
            toml::from_str(&text).map_err(|e| DeriveError::Spec { path: path.into(), message: e.to_string() })?;
        spec.validate().map_err(|message| DeriveError::Spec { path: path.into(), message })?;
        Ok(spec)
    }

    /// Names unique and file-safe, at least one group of each set, every step's numbers in range.
    pub fn validate(&self) -> Result<(), String> {
        let mut seen = std::collections::HashSet::new();
        for g in &self.groups {
            if g.name.is_empty() || !g.name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')) {
                return Err(format!("group name `{}`: letters, digits, -, _ and . only", g.name));
            }
            if !seen.insert(&g.name) {
                return Err(format!("group name `{}` is given twice", g.name));
            }
            for step in &g.steps {
                let bad = match *step {
                    Step::Volume { factor, copy_spread_s } | Step::Sector { factor, copy_spread_s, .. } => {
                        !(factor.is_finite()
                            && factor > 0.0
                            && factor <= 10.0
                            && copy_spread_s.is_finite()
                            && copy_spread_s >= 0.0)
                    }
                    Step::Compress { factor } => !(factor > 0.0 && factor <= 1.0),
                    Step::Shift { seconds } => !seconds.is_finite(),
                    Step::Reroute { random_factor, .. } => !(random_factor.is_finite() && random_factor >= 1.0),
                };
                if bad {
                    return Err(format!(
                        "group {}: step {step:?} is out of range (volume and sector factors in (0, 10], compress in (0, 1], random_factor at least 1)",
                        g.name
                    ));
                }
            }
        }
        for set in [GroupSet::Training, GroupSet::Evaluation] {
            if !self.groups.iter().any(|g| g.set == set) {
                return Err(format!("no {set:?} group: give at least one of each set"));
            }
        }
        Ok(())
    }
}

/// One vehicle or trip of a route file.
#[derive(Debug, Clone, PartialEq)]
pub struct Vehicle {
    /// `vehicle` or `trip`.
    pub tag: String,
    /// Every attribute, in file order.
    pub attrs: Vec<(String, String)>,
    /// The element's children as written (a nested `<route …/>`, stops, params), or empty.
    pub inner: String,
    pub depart: f64,
    /// The edges it is known to start and end on.
    pub first_edge: String,
    pub last_edge: String,
}

impl Vehicle {
    /// The attribute `key` as the file gives it.
    pub fn attr(&self, key: &str) -> Option<&str> {
        self.attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    fn set(&mut self, key: &str, value: String) {
        match self.attrs.iter_mut().find(|(k, _)| k == key) {
            Some((_, v)) => *v = value,
            None => self.attrs.push((key.to_owned(), value)),
        }
    }

    fn write(&self, out: &mut String) {
        let _ = write!(out, "    <{}", self.tag);
        for (k, v) in &self.attrs {
            let _ = write!(out, " {k}=\"{}\"", escape(v));
        }
        if self.inner.trim().is_empty() {
            out.push_str("/>\n");
        } else {
            let _ = writeln!(out, ">{}</{}>", self.inner, self.tag);
        }
    }
}

/// What a scenario's route files hold: the definitions every vehicle may refer to (types,
/// shared routes, distributions) as written, and the vehicles.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RouteSet {
    pub definitions: Vec<String>,
    pub vehicles: Vec<Vehicle>,
    /// What a step had to do otherwise than its description says (for the file's header).
    pub notes: Vec<String>,
}

/// Reads route files. A `flow` is refused (expand flows into vehicles first, e.g. with
/// duarouter); so is a vehicle whose route cannot be known.
pub fn read_routes(paths: &[PathBuf]) -> Result<RouteSet, DeriveError> {
    let mut set = RouteSet::default();
    let mut shared: HashMap<String, (String, String)> = HashMap::new();
    let mut ids = std::collections::HashSet::new();
    for path in paths {
        let text = std::fs::read_to_string(path).map_err(|source| DeriveError::Read { path: path.clone(), source })?;
        let lines = Lines::new(&text);
        let mut reader = quick_xml::Reader::from_str(&text);
        let mut depth = 0usize;
        loop {
            let start = reader.buffer_position() as usize;
            let line = lines.line(reader.buffer_position());
            let err = |message: String| DeriveError::Routes { path: path.clone(), line, message };
            let event = reader.read_event().map_err(|e| err(e.to_string()))?;
            let (e, empty) = match event {
                Event::Start(e) => (e, false),
                Event::Empty(e) => (e, true),
                Event::End(_) => {
                    depth = depth.saturating_sub(1);
                    continue;
                }
                Event::Eof => break,
                _ => continue,
            };
            let name = e.name().as_ref().to_owned();
            if depth == 0 {
                if name != "routes" {
                    return Err(err(format!("not a SUMO route file: the root element is <{name}>, not <routes>")));
                }
                depth += usize::from(!empty);
                continue;
            }
            let attrs = Attrs::read(&e).map_err(err)?;
            let head_end = reader.buffer_position() as usize;
            // The element's whole text and its children's.
            let (whole_end, inner) = if empty {
                (head_end, String::new())
            } else {
                let span = reader.read_to_end(e.name()).map_err(|e| err(e.to_string()))?;
                (reader.buffer_position() as usize, text[span.start as usize..span.end as usize].to_owned())
            };
            match name.as_str() {
                "flow" => {
                    return Err(err(format!(
                        "flow {}: derive needs single vehicles; expand flows first (duarouter writes them out)",
                        attrs.get("id").unwrap_or("?")
                    )));
                }
                "vehicle" | "trip" => {
                    let id = attrs.need("id").map_err(err)?.to_owned();
                    if !ids.insert(id.clone()) {
                        return Err(err(format!("{name} {id}: the id is given twice")));
                    }
                    let depart = attrs.number("depart").map_err(|m| err(format!("{name} {id}: {m}")))?;
                    let route_edges =
                        nested_route(&inner).or_else(|| attrs.get("route").and_then(|r| shared.get(r).cloned()));
                    let (first_edge, last_edge) = match (attrs.get("from"), attrs.get("to"), route_edges) {
                        (Some(f), Some(t), _) => (f.to_owned(), t.to_owned()),
                        (_, _, Some(ends)) => ends,
                        _ => {
                            return Err(err(format!(
                                "{name} {id}: neither from and to nor a route that names its edges"
                            )));
                        }
                    };
                    set.vehicles.push(Vehicle {
                        tag: name,
                        attrs: attrs.into_pairs(),
                        inner,
                        depart,
                        first_edge,
                        last_edge,
                    });
                }
                _ => {
                    if name == "route"
                        && let (Some(id), Some(edges)) = (attrs.get("id"), attrs.get("edges"))
                        && let (Some(a), Some(b)) = (edges.split_whitespace().next(), edges.split_whitespace().last())
                    {
                        shared.insert(id.to_owned(), (a.to_owned(), b.to_owned()));
                    }
                    set.definitions.push(text[start..whole_end].trim().to_owned());
                }
            }
        }
    }
    Ok(set)
}

fn nested_route(inner: &str) -> Option<(String, String)> {
    let edges = nested_route_edges(inner)?;
    Some((edges.first()?.clone(), edges.last()?.clone()))
}

/// The edges of the first `<route edges=…>` in `text` (a vehicle's nested route, or a shared
/// route's definition), if it has any.
pub fn nested_route_edges(text: &str) -> Option<Vec<String>> {
    let at = text.find("<route")?;
    let rest = &text[at..];
    let edges_at = rest.find("edges=")? + "edges=".len();
    let quote = rest[edges_at..].chars().next()?;
    let body = &rest[edges_at + 1..];
    let edges: Vec<String> = body[..body.find(quote)?].split_whitespace().map(str::to_owned).collect();
    (!edges.is_empty()).then_some(edges)
}

fn escape(v: &str) -> String {
    v.replace('&', "&amp;").replace('"', "&quot;").replace('<', "&lt;").replace('>', "&gt;")
}

/// The start node coordinates of every edge of a net, for the compass sectors.
pub fn edge_origins(net: &Path) -> Result<HashMap<String, (f64, f64)>, DeriveError> {
    let text = std::fs::read_to_string(net).map_err(|source| DeriveError::Read { path: net.into(), source })?;
    let lines = Lines::new(&text);
    let mut reader = quick_xml::Reader::from_str(&text);
    let mut nodes: HashMap<String, (f64, f64)> = HashMap::new();
    let mut edge_from: Vec<(String, String)> = Vec::new();
    loop {
        let line = lines.line(reader.buffer_position());
        let err = |message: String| DeriveError::Routes { path: net.into(), line, message };
        let e = match reader.read_event().map_err(|e| err(e.to_string()))? {
            Event::Start(e) | Event::Empty(e) => e,
            Event::Eof => break,
            _ => continue,
        };
        match e.name().as_ref() {
            "junction" => {
                let a = Attrs::read(&e).map_err(err)?;
                if let (Some(id), Ok(x), Ok(y)) = (a.get("id"), a.number("x"), a.number("y")) {
                    nodes.insert(id.to_owned(), (x, y));
                }
            }
            "edge" => {
                let a = Attrs::read(&e).map_err(err)?;
                if a.get("function") != Some("internal")
                    && let (Some(id), Some(from)) = (a.get("id"), a.get("from"))
                {
                    edge_from.push((id.to_owned(), from.to_owned()));
                }
            }
            _ => {}
        }
    }
    Ok(edge_from.into_iter().filter_map(|(edge, from)| nodes.get(&from).map(|&p| (edge, p))).collect())
}

/// Where a group's steps run: the scenario's window and net, and the duarouter to call.
pub struct Context<'a> {
    pub net: &'a Path,
    pub begin_s: f64,
    pub end_s: f64,
    pub origins: &'a HashMap<String, (f64, f64)>,
    pub duarouter: &'a Path,
    /// Scratch folder for duarouter's files.
    pub scratch: &'a Path,
}

/// The group's vehicles: `base`'s under `group`'s steps, sorted by departure.
pub fn apply(group: &GroupSpec, base: &RouteSet, cx: &Context<'_>) -> Result<RouteSet, DeriveError> {
    let mut rng = Rng::stream(group.seed, 0x0de7_1be5);
    let mut set = base.clone();
    let step_err = |message: String| DeriveError::Step { group: group.name.clone(), message };
    for (s, step) in group.steps.iter().enumerate() {
        set.vehicles = match *step {
            Step::Volume { factor, copy_spread_s } => {
                let mut out = Vec::new();
                for v in &set.vehicles {
                    copies(v, s, factor, copy_spread_s, &mut rng, &mut out);
                }
                out
            }
            Step::Sector { sector, factor, copy_spread_s } => {
                let mut inside: Vec<bool> = in_sector(&set.vehicles, sector, cx.origins);
                let n = set.vehicles.len() as f64;
                if !inside.contains(&true) {
                    // A small net (one junction) may have no origin in a quarter: its origin
                    // nearest the quarter's bearing stands in, and the header says so.
                    let (edge, nearest) = nearest_origin(&set.vehicles, sector, cx.origins)
                        .ok_or_else(|| step_err(format!("no vehicle starts in the {sector:?} quarter")))?;
                    inside = set.vehicles.iter().map(|v| v.first_edge == edge).collect();
                    set.notes.push(format!(
                        "no origin lies in the {sector:?} quarter: edge {edge}, the origin nearest its bearing \
                         ({nearest:.0}° from east), stands in for it"
                    ));
                }
                let n_in = inside.iter().filter(|&&b| b).count() as f64;
                let rest = (n - factor * n_in) / (n - n_in).max(1.0);
                if rest < 0.0 {
                    return Err(step_err(format!(
                        "{n_in} of {n} vehicles start in the {sector:?} quarter: ×{factor} leaves nothing to thin"
                    )));
                }
                let mut out = Vec::new();
                for (v, &inside) in set.vehicles.iter().zip(&inside) {
                    copies(v, s, if inside { factor } else { rest }, copy_spread_s, &mut rng, &mut out);
                }
                out
            }
            Step::Compress { factor } => {
                let middle = 0.5 * (cx.begin_s + cx.end_s);
                retime(
                    &set.vehicles,
                    |t| if t >= cx.begin_s && t < cx.end_s { middle + factor * (t - middle) } else { t },
                )
            }
            Step::Shift { seconds } => retime(&set.vehicles, |t| (t + seconds).clamp(cx.begin_s, cx.end_s - 1.0)),
            Step::Reroute { seed, random_factor } => reroute(group, &set, cx, seed, random_factor)?.vehicles,
        };
    }
    set.vehicles.sort_by(|a, b| a.depart.total_cmp(&b.depart));
    Ok(set)
}

/// `factor` copies of `v` in expectation (see `volume`), made by the group's step `step`.
fn copies(v: &Vehicle, step: usize, factor: f64, spread_s: f64, rng: &mut Rng, out: &mut Vec<Vehicle>) {
    let whole = factor.floor() as usize;
    let n = whole + usize::from(rng.next_f64() < factor - factor.floor());
    for k in 0..n {
        let mut c = v.clone();
        if k > 0 {
            let id = c.attr("id").unwrap_or("v").to_owned();
            let name = if step == 0 { format!("{id}#d{k}") } else { format!("{id}#{step}d{k}") };
            c.set("id", name);
            c.depart += spread_s * rng.next_f64();
            c.set("depart", format!("{:.2}", c.depart));
        }
        out.push(c);
    }
}

fn retime(vehicles: &[Vehicle], f: impl Fn(f64) -> f64) -> Vec<Vehicle> {
    vehicles
        .iter()
        .map(|v| {
            let mut c = v.clone();
            c.depart = f(v.depart);
            c.set("depart", format!("{:.2}", c.depart));
            c
        })
        .collect()
}

/// The origin edge (of some vehicle) whose bearing from the origins' centroid is nearest the
/// middle of `sector`'s quarter, and that bearing (degrees from east, counter-clockwise).
fn nearest_origin(
    vehicles: &[Vehicle],
    sector: Sector,
    origins: &HashMap<String, (f64, f64)>,
) -> Option<(String, f64)> {
    let known: Vec<(f64, f64)> = vehicles.iter().filter_map(|v| origins.get(&v.first_edge).copied()).collect();
    let n = known.len().max(1) as f64;
    let (cx, cy) = (known.iter().map(|p| p.0).sum::<f64>() / n, known.iter().map(|p| p.1).sum::<f64>() / n);
    let middle = match sector {
        Sector::E => 0.0,
        Sector::N => 90.0,
        Sector::W => 180.0,
        Sector::S => 270.0,
    };
    let mut best: Option<(f64, String, f64)> = None;
    for v in vehicles {
        let Some(&(x, y)) = origins.get(&v.first_edge) else { continue };
        let bearing = (y - cy).atan2(x - cx).to_degrees().rem_euclid(360.0);
        let off = (bearing - middle).rem_euclid(360.0);
        let off = off.min(360.0 - off);
        // Ties go to the edge named first in sort order, so the choice is reproducible.
        let better = match &best {
            None => true,
            Some((o, e, _)) => off < *o - 1e-9 || ((off - *o).abs() <= 1e-9 && v.first_edge < *e),
        };
        if better {
            best = Some((off, v.first_edge.clone(), bearing));
        }
    }
    best.map(|(_, edge, bearing)| (edge, bearing))
}

/// Whether each vehicle's origin lies in `sector`: the compass quarter (N: 45°–135° from east,
/// counter-clockwise) around the centroid of all origins.
fn in_sector(vehicles: &[Vehicle], sector: Sector, origins: &HashMap<String, (f64, f64)>) -> Vec<bool> {
    let points: Vec<Option<(f64, f64)>> = vehicles.iter().map(|v| origins.get(&v.first_edge).copied()).collect();
    let known: Vec<(f64, f64)> = points.iter().flatten().copied().collect();
    let n = known.len().max(1) as f64;
    let (cx, cy) = (known.iter().map(|p| p.0).sum::<f64>() / n, known.iter().map(|p| p.1).sum::<f64>() / n);
    points
        .iter()
        .map(|p| {
            let Some((x, y)) = *p else { return false };
            let angle = (y - cy).atan2(x - cx).to_degrees().rem_euclid(360.0);
            let quarter = match angle {
                a if (45.0..135.0).contains(&a) => Sector::N,
                a if (135.0..225.0).contains(&a) => Sector::W,
                a if (225.0..315.0).contains(&a) => Sector::S,
                _ => Sector::E,
            };
            quarter == sector
        })
        .collect()
}

/// Every vehicle as a trip between its first and last edge, routed by duarouter.
fn reroute(
    group: &GroupSpec,
    set: &RouteSet,
    cx: &Context<'_>,
    seed: u64,
    random_factor: f64,
) -> Result<RouteSet, DeriveError> {
    let trips_path = cx.scratch.join(format!("{}.trips.xml", group.name));
    let routed_path = cx.scratch.join(format!("{}.routed.xml", group.name));
    let mut trips = RouteSet { definitions: set.definitions.clone(), ..RouteSet::default() };
    for v in &set.vehicles {
        let mut attrs: Vec<(String, String)> =
            v.attrs.iter().filter(|(k, _)| !matches!(k.as_str(), "route" | "from" | "to" | "via")).cloned().collect();
        attrs.push(("from".into(), v.first_edge.clone()));
        attrs.push(("to".into(), v.last_edge.clone()));
        trips.vehicles.push(Vehicle { tag: "trip".into(), attrs, inner: String::new(), ..v.clone() });
    }
    write_file(&trips_path, &render(&trips, &format!("trips of group {} for duarouter", group.name)))?;
    let output = std::process::Command::new(cx.duarouter)
        .arg("--net-file")
        .arg(cx.net)
        .arg("--route-files")
        .arg(&trips_path)
        .arg("--output-file")
        .arg(&routed_path)
        .args(["--weights.random-factor", &random_factor.to_string(), "--seed", &seed.to_string()])
        .args(["--no-step-log", "true", "--no-warnings", "true", "--write-license", "false"])
        .args(["--begin", &cx.begin_s.to_string(), "--end", &cx.end_s.max(cx.begin_s + 1.0).to_string()])
        .output()
        .map_err(|source| DeriveError::Read { path: cx.duarouter.into(), source })?;
    if !output.status.success() {
        return Err(DeriveError::Duarouter {
            group: group.name.clone(),
            status: output.status.to_string(),
            stderr: String::from_utf8_lossy(&output.stderr).chars().take(2000).collect(),
        });
    }
    let mut routed = read_routes(std::slice::from_ref(&routed_path))?;
    // duarouter writes the types it used again; the scenario's own definitions stay the ones kept.
    routed.definitions = set.definitions.clone();
    Ok(routed)
}

/// A route file of `set` headed by `header` (an XML comment).
pub fn render(set: &RouteSet, header: &str) -> String {
    let mut out = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    let _ = writeln!(out, "<!--\n{}\n-->", header.replace("--", "- -"));
    out.push_str("<routes xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" xsi:noNamespaceSchemaLocation=\"http://sumo.dlr.de/xsd/routes_file.xsd\">\n");
    for d in &set.definitions {
        let _ = writeln!(out, "    {d}");
    }
    for v in &set.vehicles {
        v.write(&mut out);
    }
    out.push_str("</routes>\n");
    out
}

fn write_file(path: &Path, text: &str) -> Result<(), DeriveError> {
    std::fs::write(path, text).map_err(|source| DeriveError::Write { path: path.into(), source })
}

/// One group written.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DerivedGroup {
    pub name: String,
    pub set: GroupSet,
    pub file: String,
    /// Vehicles in the file, and of them those departing inside the window.
    pub vehicles: usize,
    pub in_window: usize,
    /// The header's description of the steps.
    pub steps: Vec<String>,
    pub seed: u64,
}

/// Writes every group of `spec` from the scenario's `routes` into `out` (`<name>.rou.xml` and
/// `groups.toml`, the manifest), group 0 first as the original routes.
pub fn derive(
    scenario: &str,
    routes: &[PathBuf],
    spec: &DeriveSpec,
    cx: &Context<'_>,
    out: &Path,
) -> Result<Vec<DerivedGroup>, DeriveError> {
    std::fs::create_dir_all(out).map_err(|source| DeriveError::Write { path: out.into(), source })?;
    let base = read_routes(routes)?;
    let sources = routes.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
    let mut written = Vec::new();
    for group in &spec.groups {
        let set = apply(group, &base, cx)?;
        let in_window = set.vehicles.iter().filter(|v| v.depart >= cx.begin_s && v.depart < cx.end_s).count();
        let steps: Vec<String> = group.steps.iter().map(Step::describe).collect();
        let header = format!(
            "Demand group `{}` ({:?} set) of scenario {scenario}, written by `actor network derive`.\n\
             From: {sources} ({} vehicles).\n\
             Steps, in order: {}.\n\
             Seed: {}. Vehicles: {} ({} departing in the window {}–{} s).{}",
            group.name,
            group.set,
            base.vehicles.len(),
            if steps.is_empty() { "none (the scenario's own routes)".to_owned() } else { steps.join("; ") },
            group.seed,
            set.vehicles.len(),
            in_window,
            cx.begin_s,
            cx.end_s,
            set.notes.iter().map(|n| format!("\nNote: {n}.")).collect::<String>()
        );
        let file = format!("{}.rou.xml", group.name);
        write_file(&out.join(&file), &render(&set, &header))?;
        written.push(DerivedGroup {
            name: group.name.clone(),
            set: group.set,
            file,
            vehicles: set.vehicles.len(),
            in_window,
            steps,
            seed: group.seed,
        });
    }
    #[derive(Serialize)]
    struct Manifest<'a> {
        scenario: &'a str,
        #[serde(rename = "group")]
        groups: &'a [DerivedGroup],
    }
    let manifest = toml::to_string(&Manifest { scenario, groups: &written })
        .map_err(|e| DeriveError::Spec { path: out.join("groups.toml"), message: e.to_string() })?;
    write_file(&out.join("groups.toml"), &manifest)?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROUTES: &str = r#"<routes>
    <vType id="car" vClass="passenger"/>
    <route id="r0" edges="a b c"/>
    <vehicle id="v0" route="r0" depart="10" type="car"/>
    <vehicle id="v1" depart="1800" type="car">
        <route edges="d e"/>
    </vehicle>
    <trip id="t0" from="a" to="e" depart="3000.00" type="car"/>
    <trip id="t1" from="d" to="c" depart="3500" type="car"/>
</routes>
"#;

    fn files(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.rou.xml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    fn context<'a>(origins: &'a HashMap<String, (f64, f64)>, scratch: &'a Path) -> Context<'a> {
        Context {
            net: Path::new("x.net.xml"),
            begin_s: 0.0,
            end_s: 3600.0,
            origins,
            duarouter: Path::new("duarouter"),
            scratch,
        }
    }

    #[test]
    fn route_files_are_read_with_their_definitions_and_every_vehicles_ends() {
        let (_dir, path) = files(ROUTES);
        let set = read_routes(&[path]).unwrap();
        assert_eq!(
            set.definitions,
            vec![r#"<vType id="car" vClass="passenger"/>"#, r#"<route id="r0" edges="a b c"/>"#]
        );
        let ends: Vec<(&str, &str, f64)> =
            set.vehicles.iter().map(|v| (v.first_edge.as_str(), v.last_edge.as_str(), v.depart)).collect();
        assert_eq!(ends, vec![("a", "c", 10.0), ("d", "e", 1800.0), ("a", "e", 3000.0), ("d", "c", 3500.0)]);
        assert!(set.vehicles[1].inner.contains(r#"<route edges="d e"/>"#));
        // What is rendered reads back as the same vehicles.
        let (_dir2, again) = files(&render(&set, "a header"));
        assert_eq!(read_routes(&[again]).unwrap(), set);
    }

    #[test]
    fn bad_route_files_are_refused_with_the_file_and_line() {
        let (_d, flow) =
            files("<routes>\n<flow id=\"f\" from=\"a\" to=\"b\" begin=\"0\" end=\"9\" number=\"3\"/>\n</routes>");
        let e = read_routes(&[flow]).unwrap_err().to_string();
        assert!(e.contains("x.rou.xml:2: flow f: derive needs single vehicles"), "{e}");
        let (_d, twice) = files(
            "<routes>\n<trip id=\"t\" from=\"a\" to=\"b\" depart=\"1\"/>\n<trip id=\"t\" from=\"a\" to=\"b\" depart=\"2\"/>\n</routes>",
        );
        assert!(read_routes(&[twice]).unwrap_err().to_string().contains("x.rou.xml:3: trip t: the id is given twice"));
        let (_d, nowhere) = files("<routes>\n<vehicle id=\"v\" route=\"unknown\" depart=\"1\"/>\n</routes>");
        assert!(
            read_routes(&[nowhere]).unwrap_err().to_string().contains("x.rou.xml:2: vehicle v: neither from and to")
        );
        let (_d, root) = files("<additional/>");
        assert!(read_routes(&[root]).unwrap_err().to_string().contains("not a SUMO route file"));
    }

    #[test]
    fn volume_sector_compress_and_shift_do_what_their_headers_say() {
        let mut text = String::from("<routes>\n");
        for i in 0..2000 {
            let from = if i % 4 == 0 { "north" } else { "south" };
            let _ = writeln!(text, "<trip id=\"t{i}\" from=\"{from}\" to=\"x\" depart=\"{}\"/>", i as f64 * 1.8);
        }
        text.push_str("</routes>\n");
        let (dir, path) = files(&text);
        let base = read_routes(&[path]).unwrap();
        let origins: HashMap<String, (f64, f64)> =
            [("north".to_owned(), (0.0, 100.0)), ("south".to_owned(), (0.0, -100.0))].into_iter().collect();
        let cx = context(&origins, dir.path());
        let group = |steps: Vec<Step>| GroupSpec { name: "g".into(), set: GroupSet::Training, seed: 3, steps };

        let up = apply(&group(vec![Step::Volume { factor: 1.3, copy_spread_s: 60.0 }]), &base, &cx).unwrap();
        let ratio = up.vehicles.len() as f64 / 2000.0;
        assert!((ratio - 1.3).abs() < 0.04, "{ratio}");
        assert!(up.vehicles.windows(2).all(|w| w[0].depart <= w[1].depart), "sorted by departure");
        let ids: std::collections::HashSet<&str> = up.vehicles.iter().filter_map(|v| v.attr("id")).collect();
        assert_eq!(ids.len(), up.vehicles.len(), "copies get their own ids");
        let again = apply(&group(vec![Step::Volume { factor: 1.3, copy_spread_s: 60.0 }]), &base, &cx).unwrap();
        assert_eq!(again, up, "the same seed gives the same group");
        // Two duplicating steps (the evaluation set's volume then sector): every id once.
        let both = apply(
            &group(vec![
                Step::Volume { factor: 1.3, copy_spread_s: 60.0 },
                Step::Sector { sector: Sector::N, factor: 1.5, copy_spread_s: 60.0 },
            ]),
            &base,
            &cx,
        )
        .unwrap();
        let ids: std::collections::HashSet<&str> = both.vehicles.iter().filter_map(|v| v.attr("id")).collect();
        assert_eq!(ids.len(), both.vehicles.len(), "a second step's copies get their own ids");
        assert!(ids.iter().any(|id| id.contains("#d1#1d1")), "a copy of a copy");

        // 500 of 2000 start north: ×2 there, the other 1500 thinned to 1000, total kept.
        let north =
            apply(&group(vec![Step::Sector { sector: Sector::N, factor: 2.0, copy_spread_s: 60.0 }]), &base, &cx)
                .unwrap();
        let from_north = north.vehicles.iter().filter(|v| v.first_edge == "north").count();
        assert_eq!(from_north, 1000, "a whole factor copies exactly");
        let total = north.vehicles.len() as f64;
        assert!((total - 2000.0).abs() < 60.0, "{total}");
        let e = apply(&group(vec![Step::Sector { sector: Sector::N, factor: 5.0, copy_spread_s: 60.0 }]), &base, &cx);
        assert!(e.unwrap_err().to_string().contains("leaves nothing to thin"));
        // No origin lies in the E quarter: the origin nearest east stands in (north and south
        // tie at 90°; the first by name), and the note says so.
        let east =
            apply(&group(vec![Step::Sector { sector: Sector::E, factor: 2.0, copy_spread_s: 60.0 }]), &base, &cx)
                .unwrap();
        assert_eq!(east.vehicles.iter().filter(|v| v.first_edge == "north").count(), 1000);
        assert_eq!(east.notes.len(), 1);
        assert!(east.notes[0].contains("no origin lies in the E quarter: edge north"), "{:?}", east.notes);
        assert!(north.notes.is_empty(), "{:?}", north.notes);

        let peak = apply(&group(vec![Step::Compress { factor: 0.5 }]), &base, &cx).unwrap();
        let (lo, hi) = (peak.vehicles[0].depart, peak.vehicles.last().unwrap().depart);
        assert!((lo - 900.0).abs() < 1e-9 && (hi - (1800.0 + 0.5 * (1999.0 * 1.8 - 1800.0))).abs() < 1e-6, "{lo} {hi}");
        assert_eq!(peak.vehicles.len(), 2000);
        let late = apply(&group(vec![Step::Shift { seconds: 600.0 }]), &base, &cx).unwrap();
        assert_eq!(late.vehicles[0].attr("depart"), Some("600.00"));
        assert_eq!(late.vehicles.last().unwrap().depart, 3599.0, "clamped into the window");
    }

    #[test]
    fn a_spec_is_checked_before_anything_is_written() {
        let ok: DeriveSpec = toml::from_str(
            "[[group]]\nname = \"g0\"\nset = \"training\"\n\
             [[group]]\nname = \"e0\"\nset = \"evaluation\"\nseed = 4\n\
             steps = [{ volume = { factor = 1.3 } }, { sector = { sector = \"W\", factor = 1.5 } }]\n",
        )
        .unwrap();
        ok.validate().unwrap();
        assert_eq!(ok.groups[1].steps[0], Step::Volume { factor: 1.3, copy_spread_s: 60.0 });
        let mut bad = ok.clone();
        bad.groups[1].name = "g0".into();
        assert!(bad.validate().unwrap_err().contains("given twice"));
        let mut bad = ok.clone();
        bad.groups[1].steps.push(Step::Compress { factor: 1.5 });
        assert!(bad.validate().unwrap_err().contains("out of range"));
        let mut bad = ok.clone();
        bad.groups.pop();
        assert!(bad.validate().unwrap_err().contains("no Evaluation group"));
    }
}
