//! Demand mixtures over a route-file scenario's demand groups (issue 29, Deliver 2): the grid's
//! 600 s windows and the CB-WCE on any network.
//!
//! The groups are the training groups of an `actor network derive` folder (`groups.toml`, in
//! its order; the evaluation groups are never read here). Each group's file is routed once by
//! SUMO's `duarouter` (a trip becomes a vehicle on the fastest route at free flow, which is what
//! SUMO gives a trip it routes at insertion), so every vehicle is an id, a departure, its edges
//! and its type and departure attributes ([`Insertion`]).
//!
//! A mixture `w` over the K groups gives, for the window `[from, to)`, each vehicle of group `k`
//! that departs in the window with probability `w_k`, independently ([`RouteGroups::draw`]).
//! Thinning each group's departures by `w_k` gives exactly the mixture `Σ_k w_k λ_k(t)` of their
//! rates, as the grid's OD demand mixes its groups' rates. A drawn vehicle keeps its departure
//! and its route, and is named `g<k>.<id>` so that the same vehicle of two groups are two
//! vehicles. The environment hands each to SUMO at its departure second
//! ([`crate::netenv::NetEnv::schedule`]); SUMO itself loads only the groups' definitions
//! (vehicle types), from [`RouteGroups::definitions`].

use crate::derive::{DerivedGroup, GroupSet, Vehicle, nested_route_edges, read_routes};
use crate::rng::SplitMix64;
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Why the groups could not be loaded; each names the file or the group.
#[derive(Debug, thiserror::Error)]
pub enum RouteGroupsError {
    #[error("cannot read {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Manifest { path: PathBuf, message: String },
    #[error("group {group} ({path}): {message}")]
    Group { group: String, path: PathBuf, message: String },
    #[error("duarouter could not route group {group} ({status}): {stderr}")]
    Duarouter { group: String, status: String, stderr: String },
    #[error("mixture: {0}")]
    Mixture(String),
}

/// One vehicle as SUMO is given it at run time.
#[derive(Debug, Clone, PartialEq)]
pub struct Insertion {
    /// `g<k>.<id in the group's file>`.
    pub id: String,
    /// The route file's departure, s.
    pub depart_s: f64,
    pub edges: Vec<String>,
    /// `type`, `departLane`, `departPos`, `departSpeed` as the file gives them, else SUMO's
    /// defaults (`DEFAULT_VEHTYPE`, `first`, `base`, `0`).
    pub type_id: String,
    pub depart_lane: String,
    pub depart_pos: String,
    pub depart_speed: String,
}

/// The training groups of a derived folder, ready to be mixed.
#[derive(Debug)]
pub struct RouteGroups {
    /// The groups' names, in the manifest's order (the mixture's order).
    pub names: Vec<String>,
    /// Per group, its vehicles by departure.
    groups: Vec<Vec<Insertion>>,
    /// A route file with every group's definitions (vehicle types) and no vehicle: SUMO loads
    /// it in place of the scenario's route files.
    pub definitions: PathBuf,
    /// Holds the routed files and the definitions.
    _dir: tempfile::TempDir,
}

#[derive(Deserialize)]
struct Manifest {
    #[serde(rename = "group", default)]
    groups: Vec<DerivedGroup>,
}

