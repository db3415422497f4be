//! pNEUMA trajectories (Barmpounakis & Geroliminis 2020) → OD trips over the grid's outer roads →
//! the pNEUMA-based group 7 (paper §4.2).
//!
//! **Input.** One CSV file per drone and 30-minute recording window, named
//! `YYYYMMDD_dN_HHMM_HHMM.csv` (date, drone, start and end). One row per vehicle, values separated
//! by `; ` and each row ending in `; `: `track_id; type; traveled_d; avg_speed` (per vehicle), then
//! `lat; lon; speed; lon_acc; lat_acc; time` repeated every 0.04 s (WGS-84 degrees, km/h, m/s²,
//! seconds). The 2020 pre-release sample names the columns `traveled_distance`, `tan_accel`,
//! `lat_accel`, gives `time` in milliseconds and may start with a UTF-8 byte-order mark; both
//! variants are recognised by their header. Rows whose trajectory values are not whole points of
//! six, or whose values are not numbers, are errors naming the file and line.
//!
//! **Trips.** Each point is placed in the [`StudyArea`] (the nine Athens intersections plus a
//! margin). Every pass of a trajectory through the area is one trip: from the outer road whose
//! border it crosses coming in to the one it crosses going out. A trajectory that is already in
//! the area at its first point (it was there when the recording started, or it left a kerb)
//! enters by the outer road nearest to that point; one still inside at its last point leaves by
//! the road nearest to that point. Trips that enter and leave by the same road (U-turns, or
//! jitter along the border) are dropped and counted as such; trajectories that never enter are
//! ignored. Vehicle types can be excluded (e.g. `Motorcycle`).
//!
//! **Rates.** Trips are counted per OD pair per file, summed over all files, and divided by the
//! recorded hours: the number of distinct recording windows (date and slot; several drones
//! filming the same slot count once) times their length. Normalized to 5000 veh/h, that is group 7.

use super::GeneratedGroup;
use super::study_area::StudyArea;
use super::{GROUPS, ScenarioError, normalize};
use crate::demand::OdMatrix;
use serde::Serialize;
use std::collections::BTreeSet;
use std::io::BufRead;
use std::path::Path;

/// Which of the two published layouts a file uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// The published dataset: `traveled_d`, `lon_acc`, `lat_acc`, time in seconds.
    Published,
    /// The 2020 pre-release sample: `traveled_distance`, `tan_accel`, `lat_accel`, time in ms.
    Sample2020,
}

const VEHICLE_FIELDS: usize = 4;
const POINT_FIELDS: [&str; 6] = ["lat", "lon", "speed", "lon_acc", "lat_acc", "time"];
const PUBLISHED: [&str; 10] =
    ["track_id", "type", "traveled_d", "avg_speed", "lat", "lon", "speed", "lon_acc", "lat_acc", "time"];
const SAMPLE_2020: [&str; 10] =
    ["track_id", "type", "traveled_distance", "avg_speed", "lat", "lon", "speed", "tan_accel", "lat_accel", "time"];

/// One recording window, from the file name.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub struct Window {
    /// `YYYYMMDD`.
    pub date: String,
    pub drone: u32,
    /// `HHMM`.
    pub start: String,
    pub end: String,
    pub minutes: u32,
}

impl Window {
    /// Parses `YYYYMMDD_dN_HHMM_HHMM.csv`.
    pub fn from_path(path: &Path) -> Result<Self, ScenarioError> {
        let err = |message: String| ScenarioError::File { path: path.display().to_string(), message };
        let expected = "a pNEUMA file name is YYYYMMDD_dN_HHMM_HHMM.csv (date, drone, start, end)";
        let name = path.file_name().and_then(|n| n.to_str()).ok_or_else(|| err(expected.into()))?;
        let stem = name.strip_suffix(".csv").ok_or_else(|| err(expected.into()))?;
        let parts: Vec<&str> = stem.split('_').collect();
        let digits = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_digit());
        if parts.len() != 4 || !digits(parts[0], 8) || !digits(parts[2], 4) || !digits(parts[3], 4) {
            return Err(err(expected.into()));
        }
        let drone = parts[1]
            .strip_prefix('d')
            .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
            .and_then(|d| d.parse::<u32>().ok())
            .ok_or_else(|| err(expected.into()))?;
        let minutes_of = |hhmm: &str| -> Result<u32, ScenarioError> {
            // Four ASCII digits, checked above.
            let (h, m) = (hhmm[..2].parse::<u32>().unwrap_or(99), hhmm[2..].parse::<u32>().unwrap_or(99));
            if h < 24 && m < 60 { Ok(h * 60 + m) } else { Err(err(format!("`{hhmm}` is not a time of day"))) }
        };
        let (start, end) = (minutes_of(parts[2])?, minutes_of(parts[3])?);
        if end <= start {
            return Err(err(format!("the window ends ({}) before it starts ({})", parts[3], parts[2])));
        }
        Ok(Self {
            date: parts[0].to_owned(),
            drone,
            start: parts[2].to_owned(),
            end: parts[3].to_owned(),
            minutes: end - start,
        })
    }
}

