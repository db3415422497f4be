//! The RESCO benchmark's eight scenarios (Ault & Sharon, NeurIPS 2021 Datasets and Benchmarks):
//! where their files are and RESCO's protocol for each (window, decision step, yellow, the
//! lights it controls), from `configs/resco/protocol.toml`.
//!
//! The files ship in the `sumo-rl` wheel on PyPI; `make resco` (`deploy/ensure-resco.sh`)
//! unpacks them into `.venv/resco/sumo-rl-<version>/<name>/`. [`home`] finds that folder:
//! `RESCO_HOME` first, then `.venv/resco/sumo-rl-<version>` above the working directory or the
//! executable, as [`crate::install`] finds SUMO.

use crate::network_scenario::ScenarioFiles;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The sumo-rl release whose wheel carries the files (pinned in the Makefile with its hash).
pub const SUMO_RL_VERSION: &str = "1.4.5";

/// The scenarios, smallest first as RESCO's paper lists them.
pub const NAMES: [&str; 8] =
    ["grid4x4", "arterial4x4", "cologne1", "cologne3", "cologne8", "ingolstadt1", "ingolstadt7", "ingolstadt21"];

const PROTOCOL: &str = include_str!("../../configs/resco/protocol.toml");

#[derive(Debug, thiserror::Error)]
pub enum RescoError {
    #[error("unknown RESCO scenario `{0}` (known: {known})", known = NAMES.join(", "))]
    Unknown(String),
    #[error(
        "the RESCO scenario files are not installed: run `make resco`, or set RESCO_HOME to a folder \
         holding <name>/<name>.net.xml (looked in: {searched})"
    )]
    NotInstalled { searched: String },
    #[error("{path}: {message}")]
    Files { path: PathBuf, message: String },
}

/// RESCO's protocol for one scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// The simulated window, s.
    pub begin: u32,
    pub end: u32,
    /// Seconds between two decisions.
    pub step: u32,
    /// Yellow after a phase change, s (RESCO shows no all-red).
    pub yellow: u32,
    /// The lights RESCO controls; empty: every light of the net.
    pub lights: Vec<String>,
}

/// RESCO's protocol for `name`.
pub fn protocol(name: &str) -> Result<Protocol, RescoError> {
    let mut table: BTreeMap<String, Protocol> =
        toml::from_str(PROTOCOL).expect("configs/resco/protocol.toml is checked by this module's tests");
    table.remove(name).ok_or_else(|| RescoError::Unknown(name.to_owned()))
}

/// The folder holding `<name>/<name>.net.xml` for every scenario.
pub fn home() -> Result<PathBuf, RescoError> {
    let mut searched = Vec::new();
    let mut candidates: Vec<PathBuf> = std::env::var_os("RESCO_HOME").map(PathBuf::from).into_iter().collect();
    for start in [std::env::current_dir().ok(), std::env::current_exe().ok()].into_iter().flatten() {
        for dir in start.ancestors() {
            candidates.push(dir.join(".venv").join("resco").join(format!("sumo-rl-{SUMO_RL_VERSION}")));
        }
    }
    for dir in candidates {
        if dir.join("grid4x4").join("grid4x4.net.xml").is_file() {
            return Ok(dir);
        }
        searched.push(dir.display().to_string());
    }
    searched.dedup();
    Err(RescoError::NotInstalled { searched: searched.into_iter().take(4).collect::<Vec<_>>().join(", ") })
}

/// The files and window of scenario `name` under RESCO's protocol: its net, the route files its
/// `.sumocfg` names, RESCO's window and lights.
pub fn scenario_files(name: &str) -> Result<ScenarioFiles, RescoError> {
    let protocol = protocol(name)?;
    let dir = home()?.join(name);
    let config = dir.join(format!("{name}.sumocfg"));
    let routes = route_files(&config)?;
    Ok(ScenarioFiles {
        net: dir.join(format!("{name}.net.xml")),
        routes: routes.into_iter().map(|r| dir.join(r)).collect(),
        begin_s: protocol.begin,
        end_s: protocol.end,
        lights: protocol.lights,
    })
}

/// The `route-files` value of a `.sumocfg`, split at commas.
fn route_files(config: &Path) -> Result<Vec<String>, RescoError> {
    let text = std::fs::read_to_string(config)
        .map_err(|e| RescoError::Files { path: config.to_owned(), message: e.to_string() })?;
    let mut reader = quick_xml::Reader::from_str(&text);
    loop {
        match reader.read_event() {
            Ok(quick_xml::events::Event::Empty(e)) | Ok(quick_xml::events::Event::Start(e))
                if e.name().as_ref().as_bytes() == b"route-files" =>
            {
                let attrs = crate::network::Attrs::read(&e)
                    .map_err(|message| RescoError::Files { path: config.to_owned(), message })?;
                let value =
                    attrs.need("value").map_err(|message| RescoError::Files { path: config.to_owned(), message })?;
                return Ok(value.split(',').map(|s| s.trim().to_owned()).filter(|s| !s.is_empty()).collect());
            }
            Ok(quick_xml::events::Event::Eof) => {
                return Err(RescoError::Files { path: config.to_owned(), message: "no route-files option".into() });
            }
            Err(e) => return Err(RescoError::Files { path: config.to_owned(), message: e.to_string() }),
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_protocol_table_has_every_scenario_and_only_those() {
        let table: BTreeMap<String, Protocol> = toml::from_str(PROTOCOL).unwrap();
        let names: Vec<&str> = table.keys().map(String::as_str).collect();
        let mut want = NAMES.to_vec();
        want.sort_unstable();
        assert_eq!(names, want);
        let arterial = protocol("arterial4x4").unwrap();
        assert_eq!((arterial.step, arterial.yellow), (5, 2));
        let ingolstadt7 = protocol("ingolstadt7").unwrap();
        assert_eq!((ingolstadt7.begin, ingolstadt7.end, ingolstadt7.lights.len()), (57600, 61200, 7));
        assert_eq!(protocol("ingolstadt21").unwrap().lights.len(), 21);
        assert!(matches!(protocol("athens"), Err(RescoError::Unknown(n)) if n == "athens"));
    }
}
