//! A scenario given as files: a SUMO network, its route files and a time window, with the
//! traffic lights to control (the rest run their own programs). RESCO's eight scenarios
//! ([`crate::resco`]) and a user's own city are both this; the paper's grid is built from its
//! configuration instead (`crate::netgen`) and stays as it is.
//!
//! [`NetworkScenario::load`] checks everything a run would otherwise trip over late, with an
//! error that names the file, the line and the id: a net without traffic lights, a light id the
//! net does not have, a controlled light whose program has no green phase, a route over an edge
//! the net does not have, a window that ends before it begins.

use crate::netfile::{Lines, NetFile, NetFileError, TrafficLight};
use crate::network::Attrs;
use crate::signal::PhaseTable;
use quick_xml::events::Event;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Net(#[from] NetFileError),
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Routes { path: PathBuf, line: usize, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// What a scenario's files say, before anything runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioFiles {
    pub net: PathBuf,
    pub routes: Vec<PathBuf>,
    /// Simulated seconds of the window: SUMO's `--begin` and `--end`.
    pub begin_s: u32,
    pub end_s: u32,
    /// The lights to control, by id; empty: every light of the net.
    pub lights: Vec<String>,
}

/// The route files' vehicles, as far as the scenario needs them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RouteSummary {
    /// `vehicle` and `trip` elements.
    pub vehicles: usize,
    /// `flow` elements (each inserts many vehicles).
    pub flows: usize,
    /// The vehicles and trips that depart inside the window: ids and scheduled departures (s),
    /// in file order. RESCO's delay counts every one, inserted or not.
    pub scheduled: Vec<(String, f64)>,
}

/// A loaded scenario: the net, the controlled lights and their phase tables.
#[derive(Debug, Clone)]
pub struct NetworkScenario {
    pub files: ScenarioFiles,
    pub net: NetFile,
    /// Indices into `net.lights` of the controlled lights, in the order `files.lights` gives
    /// (the net's order when it gives none).
    pub controlled: Vec<usize>,
    /// Per controlled light: its green phases as the net numbers them.
    pub green_phases: Vec<Vec<usize>>,
    pub routes: RouteSummary,
}

impl NetworkScenario {
    pub fn load(files: ScenarioFiles) -> Result<Self, ScenarioError> {
        if files.end_s <= files.begin_s {
            return Err(ScenarioError::Invalid(format!(
                "the window ends at {} s, not after it begins at {} s (--begin, --end)",
                files.end_s, files.begin_s
            )));
        }
        if files.routes.is_empty() {
            return Err(ScenarioError::Invalid(format!("{}: no route file given (--routes)", files.net.display())));
        }
        let net = NetFile::load(&files.net)?;
        let selected: Vec<String> = net.select(&files.lights)?.iter().map(|l| l.id.clone()).collect();
        let mut controlled = Vec::new();
        let mut green_phases = Vec::new();
        for id in &selected {
            let k = net.lights.iter().position(|l| &l.id == id).expect("selected from the net");
            let light = &net.lights[k];
            let greens = light.green_phases();
            if greens.is_empty() {
                return Err(NetFileError::Light {
                    path: net.path.clone(),
                    line: light.line,
                    id: light.id.clone(),
                    message: format!(
                        "program {} has no green phase (every phase is yellow, shows no green or greens no vehicle connection), so it cannot be controlled",
                        light.program_id
                    ),
                }
                .into());
            }
            if let Some(&p) = greens.iter().find(|&&p| light.conflict_in(&light.phases[p].state).is_some()) {
                let (a, b) = light.conflict_in(&light.phases[p].state).expect("found above");
                return Err(NetFileError::Light {
                    path: net.path.clone(),
                    line: light.line,
                    id: light.id.clone(),
                    message: format!(
                        "phase {p} ({}) greens links {a} and {b}, which conflict and neither yields",
                        light.phases[p].state
                    ),
                }
                .into());
            }
            controlled.push(k);
            green_phases.push(greens);
        }
        let mut routes = RouteSummary::default();
        for path in &files.routes {
            check_routes(path, &net, files.begin_s, files.end_s, &mut routes)?;
        }
        Ok(Self { files, net, controlled, green_phases, routes })
    }