/// What happened to the trajectories of one file.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct TripStats {
    /// Rows (vehicles) read.
    pub vehicles: u64,
    /// Vehicles of an excluded type.
    pub excluded: u64,
    /// Vehicles that never entered the area.
    pub never_inside: u64,
    /// Trips counted (entry and exit on different roads).
    pub trips: u64,
    /// Trips whose entry is the road nearest the first point (already inside).
    pub started_inside: u64,
    /// Trips whose exit is the road nearest the last point (still inside).
    pub ended_inside: u64,
    /// Passes that entered and left by the same road, dropped.
    pub same_road: u64,
}

impl TripStats {
    fn add(&mut self, other: &TripStats) {
        self.vehicles += other.vehicles;
        self.excluded += other.excluded;
        self.never_inside += other.never_inside;
        self.trips += other.trips;
        self.started_inside += other.started_inside;
        self.ended_inside += other.ended_inside;
        self.same_road += other.same_road;
    }
}

/// The OD counts of one file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FileCounts {
    pub file: String,
    pub window: Window,
    pub layout: Layout,
    /// `counts[o][d]`: trips from outer road o to outer road d.
    pub counts: Vec<Vec<u64>>,
    pub stats: TripStats,
}

/// How trajectories are read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoaderOptions {
    /// Vehicle types to leave out (compared without regard to case), e.g. `Motorcycle`.
    pub exclude_types: Vec<String>,
}

/// Counts the trips of one file.
pub fn count_file(path: &Path, area: &StudyArea, options: &LoaderOptions) -> Result<FileCounts, ScenarioError> {
    let window = Window::from_path(path)?;
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|source| ScenarioError::Read { path: name.clone(), source })?;
    let (layout, counts, stats) = count_reader(std::io::BufReader::new(file), &name, area, options)?;
    Ok(FileCounts { file: name, window, layout, counts, stats })
}

