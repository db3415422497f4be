//! The nine-intersection study area in Athens, for mapping real trajectories onto the grid.
//!
//! Points are projected exactly as [`crate::grid`] projects the intersections (equirectangular on
//! the tangent plane at the centroid of the intersections; the constructor checks the result
//! against the grid's positions), then expressed in *fractional grid coordinates* `(row, col)`:
//! the inverse of the bilinear interpolation between the four intersections of each block, so
//! that intersection (r, c) is exactly (r, c) and a point half-way along a block is at .5 (the
//! Athens blocks differ: about 115 m from Stadiou to Panepistimiou but 160 m from Panepistimiou to
//! Akadimias). Beyond the outer intersections the outer blocks are extrapolated.
//!
//! The **area** is the box `−m ≤ row ≤ rows − 1 + m`, `−m ≤ col ≤ cols − 1 + m`, i.e. the
//! intersections plus a margin of `m` blocks (0.5 by default: half-way to the next cross street
//! or avenue). A trajectory **enters** by the outer road whose part of the box's border it
//! crosses: crossing the north edge at column `c` is road `N_round(c)`, the east edge at row `r`
//! is `E_round(r)`, and so on (rounded to the nearest intersection, clamped to the grid).

use super::ScenarioError;
use crate::grid::{Grid, LocalProjection, Side};
use std::path::Path;

/// The projection, the fitted affine map and the box.
#[derive(Debug, Clone)]
pub struct StudyArea {
    rows: usize,
    cols: usize,
    /// The grid's own projection.
    projection: LocalProjection,
    /// Row-major intersection positions, metres.
    positions: Vec<[f64; 2]>,
    /// The least-squares affine map `p = origin + col·a + row·b` gives [`Self::locate`] its first
    /// guess: `origin`, and the inverse of the matrix with columns `a` and `b`.
    origin: [f64; 2],
    inverse: [[f64; 2]; 2],
    margin: f64,
    /// `road[side][offset]`: index of the outer road.
    road: [Vec<usize>; 4],
}

