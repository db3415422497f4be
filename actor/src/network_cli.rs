//! `actor network …`: a scenario given as files or as a RESCO name, checked, and run under a
//! classical controller ([`crate::netenv::Controller`]) with RESCO's delay metric.
//!
//! ```text
//! actor network check --resco cologne8
//! actor network check --net city.net.xml --routes a.rou.xml,b.rou.xml --begin 0 --end 3600 --lights J1,J2
//! actor network evaluate --resco ingolstadt7 --controller max-pressure --seeds 1,2,3
//! ```

use crate::config::{Backend, SignalConfig, SumoConfig};
use crate::install::SumoInstall;
use crate::netenv::{self, Controller, NetWorld};
use crate::network_scenario::{NetworkScenario, ScenarioFiles};
use crate::resco;
use serde::Serialize;
use std::path::PathBuf;

/// Which scenario: a RESCO one by name, or files.
#[derive(Debug, Clone, clap::Args)]
pub struct ScenarioArgs {
    /// A RESCO scenario by name (grid4x4, arterial4x4, cologne1, cologne3, cologne8, ingolstadt1,
    /// ingolstadt7, ingolstadt21), with RESCO's window and lights. With --routes, other route
    /// files on its net (a demand group `actor network derive` wrote, say).
    #[arg(long, conflicts_with = "net")]
    pub resco: Option<String>,
    /// A SUMO network (`.net.xml`, as netconvert writes it).
    #[arg(long, requires = "routes")]
    pub net: Option<PathBuf>,
    /// Its route files, comma-separated (with --resco: in place of the scenario's).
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
    #[error(transparent)]
    Derive(#[from] crate::derive::DeriveError),
    #[error(transparent)]
    Groups(#[from] crate::route_groups::RouteGroupsError),
    #[error(transparent)]
    Env(#[from] crate::netenv::NetEnvError),
    #[error(transparent)]
    Worker(Box<crate::worker::WorkerError>),
    #[error("{0}")]
    Args(String),
    #[error(transparent)]
    Watch(Box<crate::watch::WatchError>),
    #[error("the rollout of seed {seed} in its own process: {message}")]
    Rollout { seed: u64, message: String },
    #[error("--policy {path}: {source}")]
    Policy {
        path: PathBuf,
        #[source]
        source: Box<policy::PolicyError>,
    },
}

impl From<crate::worker::WorkerError> for NetworkCliError {
    fn from(error: crate::worker::WorkerError) -> Self {
        Self::Worker(Box::new(error))
    }
}

impl ScenarioArgs {
    /// The scenario's files and window; explicit `--begin`, `--end` and `--lights` override a
    /// RESCO scenario's.
    pub fn files(&self) -> Result<ScenarioFiles, NetworkCliError> {
        let mut files = match (&self.resco, &self.net) {
            (Some(name), _) if !self.routes.is_empty() => {
                ScenarioFiles { routes: self.routes.clone(), ..resco::scenario_files(name)? }
            }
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

/// The timing every controller of a scenario switches under. A RESCO scenario defaults to
/// RESCO's (its decision step and yellow, no all-red, minimum green = step − yellow); files to
/// the same 10 s step with 3 s yellow.
#[derive(Debug, Clone, clap::Args)]
pub struct TimingArgs {
    /// Seconds between two decisions.
    #[arg(long)]
    pub decision_step: Option<u32>,
    /// Yellow after a phase change, s.
    #[arg(long)]
    pub yellow: Option<u32>,
    /// All-red after the yellow, s.
    #[arg(long)]
    pub all_red: Option<u32>,
    /// Green shown after a change before the next decision counts, s.
    #[arg(long)]
    pub min_green: Option<u32>,
    /// Hold the red on the links losing their green, after the yellow and all-red, while a
    /// vehicle of theirs is still inside the junction: at most this many seconds more (0: the
    /// fixed clearance, RESCO's). For max-pressure, greedy and learned policies; fixed-time
    /// runs the net's programs.
    #[arg(long, default_value_t = 0)]
    pub clearance_extension: u32,
    /// SUMO's `--time-to-teleport` (RESCO: -1, never, so a gridlock stays a gridlock).
    #[arg(long, default_value_t = -1, allow_hyphen_values = true)]
    pub time_to_teleport: i64,
    /// How far from the stop line max-pressure counts queues, m (RESCO: 200; `inf`: the lane).
    #[arg(long, default_value_t = crate::netenv::PRESSURE_RANGE_M)]
    pub pressure_range_m: f64,
    /// How far from the stop line greedy counts vehicles, m (RESCO: 50; `inf`: the lane).
    #[arg(long, default_value_t = crate::netenv::WAVE_RANGE_M)]
    pub wave_range_m: f64,
}

impl TimingArgs {
    /// The timing and decision step for `scenario`.
    pub fn resolve(&self, scenario: &ScenarioArgs) -> Result<(SignalConfig, u32), NetworkCliError> {
        let protocol = match &scenario.resco {
            Some(name) => resco::protocol(name)?,
            None => resco::Protocol { begin: 0, end: 0, step: 10, yellow: 3, lights: Vec::new() },
        };
        let (mut timing, mut step) = NetWorld::resco_timing(&protocol);
        if let Some(s) = self.decision_step {
            step = s;
            timing.min_green_s = s.saturating_sub(timing.yellow_s + timing.all_red_s);
        }
        if let Some(y) = self.yellow {
            timing.yellow_s = y;
        }
        if let Some(a) = self.all_red {
            timing.all_red_s = a;
        }
        if let Some(g) = self.min_green {
            timing.min_green_s = g;
        }
        timing.clearance_extension_s = self.clearance_extension;
        Ok((timing, step))
    }
}

#[derive(Debug, Clone, clap::Subcommand)]
#[allow(clippy::large_enum_variant, reason = "parsed once at start; boxing buys nothing")]
pub enum NetworkCommand {
    /// Loads and checks a scenario (net, lights, programs, routes); prints one JSON line with
    /// its lights, their green phases and links, and its vehicles.
    Check {
        #[command(flatten)]
        scenario: ScenarioArgs,
    },
    /// Derives demand groups from the scenario's own route files (`crate::derive`): one route
    /// file per group of the spec, each headed by how it was made, and `groups.toml`; prints one
    /// JSON line per group with its vehicle count.
    Derive {
        #[command(flatten)]
        scenario: ScenarioArgs,
        /// The groups to make (`[[group]]` tables).
        #[arg(long, default_value = "configs/network/groups.toml")]
        spec: PathBuf,
        /// The folder the groups are written to.
        #[arg(long)]
        out: PathBuf,
    },
    /// Runs a classical controller over the scenario's window, once per seed, and prints one
    /// JSON line per rollout: RESCO's delay, trips, vehicles never inserted, queue, teleports.
    Evaluate {
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[command(flatten)]
        timing: TimingArgs,
        /// `fixed-time` (the net's own programs), `max-pressure` or `greedy`.
        #[arg(long, value_enum, required_unless_present = "policy", conflicts_with = "policy")]
        controller: Option<Controller>,
        /// A learned phase-competition policy instead: a learner checkpoint (root or directory);
        /// it acts deterministically and its records are named `marl`.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// With --policy: draw each phase from the policy's distribution, as in training (the
        /// draws seeded by the SUMO seed), instead of its most probable one; records are named
        /// `marl-sampled`.
        #[arg(long)]
        sample: bool,
        /// SUMO seeds, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,5,6,7,8,9,10")]
        seeds: Vec<u64>,
        /// Keep each rollout's tripinfo as DIR/<scenario>.<controller>.<seed>.tripinfo.xml.
        #[arg(long)]
        trips_dir: Option<PathBuf>,
        /// More SUMO options, space-separated (e.g. `--fcd-output fcd.xml`); none that the
        /// command sets itself (network, routes, window, seed, teleport, tripinfo).
        #[arg(long, allow_hyphen_values = true)]
        sumo_args: Option<String>,
    },
    /// One rollout of `evaluate` shown in sumo-gui, each controlled light labelled with its
    /// phase; prints its record (the same as `evaluate`'s for the seed) unless the window is
    /// closed first. Needs a display (`xvfb-run -a actor network watch …` gives a virtual one).
    Watch {
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[command(flatten)]
        timing: TimingArgs,
        /// `fixed-time`, `max-pressure` or `greedy`.
        #[arg(long, value_enum, required_unless_present = "policy", conflicts_with = "policy")]
        controller: Option<Controller>,
        /// A learned phase-competition policy instead (a learner checkpoint).
        #[arg(long)]
        policy: Option<PathBuf>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Milliseconds sumo-gui waits between steps.
        #[arg(long, default_value_t = 100)]
        delay: u32,
        /// Save a screenshot of the view here (PNG by the extension).
        #[arg(long)]
        screenshot: Option<PathBuf>,
        /// The second of the window the screenshot shows (default: the last).
        #[arg(long, requires = "screenshot")]
        screenshot_at: Option<u64>,
    },
    /// SUMO alone (the net's programs, no TraCI) against the actor on the same window: one
    /// JSON line with both speeds and their ratio in wall and CPU time.
    Bench {
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[command(flatten)]
        timing: TimingArgs,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Runs of each, alternating; the medians are reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Prints the scenario as the learner's `Describe` reports it (JSON): per controlled light
    /// its movements in the observation's order and its green phases with the net's indices.
    /// Give the file to `learner serve-train --describe`.
    Describe {
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[command(flatten)]
        timing: TimingArgs,
    },
    /// Trains: runs episodes of the scenario's whole window with the learner's current
    /// phase-competition policy and streams them to the learner, as `actor train-worker` does
    /// on the grid (one trajectory step per decision).
    TrainWorker {
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[command(flatten)]
        timing: TimingArgs,
        #[command(flatten)]
        worker: crate::worker::WorkerArgs,
        /// Simulated seconds per trajectory chunk.
        #[arg(long, default_value_t = 600)]
        chunk_seconds: u32,
        /// Each light trains on its own reward instead of the team's sum.
        #[arg(long)]
        local_rewards: bool,
        /// κ_b, the weight of the vehicles waiting to enter (0: off).
        #[arg(long, default_value_t = 0.0)]
        kappa_backlog: f64,
        /// Demand groups written by `actor network derive` (the folder of its `groups.toml`):
        /// with --scheduler, each window's vehicles are drawn from the scheduler's mixture over
        /// the training groups instead of the scenario's route files.
        #[arg(long)]
        groups: Option<PathBuf>,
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
    /// Green phases of its program that serve no vehicle movement: not actions.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub vehicle_free_greens: Vec<usize>,
}

/// Runs one subcommand; each JSON line goes to `emit`.
/// Runs `command` with SUMO on `backend` (`auto`: libsumo when the build has it).
pub fn run(command: NetworkCommand, backend: Backend, emit: &mut dyn FnMut(String)) -> Result<(), NetworkCliError> {
    let sumo = SumoConfig { backend, ..SumoConfig::default() };
    match command {
        NetworkCommand::Check { scenario } => {
            let s = NetworkScenario::load(scenario.files()?)?;
            emit(serde_json::to_string(&check_report(&scenario.name(), &s)).expect("plain data"));
        }
        NetworkCommand::Derive { scenario, spec, out } => {
            let files = scenario.files()?;
            // The scenario is checked first: every edge a route names is in the net.
            NetworkScenario::load(files.clone())?;
            let spec = crate::derive::DeriveSpec::load(&spec)?;
            let install = SumoInstall::locate(None)?;
            let origins = crate::derive::edge_origins(&files.net)?;
            let scratch = tempfile::tempdir()
                .map_err(|source| crate::derive::DeriveError::Write { path: out.clone(), source })?;
            let duarouter = install.home.join("bin").join("duarouter");
            let cx = crate::derive::Context {
                net: &files.net,
                begin_s: f64::from(files.begin_s),
                end_s: f64::from(files.end_s),
                origins: &origins,
                duarouter: &duarouter,
                scratch: scratch.path(),
            };
            for group in crate::derive::derive(&scenario.name(), &files.routes, &spec, &cx, &out)? {
                emit(serde_json::to_string(&group).expect("plain data"));
            }
        }
        NetworkCommand::Bench { scenario, timing, seed, repeats } => {
            let world = world(&scenario, &timing, sumo.clone())?;
            emit(serde_json::to_string(&netenv::bench(&world, seed, repeats)?).expect("plain data"));
        }
        NetworkCommand::Describe { scenario, timing } => {
            let world = world(&scenario, &timing, sumo.clone())?;
            emit(serde_json::to_string(&crate::describe::network(&world)).expect("plain data"));
        }
        NetworkCommand::TrainWorker {
            scenario,
            timing,
            worker,
            chunk_seconds,
            local_rewards,
            kappa_backlog,
            groups,
        } => {
            let (world, groups) = match groups {
                None => (world(&scenario, &timing, sumo.clone())?, None),
                Some(dir) => {
                    let files = scenario.files()?;
                    let install = SumoInstall::locate(None)?;
                    let duarouter = install.home.join("bin").join("duarouter");
                    let groups = crate::route_groups::RouteGroups::load(&dir, &files.net, &duarouter)?;
                    // SUMO loads the groups' vehicle types only; the vehicles come window by window.
                    let routes = vec![groups.definitions.clone()];
                    (
                        world_with_routes(&scenario, &timing, sumo.clone(), Some(routes))?,
                        Some(std::sync::Arc::new(groups)),
                    )
                }
            };
            let (config, episodes) = worker.into_config().map_err(|e| NetworkCliError::Args(format!("{e:#}")))?;
            if chunk_seconds == 0 {
                return Err(NetworkCliError::Args("--chunk-seconds must be positive".into()));
            }
            let reward = crate::config::RewardConfig {
                kappa_backlog,
                sharing: if local_rewards {
                    crate::config::RewardSharing::Local
                } else {
                    crate::config::RewardSharing::Team
                },
                ..crate::config::RewardConfig::default()
            };
            let scenario = crate::worker::Scenario::Net { world, reward, chunk_seconds, groups };
            let report = crate::worker::run(scenario, config, episodes)?;
            emit(plumbing::events::Event::Stopped(report).to_line());
        }
        NetworkCommand::Watch { scenario, timing, controller, policy, seed, delay, screenshot, screenshot_at } => {
            use crate::watch::{NetWatched, WatchOptions};
            let loaded_policy = load_policy(policy.as_deref())?;
            let driver = driver(loaded_policy.as_ref(), controller, false)?;
            let world = world(&scenario, &timing, sumo.clone())?;
            let options = WatchOptions {
                delay_ms: delay,
                screenshot: screenshot.clone(),
                screenshot_at_s: screenshot_at,
                ..WatchOptions::default()
            };
            match crate::watch::watch_network(&world, &driver, seed, &options)
                .map_err(|e| NetworkCliError::Watch(Box::new(e)))?
            {
                NetWatched::Finished(record) => emit(serde_json::to_string(&record).expect("plain data")),
                NetWatched::Closed { at_s } => {
                    eprintln!("sumo-gui was closed at t = {at_s} s: the rollout stopped there (no record)")
                }
            }
        }
        NetworkCommand::Evaluate { scenario, timing, controller, policy, sample, seeds, trips_dir, sumo_args } => {
            if sample && policy.is_none() {
                return Err(NetworkCliError::Args(
                    "--sample draws each phase from a learned policy's distribution: give --policy".into(),
                ));
            }
            let loaded_policy = load_policy(policy.as_deref())?;
            let driver = driver(loaded_policy.as_ref(), controller, sample)?;
            let sumo = SumoConfig {
                extra_args: sumo_args.iter().flat_map(|a| a.split_whitespace().map(str::to_owned)).collect(),
                ..sumo
            };
            let libsumo =
                sumo.backend == Backend::Libsumo || (sumo.backend == Backend::Auto && crate::libsumo::available());
            let world = world(&scenario, &timing, sumo)?;
            if libsumo && seeds.len() > 1 {
                // libsumo carries some of SUMO's state from one simulation to the next in a
                // process, so a rollout's record would depend on the rollouts before it (cologne1,
                // max-pressure, seed 3: 25.186 s alone, 26.676 s after seeds 1 and 2). Each rollout
                // runs in a process of its own: the record the seed gives alone, and over TraCI.
                for seed in seeds {
                    emit(rollout_in_own_process(seed)?);
                }
                return Ok(());
            }
            for seed in seeds {
                let keep = match &trips_dir {
                    Some(dir) => {
                        std::fs::create_dir_all(dir).map_err(|e| {
                            NetworkCliError::Env(crate::netenv::NetEnvError::Invalid(format!("{}: {e}", dir.display())))
                        })?;
                        Some(dir.join(format!("{}.{}.{seed}.tripinfo.xml", scenario.name(), driver.name())))
                    }
                    None => None,
                };
                let record = netenv::rollout_with(&world, &driver, seed, keep.as_deref())?;
                emit(serde_json::to_string(&record).expect("plain data"));
            }
        }
    }
    Ok(())
}

/// One rollout of this process's own command (`actor … network evaluate …`) in a new process of
/// the same binary, with `--seeds` replaced by `seed`: its JSON line. Its stderr is this one's;
/// it dies with this process.
fn rollout_in_own_process(seed: u64) -> Result<String, NetworkCliError> {
    use std::process::Stdio;
    let fail = |message: String| NetworkCliError::Rollout { seed, message };
    let exe = std::env::current_exe().map_err(|e| fail(format!("this binary's path: {e}")))?;
    let mut command = std::process::Command::new(&exe);
    command.args(with_seed(std::env::args_os().skip(1), seed));
    command.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::inherit());
    plumbing::process::die_with_parent(&mut command);
    let child = command.spawn().map_err(|e| fail(format!("cannot start {}: {e}", exe.display())))?;
    let out = child.wait_with_output().map_err(|e| fail(format!("waiting for it: {e}")))?;
    if !out.status.success() {
        return Err(fail(format!("it ended with {} (its error is above)", out.status)));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let mut records = stdout.lines().filter(|l| l.starts_with('{'));
    match (records.next(), records.next()) {
        (Some(line), None) => Ok(line.to_owned()),
        _ => Err(fail(format!("it printed no single record: {stdout:?}"))),
    }
}

/// `args` with their `--seeds` value (`--seeds V` or `--seeds=V`; appended when absent) replaced
/// by `seed`. The value of `--sumo-args` is passed on as it is, whatever it reads.
fn with_seed(args: impl IntoIterator<Item = std::ffi::OsString>, seed: u64) -> Vec<std::ffi::OsString> {
    let mut args = args.into_iter();
    let mut out = Vec::new();
    let mut replaced = false;
    while let Some(arg) = args.next() {
        let is_seeds = arg == "--seeds";
        if is_seeds || arg.to_str().is_some_and(|a| a.starts_with("--seeds=")) {
            if is_seeds {
                args.next();
            }
            out.extend(["--seeds".into(), seed.to_string().into()]);
            replaced = true;
            continue;
        }
        let verbatim = arg == "--sumo-args";
        out.push(arg);
        if verbatim {
            out.extend(args.next());
        }
    }
    if !replaced {
        out.extend(["--seeds".into(), seed.to_string().into()]);
    }
    out
}

/// The checkpoint at `path`, if given.
fn load_policy(path: Option<&std::path::Path>) -> Result<Option<policy::inference::Policy>, NetworkCliError> {
    path.map(|path| {
        policy::checkpoint::load_policy(path)
            .map_err(|source| NetworkCliError::Policy { path: path.to_owned(), source: Box::new(source) })
    })
    .transpose()
}

/// Who decides: the loaded policy (its phases drawn from it when `sample`, else its most
/// probable ones), else the classical controller.
fn driver(
    policy: Option<&policy::inference::Policy>,
    controller: Option<Controller>,
    sample: bool,
) -> Result<netenv::Driver<'_>, NetworkCliError> {
    use policy::inference::ActionMode;
    match (policy, controller) {
        (Some(p), _) => {
            Ok(netenv::Driver::Policy(p, if sample { ActionMode::Stochastic } else { ActionMode::Deterministic }))
        }
        (None, Some(c)) => Ok(netenv::Driver::Classical(c)),
        (None, None) => Err(NetworkCliError::Args("give --controller or --policy".into())),
    }
}

/// The scenario's world under `timing`, with SUMO found as everywhere else.
pub fn world(
    scenario: &ScenarioArgs,
    timing: &TimingArgs,
    sumo: SumoConfig,
) -> Result<std::sync::Arc<NetWorld>, NetworkCliError> {
    world_with_routes(scenario, timing, sumo, None)
}

/// [`world`] with other route files than the scenario's, when given.
fn world_with_routes(
    scenario: &ScenarioArgs,
    timing: &TimingArgs,
    sumo: SumoConfig,
    routes: Option<Vec<PathBuf>>,
) -> Result<std::sync::Arc<NetWorld>, NetworkCliError> {
    let (signal, step) = timing.resolve(scenario)?;
    let mut files = scenario.files()?;
    if let Some(routes) = routes {
        files.routes = routes;
    }
    let loaded = NetworkScenario::load(files)?;
    let install = SumoInstall::locate(None)?;
    Ok(NetWorld::new(&scenario.name(), loaded, install, sumo, signal, step, timing.time_to_teleport)?
        .with_ranges(netenv::Ranges { pressure_m: timing.pressure_range_m, wave_m: timing.wave_range_m }))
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
                vehicle_free_greens: l.vehicle_free_greens(),
            })
            .collect(),
        vehicles: s.routes.vehicles,
        flows: s.routes.flows,
        vehicles_in_window: s.routes.scheduled.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::with_seed;
    use std::ffi::OsString;

    fn args(a: &[&str]) -> Vec<OsString> {
        a.iter().map(OsString::from).collect()
    }

    #[test]
    fn a_rollouts_own_process_gets_its_seed_alone() {
        let evaluate = ["network", "evaluate", "--resco", "cologne1"];
        let with = |rest: &[&str]| with_seed(args(&[&evaluate[..], rest].concat()), 3);
        let expected = |rest: &[&str]| args(&[&evaluate[..], rest].concat());
        assert_eq!(
            with(&["--seeds", "1,2,3", "--controller", "greedy"]),
            expected(&["--seeds", "3", "--controller", "greedy"])
        );
        assert_eq!(with(&["--seeds=1,2,3"]), expected(&["--seeds", "3"]));
        // The default seeds: the one seed is appended.
        assert_eq!(with(&["--controller", "greedy"]), expected(&["--controller", "greedy", "--seeds", "3"]));
        // SUMO's options pass as they are, even one that reads like ours.
        assert_eq!(
            with(&["--sumo-args", "--seeds 9", "--seeds", "2,3"]),
            expected(&["--sumo-args", "--seeds 9", "--seeds", "3"])
        );
    }
}