impl RouteGroups {
    /// The training groups of the derived folder `dir` (its `groups.toml`), routed on `net` by
    /// `duarouter`. At least two are needed (a mixture of one group is no choice).
    pub fn load(dir: &Path, net: &Path, duarouter: &Path) -> Result<Self, RouteGroupsError> {
        let manifest_path = dir.join("groups.toml");
        let text = std::fs::read_to_string(&manifest_path)
            .map_err(|e| RouteGroupsError::Read { path: manifest_path.clone(), message: e.to_string() })?;
        let manifest: Manifest = toml::from_str(&text)
            .map_err(|e| RouteGroupsError::Manifest { path: manifest_path.clone(), message: e.to_string() })?;
        let training: Vec<&DerivedGroup> = manifest.groups.iter().filter(|g| g.set == GroupSet::Training).collect();
        if training.len() < 2 {
            return Err(RouteGroupsError::Manifest {
                path: manifest_path,
                message: format!("has {} training groups; a mixture needs at least 2", training.len()),
            });
        }
        let scratch = tempfile::tempdir().map_err(|source| RouteGroupsError::Write { path: dir.into(), source })?;
        let mut definitions: Vec<String> = Vec::new();
        let mut definition_ids: HashMap<String, (String, String)> = HashMap::new();
        let mut groups = Vec::with_capacity(training.len());
        for (k, group) in training.iter().enumerate() {
            let file = dir.join(&group.file);
            let routed = scratch.path().join(format!("{k}.routed.rou.xml"));
            route(duarouter, net, &file, &routed, &group.name)?;
            let set = read_routes(std::slice::from_ref(&routed)).map_err(|e| RouteGroupsError::Group {
                group: group.name.clone(),
                path: file.clone(),
                message: e.to_string(),
            })?;
            let mut shared: HashMap<String, Vec<String>> = HashMap::new();
            for d in &set.definitions {
                let Some((tag, id)) = element_id(d) else { continue };
                match tag.as_str() {
                    "route" => {
                        if let Some(edges) = nested_route_edges(d) {
                            shared.insert(id, edges);
                        }
                    }
                    "vType" | "vTypeDistribution" => match definition_ids.get(&id) {
                        None => {
                            definition_ids.insert(id, (d.clone(), group.name.clone()));
                            definitions.push(d.clone());
                        }
                        Some((first, _)) if normalised(first) == normalised(d) => {}
                        Some((_, other)) => {
                            return Err(RouteGroupsError::Group {
                                group: group.name.clone(),
                                path: file,
                                message: format!(
                                    "{tag} {id} differs from group {other}'s; the groups must share their types"
                                ),
                            });
                        }
                    },
                    _ => {}
                }
            }
            let mut vehicles = Vec::with_capacity(set.vehicles.len());
            for v in &set.vehicles {
                vehicles.push(insertion(k, v, &shared).map_err(|message| RouteGroupsError::Group {
                    group: group.name.clone(),
                    path: file.clone(),
                    message,
                })?);
            }
            vehicles.sort_by(|a, b| a.depart_s.total_cmp(&b.depart_s));
            groups.push(vehicles);
        }
        let definitions_path = scratch.path().join("definitions.rou.xml");
        let mut out = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
        out.push_str("<!-- The demand groups' vehicle types; the vehicles are given at run time (actor::route_groups). -->\n<routes>\n");
        for d in &definitions {
            out.push_str("    ");
            out.push_str(d);
            out.push('\n');
        }
        out.push_str("</routes>\n");
        std::fs::write(&definitions_path, out)
            .map_err(|source| RouteGroupsError::Write { path: definitions_path.clone(), source })?;
        Ok(Self {
            names: training.iter().map(|g| g.name.clone()).collect(),
            groups,
            definitions: definitions_path,
            _dir: scratch,
        })
    }

    /// Number of groups K.
    pub fn len(&self) -> usize {
        self.groups.len()
    }

    pub fn is_empty(&self) -> bool {
        self.groups.is_empty()
    }

    /// Group `k`'s vehicles departing in `[from_s, to_s)`, by departure.
    pub fn departing(&self, k: usize, from_s: f64, to_s: f64) -> &[Insertion] {
        let vehicles = &self.groups[k];
        let a = vehicles.partition_point(|v| v.depart_s < from_s);
        let b = vehicles.partition_point(|v| v.depart_s < to_s);
        &vehicles[a..b]
    }

    /// The window `[from_s, to_s)` under mixture `weights`: each vehicle of group `k` departing
    /// in it, kept with probability `weights[k]` (a weight of 1 keeps all, 0 none), merged by
    /// departure. The weights must be K finite non-negative numbers summing to 1 (within 1e-6).
    pub fn draw(
        &self,
        weights: &[f64],
        from_s: f64,
        to_s: f64,
        rng: &mut SplitMix64,
    ) -> Result<Vec<&Insertion>, RouteGroupsError> {
        if weights.len() != self.len() {
            return Err(RouteGroupsError::Mixture(format!(
                "{} weights for {} groups ({})",
                weights.len(),
                self.len(),
                self.names.join(", ")
            )));
        }
        if let Some(w) = weights.iter().find(|w| !w.is_finite() || **w < 0.0) {
            return Err(RouteGroupsError::Mixture(format!("weight {w} is not a finite non-negative number")));
        }
        let sum: f64 = weights.iter().sum();
        if (sum - 1.0).abs() > 1e-6 {
            return Err(RouteGroupsError::Mixture(format!("the weights sum to {sum}, not 1")));
        }
        let mut drawn = Vec::new();
        for (k, &w) in weights.iter().enumerate() {
            for v in self.departing(k, from_s, to_s) {
                // Every vehicle takes one draw whatever its weight, so a window's draws for one
                // group do not depend on another group's weight.
                if rng.next_f64() < w {
                    drawn.push(v);
                }
            }
        }
        drawn.sort_by(|a, b| a.depart_s.total_cmp(&b.depart_s));
        Ok(drawn)
    }
}

/// Routes `file` on `net` into `out` with duarouter at free flow (no randomised weights).
fn route(duarouter: &Path, net: &Path, file: &Path, out: &Path, group: &str) -> Result<(), RouteGroupsError> {
    let output = std::process::Command::new(duarouter)
        .arg("--net-file")
        .arg(net)
        .arg("--route-files")
        .arg(file)
        .arg("--output-file")
        .arg(out)
        .args(["--no-step-log", "true", "--no-warnings", "true", "--write-license", "false"])
        .arg("--alternatives-output")
        .arg(out.with_extension("alt.xml"))
        .output()
        .map_err(|e| RouteGroupsError::Read { path: duarouter.into(), message: e.to_string() })?;
    if !output.status.success() {
        return Err(RouteGroupsError::Duarouter {
            group: group.to_owned(),
            status: output.status.to_string(),
            stderr: String::from_utf8_lossy(&output.stderr).chars().take(2000).collect(),
        });
    }
    Ok(())
}

