//! `actor network …`: a scenario given as files or as a RESCO name, checked, and run under the
//! net's own signal programs (RESCO's FIXED) with RESCO's delay metric.
//!
//! ```text
//! actor network check --resco cologne8
//! actor network check --net city.net.xml --routes a.rou.xml,b.rou.xml --begin 0 --end 3600 --lights J1,J2
//! actor network programs --resco ingolstadt7 --seeds 1,2,3
//! ```

use crate::delay::{DelaySummary, read_tripinfo, resco_delay};
use crate::install::SumoInstall;
use crate::network_scenario::{NetworkScenario, ScenarioFiles};
use crate::resco;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which scenario: a RESCO one by name, or files.
#[derive(Debug, Clone, clap::Args)]
pub struct ScenarioArgs {
    /// A RESCO scenario by name (grid4x4, arterial4x4, cologne1, cologne3, cologne8, ingolstadt1,
    /// ingolstadt7, ingolstadt21), with RESCO's window and lights.
    #[arg(long, conflicts_with_all = ["net", "routes"])]
    pub resco: Option<String>,
    /// A SUMO network (`.net.xml`, as netconvert writes it).
    #[arg(long, requires = "routes")]
    pub net: Option<PathBuf>,
    /// Its route files, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub routes: Vec<PathBuf>,
    /// The window's first simulated second (with --net; a RESCO scenario has its own).
    #[arg(long)]
    pub begin: Option<u32>,
    /// The window's end, simulated seconds.
    #[arg(long)]
    pub end: Option<u32>,
    /// The lights to control, comma-separated ids; the others run their own programs. Default:
    /// every light of the net (with --resco: RESCO's).
    #[arg(long, value_delimiter = ',')]
    pub lights: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum NetworkCliError {
    #[error(transparent)]
    Resco(#[from] resco::RescoError),
    #[error(transparent)]
    Scenario(#[from] crate::network_scenario::ScenarioError),
    #[error("give a scenario: --resco NAME, or --net FILE --routes FILE[,…] --begin S --end S")]
    NoScenario,
    #[error("--net needs --begin and --end (the window, simulated seconds)")]
    NoWindow,
    #[error(transparent)]
    Sumo(#[from] crate::install::NotFound),
    #[error("SUMO on {scenario}, seed {seed}: {message}")]
    Run { scenario: String, seed: u64, message: String },
    #[error(transparent)]
    Tripinfo(#[from] crate::delay::TripinfoError),
}

impl ScenarioArgs {
    /// The scenario's files and window; explicit `--begin`, `--end` and `--lights` override a
    /// RESCO scenario's.
    pub fn files(&self) -> Result<ScenarioFiles, NetworkCliError> {
        let mut files = match (&self.resco, &self.net) {
            (Some(name), _) => resco::scenario_files(name)?,
            (None, Some(net)) => ScenarioFiles {
                net: net.clone(),
                routes: self.routes.clone(),
                begin_s: self.begin.ok_or(NetworkCliError::NoWindow)?,
                end_s: self.end.ok_or(NetworkCliError::NoWindow)?,
                lights: Vec::new(),
            },
            (None, None) => return Err(NetworkCliError::NoScenario),
        };
        if let Some(b) = self.begin {
            files.begin_s = b;
        }
        if let Some(e) = self.end {
            files.end_s = e;
        }
        if !self.lights.is_empty() {
            files.lights = self.lights.clone();
        }
        Ok(files)
    }

    /// A name for reports: the RESCO name or the net's file stem.
    pub fn name(&self) -> String {
        match (&self.resco, &self.net) {
            (Some(name), _) => name.clone(),
            (None, Some(net)) => {
                net.file_name().map_or("net".into(), |n| n.to_string_lossy().trim_end_matches(".net.xml").to_owned())
            }
            (None, None) => "none".into(),
        }
    }
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum NetworkCommand {
    /// Loads and checks a scenario (net, lights, programs, routes); prints one JSON line with
    /// its lights, their green phases and links, and its vehicles.
    Check {
        #[command(flatten)]
        scenario: ScenarioArgs,
    },
    /// Runs the scenario's window under the net's own signal programs (RESCO's FIXED) with plain
    /// SUMO, once per seed, and prints RESCO's delay per seed as JSON lines.
    Programs {
        #[command(flatten)]
        scenario: ScenarioArgs,
        /// SUMO seeds, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,5,6,7,8,9,10")]
        seeds: Vec<u64>,
        /// SUMO's `--time-to-teleport` (RESCO: -1, never, so a gridlock stays a gridlock).
        #[arg(long, default_value_t = -1, allow_hyphen_values = true)]
        time_to_teleport: i64,
    },
}

/// `actor network check`'s line.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub scenario: String,
    pub net: String,
    pub begin_s: u32,
    pub end_s: u32,
    pub lights_in_net: usize,
    pub lights: Vec<LightReport>,
    pub vehicles: usize,
    pub flows: usize,
    pub vehicles_in_window: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct LightReport {
    pub id: String,
    /// Controlled links (state characters that some connection uses).
    pub links: usize,
    /// The net's indices of its green phases, and their states.
    pub green_phases: Vec<usize>,
    pub states: Vec<String>,
}

/// One seed of `actor network programs`.
#[derive(Debug, Clone, Serialize)]
pub struct ProgramsRecord {
    pub scenario: String,
    pub controller: &'static str,
    pub seed: u64,
    #[serde(flatten)]
    pub delay: DelaySummary,
    pub teleports: u64,
    pub wall_s: f64,
}

/// Runs one subcommand; each JSON line goes to `emit`.
pub fn run(command: NetworkCommand, emit: &mut dyn FnMut(String)) -> Result<(), NetworkCliError> {
    match command {
        NetworkCommand::Check { scenario } => {
            let s = NetworkScenario::load(scenario.files()?)?;
            emit(serde_json::to_string(&check_report(&scenario.name(), &s)).expect("plain data"));
        }
        NetworkCommand::Programs { scenario, seeds, time_to_teleport } => {
            let s = NetworkScenario::load(scenario.files()?)?;
            let install = SumoInstall::locate(None)?;
            for seed in seeds {
                let record = run_programs(&install, &scenario.name(), &s, seed, time_to_teleport)?;
                emit(serde_json::to_string(&record).expect("plain data"));
            }
        }
    }
    Ok(())
}

pub fn check_report(name: &str, s: &NetworkScenario) -> CheckReport {
    CheckReport {
        scenario: name.to_owned(),
        net: s.files.net.display().to_string(),
        begin_s: s.files.begin_s,
        end_s: s.files.end_s,
        lights_in_net: s.net.lights.len(),
        lights: s
            .lights()
            .zip(&s.green_phases)
            .map(|(l, greens)| LightReport {
                id: l.id.clone(),
                links: l.links.iter().filter(|c| !c.is_empty()).count(),
                green_phases: greens.clone(),
                states: greens.iter().map(|&p| l.phases[p].state.clone()).collect(),
            })
            .collect(),
        vehicles: s.routes.vehicles,
        flows: s.routes.flows,
        vehicles_in_window: s.routes.in_window,
    }
}

/// The window under the net's own programs, plain SUMO (no TraCI), with RESCO's metric.
pub fn run_programs(
    install: &SumoInstall,
    name: &str,
    s: &NetworkScenario,
    seed: u64,
    time_to_teleport: i64,
) -> Result<ProgramsRecord, NetworkCliError> {
    let started = Instant::now();
    let fail = |message: String| NetworkCliError::Run { scenario: name.to_owned(), seed, message };
    let dir = tempfile::tempdir().map_err(|e| fail(e.to_string()))?;
    let tripinfo = dir.path().join("tripinfo.xml");
    let statistics = dir.path().join("statistics.xml");
    let out = std::process::Command::new(install.sumo())
        .env("SUMO_HOME", &install.home)
        .args(["--net-file", &s.files.net.display().to_string()])
        .args(s.sumo_args())
        .args(["--seed", &seed.to_string(), "--time-to-teleport", &time_to_teleport.to_string()])
        .args(["--tripinfo-output", &tripinfo.display().to_string(), "--tripinfo-output.write-unfinished", "true"])
        .args(["--statistic-output", &statistics.display().to_string()])
        .args(["--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"])
        .output()
        .map_err(|e| fail(format!("cannot start {}: {e}", install.sumo().display())))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = stderr.lines().rev().take(5).collect();
        return Err(fail(format!("{} exited with {}: {}", install.sumo().display(), out.status, tail.join(" | "))));
    }
    let trips = read_tripinfo(&tripinfo)?;
    let delay = resco_delay(&trips, &s.routes.scheduled, f64::from(s.files.end_s));
    Ok(ProgramsRecord {
        scenario: name.to_owned(),
        controller: "fixed-time",
        seed,
        delay,
        teleports: teleports(&statistics).map_err(fail)?,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// `<teleports total="N">` of SUMO's `--statistic-output`.
fn teleports(path: &Path) -> Result<u64, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut reader = quick_xml::Reader::from_str(&text);
    loop {
        match reader.read_event().map_err(|e| format!("{}: {e}", path.display()))? {
            quick_xml::events::Event::Start(e) | quick_xml::events::Event::Empty(e)
                if e.name().as_ref().as_bytes() == b"teleports" =>
            {
                let attrs = crate::network::Attrs::read(&e).map_err(|m| format!("{}: {m}", path.display()))?;
                return attrs.number("total").map(|t| t as u64).map_err(|m| format!("{}: {m}", path.display()));
            }
            quick_xml::events::Event::Eof => return Err(format!("{}: no <teleports> element", path.display())),
            _ => {}
        }
    }
}