    pub fn lights(&self) -> impl Iterator<Item = &TrafficLight> {
        self.controlled.iter().map(|&k| &self.net.lights[k])
    }

    /// The phase table of controlled light `j` (its green phases, in the net's order).
    pub fn phase_table(&self, j: usize) -> PhaseTable {
        let light = &self.net.lights[self.controlled[j]];
        PhaseTable::from_program(self.green_phases[j].iter().map(|&p| light.phases[p].state.as_str()))
    }

    /// SUMO's options for this scenario beyond the network: the route files and the window.
    pub fn sumo_args(&self) -> Vec<String> {
        let routes: Vec<String> = self.files.routes.iter().map(|p| p.display().to_string()).collect();
        vec![
            "--route-files".into(),
            routes.join(","),
            "--begin".into(),
            self.files.begin_s.to_string(),
            "--end".into(),
            self.files.end_s.to_string(),
        ]
    }
}

/// Reads one route file: every edge a route, trip or flow names must be in the net.
fn check_routes(path: &Path, net: &NetFile, begin: u32, end: u32, out: &mut RouteSummary) -> Result<(), ScenarioError> {
    let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read { path: path.to_owned(), source })?;
    let lines = Lines::new(&text);
    let mut reader = quick_xml::Reader::from_str(&text);
    // The vehicle, trip or flow whose nested route is being read, for the message.
    let mut owner: Option<String> = None;
    let mut seen_root = false;
    loop {
        let line = lines.line(reader.buffer_position());
        let err = |message: String| ScenarioError::Routes { path: path.to_owned(), line, message };
        let event = reader.read_event().map_err(|e| err(e.to_string()))?;
        let (e, empty) = match event {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::End(e) => {
                if matches!(e.name().as_ref().as_bytes(), b"vehicle" | b"trip" | b"flow") {
                    owner = None;
                }
                continue;
            }
            Event::Eof => break,
            _ => continue,
        };
        let attrs = Attrs::read(&e).map_err(err)?;
        let name = e.name();
        let name = name.as_ref().as_bytes();
        if !seen_root {
            if name != b"routes" {
                return Err(err(format!(
                    "not a SUMO route file: the root element is <{}>, not <routes>",
                    String::from_utf8_lossy(name)
                )));
            }
            seen_root = true;
            continue;
        }
        let id = attrs.get("id").unwrap_or("?").to_owned();
        let what = |kind: &str| match &owner {
            Some(o) => format!("{kind} of {o}"),
            None => format!("{kind} {id}"),
        };
        let need_edge = |edge: &str, whose: String| -> Result<(), ScenarioError> {
            if net.edge(edge).is_some() {
                Ok(())
            } else {
                Err(err(format!("{whose} uses edge {edge}, which is not in {}", net.path.display())))
            }
        };
        match name {
            b"route" => {
                let edges = attrs.need("edges").map_err(err)?;
                for edge in edges.split_whitespace() {
                    need_edge(edge, what("route"))?;
                }
            }
            b"vehicle" | b"trip" | b"flow" => {
                let kind = String::from_utf8_lossy(name).into_owned();
                for key in ["from", "to"] {
                    if let Some(edge) = attrs.get(key) {
                        need_edge(edge, format!("{kind} {id}"))?;
                    }
                }
                if let Some(via) = attrs.get("via") {
                    for edge in via.split_whitespace() {
                        need_edge(edge, format!("{kind} {id}"))?;
                    }
                }
                if name == b"flow" {
                    out.flows += 1;
                } else {
                    out.vehicles += 1;
                    // SUMO's depart may also be a word (`triggered`, `now`): not in a window.
                    if let Some(depart) = attrs.get("depart").and_then(|d| d.parse::<f64>().ok())
                        && depart >= f64::from(begin)
                        && depart < f64::from(end)
                    {
                        out.scheduled.push((id.clone(), depart));
                    }
                }
                if !empty {
                    owner = Some(format!("{kind} {id}"));
                }
            }
            _ => {}
        }
    }
    if !seen_root {
        return Err(ScenarioError::Routes {
            path: path.to_owned(),
            line: 1,
            message: "empty file: not a SUMO route file".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::netfile::tests::merge_net;

    struct Files {
        dir: tempfile::TempDir,
    }

    impl Files {
        fn new(net: &str, routes: &str) -> Self {
            let dir = tempfile::tempdir().unwrap();
            std::fs::write(dir.path().join("x.net.xml"), net).unwrap();
            std::fs::write(dir.path().join("x.rou.xml"), routes).unwrap();
            Self { dir }
        }

        fn scenario(&self, lights: &[&str], begin_s: u32, end_s: u32) -> ScenarioFiles {
            ScenarioFiles {
                net: self.dir.path().join("x.net.xml"),
                routes: vec![self.dir.path().join("x.rou.xml")],
                begin_s,
                end_s,
                lights: lights.iter().map(|s| s.to_string()).collect(),
            }
        }
    }

    const ROUTES: &str = r#"<routes>
    <route id="r0" edges="a c"/>
    <vehicle id="v0" route="r0" depart="10"/>
    <vehicle id="v1" depart="4000">
        <route edges="b c"/>
    </vehicle>
    <trip id="t0" from="a" to="c" depart="20"/>
    <flow id="f0" from="b" to="c" begin="0" end="100" vehsPerHour="300"/>
</routes>
"#;

    #[test]
    fn a_scenario_from_files_loads_its_lights_phases_and_routes() {
        let files = Files::new(&merge_net("01"), ROUTES);
        let s = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap();
        assert_eq!(s.controlled, vec![0]);
        assert_eq!(s.green_phases, vec![vec![0, 2]]);
        assert_eq!((s.routes.vehicles, s.routes.flows, s.routes.scheduled.len()), (3, 1, 2));
        assert_eq!(s.routes.scheduled, vec![("v0".to_string(), 10.0), ("t0".to_string(), 20.0)]);
        let table = s.phase_table(0);
        assert_eq!(table.phase_count(), 2);
        assert_eq!(table.green_state(1usize), "rG");
        assert_eq!(table.clearance_state(0usize, 1usize, true), "yr");
        assert!(s.sumo_args().contains(&"--begin".to_string()));
    }

    #[test]
    fn bad_scenarios_are_refused_naming_the_file_line_and_id() {
        let files = Files::new(&merge_net("01"), &ROUTES.replace("edges=\"b c\"", "edges=\"b nowhere\""));
        let e = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("x.rou.xml:5: route of vehicle v1 uses edge nowhere, which is not in"), "{e}");

        let files = Files::new(&merge_net("01"), &ROUTES.replace("from=\"a\"", "from=\"q\""));
        let e = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("x.rou.xml:7: trip t0 uses edge q"), "{e}");

        let files = Files::new(&merge_net("01"), ROUTES);
        let e = NetworkScenario::load(files.scenario(&["J7"], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("x.net.xml") && e.contains("light J7 is not a traffic light of this net"), "{e}");

        let e = NetworkScenario::load(files.scenario(&[], 3600, 3600)).unwrap_err().to_string();
        assert!(e.contains("--begin") && e.contains("3600"), "{e}");

        let no_green = merge_net("01").replace("state=\"Gr\"", "state=\"rr\"").replace("state=\"rG\"", "state=\"rr\"");
        let files = Files::new(&no_green, ROUTES);
        let e = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("x.net.xml:19: traffic light C: program 0 has no green phase"), "{e}");

        // Both links green in one phase, and neither yields: SUMO would let them collide.
        let files = Files::new(&merge_net("00").replace("state=\"Gr\"", "state=\"GG\""), ROUTES);
        let e = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("traffic light C: phase 0 (GG) greens links 0 and 1, which conflict"), "{e}");

        let files = Files::new(&merge_net("01"), "<additional/>");
        let e = NetworkScenario::load(files.scenario(&[], 0, 3600)).unwrap_err().to_string();
        assert!(e.contains("x.rou.xml:1: not a SUMO route file"), "{e}");
    }
}