/// A routed vehicle of group `k` as an [`Insertion`].
fn insertion(k: usize, v: &Vehicle, shared: &HashMap<String, Vec<String>>) -> Result<Insertion, String> {
    let id = v.attr("id").unwrap_or_default();
    let edges = nested_route_edges(&v.inner)
        .or_else(|| v.attr("route").and_then(|r| shared.get(r).cloned()))
        .ok_or_else(|| format!("{} {id}: duarouter gave it no route", v.tag))?;
    let get = |key: &str, default: &str| v.attr(key).unwrap_or(default).to_owned();
    Ok(Insertion {
        id: format!("g{k}.{id}"),
        depart_s: v.depart,
        edges,
        type_id: get("type", "DEFAULT_VEHTYPE"),
        depart_lane: get("departLane", "first"),
        depart_pos: get("departPos", "base"),
        depart_speed: get("departSpeed", "0"),
    })
}

/// A definition's tag and id (`<vType id="pkw" …/>` → ("vType", "pkw")).
fn element_id(definition: &str) -> Option<(String, String)> {
    let mut reader = quick_xml::Reader::from_str(definition);
    loop {
        match reader.read_event().ok()? {
            quick_xml::events::Event::Start(e) | quick_xml::events::Event::Empty(e) => {
                let tag = e.name().as_ref().to_owned();
                let id = crate::network::Attrs::read(&e).ok()?.get("id")?.to_owned();
                return Some((tag, id));
            }
            quick_xml::events::Event::Eof => return None,
            _ => {}
        }
    }
}

/// A definition without its whitespace, to compare two groups' copies.
fn normalised(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vehicle(id: &str, depart: f64) -> Insertion {
        Insertion {
            id: id.into(),
            depart_s: depart,
            edges: vec!["a".into()],
            type_id: "DEFAULT_VEHTYPE".into(),
            depart_lane: "first".into(),
            depart_pos: "base".into(),
            depart_speed: "0".into(),
        }
    }

    fn two_groups() -> RouteGroups {
        let g0: Vec<Insertion> = (0..1000).map(|i| vehicle(&format!("g0.v{i}"), f64::from(i))).collect();
        let g1: Vec<Insertion> = (0..1000).map(|i| vehicle(&format!("g1.v{i}"), f64::from(i) + 0.5)).collect();
        RouteGroups {
            names: vec!["a".into(), "b".into()],
            groups: vec![g0, g1],
            definitions: PathBuf::new(),
            _dir: tempfile::tempdir().unwrap(),
        }
    }

    #[test]
    fn a_one_hot_mixture_gives_exactly_that_groups_window_and_a_blend_thins_each() {
        let groups = two_groups();
        let mut rng = SplitMix64::new(7);
        let only_b = groups.draw(&[0.0, 1.0], 100.0, 700.0, &mut rng).unwrap();
        assert_eq!(only_b.len(), 600);
        assert!(only_b.iter().all(|v| v.id.starts_with("g1.") && (100.0..700.0).contains(&v.depart_s)));
        assert!(only_b.windows(2).all(|p| p[0].depart_s <= p[1].depart_s));
        // A quarter and three quarters: about 150 and 450 of the 600 each group has.
        let (mut a, mut b) = (0usize, 0usize);
        for _ in 0..20 {
            for v in groups.draw(&[0.25, 0.75], 100.0, 700.0, &mut rng).unwrap() {
                if v.id.starts_with("g0.") { a += 1 } else { b += 1 }
            }
        }
        let (a, b) = (a as f64 / 20.0, b as f64 / 20.0);
        assert!((a - 150.0).abs() < 10.0 && (b - 450.0).abs() < 10.0, "{a} {b}");
        // The same seed draws the same vehicles.
        let once: Vec<&str> = groups
            .draw(&[0.5, 0.5], 0.0, 600.0, &mut SplitMix64::new(3))
            .unwrap()
            .iter()
            .map(|v| v.id.as_str())
            .collect();
        let again: Vec<&str> = groups
            .draw(&[0.5, 0.5], 0.0, 600.0, &mut SplitMix64::new(3))
            .unwrap()
            .iter()
            .map(|v| v.id.as_str())
            .collect();
        assert_eq!(once, again);
    }

    #[test]
    fn a_bad_mixture_is_refused_with_what_is_wrong() {
        let groups = two_groups();
        let mut rng = SplitMix64::new(1);
        let e = groups.draw(&[1.0], 0.0, 600.0, &mut rng).unwrap_err().to_string();
        assert!(e.contains("1 weights for 2 groups (a, b)"), "{e}");
        let e = groups.draw(&[0.5, 0.6], 0.0, 600.0, &mut rng).unwrap_err().to_string();
        assert!(e.contains("sum to 1.1"), "{e}");
        let e = groups.draw(&[f64::NAN, 1.0], 0.0, 600.0, &mut rng).unwrap_err().to_string();
        assert!(e.contains("NaN"), "{e}");
    }
}