/// Counts the trips in pNEUMA text from `reader`; `name` is the file name errors cite.
pub fn count_reader(
    mut reader: impl BufRead,
    name: &str,
    area: &StudyArea,
    options: &LoaderOptions,
) -> Result<(Layout, Vec<Vec<u64>>, TripStats), ScenarioError> {
    let n = area.road_count();
    let mut counts = vec![vec![0u64; n]; n];
    let mut stats = TripStats::default();
    let mut detected = None;
    let mut buffer = String::new();
    let excluded: Vec<String> = options.exclude_types.iter().map(|t| t.trim().to_lowercase()).collect();
    let mut line_no = 0;
    loop {
        buffer.clear();
        let read = reader
            .read_line(&mut buffer)
            .map_err(|source| ScenarioError::Read { path: format!("{name}:{}", line_no + 1), source })?;
        if read == 0 {
            break;
        }
        line_no += 1;
        let err = |message: String| ScenarioError::Line { path: name.to_owned(), line: line_no, message };
        let text = buffer.strip_prefix('\u{feff}').filter(|_| line_no == 1).unwrap_or(&buffer);
        let mut fields: Vec<&str> = text.split(';').map(str::trim).collect();
        if fields.last() == Some(&"") {
            fields.pop();
        }
        if fields.is_empty() {
            continue;
        }
        let Some(layout) = detected else {
            detected = Some(if fields == PUBLISHED {
                Layout::Published
            } else if fields == SAMPLE_2020 {
                Layout::Sample2020
            } else {
                return Err(err(format!(
                    "not a pNEUMA header: expected `{}` (or the 2020 sample's `{}`)",
                    PUBLISHED.join("; "),
                    SAMPLE_2020.join("; ")
                )));
            });
            continue;
        };
        stats.vehicles += 1;
        if fields.len() < VEHICLE_FIELDS {
            return Err(err(format!(
                "truncated row: {} values, a vehicle needs at least {VEHICLE_FIELDS}",
                fields.len()
            )));
        }
        if fields[0].parse::<u64>().is_err() {
            return Err(err(format!("track_id `{}` is not a whole number", fields[0])));
        }
        if fields[1].is_empty() {
            return Err(err("the vehicle type is empty".into()));
        }
        let distance = if layout == Layout::Published { "traveled_d" } else { "traveled_distance" };
        for (k, label) in [(2, distance), (3, "avg_speed")] {
            if !fields[k].parse::<f64>().is_ok_and(f64::is_finite) {
                return Err(err(format!("{label} `{}` is not a number", fields[k])));
            }
        }
        let values = fields.len() - VEHICLE_FIELDS;
        if values == 0 || !values.is_multiple_of(POINT_FIELDS.len()) {
            return Err(err(format!(
                "truncated row: {values} trajectory values after the {VEHICLE_FIELDS} vehicle fields, not a whole \
                 number of points of {} ({})",
                POINT_FIELDS.len(),
                POINT_FIELDS.join(", ")
            )));
        }
        let mut tracker = Tracker::new(area);
        let mut last_time = f64::NEG_INFINITY;
        for (j, point) in fields[VEHICLE_FIELDS..].chunks_exact(POINT_FIELDS.len()).enumerate() {
            let mut v = [0.0; 6];
            for (i, (value, slot)) in point.iter().zip(&mut v).enumerate() {
                *slot = value.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| {
                    err(format!(
                        "point {} (field {}): {} `{value}` is not a number",
                        j + 1,
                        VEHICLE_FIELDS + j * POINT_FIELDS.len() + i + 1,
                        POINT_FIELDS[i]
                    ))
                })?;
            }
            let (lat, lon, time) = (v[0], v[1], v[5]);
            if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
                return Err(err(format!("point {}: ({lat}, {lon}) is not a latitude/longitude pair", j + 1)));
            }
            if time < last_time {
                return Err(err(format!("point {}: time {time} goes back (previous {last_time})", j + 1)));
            }
            last_time = time;
            tracker.step(area.locate(lat, lon));
        }
        if excluded.iter().any(|t| *t == fields[1].to_lowercase()) {
            stats.excluded += 1;
            continue;
        }
        tracker.finish(&mut counts, &mut stats);
    }
    let layout = detected
        .ok_or_else(|| ScenarioError::File { path: name.to_owned(), message: "empty file: no header".into() })?;
    Ok((layout, counts, stats))
}

/// Follows one trajectory through the area.
struct Tracker<'a> {
    area: &'a StudyArea,
    previous: Option<([f64; 2], bool)>,
    entry: Option<(usize, bool)>,
    passes: Vec<(usize, usize, bool, bool)>,
    ever_inside: bool,
}

impl<'a> Tracker<'a> {
    fn new(area: &'a StudyArea) -> Self {
        Self { area, previous: None, entry: None, passes: Vec::new(), ever_inside: false }
    }

    fn step(&mut self, p: [f64; 2]) {
        let inside = self.area.contains(p);
        match self.previous {
            None if inside => self.entry = Some((self.area.nearest(p), true)),
            Some((q, false)) if inside => self.entry = Some((self.area.crossing(p, q), false)),
            Some((q, true)) if !inside => {
                if let Some((entry, started)) = self.entry.take() {
                    self.passes.push((entry, self.area.crossing(q, p), started, false));
                }
            }
            _ => {}
        }
        self.ever_inside |= inside;
        self.previous = Some((p, inside));
    }

    fn finish(mut self, counts: &mut [Vec<u64>], stats: &mut TripStats) {
        if let (Some((p, true)), Some((entry, started))) = (self.previous, self.entry.take()) {
            self.passes.push((entry, self.area.nearest(p), started, true));
        }
        if !self.ever_inside {
            stats.never_inside += 1;
        }
        for (o, d, started, ended) in self.passes {
            if o == d {
                stats.same_road += 1;
                continue;
            }
            counts[o][d] += 1;
            stats.trips += 1;
            stats.started_inside += u64::from(started);
            stats.ended_inside += u64::from(ended);
        }
    }
}

