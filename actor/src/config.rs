//! The actor's configuration: raw values read from TOML, validated, with every default in one place.
//!
//! Relative paths inside a configuration file are resolved against the directory of that file;
//! the built-in defaults are relative to the current directory (the project root under `make`).

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Number of phases at every intersection (the signal's phase table has this many).
pub const PHASE_COUNT: usize = 8;

/// Features per intersection with the paper's (ordinal) phase encoding; see
/// [`ObservationConfig::dim`] for the one-hot one. `config` depends on no other module of the
/// crate, so the sizes every module agrees on are defined here.
pub const OBSERVATION_DIM: usize = 79;

/// A configuration value that is out of its range, or a file that could not be read or parsed.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config field `{field}`: {message}")]
    Invalid { field: &'static str, message: String },
    #[error("config override `{item}`: {message}")]
    Override { item: String, message: String },
}

/// The records of a project CSV file (OD matrices, coordinates): `(line number, trimmed fields)`
/// for every line that is neither blank nor a `#` comment.
pub(crate) fn csv_records(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(i, raw)| {
        let line = raw.trim();
        (!line.is_empty() && !line.starts_with('#')).then(|| (i + 1, line.split(',').map(str::trim).collect()))
    })
}

fn invalid(field: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field, message: message.into() }
}

/// Everything one actor needs to build its network and run its simulation.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    pub network: NetworkConfig,
    pub sumo: SumoConfig,
    pub signal: SignalConfig,
    pub observation: ObservationConfig,
    pub reward: RewardConfig,
    pub controllers: ControllersConfig,
}

