//! The report's trip-level part: what traffic engineers read beside the means. From the
//! rollouts' trips (`evaluation/trips/<label>-group-<K>-r<R>.trips.csv`, SUMO's tripinfo) it
//! draws the travel-time distribution of each controller on the worst group and on the even
//! demand (group 0) and tabulates the share of vehicles that waited more than two minutes; from
//! the records' per-intersection queues it draws a 3×3 heat map per controller; and it links the
//! sumo-gui snapshots of the worst group.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plumbing::events::TripRow;

use super::PipelineError;
use super::report::{Records, snapshot_file};

/// Waiting longer than this (seconds, summed over the trip) counts as a long wait.
pub const LONG_WAIT_S: f64 = 120.0;

/// The trips of every rollout of `label` on `group` (none when no file is there).
pub fn load(dir: &Path, label: &str, group: u32, rollouts: u32) -> Result<Vec<TripRow>, PipelineError> {
    let mut trips = Vec::new();
    for r in 0..rollouts {
        let path = dir.join(format!("{label}-group-{group}-r{r}.trips.csv"));
        if !path.is_file() {
            continue;
        }
        let bad = |e: csv::Error| PipelineError::Record {
            path: path.clone(),
            line: e.position().map_or(0, |p| p.line() as usize),
            message: e.to_string(),
        };
        for row in csv::Reader::from_path(&path).map_err(bad)?.deserialize::<TripRow>() {
            trips.push(row.map_err(bad)?);
        }
    }
    Ok(trips)
}

/// What one controller's trips on one group come to.
#[derive(Debug, Clone, PartialEq)]
pub struct TripSummary {
    pub trips: usize,
    pub arrived: usize,
    /// Share of all trips (arrived or not) that waited more than [`LONG_WAIT_S`].
    pub long_wait_share: f64,
    /// Median and 95th percentile travel time of the arrived trips, seconds.
    pub median_s: f64,
    pub p95_s: f64,
    pub mean_time_loss_s: f64,
}

/// The `q`-quantile (0–1) of sorted values, by the nearest rank.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

pub fn summarize(trips: &[TripRow]) -> Option<TripSummary> {
    if trips.is_empty() {
        return None;
    }
    let mut times: Vec<f64> = trips.iter().filter(|t| t.arrived).map(|t| t.travel_time_s).collect();
    times.sort_by(f64::total_cmp);
    let long = trips.iter().filter(|t| t.waiting_time_s > LONG_WAIT_S).count();
    Some(TripSummary {
        trips: trips.len(),
        arrived: times.len(),
        long_wait_share: long as f64 / trips.len() as f64,
        median_s: quantile(&times, 0.5),
        p95_s: quantile(&times, 0.95),
        mean_time_loss_s: trips.iter().map(|t| t.time_loss_s).sum::<f64>() / trips.len() as f64,
    })
}

/// Points of the empirical distribution function of the arrived trips' travel times (at most
/// about 400 points).
pub fn cdf(trips: &[TripRow]) -> Vec<(f64, f64)> {
    let mut times: Vec<f64> = trips.iter().filter(|t| t.arrived).map(|t| t.travel_time_s).collect();
    times.sort_by(f64::total_cmp);
    let n = times.len();
    let step = n.div_ceil(400).max(1);
    let mut points: Vec<(f64, f64)> = (0..n).step_by(step).map(|i| (times[i], (i + 1) as f64 / n as f64)).collect();
    if let Some(&last) = times.last() {
        points.push((last, 1.0));
    }
    points
}

