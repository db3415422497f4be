//! The abstract grid: intersection positions in metres, the four sides, and the outer roads.
//!
//! Rows count from north (row 0) to south and columns from west (column 0) to east. Compass words
//! are grid-relative: "north" is the direction of decreasing row, whatever the real bearing (the
//! Athens block is rotated by about −33°).
//!
//! **Outer-road order** (the row and column order of every OD matrix): the north side's roads
//! from west to east (`N0..`), then the east side's from north to south (`E0..`), then the south
//! side's from west to east (`S0..`), then the west side's from north to south (`W0..`). Each outer
//! road has an inbound edge (an origin) and an outbound edge (a destination).

use crate::config::{ConfigError, Geometry, NetworkConfig};
use std::path::Path;

/// A side of an intersection or of the grid, in clockwise order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Side {
    North = 0,
    East = 1,
    South = 2,
    West = 3,
}

impl Side {
    pub const ALL: [Side; 4] = [Side::North, Side::East, Side::South, Side::West];

    /// The side a vehicle arriving from `self` leaves by when it makes `turn` (right-hand traffic).
    pub fn exit_for(self, turn: Turn) -> Side {
        let offset = match turn {
            Turn::Straight => 2,
            Turn::Left => 1,
            Turn::Right => 3,
            Turn::UTurn => 0,
        };
        Side::ALL[(self as usize + offset) % 4]
    }

    pub fn letter(self) -> char {
        ['N', 'E', 'S', 'W'][self as usize]
    }
}

/// A turning movement, as seen by the driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Turn {
    Straight,
    Right,
    Left,
    UTurn,
}

/// One outer road: where it touches the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OuterRoad {
    pub side: Side,
    /// Column for north/south roads, row for east/west roads.
    pub offset: usize,
    /// The border intersection it connects to.
    pub row: usize,
    pub col: usize,
}

impl OuterRoad {
    /// `N0`, `E2`, … as used in OD matrix headers.
    pub fn label(&self) -> String {
        format!("{}{}", self.side.letter(), self.offset)
    }
}

/// Positions and the outer roads of a rows × cols grid.
#[derive(Debug, Clone)]
pub struct Grid {
    pub rows: usize,
    pub cols: usize,
    /// Row-major intersection positions, metres.
    pub positions: Vec<[f64; 2]>,
    /// The outer roads in the documented order.
    pub outer: Vec<OuterRoad>,
    /// Unit vectors of grid north and grid east in the plane.
    pub north: [f64; 2],
    pub east: [f64; 2],
}

impl Grid {
    pub fn from_config(config: &NetworkConfig) -> Result<Self, GridError> {
        let (rows, cols) = (config.rows, config.cols);
        let positions = match &config.geometry {
            Geometry::Regular { spacing_m } => (0..rows)
                .flat_map(|r| (0..cols).map(move |c| [c as f64 * spacing_m, -(r as f64) * spacing_m]))
                .collect(),
            Geometry::Coordinates { file } => project(&read_coordinates(file, rows, cols)?),
        };
        let (north, east) = axes(&positions, rows, cols);
        let mut outer = Vec::with_capacity(2 * (rows + cols));
        outer.extend((0..cols).map(|c| OuterRoad { side: Side::North, offset: c, row: 0, col: c }));
        outer.extend((0..rows).map(|r| OuterRoad { side: Side::East, offset: r, row: r, col: cols - 1 }));
        outer.extend((0..cols).map(|c| OuterRoad { side: Side::South, offset: c, row: rows - 1, col: c }));
        outer.extend((0..rows).map(|r| OuterRoad { side: Side::West, offset: r, row: r, col: 0 }));
        Ok(Self { rows, cols, positions, outer, north, east })
    }

    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn index(&self, row: usize, col: usize) -> usize {
        row * self.cols + col
    }

    /// The neighbouring intersection on `side`, if any.
    pub fn neighbour(&self, row: usize, col: usize, side: Side) -> Option<(usize, usize)> {
        match side {
            Side::North => row.checked_sub(1).map(|r| (r, col)),
            Side::South => (row + 1 < self.rows).then_some((row + 1, col)),
            Side::West => col.checked_sub(1).map(|c| (row, c)),
            Side::East => (col + 1 < self.cols).then_some((row, col + 1)),
        }
    }

    /// Unit vector pointing from an intersection towards `side`.
    pub fn direction(&self, side: Side) -> [f64; 2] {
        match side {
            Side::North => self.north,
            Side::South => [-self.north[0], -self.north[1]],
            Side::East => self.east,
            Side::West => [-self.east[0], -self.east[1]],
        }
    }