impl ActorConfig {
    /// Reads and validates a TOML file; relative paths in it become relative to its directory.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::load_with(Some(path), &[])
    }

    /// Reads a TOML file (none: the defaults), applies `overrides` (`table.field=VALUE`, the
    /// value in TOML syntax, or else taken as a string: `signal.min_green_s=10`,
    /// `observation.phase_encoding=one-hot`), then validates. Relative paths in the file become
    /// relative to its directory.
    pub fn load_with(path: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        let (mut table, file) = match path {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| ConfigError::Read { path: path.to_owned(), source })?;
                let table: toml::Table = toml::from_str(&text)
                    .map_err(|e| ConfigError::Parse { path: path.to_owned(), message: e.to_string() })?;
                (table, path.to_owned())
            }
            None => (toml::Table::new(), PathBuf::from("<defaults>")),
        };
        for item in overrides {
            plumbing::overrides::toml_override(&mut table, item)
                .map_err(|message| ConfigError::Override { item: item.clone(), message })?;
        }
        let mut config: ActorConfig = table.try_into().map_err(|e: toml::de::Error| {
            let message = e.to_string();
            if overrides.is_empty() {
                ConfigError::Parse { path: file.clone(), message }
            } else {
                ConfigError::Parse {
                    path: file.clone(),
                    message: format!("{message} (with --set {})", overrides.join(" --set ")),
                }
            }
        })?;
        if let Some(path) = path {
            config.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        }
        config.validate()?;
        Ok(config)
    }

    fn resolve_paths(&mut self, base: &Path) {
        let resolve = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Geometry::Coordinates { file } = &mut self.network.geometry {
            resolve(file);
        }
        resolve(&mut self.network.cache_dir);
        if let Some(home) = &mut self.sumo.home {
            resolve(home);
        }
    }

    /// Checks every value against its range; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let n = &self.network;
        if n.rows == 0 || n.cols == 0 {
            return Err(invalid("network.rows/cols", "the grid needs at least one row and one column"));
        }
        if n.rows > 50 || n.cols > 50 {
            return Err(invalid("network.rows/cols", "at most 50 × 50 intersections"));
        }
        positive("network.outer_length_m", n.outer_length_m)?;
        positive("network.speed_limit_mps", n.speed_limit_mps)?;
        positive("network.junction_radius_m", n.junction_radius_m)?;
        if let Geometry::Regular { spacing_m } = n.geometry {
            positive("network.geometry.spacing_m", spacing_m)?;
        }
        let s = &self.signal;
        if s.yellow_s == 0 {
            return Err(invalid("signal.yellow_s", "a clearance needs at least 1 s of yellow"));
        }
        if s.min_green_s == 0 {
            return Err(invalid("signal.min_green_s", "every phase change shows at least 1 s of green"));
        }
        if s.clearance_extension_s != 0 {
            return Err(invalid(
                "signal.clearance_extension_s",
                "the grid's environment does not measure its junctions: this is for networks from files \
                 (`actor network … --clearance-extension`)",
            ));
        }
        let o = &self.observation;
        positive("observation.max_phase_time_s", o.max_phase_time_s)?;
        positive("observation.jam_spacing_m", o.jam_spacing_m)?;
        positive("observation.queue_norm_vehicles", o.queue_norm_vehicles)?;
        positive("observation.halting_speed_mps", o.halting_speed_mps)?;
        positive("observation.pressure_scale_vehicles", o.pressure_scale_vehicles)?;
        finite("reward.kappa_speed", self.reward.kappa_speed)?;
        finite("reward.kappa_queue", self.reward.kappa_queue)?;
        finite("reward.kappa_backlog", self.reward.kappa_backlog)?;
        positive("reward.backlog_norm_vehicles", self.reward.backlog_norm_vehicles)?;
        finite("reward.neighbour_weight", self.reward.neighbour_weight)?;
        positive("sumo.reply_timeout_s", self.sumo.reply_timeout_s)?;
        positive("sumo.connect_timeout_s", self.sumo.connect_timeout_s)?;
        let c = &self.controllers;
        if c.fixed_time.plan.is_empty() {
            return Err(invalid("controllers.fixed_time.plan", "the plan needs at least one phase"));
        }
        for entry in &c.fixed_time.plan {
            if entry.phase >= PHASE_COUNT {
                return Err(invalid(
                    "controllers.fixed_time.plan.phase",
                    format!("phase {} is not one of 0..8", entry.phase),
                ));
            }
            if entry.green_s < s.min_green_s {
                return Err(invalid(
                    "controllers.fixed_time.plan.green_s",
                    format!("{} s is below signal.min_green_s", entry.green_s),
                ));
            }
        }
        positive("controllers.webster.saturation_flow_vphpl", c.webster.saturation_flow_vphpl)?;
        positive("controllers.max_pressure.saturation_flow_vphpl", c.max_pressure.saturation_flow_vphpl)?;
        if !(c.webster.startup_lost_s.is_finite() && c.webster.startup_lost_s >= 0.0) {
            return Err(invalid("controllers.webster.startup_lost_s", "must be a finite number of seconds, 0 or more"));
        }
        if c.webster.min_cycle_s >= c.webster.max_cycle_s {
            return Err(invalid("controllers.webster.min_cycle_s", "must be below max_cycle_s"));
        }
        Ok(())
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be a finite number above 0, got {value}")))
    }
}

fn finite(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() { Ok(()) } else { Err(invalid(field, format!("must be finite, got {value}"))) }
}

/// The grid: its size, where its intersections are, and the roads around it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Intersections from north to south.
    pub rows: usize,
    /// Intersections from west to east.
    pub cols: usize,
    /// Where the intersections are.
    pub geometry: Geometry,
    /// Length of each of the outer approach roads, in metres.
    pub outer_length_m: f64,
    /// Speed limit on every lane, in m/s (13.89 = 50 km/h).
    pub speed_limit_mps: f64,
    /// Corner radius of every signalized junction, in metres (netconvert's node `radius`). With
    /// netconvert's default of 4 m, SUMO's junction shapes make the opposing inner left turns
    /// touch, so that the protected-left phases would green conflicting links; 2 m avoids that
    /// and keeps the most storage on the short Athens blocks. The safety tests check the result
    /// against SUMO's own conflict matrix.
    pub junction_radius_m: f64,
    /// Where generated networks are cached, keyed by a hash of this section.
    pub cache_dir: PathBuf,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            rows: 3,
            cols: 3,
            geometry: Geometry::default(),
            outer_length_m: 150.0,
            speed_limit_mps: 13.89,
            junction_radius_m: 2.0,
            cache_dir: PathBuf::from(".cache/networks"),
        }
    }
}