/// The trip tables and figures, the heat map and the snapshots; returns the figure files.
pub fn section(
    md: &mut String,
    out: &Path,
    records: &Records,
    order: &[String],
    worst: u32,
    snapshots: Option<(u64, &[String])>,
) -> Result<Vec<String>, PipelineError> {
    let dir = out.join("evaluation").join("trips");
    let mut figures = Vec::new();
    let groups: Vec<u32> = if worst == 0 { vec![0] } else { vec![worst, 0] };
    let _ = writeln!(
        md,
        "## Trips\n\nFrom SUMO's per-vehicle trip records of every rollout (`evaluation/trips/`): travel time \
         (insertion to arrival) of the trips that arrived, the share of all trips that stood more than {LONG_WAIT_S:.0} s \
         in all, and the mean time loss against free driving. Vehicles that never entered are not trips: the \
         backlog column of the state table counts them.\n"
    );
    for &group in &groups {
        let what = if group == worst { "the worst group" } else { "the even demand" };
        let _ = writeln!(
            md,
            "### Group {group} ({what})\n\n| controller | trips | arrived | waited > {LONG_WAIT_S:.0} s | median travel (s) | \
             p95 travel (s) | mean time loss (s) |\n|---|---:|---:|---:|---:|---:|---:|"
        );
        let mut lines = Vec::new();
        for label in order {
            let Some(rollouts) = records.get(label).and_then(|g| g.get(&group)) else { continue };
            let trips = load(&dir, label, group, rollouts.len() as u32)?;
            let Some(s) = summarize(&trips) else { continue };
            let _ = writeln!(
                md,
                "| {label} | {} | {} | {:.1} % | {:.0} | {:.0} | {:.1} |",
                s.trips,
                s.arrived,
                100.0 * s.long_wait_share,
                s.median_s,
                s.p95_s,
                s.mean_time_loss_s
            );
            lines.push((label.clone(), cdf(&trips)));
        }
        md.push('\n');
        if !lines.is_empty() {
            let file = format!("fig-travel-time-group-{group}.png");
            cdf_figure(&out.join(&file), group, &lines)?;
            figures.push(file);
        }
    }
    let file = "fig-intersection-queue.png".to_owned();
    if heat_map(&out.join(&file), records, order, worst)? {
        let _ = writeln!(
            md,
            "Per-intersection mean queue on group {worst} (halting vehicles on each intersection's incoming lanes, \
             north up): `{file}`.\n"
        );
        figures.push(file);
    }
    if let Some((at_s, controllers)) = snapshots {
        let shots: Vec<(String, PathBuf)> = controllers
            .iter()
            .map(|c| (c.clone(), PathBuf::from("evaluation/snapshots").join(snapshot_file(c, worst, at_s))))
            .filter(|(_, p)| out.join(p).is_file())
            .collect();
        if !shots.is_empty() {
            let _ = writeln!(
                md,
                "## Snapshots\n\nsumo-gui (`actor watch`) on group {worst} at t = {at_s} s of rollout 0's seed, the \
                 same moment under every controller; each intersection's phase is written beside it.\n"
            );
            for (label, path) in shots {
                let _ = writeln!(md, "**{label}**\n\n![{label}]({})\n", path.display());
            }
        }
    }
    Ok(figures)
}