/// The counts of several files and their conversion to hourly rates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PneumaCounts {
    pub labels: Vec<String>,
    pub files: Vec<FileCounts>,
    /// Margin of the study area, blocks.
    pub margin: f64,
    pub excluded_types: Vec<String>,
}

impl PneumaCounts {
    /// Counts every file; the same drone and window twice is an error.
    pub fn from_files(
        paths: &[std::path::PathBuf],
        area: &StudyArea,
        labels: Vec<String>,
        options: &LoaderOptions,
    ) -> Result<Self, ScenarioError> {
        if paths.is_empty() {
            return Err(ScenarioError::Invalid { context: "pneuma".into(), message: "no files given".into() });
        }
        let mut files: Vec<FileCounts> = Vec::with_capacity(paths.len());
        for path in paths {
            let counts = count_file(path, area, options)?;
            if let Some(other) = files.iter().find(|f| f.window == counts.window) {
                return Err(ScenarioError::File {
                    path: counts.file,
                    message: format!("the same drone and window as {}", other.file),
                });
            }
            files.push(counts);
        }
        Ok(Self { labels, files, margin: area.margin(), excluded_types: options.exclude_types.clone() })
    }

    /// Trips per OD pair over all files.
    pub fn total(&self) -> Vec<Vec<u64>> {
        let n = self.labels.len();
        let mut sum = vec![vec![0u64; n]; n];
        for f in &self.files {
            for (s, row) in sum.iter_mut().zip(&f.counts) {
                for (a, &b) in s.iter_mut().zip(row) {
                    *a += b;
                }
            }
        }
        sum
    }

    /// Distinct recording windows (date, start, end) and their total length in hours.
    pub fn recorded_hours(&self) -> (usize, f64) {
        let windows: BTreeSet<(&str, &str, &str, u32)> =
            self.files.iter().map(|f| (&*f.window.date, &*f.window.start, &*f.window.end, f.window.minutes)).collect();
        (windows.len(), windows.iter().map(|w| f64::from(w.3)).sum::<f64>() / 60.0)
    }

    /// Trips per hour per OD pair.
    pub fn hourly(&self) -> Vec<Vec<f64>> {
        let (_, hours) = self.recorded_hours();
        self.total().iter().map(|row| row.iter().map(|&c| c as f64 / hours).collect()).collect()
    }

    pub fn stats(&self) -> TripStats {
        let mut s = TripStats::default();
        for f in &self.files {
            s.add(&f.stats);
        }
        s
    }

    /// Group 7 from these counts, normalized to `total` veh/h.
    pub fn to_group(&self, total: f64, decimals: u32) -> Result<GeneratedGroup, ScenarioError> {
        let rates = normalize(&self.hourly(), total, decimals, "pNEUMA counts")?;
        let (windows, hours) = self.recorded_hours();
        let s = self.stats();
        let names: Vec<String> = self
            .files
            .iter()
            .map(|f| Path::new(&f.file).file_name().map_or(f.file.clone(), |n| n.to_string_lossy().into_owned()))
            .collect();
        let mut comments = vec![
            format!(
                "Demand group 7 of {GROUPS}: pNEUMA-based (a training group). veh/h, rows = origins, columns = destinations."
            ),
            format!(
                "Made by `actor scenarios pneuma` from {} file(s), {windows} recording window(s), {hours} h recorded \
                 (pNEUMA, Barmpounakis & Geroliminis 2020; only aggregated rates are kept here):",
                self.files.len()
            ),
        ];
        comments.extend(names.chunks(4).map(|c| format!("  {}", c.join(" "))));
        comments.push(format!(
            "Study area: the nine intersections plus {} block(s) (actor/src/scenarios/pneuma.rs); excluded types: {}.",
            self.margin,
            if self.excluded_types.is_empty() { "none".to_owned() } else { self.excluded_types.join(", ") }
        ));
        comments.push(format!(
            "{} vehicles, {} trips counted ({} entered where their first point was, {} left where their last was), \
             {} same-road passes dropped, {} never in the area, {} excluded.",
            s.vehicles, s.trips, s.started_inside, s.ended_inside, s.same_road, s.never_inside, s.excluded
        ));
        comments.push(format!(
            "Trips per OD pair / recorded hours, normalized to {total} veh/h, rounded to {decimals} decimals by largest remainders."
        ));
        Ok(GeneratedGroup { id: 7, matrix: OdMatrix { labels: self.labels.clone(), rates }, comments })
    }
}