    /// Index of the outer road on `side` of border intersection (row, col).
    pub fn outer_index(&self, row: usize, col: usize, side: Side) -> Option<usize> {
        self.outer.iter().position(|o| o.side == side && o.row == row && o.col == col)
    }
}

/// A coordinates file that does not describe the configured grid.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    #[error("cannot read coordinates file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Line { path: String, line: usize, message: String },
    #[error("{path}: {message}")]
    File { path: String, message: String },
}

impl From<GridError> for ConfigError {
    fn from(e: GridError) -> Self {
        ConfigError::Invalid { field: "network.geometry", message: e.to_string() }
    }
}

/// Reads `grid_row,grid_col,lat,lon,…` lines (comments start with `#`, one header line) into
/// row-major (latitude, longitude) pairs.
pub fn read_coordinates(path: &Path, rows: usize, cols: usize) -> Result<Vec<[f64; 2]>, GridError> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| GridError::Read { path: name.clone(), source })?;
    let mut cells: Vec<Option<[f64; 2]>> = vec![None; rows * cols];
    let mut header_seen = false;
    for (line_no, fields) in crate::config::csv_records(&text) {
        let err = |message: String| GridError::Line { path: name.clone(), line: line_no, message };
        if !header_seen {
            header_seen = true;
            if fields.len() < 4 || fields[..4] != ["grid_row", "grid_col", "lat", "lon"] {
                return Err(err("the header must start with grid_row,grid_col,lat,lon".into()));
            }
            continue;
        }
        if fields.len() < 4 {
            return Err(err(format!("expected at least 4 fields, found {}", fields.len())));
        }
        let index = |k: usize, label: &str| -> Result<usize, GridError> {
            fields[k].parse().map_err(|_| err(format!("{label} `{}` is not a whole number", fields[k])))
        };
        let number = |k: usize, label: &str| -> Result<f64, GridError> {
            match fields[k].parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(err(format!("{label} `{}` is not a finite number", fields[k]))),
            }
        };
        let (r, c) = (index(0, "grid_row")?, index(1, "grid_col")?);
        let (lat, lon) = (number(2, "lat")?, number(3, "lon")?);
        if r >= rows || c >= cols {
            return Err(err(format!("cell ({r}, {c}) is outside the configured {rows} × {cols} grid")));
        }
        if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            return Err(err(format!("({lat}, {lon}) is not a latitude/longitude pair")));
        }
        if cells[r * cols + c].replace([lat, lon]).is_some() {
            return Err(err(format!("cell ({r}, {c}) is given twice")));
        }
    }
    cells
        .iter()
        .enumerate()
        .map(|(k, cell)| {
            cell.ok_or_else(|| GridError::File {
                path: name.clone(),
                message: format!("no coordinates for cell ({}, {})", k / cols, k % cols),
            })
        })
        .collect()
}

/// Equirectangular projection on the tangent plane at the centroid of a set of points: x east,
/// y north, metres. Over a block of a few hundred metres its error is far below a millimetre.
/// The grid's positions and anything mapped onto them (trajectories) use this one projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalProjection {
    lat0: f64,
    lon0: f64,
    /// Metres per degree of longitude and of latitude.
    kx: f64,
    ky: f64,
}

impl LocalProjection {
    /// The projection at the centroid of `lat_lon` (pairs of latitude, longitude; not empty).
    pub fn at_centroid(lat_lon: &[[f64; 2]]) -> Self {
        const EARTH_RADIUS_M: f64 = 6_371_008.8;
        let n = lat_lon.len() as f64;
        let lat0 = lat_lon.iter().map(|p| p[0]).sum::<f64>() / n;
        let lon0 = lat_lon.iter().map(|p| p[1]).sum::<f64>() / n;
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        Self { lat0, lon0, kx: k * lat0.to_radians().cos(), ky: k }
    }

    /// The point in metres.
    pub fn project(&self, lat: f64, lon: f64) -> [f64; 2] {
        [self.kx * (lon - self.lon0), self.ky * (lat - self.lat0)]
    }

    /// The latitude and longitude of a point in metres (the inverse of [`Self::project`]).
    pub fn unproject(&self, p: [f64; 2]) -> (f64, f64) {
        (self.lat0 + p[1] / self.ky, self.lon0 + p[0] / self.kx)
    }
}