fn cdf_figure(path: &Path, group: u32, lines: &[(String, Vec<(f64, f64)>)]) -> Result<(), PipelineError> {
    let err = |e: &dyn std::fmt::Display| PipelineError::Report(format!("{}: {e}", path.display()));
    // To the largest 99th percentile: a few trips stuck for half an hour would squeeze the rest.
    let x1 = lines
        .iter()
        .filter_map(|l| l.1.iter().find(|p| p.1 >= 0.99).or(l.1.last()).map(|p| p.0))
        .fold(0.0, f64::max)
        .max(1.0);
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut c = ChartBuilder::on(&root)
        .caption(
            format!("Travel time of the arrived trips, group {group} (to the 99th percentile)"),
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..x1 * 1.02, 0.0..1.0)
        .map_err(|e| err(&e))?;
    c.configure_mesh()
        .x_desc("travel time (s)")
        .y_desc("share of arrived trips")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, (label, points)) in lines.iter().enumerate() {
        let color = super::report::PALETTE[i % super::report::PALETTE.len()];
        let shown: Vec<(f64, f64)> = points.iter().copied().filter(|p| p.0 <= x1 * 1.02).collect();
        c.draw_series(LineSeries::new(shown, color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Mean over rollouts of each intersection's mean queue (row-major), if the records have them.
pub fn intersection_means(rollouts: &[plumbing::events::RolloutRecord]) -> Option<Vec<f64>> {
    let n = rollouts.first()?.intersection_queue.len();
    if n == 0 || rollouts.iter().any(|r| r.intersection_queue.len() != n) {
        return None;
    }
    Some(
        (0..n).map(|j| rollouts.iter().map(|r| r.intersection_queue[j]).sum::<f64>() / rollouts.len() as f64).collect(),
    )
}

/// One 3×3 panel per controller on `group`, white (0) to red (the largest cell of all
/// panels), each cell labelled with its value. False when no record has the queues.
fn heat_map(path: &Path, records: &Records, order: &[String], group: u32) -> Result<bool, PipelineError> {
    let panels: Vec<(String, Vec<f64>)> =
        order.iter().filter_map(|c| Some((c.clone(), intersection_means(records.get(c)?.get(&group)?)?))).collect();
    let Some(n) = panels.first().map(|p| p.1.len()) else { return Ok(false) };
    let side = (n as f64).sqrt().round() as usize;
    if side * side != n {
        return Ok(false);
    }
    let top = panels.iter().flat_map(|p| p.1.iter().copied()).fold(0.0, f64::max).max(1e-9);
    let err = |e: &dyn std::fmt::Display| PipelineError::Report(format!("{}: {e}", path.display()));
    let cols = panels.len().min(3);
    let rows = panels.len().div_ceil(cols);
    let root = BitMapBackend::new(path, (320 * cols as u32, 340 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (title, body) = root.split_vertically(40);
    title
        .draw_text(
            &format!("Mean queue per intersection, group {group} (north up; darker = longer, max {top:.1})"),
            &("sans-serif", 18).into_text_style(&title),
            (10, 10),
        )
        .map_err(|e| err(&e))?;
    for (area, (label, cells)) in body.split_evenly((rows, cols)).iter().zip(&panels) {
        let (head, grid) = area.split_vertically(30);
        head.draw_text(label, &("sans-serif", 18).into_text_style(&head), (10, 6)).map_err(|e| err(&e))?;
        let (w, h) = grid.dim_in_pixel();
        let cell = ((w.min(h) as i32) - 20) / side as i32;
        for (k, &v) in cells.iter().enumerate() {
            let (r, c) = ((k / side) as i32, (k % side) as i32);
            let share = (v / top).clamp(0.0, 1.0);
            let fill = RGBColor(255, (255.0 * (1.0 - share)) as u8, (255.0 * (1.0 - share)) as u8);
            let (x, y) = (10 + c * cell, 4 + r * cell);
            grid.draw(&Rectangle::new([(x, y), (x + cell - 4, y + cell - 4)], fill.filled())).map_err(|e| err(&e))?;
            grid.draw(&Rectangle::new([(x, y), (x + cell - 4, y + cell - 4)], BLACK.stroke_width(1)))
                .map_err(|e| err(&e))?;
            grid.draw_text(
                &format!("{v:.1}"),
                &("sans-serif", 16).into_text_style(&grid),
                (x + cell / 2 - 16, y + cell / 2 - 10),
            )
            .map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trip(travel: f64, waiting: f64, arrived: bool) -> TripRow {
        TripRow { depart_s: 0.0, travel_time_s: travel, waiting_time_s: waiting, time_loss_s: travel / 2.0, arrived }
    }

    #[test]
    fn summaries_count_long_waits_over_all_trips_and_quantiles_over_the_arrived() {
        let trips = vec![
            trip(100.0, 10.0, true),
            trip(200.0, 130.0, true),
            trip(300.0, 0.0, true),
            trip(400.0, 121.0, true),
            trip(3000.0, 2000.0, false),
        ];
        let s = summarize(&trips).unwrap();
        assert_eq!((s.trips, s.arrived), (5, 4));
        assert!((s.long_wait_share - 0.6).abs() < 1e-12, "{s:?}");
        assert_eq!((s.median_s, s.p95_s), (200.0, 400.0));
        assert!((s.mean_time_loss_s - 400.0).abs() < 1e-12);
        assert_eq!(summarize(&[]), None);
        let points = cdf(&trips);
        assert_eq!(points.first(), Some(&(100.0, 0.25)));
        assert_eq!(points.last(), Some(&(400.0, 1.0)));
        assert!(points.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1), "{points:?}");
    }

    #[test]
    fn nearest_rank_quantiles() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        assert_eq!(quantile(&v, 0.5), 5.0);
        assert_eq!(quantile(&v, 0.95), 10.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