/// Intersection positions.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Geometry {
    /// Real coordinates from a CSV file with columns `grid_row,grid_col,lat,lon,…`, projected to
    /// metres on a local tangent plane.
    Coordinates { file: PathBuf },
    /// A regular grid with the same spacing in both directions, in metres.
    Regular { spacing_m: f64 },
}

impl Default for Geometry {
    fn default() -> Self {
        Geometry::Coordinates { file: PathBuf::from("configs/network/athens_3x3_intersections.csv") }
    }
}

/// Which implementation of the simulation trait runs SUMO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// libsumo when this build has it, else TraCI.
    #[default]
    Auto,
    /// SUMO inside the actor process (one simulation per process).
    Libsumo,
    /// SUMO as a child process over TraCI (also for `sumo-gui` or a remote SUMO).
    Traci,
}

/// How SUMO is found and started.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SumoConfig {
    /// The backend: `auto`, `libsumo` or `traci`.
    pub backend: Backend,
    /// SUMO's home (the folder with `bin/sumo`); found from `SUMO_HOME`, `PATH` or the project's
    /// `.venv` when absent.
    pub home: Option<PathBuf>,
    /// Seconds before SUMO's reply to one message counts as a hang.
    pub reply_timeout_s: f64,
    /// Seconds to wait for SUMO to accept the TraCI connection.
    pub connect_timeout_s: f64,
    /// Seconds a vehicle may wait before SUMO teleports it (SUMO's `--time-to-teleport`).
    pub time_to_teleport_s: u32,
    /// Further command-line options passed to SUMO as they are.
    pub extra_args: Vec<String>,
}

impl Default for SumoConfig {
    fn default() -> Self {
        Self {
            backend: Backend::Auto,
            home: None,
            reply_timeout_s: 30.0,
            connect_timeout_s: 10.0,
            time_to_teleport_s: 300,
            extra_args: Vec::new(),
        }
    }
}

/// Signal timing shared by every controller (fixed-time, Webster, max-pressure and the learned
/// policies all switch under these three numbers, and nothing else sets a green's length), and
/// the learned policy's action encoding.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SignalConfig {
    /// Yellow part of the clearance after a phase change, in seconds.
    pub yellow_s: u32,
    /// All-red part of the clearance after the yellow, in seconds.
    pub all_red_s: u32,
    /// Green shown after every clearance before the next decision is taken, in seconds: the one
    /// minimum green of every controller.
    pub min_green_s: u32,
    /// At most this many seconds of further red after the yellow and all-red while a vehicle of
    /// a link losing its green is still inside the junction (on the link's internal lanes): the
    /// clearance ends when the junction has cleared or this runs out. 0 (the default, the
    /// paper's and RESCO's): the clearance is fixed. Networks from files only; the grid's
    /// environment does not measure the junction.
    #[serde(skip_serializing_if = "is_zero")]
    pub clearance_extension_s: u32,
    /// The learned policy's actions: `phases` (the paper's 8, one per phase) or `keep-or-phase`
    /// (the 8 phases and a 9th, "keep the current phase", so that holding a green is one action).
    pub actions: ActionEncoding,
}

/// What the learned policy's action indices mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionEncoding {
    /// Action k selects phase k (the paper's; picking the current phase keeps it).
    Phases,
    /// Actions 0–7 select a phase as in `phases`; action 8 keeps the current phase.
    KeepOrPhase,
}

impl ActionEncoding {
    /// Number of actions.
    pub fn count(self) -> usize {
        match self {
            Self::Phases => PHASE_COUNT,
            Self::KeepOrPhase => PHASE_COUNT + 1,
        }
    }
}

impl Default for SignalConfig {
    fn default() -> Self {
        Self { yellow_s: 3, all_red_s: 2, min_green_s: 1, clearance_extension_s: 0, actions: ActionEncoding::Phases }
    }
}

/// serde's test for a field left out when 0, so files written before it existed read the same.
fn is_zero(v: &u32) -> bool {
    *v == 0
}