impl StudyArea {
    /// Reads the intersections' latitude and longitude from `coordinates` (the grid's
    /// `network.geometry.file`) and checks that they project onto `grid`'s positions.
    pub fn new(grid: &Grid, coordinates: &Path, margin: f64) -> Result<Self, ScenarioError> {
        let name = coordinates.display().to_string();
        let file_err = |message: String| ScenarioError::File { path: name.clone(), message };
        if grid.rows < 2 || grid.cols < 2 {
            return Err(file_err(format!(
                "a study area needs at least 2 × 2 intersections, the grid has {} × {}",
                grid.rows, grid.cols
            )));
        }
        if !(margin.is_finite() && margin > 0.0) {
            return Err(file_err(format!("the margin must be a positive number of blocks, got {margin}")));
        }
        let lat_lon = crate::grid::read_coordinates(coordinates, grid.rows, grid.cols)?;
        let projection = LocalProjection::at_centroid(&lat_lon);
        let n = lat_lon.len() as f64;
        let projected: Vec<[f64; 2]> = lat_lon.iter().map(|p| projection.project(p[0], p[1])).collect();
        let worst =
            projected.iter().zip(&grid.positions).map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1])).fold(0.0, f64::max);
        if grid.positions.len() != projected.len() || worst > 1e-6 {
            return Err(file_err(format!(
                "these coordinates do not project onto the grid's intersections (off by {worst} m): \
                 pass the file of the configured network.geometry"
            )));
        }
        // Least squares of p = p0 + col·a + row·b over a full lattice: rows and columns are
        // uncorrelated, so each axis is a simple regression.
        let cells: Vec<(f64, f64)> =
            (0..grid.rows).flat_map(|r| (0..grid.cols).map(move |c| (r as f64, c as f64))).collect();
        let mean_r = cells.iter().map(|c| c.0).sum::<f64>() / n;
        let mean_c = cells.iter().map(|c| c.1).sum::<f64>() / n;
        let mean_p = [projected.iter().map(|p| p[0]).sum::<f64>() / n, projected.iter().map(|p| p[1]).sum::<f64>() / n];
        let (mut a, mut b) = ([0.0; 2], [0.0; 2]);
        let (mut scc, mut srr) = (0.0, 0.0);
        for (&(r, c), p) in cells.iter().zip(&projected) {
            for i in 0..2 {
                a[i] += (c - mean_c) * (p[i] - mean_p[i]);
                b[i] += (r - mean_r) * (p[i] - mean_p[i]);
            }
            scc += (c - mean_c).powi(2);
            srr += (r - mean_r).powi(2);
        }
        let (a, b) = ([a[0] / scc, a[1] / scc], [b[0] / srr, b[1] / srr]);
        let origin = [mean_p[0] - mean_c * a[0] - mean_r * b[0], mean_p[1] - mean_c * a[1] - mean_r * b[1]];
        let det = a[0] * b[1] - b[0] * a[1];
        if det.abs() < 1e-6 {
            return Err(file_err("the intersections are collinear: no grid can be fitted to them".into()));
        }
        let inverse = [[b[1] / det, -b[0] / det], [-a[1] / det, a[0] / det]];
        let mut road: [Vec<usize>; 4] = Default::default();
        for side in Side::ALL {
            let count = if matches!(side, Side::North | Side::South) { grid.cols } else { grid.rows };
            road[side as usize] = (0..count)
                .map(|offset| grid.outer.iter().position(|o| o.side == side && o.offset == offset))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| file_err("the grid has no outer road on every border position".into()))?;
        }
        Ok(Self { rows: grid.rows, cols: grid.cols, projection, positions: projected, origin, inverse, margin, road })
    }

    /// Number of outer roads.
    pub fn road_count(&self) -> usize {
        self.road.iter().map(Vec::len).sum()
    }

    /// The margin around the intersections, in blocks.
    pub fn margin(&self) -> f64 {
        self.margin
    }

    /// The point in metres on the grid's plane (x east, y north).
    pub fn project(&self, lat: f64, lon: f64) -> [f64; 2] {
        self.projection.project(lat, lon)
    }

    /// Fractional grid coordinates `[row, col]` of a point.
    pub fn locate(&self, lat: f64, lon: f64) -> [f64; 2] {
        let p = self.project(lat, lon);
        let v = [p[0] - self.origin[0], p[1] - self.origin[1]];
        let mut at = [
            self.inverse[1][0] * v[0] + self.inverse[1][1] * v[1],
            self.inverse[0][0] * v[0] + self.inverse[0][1] * v[1],
        ];
        // Solve in the block the guess falls in; move to the block the answer falls in, if other.
        for _ in 0..4 {
            let (r0, c0) = self.block(at);
            let local = self.solve_block(r0, c0, p, [at[0] - r0 as f64, at[1] - c0 as f64]);
            let next = [r0 as f64 + local[0], c0 as f64 + local[1]];
            let settled = self.block(next) == (r0, c0);
            at = next;
            if settled {
                break;
            }
        }
        at
    }

    /// The latitude and longitude of fractional grid coordinates (the inverse of [`Self::locate`]).
    pub fn lat_lon(&self, row: f64, col: f64) -> (f64, f64) {
        let (r0, c0) = self.block([row, col]);
        let p = self.bilinear(r0, c0, [row - r0 as f64, col - c0 as f64]);
        self.projection.unproject(p)
    }

    /// The block (top-left intersection) whose interpolation covers `[row, col]`; outer blocks
    /// are extended beyond the grid.
    fn block(&self, at: [f64; 2]) -> (usize, usize) {
        let clamp = |x: f64, n: usize| if x.is_finite() { x.floor().clamp(0.0, (n - 2) as f64) as usize } else { 0 };
        (clamp(at[0], self.rows), clamp(at[1], self.cols))
    }

    /// The point at local coordinates `[v, u]` (down, right) of block (r0, c0).
    fn bilinear(&self, r0: usize, c0: usize, local: [f64; 2]) -> [f64; 2] {
        let at = |r: usize, c: usize| self.positions[r * self.cols + c];
        let (p00, p01, p10, p11) = (at(r0, c0), at(r0, c0 + 1), at(r0 + 1, c0), at(r0 + 1, c0 + 1));
        let [v, u] = local;
        let mut out = [0.0; 2];
        for i in 0..2 {
            out[i] = (1.0 - u) * (1.0 - v) * p00[i] + u * (1.0 - v) * p01[i] + (1.0 - u) * v * p10[i] + u * v * p11[i];
        }
        out
    }

    /// Newton's method for the local coordinates of `p` in block (r0, c0).
    fn solve_block(&self, r0: usize, c0: usize, p: [f64; 2], start: [f64; 2]) -> [f64; 2] {
        let at = |r: usize, c: usize| self.positions[r * self.cols + c];
        let (p00, p01, p10, p11) = (at(r0, c0), at(r0, c0 + 1), at(r0 + 1, c0), at(r0 + 1, c0 + 1));
        let mut local = start;
        for _ in 0..20 {
            let [v, u] = local;
            let q = self.bilinear(r0, c0, local);
            let f = [q[0] - p[0], q[1] - p[1]];
            let du: Vec<f64> = (0..2).map(|i| (1.0 - v) * (p01[i] - p00[i]) + v * (p11[i] - p10[i])).collect();
            let dv: Vec<f64> = (0..2).map(|i| (1.0 - u) * (p10[i] - p00[i]) + u * (p11[i] - p01[i])).collect();
            let det = du[0] * dv[1] - dv[0] * du[1];
            if det.abs() < 1e-9 {
                break;
            }
            let step_u = (f[0] * dv[1] - dv[0] * f[1]) / det;
            let step_v = (du[0] * f[1] - f[0] * du[1]) / det;
            local = [v - step_v, u - step_u];
            if step_u.abs().max(step_v.abs()) < 1e-13 {
                break;
            }
        }
        local
    }

    fn bounds(&self) -> [f64; 4] {
        let m = self.margin;
        // North, east, south, west edges: row min, col max, row max, col min.
        [-m, self.cols as f64 - 1.0 + m, self.rows as f64 - 1.0 + m, -m]
    }

    /// Whether fractional coordinates `[row, col]` are inside the area.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let [north, east, south, west] = self.bounds();
        (north..=south).contains(&p[0]) && (west..=east).contains(&p[1])
    }

    fn road_at(&self, side: Side, along: f64) -> usize {
        let list = &self.road[side as usize];
        let k = along.round().clamp(0.0, (list.len() - 1) as f64) as usize;
        list[k]
    }

    /// The outer road through which the segment from `inside` to `outside` leaves the area
    /// (Liang–Barsky: the first border edge the segment reaches).
    pub fn crossing(&self, inside: [f64; 2], outside: [f64; 2]) -> usize {
        let [north, east, south, west] = self.bounds();
        let d = [outside[0] - inside[0], outside[1] - inside[1]];
        let mut best = (f64::INFINITY, Side::North);
        let mut consider = |t: f64, side: Side| {
            if t < best.0 {
                best = (t, side);
            }
        };
        if d[0] < 0.0 {
            consider((north - inside[0]) / d[0], Side::North);
        }
        if d[1] > 0.0 {
            consider((east - inside[1]) / d[1], Side::East);
        }
        if d[0] > 0.0 {
            consider((south - inside[0]) / d[0], Side::South);
        }
        if d[1] < 0.0 {
            consider((west - inside[1]) / d[1], Side::West);
        }
        let t = best.0.clamp(0.0, 1.0);
        let at = [inside[0] + t * d[0], inside[1] + t * d[1]];
        match best.1 {
            Side::North | Side::South => self.road_at(best.1, at[1]),
            Side::East | Side::West => self.road_at(best.1, at[0]),
        }
    }

    /// The outer road whose part of the border is nearest to a point inside (distance to the
    /// midpoint of that part; ties go to the earlier road in the grid's order).
    pub fn nearest(&self, p: [f64; 2]) -> usize {
        let [north, east, south, west] = self.bounds();
        let mut best = (f64::INFINITY, usize::MAX);
        for side in Side::ALL {
            for (offset, &k) in self.road[side as usize].iter().enumerate() {
                let o = offset as f64;
                let mid = match side {
                    Side::North => [north, o],
                    Side::South => [south, o],
                    Side::West => [o, west],
                    Side::East => [o, east],
                };
                let dist = (p[0] - mid[0]).hypot(p[1] - mid[1]);
                if dist < best.0 || (dist == best.0 && k < best.1) {
                    best = (dist, k);
                }
            }
        }
        best.1
    }
}
