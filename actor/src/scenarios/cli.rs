//! `actor scenarios …`: the tools that (re)build the committed demand groups. They need the grid
//! only, never SUMO.

use super::GeneratedGroup;
use super::pneuma::{LoaderOptions, PneumaCounts, TripStats};
use super::siouxfalls::{Feeder, ZoneRoads};
use super::study_area::StudyArea;
use super::synthetic::GeneratorConfig;
use super::{ScenarioError, labels};
use crate::config::{ActorConfig, Geometry};
use crate::grid::Grid;
use serde::Serialize;
use std::path::PathBuf;

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ScenariosCommand {
    /// Rebuilds the synthetic groups 0–6 and the group-7 stand-in from their parameter file.
    Generate {
        /// The parameter file.
        #[arg(long, default_value = "configs/scenarios/generate.toml")]
        params: PathBuf,
        /// Folder the group-K.csv files are written to.
        #[arg(long, default_value = "configs/scenarios")]
        out: PathBuf,
    },
    /// Derives group 8 (evaluation only) from the Sioux Falls TNTP tables and subarea.toml in DATA.
    Siouxfalls {
        #[arg(long, default_value = "configs/siouxfalls")]
        data: PathBuf,
        #[arg(long, default_value = "configs/scenarios/group-8.csv")]
        out: PathBuf,
    },
    /// Counts OD trips in pNEUMA trajectory files (YYYYMMDD_dN_HHMM_HHMM.csv) and writes group 7.
    Pneuma {
        /// pNEUMA CSV files, one per drone and recording window.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Margin of the study area around the intersections, in blocks.
        #[arg(long, default_value_t = 0.5)]
        margin: f64,
        /// A vehicle type to leave out (e.g. Motorcycle); may be repeated.
        #[arg(long = "exclude-type")]
        exclude_types: Vec<String>,
    },
}

/// One file written.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub group: usize,
    pub path: String,
    pub total_veh_h: f64,
}

/// What a subcommand did, printed as JSON.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub written: Vec<Written>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pneuma: Option<TripStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub siouxfalls: Option<SiouxFallsReport>,
}

/// How group 8 was mapped.
#[derive(Debug, Clone, Serialize)]
pub struct SiouxFallsReport {
    pub feeders: Vec<Feeder>,
    pub zones: Vec<ZoneRoads>,
    pub total_flow: f64,
    pub touching_flow: f64,
    pub dropped_flow: f64,
}

fn written(group: &GeneratedGroup, path: PathBuf) -> Written {
    Written { group: group.id, path: path.display().to_string(), total_veh_h: group.matrix.total() }
}

/// Runs one subcommand against the configured grid.
pub fn run(command: ScenariosCommand, config: &ActorConfig) -> Result<Report, ScenarioError> {
    let grid = Grid::from_config(&config.network)
        .map_err(|e| ScenarioError::Invalid { context: "network.geometry".into(), message: e.to_string() })?;
    match command {
        ScenariosCommand::Generate { params, out } => {
            let generator = GeneratorConfig::load(&params)?;
            let name =
                params.file_name().map_or_else(|| params.display().to_string(), |n| n.to_string_lossy().into_owned());
            let groups = super::synthetic::generate(&generator, &grid, &name)?;
            let paths = super::synthetic::write_groups(&out, &groups)?;
            let written = groups.iter().zip(paths).map(|(g, p)| written(g, p)).collect();
            Ok(Report { written, pneuma: None, siouxfalls: None })
        }
        ScenariosCommand::Siouxfalls { data, out } => {
            let d = super::siouxfalls::derive(&data, &grid)?;
            super::write_file(&out, &d.group.to_csv())?;
            Ok(Report {
                written: vec![written(&d.group, out)],
                pneuma: None,
                siouxfalls: Some(SiouxFallsReport {
                    feeders: d.feeders,
                    zones: d.zones,
                    total_flow: d.total_flow,
                    touching_flow: d.touching_flow,
                    dropped_flow: d.dropped_flow,
                }),
            })
        }
        ScenariosCommand::Pneuma { files, out, margin, exclude_types } => {
            let Geometry::Coordinates { file } = &config.network.geometry else {
                return Err(ScenarioError::Invalid {
                    context: "network.geometry".into(),
                    message: "mapping pNEUMA trajectories needs the real coordinates (kind = \"coordinates\")".into(),
                });
            };
            let area = StudyArea::new(&grid, file, margin)?;
            let options = LoaderOptions { exclude_types };
            let counts = PneumaCounts::from_files(&files, &area, labels(&grid), &options)?;
            let group = counts.to_group(super::TOTAL_VEH_H, super::DECIMALS)?;
            super::write_file(&out, &group.to_csv())?;
            Ok(Report { written: vec![written(&group, out)], pneuma: Some(counts.stats()), siouxfalls: None })
        }
    }
}