/// Normalization constants of the observation (see `observation` for each feature).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// Time since the last phase change is divided by this and clipped to 1, in seconds.
    pub max_phase_time_s: f64,
    /// Bumper-to-bumper spacing of a jammed lane, in metres: lane density is vehicles over
    /// lane length / this.
    pub jam_spacing_m: f64,
    /// Halting vehicles that make a full queue (the paper's 10-vehicle queue).
    pub queue_norm_vehicles: f64,
    /// What a movement's queue fraction (feature 7, and so the reward's queue term) divides the
    /// halting vehicles by: `cap` (the paper: `queue_norm_vehicles`, clipped to 1) or `storage`
    /// (the vehicles its lanes hold when jammed, lane length × lanes ÷ `jam_spacing_m`), which
    /// keeps responding once more than 10 vehicles queue.
    pub queue_normalisation: QueueNormalisation,
    /// Speed below which a vehicle is halting (queued), in m/s; SUMO's own threshold is 0.1.
    pub halting_speed_mps: f64,
    /// How the intersection's own phase is given: `ordinal` (the paper's one value,
    /// (index + 1) / 8; 79 features) or `one-hot` (8 values, 1 for the phase shown or being
    /// switched to; 86 features). Neighbours' phases stay ordinal.
    pub phase_encoding: PhaseEncoding,
    /// Append each phase's max-pressure (8 features, PressLight's idea: what max-pressure
    /// decides on, so a policy can match it and learn where to depart from it), squashed as
    /// tanh(pressure / (saturation flow × `pressure_scale_vehicles`)).
    pub pressure_features: bool,
    /// Vehicle-lanes of pressure that map to tanh(1) ≈ 0.76 in the pressure features.
    pub pressure_scale_vehicles: f64,
    /// What each phase's pressure is measured from before it is squashed: `zero` (the pressure
    /// itself) or `max` (its distance below the intersection's largest pressure, so the phase
    /// max-pressure picks reads 0 and the others stay apart in heavy traffic, where every
    /// absolute pressure squashes to about 1).
    pub pressure_reference: PressureReference,
}

/// The reference of the pressure features (see [`ObservationConfig::pressure_reference`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PressureReference {
    /// tanh(p_k / scale).
    #[default]
    Zero,
    /// tanh((p_k − max_j p_j) / scale), in (−1, 0].
    Max,
}

/// The denominator of the queue fraction (see [`ObservationConfig::queue_normalisation`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QueueNormalisation {
    /// Halting vehicles ÷ `queue_norm_vehicles`, at most 1 (the paper).
    #[default]
    Cap,
    /// Halting vehicles ÷ the movement's jammed storage.
    Storage,
}

/// How an observation gives the intersection's own phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhaseEncoding {
    /// One feature, (index + 1) / 8.
    Ordinal,
    /// Eight features, one per phase.
    OneHot,
}

impl ObservationConfig {
    /// Features of one intersection's observation.
    pub fn dim(&self) -> usize {
        self.base_dim() + if self.pressure_features { PHASE_COUNT } else { 0 }
    }

    /// Features before the pressure features: the paper's, with the own phase as configured.
    pub fn base_dim(&self) -> usize {
        match self.phase_encoding {
            PhaseEncoding::Ordinal => OBSERVATION_DIM,
            PhaseEncoding::OneHot => OBSERVATION_DIM + PHASE_COUNT - 1,
        }
    }
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            max_phase_time_s: 60.0,
            jam_spacing_m: 7.5,
            queue_norm_vehicles: 10.0,
            queue_normalisation: QueueNormalisation::Cap,
            halting_speed_mps: 0.1,
            phase_encoding: PhaseEncoding::Ordinal,
            pressure_features: false,
            pressure_scale_vehicles: 20.0,
            pressure_reference: PressureReference::Zero,
        }
    }
}