fn project(lat_lon: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let projection = LocalProjection::at_centroid(lat_lon);
    lat_lon.iter().map(|p| projection.project(p[0], p[1])).collect()
}

/// Mean unit vectors of grid north (row − 1) and grid east (col + 1); compass axes for a 1 × 1 grid.
fn axes(positions: &[[f64; 2]], rows: usize, cols: usize) -> ([f64; 2], [f64; 2]) {
    let unit = |v: [f64; 2]| {
        let len = v[0].hypot(v[1]);
        if len > 1e-9 { Some([v[0] / len, v[1] / len]) } else { None }
    };
    let at = |r: usize, c: usize| positions[r * cols + c];
    let mut north = [0.0, 0.0];
    let mut east = [0.0, 0.0];
    for r in 0..rows {
        for c in 0..cols {
            if r > 0 {
                let (a, b) = (at(r, c), at(r - 1, c));
                north = [north[0] + b[0] - a[0], north[1] + b[1] - a[1]];
            }
            if c + 1 < cols {
                let (a, b) = (at(r, c), at(r, c + 1));
                east = [east[0] + b[0] - a[0], east[1] + b[1] - a[1]];
            }
        }
    }
    let north = unit(north);
    let east = unit(east);
    match (north, east) {
        (Some(n), Some(e)) => (n, e),
        (Some(n), None) => (n, [n[1], -n[0]]),
        (None, Some(e)) => ([-e[1], e[0]], e),
        (None, None) => ([0.0, 1.0], [1.0, 0.0]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turns_lead_to_the_right_sides() {
        assert_eq!(Side::North.exit_for(Turn::Straight), Side::South);
        assert_eq!(Side::North.exit_for(Turn::Right), Side::West);
        assert_eq!(Side::North.exit_for(Turn::Left), Side::East);
        assert_eq!(Side::East.exit_for(Turn::Right), Side::North);
        assert_eq!(Side::West.exit_for(Turn::UTurn), Side::West);
    }

    #[test]
    fn outer_roads_are_ordered_and_counted_for_any_grid() {
        let config =
            NetworkConfig { rows: 2, cols: 4, geometry: Geometry::Regular { spacing_m: 100.0 }, ..Default::default() };
        let grid = Grid::from_config(&config).unwrap();
        let labels: Vec<String> = grid.outer.iter().map(OuterRoad::label).collect();
        assert_eq!(labels, ["N0", "N1", "N2", "N3", "E0", "E1", "S0", "S1", "S2", "S3", "W0", "W1"]);
        assert_eq!(grid.outer_index(1, 3, Side::East), Some(5));
        assert_eq!(grid.neighbour(0, 0, Side::North), None);
        assert_eq!(grid.neighbour(0, 0, Side::South), Some((1, 0)));
    }

    #[test]
    fn athens_block_projects_to_realistic_block_lengths() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/network/athens_3x3_intersections.csv");
        let config = NetworkConfig { geometry: Geometry::Coordinates { file: path }, ..Default::default() };
        let grid = Grid::from_config(&config).unwrap();
        let d = |a: usize, b: usize| {
            let (p, q) = (grid.positions[a], grid.positions[b]);
            (p[0] - q[0]).hypot(p[1] - q[1])
        };
        // Along the avenues (north-south in the grid) blocks are about 80–95 m.
        assert!((70.0..100.0).contains(&d(grid.index(0, 0), grid.index(1, 0))));
        // Stadiou to Panepistimiou (west-east) is about 110–120 m.
        assert!((100.0..130.0).contains(&d(grid.index(0, 0), grid.index(0, 1))));
        // Grid north points roughly north-north-west (bearing ≈ 327°).
        let bearing = grid.north[0].atan2(grid.north[1]).to_degrees().rem_euclid(360.0);
        assert!((310.0..345.0).contains(&bearing), "bearing {bearing}");
    }

    #[test]
    fn malformed_coordinates_name_the_line() {
        let dir = std::env::temp_dir().join(format!("grid-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.csv");
        std::fs::write(&path, "# c\ngrid_row,grid_col,lat,lon\n0,0,37.9,23.7\n0,1,north,23.7\n").unwrap();
        let config = NetworkConfig {
            rows: 1,
            cols: 2,
            geometry: Geometry::Coordinates { file: path.clone() },
            ..Default::default()
        };
        let message = Grid::from_config(&config).unwrap_err().to_string();
        assert!(message.contains("bad.csv:4") && message.contains("lat"), "{message}");
    }
}