/// The local reward r_i = κ_s·s_i − κ_q·q̄_i − κ_b·b / (B·N), and how agents share it in training.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// κ_s, weight of the normalized mean speed on incoming lanes.
    pub kappa_speed: f64,
    /// κ_q, weight of the normalized queue on incoming lanes.
    pub kappa_queue: f64,
    /// κ_b, weight of the insertion backlog b: vehicles due to enter the network that SUMO could
    /// not insert yet (they wait outside, where no queue feature sees them). 0 (the paper) turns
    /// it off. The backlog is one count for the whole grid, split evenly over the N
    /// intersections, so the team reward carries −κ_b·b / B.
    pub kappa_backlog: f64,
    /// B, the backlog that costs κ_b of team reward per second, vehicles. Not clipped, so the
    /// penalty keeps growing with the backlog.
    pub backlog_norm_vehicles: f64,
    /// Which reward each agent trains on: `team` (the paper: Σ_i r_i for every agent), `local`
    /// (its own r_i) or `neighbourhood` (r_i + β·Σ_{j ∈ N(i)} r_j over its grid neighbours).
    pub sharing: RewardSharing,
    /// β of the neighbourhood reward.
    pub neighbour_weight: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            kappa_speed: 1.0,
            kappa_queue: 1.0,
            kappa_backlog: 0.0,
            backlog_norm_vehicles: 100.0,
            sharing: RewardSharing::Team,
            neighbour_weight: 0.5,
        }
    }
}

/// Which reward an agent trains on (see [`RewardConfig::sharing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardSharing {
    /// Σ_i r_i, the same for every agent (the paper).
    #[default]
    Team,
    /// r_i.
    Local,
    /// r_i + β·Σ_{j ∈ N(i)} r_j.
    Neighbourhood,
}

/// The classical controllers.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllersConfig {
    pub fixed_time: FixedTimeConfig,
    pub webster: WebsterConfig,
    pub max_pressure: MaxPressureConfig,
}

/// One phase of a fixed plan and its green time.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlanEntry {
    /// Phase index, 0..8 (see `signal::Phase`).
    pub phase: usize,
    /// Green time in seconds; each entry is followed by the clearance.
    pub green_s: u32,
}

/// A fixed cycle, the same at every intersection, all starting together at t = 0.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FixedTimeConfig {
    pub plan: Vec<PlanEntry>,
}

impl Default for FixedTimeConfig {
    fn default() -> Self {
        // A 90 s cycle (the avenues' observed cycle in Athens): 70 s of green and 4 × 5 s clearance.
        Self {
            plan: vec![
                PlanEntry { phase: 0, green_s: 25 },
                PlanEntry { phase: 2, green_s: 10 },
                PlanEntry { phase: 1, green_s: 25 },
                PlanEntry { phase: 3, green_s: 10 },
            ],
        }
    }
}

/// Webster's fixed plan, computed per intersection from the demand.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WebsterConfig {
    /// Saturation flow of one lane, in veh/h of green.
    pub saturation_flow_vphpl: f64,
    /// Shortest cycle Webster may choose, in seconds.
    pub min_cycle_s: f64,
    /// Longest cycle, used as well when the intersection is oversaturated (Y ≥ 0.95).
    pub max_cycle_s: f64,
    /// Start-up lost time of each phase, in seconds, added to its clearance in Webster's lost time.
    /// (The shortest green of a plan is `signal.min_green_s`, as for every controller.)
    pub startup_lost_s: f64,
}

impl Default for WebsterConfig {
    fn default() -> Self {
        Self { saturation_flow_vphpl: 1800.0, min_cycle_s: 40.0, max_cycle_s: 150.0, startup_lost_s: 2.0 }
    }
}

/// Max-pressure (Varaiya 2013).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MaxPressureConfig {
    /// Saturation flow of one lane, in veh/h of green; a movement's capacity is this times its lanes.
    /// (Max-pressure decides whenever `signal.min_green_s` allows, as every controller does.)
    pub saturation_flow_vphpl: f64,
}

impl Default for MaxPressureConfig {
    fn default() -> Self {
        Self { saturation_flow_vphpl: 1800.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_refuses_a_clearance_extension_and_writes_none_when_zero() {
        let config = ActorConfig::default();
        config.validate().expect("the defaults are valid");
        let text = toml::to_string(&config.signal).unwrap();
        assert!(!text.contains("clearance_extension_s"), "0 is not written: {text}");
        let held = ActorConfig::load_with(None, &["signal.clearance_extension_s=10".to_owned()]).unwrap_err();
        assert!(held.to_string().contains("signal.clearance_extension_s"), "{held}");
        assert!(held.to_string().contains("--clearance-extension"), "{held}");
    }
}
