//! The committed demand groups and the tools that rebuild them (no SUMO needed): totals and
//! diagonals, byte-for-byte regeneration of groups 0–7 and of the Sioux Falls group 8, mixtures,
//! and the pNEUMA loader on files written here in both published layouts.

use actor::config::ActorConfig;
use actor::demand::OdMatrix;
use actor::grid::Grid;
use actor::scenarios::pneuma::{LoaderOptions, PneumaCounts, count_file};
use actor::scenarios::siouxfalls;
use actor::scenarios::study_area::StudyArea;
use actor::scenarios::synthetic::{GeneratorConfig, generate};
use actor::scenarios::{self, MixError, ScenarioSet};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn grid() -> Grid {
    let config = ActorConfig::load(&root().join("configs/actor.toml")).unwrap();
    Grid::from_config(&config.network).unwrap()
}

fn scenarios_dir() -> PathBuf {
    root().join("configs/scenarios")
}

fn coordinates() -> PathBuf {
    root().join("configs/network/athens_3x3_intersections.csv")
}

/// A directory removed when the returned guard drops (test passed or failed).
fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("actor-scenarios-{name}-")).tempdir().expect("a temporary directory")
}

fn actor(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_actor")).current_dir(root()).args(args).output().unwrap();
    assert!(out.status.success(), "actor {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn every_committed_group_totals_5000_with_a_zero_diagonal_and_says_how_it_was_made() {
    let grid = grid();
    let set = ScenarioSet::load(&scenarios_dir(), &grid).unwrap();
    assert_eq!(set.groups.len(), scenarios::GROUPS);
    for (k, m) in set.groups.iter().enumerate() {
        assert_eq!(m.rates.len(), 12);
        assert!((m.total() - 5000.0).abs() <= 0.5, "group {k} totals {}", m.total());
        for (o, row) in m.rates.iter().enumerate() {
            assert_eq!(row[o], 0.0, "group {k}: diagonal at {}", m.labels[o]);
            assert!(row.iter().all(|&v| v >= 0.0 && v.is_finite()), "group {k} row {o}");
        }
        let text = std::fs::read_to_string(scenarios_dir().join(scenarios::group_file_name(k))).unwrap();
        let header: Vec<&str> = text.lines().take_while(|l| l.starts_with('#')).collect();
        assert!(header.len() >= 3, "group {k} has a header saying how it was made");
        assert!(header[0].starts_with(&format!("# Demand group {k} of 9:")), "{}", header[0]);
        // Exactly as written: steps of 0.001 veh/h that add up to 5000.000.
        let thousandths: u64 = m.rates.iter().flatten().map(|v| (v * 1000.0).round() as u64).sum();
        assert_eq!(thousandths, 5_000_000, "group {k}");
    }
    let head = |k: usize| std::fs::read_to_string(scenarios_dir().join(scenarios::group_file_name(k))).unwrap();
    assert!(head(8).lines().next().unwrap().contains("EVALUATION ONLY, never used in training"));
    assert!(head(7).contains("STAND-IN") || head(7).contains("actor scenarios pneuma"));
    for k in 0..7 {
        assert!(head(k).contains("(synthetic; a training group)"), "group {k}");
    }
    // The groups really differ: no two are within 10 % of each other in L1 distance.
    for a in 0..9 {
        for b in a + 1..9 {
            let l1: f64 = set.groups[a]
                .rates
                .iter()
                .flatten()
                .zip(set.groups[b].rates.iter().flatten())
                .map(|(x, y)| (x - y).abs())
                .sum();
            assert!(l1 > 500.0, "groups {a} and {b} differ by only {l1} veh/h");
        }
    }
}

#[test]
fn the_generator_reproduces_groups_0_to_7_byte_for_byte() {
    let grid = grid();
    let params = scenarios_dir().join("generate.toml");
    let config = GeneratorConfig::load(&params).unwrap();
    let groups = generate(&config, &grid, "generate.toml").unwrap();
    assert_eq!(groups.iter().map(|g| g.id).collect::<Vec<_>>(), (0..8).collect::<Vec<_>>());
    for g in &groups {
        let committed = std::fs::read_to_string(scenarios_dir().join(scenarios::group_file_name(g.id))).unwrap();
        assert_eq!(g.to_csv(), committed, "group {} differs from its committed file", g.id);
    }
    // The same through the CLI, into a fresh folder.
    let out_guard = temp_dir("generate");
    let out = out_guard.path().to_path_buf();
    actor(&["scenarios", "generate", "--out", out.to_str().unwrap()]);
    for k in 0..8 {
        let name = scenarios::group_file_name(k);
        let fresh = std::fs::read(out.join(&name)).unwrap();
        let committed = std::fs::read(scenarios_dir().join(&name)).unwrap();
        assert!(fresh == committed, "actor scenarios generate rebuilt {name} differently");
    }
    assert!(!out.join("group-8.csv").exists(), "group 8 is not the generator's");
}

#[test]
fn synthetic_patterns_put_their_flow_where_their_names_say() {
    let grid = grid();
    let set = ScenarioSet::load(&scenarios_dir(), &grid).unwrap();
    let labels = &set.groups[0].labels;
    let at = |l: &str| labels.iter().position(|x| x == l).unwrap();
    let flow =
        |k: usize, pairs: &[(&str, &str)]| pairs.iter().map(|(o, d)| set.groups[k].rates[at(o)][at(d)]).sum::<f64>();
    let sum_sides = |k: usize, a: char, b: char| {
        let m = &set.groups[k];
        let mut s = 0.0;
        for (o, lo) in labels.iter().enumerate() {
            for (d, ld) in labels.iter().enumerate() {
                let (x, y) = (lo.chars().next().unwrap(), ld.chars().next().unwrap());
                if (x == a && y == b) || (x == b && y == a) {
                    s += m.rates[o][d];
                }
            }
        }
        s
    };
    // Corridors: north↔south (group 3) and east↔west (group 4) carry far more than in group 0.
    assert!(sum_sides(3, 'N', 'S') > 2.0 * sum_sides(0, 'N', 'S'));
    assert!(sum_sides(4, 'E', 'W') > 2.0 * sum_sides(0, 'E', 'W'));
    // Inbound: straight through the central intersection; outbound: around the perimeter.
    let through = [("N1", "S1"), ("S1", "N1"), ("E1", "W1"), ("W1", "E1")];
    let perimeter = [("N0", "W0"), ("W0", "N0"), ("N2", "E0"), ("E0", "N2"), ("S0", "W2"), ("E2", "S2")];
    assert!(flow(1, &through) > 2.0 * flow(2, &through));
    assert!(flow(2, &perimeter) > 2.0 * flow(1, &perimeter));
    // Diagonals: the corner roads at opposite corners.
    let nw_se = [("N0", "S2"), ("W0", "E2"), ("S2", "N0"), ("E2", "W0"), ("N0", "E2"), ("W0", "S2")];
    let ne_sw = [("N2", "S0"), ("E0", "W2"), ("S0", "N2"), ("W2", "E0"), ("N2", "W2"), ("E0", "S0")];
    assert!(flow(5, &nw_se) > 2.0 * flow(5, &ne_sw));
    assert!(flow(6, &ne_sw) > 2.0 * flow(6, &nw_se));
}

#[test]
fn the_sioux_falls_derivation_reproduces_group_8_with_the_documented_mapping() {
    let grid = grid();
    let data = root().join("configs/siouxfalls");
    let d = siouxfalls::derive(&data, &grid).unwrap();
    let committed = std::fs::read_to_string(scenarios_dir().join("group-8.csv")).unwrap();
    assert_eq!(d.group.to_csv(), committed, "group 8 differs from the derivation");
    let feeders: Vec<(String, u32, u32)> = d.feeders.iter().map(|f| (f.road.clone(), f.inside, f.outside)).collect();
    let expected: Vec<(String, u32, u32)> = [
        ("N0", 11, 4),
        ("N1", 10, 9),
        ("N2", 16, 8),
        ("E0", 16, 18),
        ("E2", 20, 18),
        ("S0", 23, 24),
        ("S1", 22, 21),
        ("S2", 20, 21),
        ("W0", 11, 12),
    ]
    .iter()
    .map(|&(r, a, b)| (r.to_owned(), a, b))
    .collect();
    assert_eq!(feeders, expected);
    let zones: BTreeMap<u32, Vec<String>> =
        d.zones.iter().map(|z| (z.zone, z.roads.iter().map(|r| r.0.clone()).collect())).collect();
    assert_eq!(zones[&15], ["N1", "E1", "S1", "W1"]);
    assert_eq!(zones[&17], ["E0", "E1"]);
    assert_eq!(zones[&14], ["W1"]);
    assert_eq!(zones[&23], ["S0", "W2"]);
    assert_eq!(d.total_flow, 360_600.0);
    assert!((d.touching_flow / d.total_flow - 0.8666).abs() < 1e-3, "{}", d.touching_flow);
    // The CLI writes the same bytes.
    let out_guard = temp_dir("siouxfalls");
    let out = out_guard.path().join("group-8.csv");
    actor(&["scenarios", "siouxfalls", "--out", out.to_str().unwrap()]);
    assert_eq!(std::fs::read_to_string(&out).unwrap(), committed);
}

#[test]
fn sioux_falls_inputs_that_do_not_fit_are_errors_naming_the_problem() {
    let grid = grid();
    let data = root().join("configs/siouxfalls");
    let tntp = siouxfalls::Tntp::load(&data).unwrap();
    let bad =
        siouxfalls::Subarea { grid: vec![vec![11, 10, 16], vec![14, 15, 19], vec![23, 22, 21]], mid_block: vec![] };
    let e = siouxfalls::derive_from(&tntp, &bad, "sub.toml", &grid).unwrap_err().to_string();
    assert!(e.contains("16 and 19") && e.contains("not linked"), "{e}");
    let dir_guard = temp_dir("tntp");
    let dir = dir_guard.path().to_path_buf();
    std::fs::write(
        dir.join("SiouxFalls_net.tntp"),
        "<NUMBER OF LINKS> 1\n<END OF METADATA>\n\t1\t2\t100\t6\tfast\t;\n",
    )
    .unwrap();
    let e = siouxfalls::read_net(&dir.join("SiouxFalls_net.tntp")).unwrap_err().to_string();
    assert!(e.contains("SiouxFalls_net.tntp:3") && e.contains("free-flow time"), "{e}");
    std::fs::write(dir.join("t.tntp"), "<TOTAL OD FLOW> 10.0\n<END OF METADATA>\nOrigin 1\n  2 : 4.0;  3 : 5.0;\n")
        .unwrap();
    let e = siouxfalls::read_trips(&dir.join("t.tntp")).unwrap_err().to_string();
    assert!(e.contains("sum to 9") && e.contains("10"), "{e}");
}

#[test]
fn mixtures_are_convex_combinations_of_the_training_groups_only() {
    let grid = grid();
    let set = ScenarioSet::load(&scenarios_dir(), &grid).unwrap();
    assert_eq!(set.training().len(), 8);
    assert_eq!(set.evaluation(), &set.groups[8]);
    let mut one_hot = [0.0; 8];
    one_hot[5] = 1.0;
    assert_eq!(set.mix(&one_hot).unwrap(), set.groups[5]);
    let w = [0.1, 0.2, 0.05, 0.15, 0.1, 0.1, 0.1, 0.2];
    let m = set.mix(&w).unwrap();
    assert!((m.total() - 5000.0).abs() < 1e-6);
    let expected: f64 = (0..8).map(|k| w[k] * set.groups[k].rates[3][7]).sum();
    assert!((m.rates[3][7] - expected).abs() < 1e-9);
    m.validate(&grid).unwrap();
    // Nine weights would reach the evaluation group: refused.
    assert_eq!(set.mix(&[1.0 / 9.0; 9]), Err(MixError::Count { expected: 8, got: 9 }));
    assert!(matches!(
        set.mix(&[0.125, 0.125, 0.125, 0.125, 0.125, 0.125, 0.125, f64::INFINITY]),
        Err(MixError::NotFinite { index: 7, .. })
    ));
    assert!(matches!(set.mix(&[0.3, 0.3, 0.3, -0.1, 0.2, 0.0, 0.0, 0.0]), Err(MixError::Negative { index: 3, .. })));
    assert!(matches!(set.mix(&[0.5; 8]), Err(MixError::Sum { .. })));
}

// ---------------------------------------------------------------------------------------------
// pNEUMA: files in the exact published layouts, with vehicles whose roads are known.

#[derive(Clone, Copy, PartialEq)]
enum Layout {
    Published,
    Sample2020,
}

/// Points every `step` grid units along a polyline of fractional (row, col) waypoints.
fn polyline(area: &StudyArea, waypoints: &[(f64, f64)], step: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    for pair in waypoints.windows(2) {
        let ((r0, c0), (r1, c1)) = (pair[0], pair[1]);
        let n = (((r1 - r0).hypot(c1 - c0)) / step).ceil().max(1.0) as usize;
        for i in 0..n {
            let t = i as f64 / n as f64;
            out.push(area.lat_lon(r0 + t * (r1 - r0), c0 + t * (c1 - c0)));
        }
    }
    let &(r, c) = waypoints.last().unwrap();
    out.push(area.lat_lon(r, c));
    out
}

/// One row in the exact format: `; ` between values and a trailing `; `.
fn row(id: u32, kind: &str, points: &[(f64, f64)], layout: Layout) -> String {
    let mut s = format!("{id}; {kind}; {:.2}; {:.6}; ", points.len() as f64 * 0.4, 36.0);
    for (i, (lat, lon)) in points.iter().enumerate() {
        let time = match layout {
            Layout::Published => format!("{:.6}", i as f64 * 0.04),
            Layout::Sample2020 => format!("{}", i * 40),
        };
        s.push_str(&format!("{lat:.6}; {lon:.6}; {:.4}; {:.4}; {:.4}; {time}; ", 36.0, 0.0123, -0.0456));
    }
    s.push('\n');
    s
}

fn header(layout: Layout) -> &'static str {
    match layout {
        Layout::Published => "track_id; type; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc; time\n",
        // With a byte-order mark and a trailing separator.
        Layout::Sample2020 => {
            "\u{feff}track_id; type; traveled_distance; avg_speed; lat; lon; speed; tan_accel; lat_accel; time; \n"
        }
    }
}

/// Latitude and longitude of intersection (row, col), read from the coordinates file itself.
fn intersection(row: usize, col: usize) -> (f64, f64) {
    let text = std::fs::read_to_string(coordinates()).unwrap();
    let line = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .find(|l| l.starts_with(&format!("{row},{col},")))
        .unwrap()
        .to_owned();
    let f: Vec<&str> = line.split(',').collect();
    (f[2].parse().unwrap(), f[3].parse().unwrap())
}

/// Straight down Stadiou in latitude and longitude (no grid mapping involved), from two blocks
/// north of its northern intersection to two blocks south of its southern one: N0 → S0.
fn down_stadiou() -> Vec<(f64, f64)> {
    let (a, b, c) = (intersection(0, 0), intersection(1, 0), intersection(2, 0));
    let ext = |p: (f64, f64), q: (f64, f64)| (2.0 * p.0 - q.0, 2.0 * p.1 - q.1);
    let corners = [ext(a, b), a, b, c, ext(c, b)];
    let mut out = Vec::new();
    for pair in corners.windows(2) {
        for i in 0..50 {
            let t = i as f64 / 50.0;
            out.push((pair[0].0 + t * (pair[1].0 - pair[0].0), pair[0].1 + t * (pair[1].1 - pair[0].1)));
        }
    }
    out.push(corners[4]);
    out
}

struct Vehicle {
    kind: &'static str,
    waypoints: Vec<(f64, f64)>,
    step: f64,
    /// The trips it makes (entry, exit), same-road passes excluded.
    trips: Vec<(&'static str, &'static str)>,
}

fn v(waypoints: &[(f64, f64)], trips: &[(&'static str, &'static str)]) -> Vehicle {
    Vehicle { kind: "Car", waypoints: waypoints.to_vec(), step: 0.02, trips: trips.to_vec() }
}

fn vehicles_a() -> Vec<Vehicle> {
    let mut list = vec![
        v(&[(-1.5, 0.0), (0.0, 0.0), (0.0, 2.0), (3.5, 2.0)], &[("N0", "S2")]),
        v(&[(1.0, -1.5), (1.0, 3.5)], &[("W1", "E1")]),
        v(&[(0.0, 3.5), (0.0, 1.0), (-1.5, 1.0)], &[("E0", "N1")]),
        v(&[(3.5, 1.0), (2.0, 1.0), (2.0, -1.5)], &[("S1", "W2")]),
        // Already in the area near N2 when the recording starts.
        v(&[(-0.3, 2.0), (3.5, 2.0)], &[("N2", "S2")]),
        // Still in the area, near E1, when the recording ends.
        v(&[(1.0, -1.5), (1.2, 1.9)], &[("W1", "E1")]),
        // Passes north of the area without entering it.
        v(&[(-3.0, -3.0), (-3.0, 5.0)], &[]),
        // Leaves by W0 and comes back by W2: two trips.
        v(&[(-1.5, 0.0), (0.0, 0.0), (0.0, -1.5), (2.0, -1.5), (2.0, 0.0), (3.5, 0.0)], &[("N0", "W0"), ("W2", "S0")]),
        // A U-turn on N1: dropped.
        v(&[(-1.5, 1.0), (0.0, 1.0), (-1.5, 1.0)], &[]),
    ];
    // Sparse sampling: the crossing is found on the segment, not at a point.
    let mut sparse = v(&[(2.0, 3.5), (2.0, 1.0), (0.0, 1.0), (0.0, -1.5)], &[("E2", "W0")]);
    sparse.step = 0.7;
    list.push(sparse);
    let mut moto = v(&[(-1.5, 0.0), (0.0, 0.0), (0.0, 2.0), (3.5, 2.0)], &[("N0", "S2")]);
    moto.kind = "Motorcycle";
    list.push(moto);
    list
}

fn vehicles_b() -> Vec<Vehicle> {
    vec![
        v(&[(-1.5, 0.0), (0.0, 0.0), (0.0, 2.0), (3.5, 2.0)], &[("N0", "S2")]),
        v(&[(1.0, -1.5), (1.0, 3.5)], &[("W1", "E1")]),
        v(&[(1.0, 3.5), (1.0, -1.5)], &[("E1", "W1")]),
        v(&[(3.5, 1.0), (2.0, 1.0), (2.0, -1.5)], &[("S1", "W2")]),
        v(&[(3.5, 1.0), (-1.5, 1.0)], &[("S1", "N1")]),
        // Written from the raw coordinates: see `down_stadiou`.
        Vehicle { kind: "Taxi", waypoints: Vec::new(), step: 0.0, trips: vec![("N0", "S0")] },
    ]
}

fn write_file(dir: &Path, name: &str, layout: Layout, vehicles: &[Vehicle], area: &StudyArea) -> PathBuf {
    let mut text = header(layout).to_owned();
    for (i, veh) in vehicles.iter().enumerate() {
        let points = if veh.kind == "Taxi" { down_stadiou() } else { polyline(area, &veh.waypoints, veh.step) };
        text.push_str(&row(i as u32 + 1, veh.kind, &points, layout));
    }
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn expected(vehicles: &[Vehicle], labels: &[String], skip: Option<&str>) -> Vec<Vec<u64>> {
    let at = |l: &str| labels.iter().position(|x| x == l).unwrap();
    let mut m = vec![vec![0u64; labels.len()]; labels.len()];
    for veh in vehicles.iter().filter(|v| Some(v.kind) != skip) {
        for (o, d) in &veh.trips {
            m[at(o)][at(d)] += 1;
        }
    }
    m
}

fn labels(grid: &Grid) -> Vec<String> {
    grid.outer.iter().map(|r| r.label()).collect()
}

#[test]
fn the_study_area_projects_like_the_grid_and_fits_the_athens_block() {
    let grid = grid();
    let area = StudyArea::new(&grid, &coordinates(), 0.5).unwrap();
    let text = std::fs::read_to_string(coordinates()).unwrap();
    for line in text.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (r, c): (usize, usize) = (f[0].parse().unwrap(), f[1].parse().unwrap());
        let (lat, lon): (f64, f64) = (f[2].parse().unwrap(), f[3].parse().unwrap());
        let p = area.project(lat, lon);
        let q = grid.positions[grid.index(r, c)];
        assert!((p[0] - q[0]).abs() < 1e-9 && (p[1] - q[1]).abs() < 1e-9, "({r}, {c}) projects like the grid");
        let at = area.locate(lat, lon);
        assert!((at[0] - r as f64).abs() < 1e-9 && (at[1] - c as f64).abs() < 1e-9, "({r}, {c}) at {at:?}");
    }
    // Half-way along a block is .5, whatever the block's length; points round-trip everywhere.
    let mid = |a: usize, b: usize| {
        let (p, q) = (grid.positions[a], grid.positions[b]);
        [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0]
    };
    for (a, b, want) in [((0, 1), (0, 2), [0.0, 1.5]), ((2, 0), (2, 1), [2.0, 0.5]), ((0, 2), (1, 2), [0.5, 2.0])] {
        let m = mid(grid.index(a.0, a.1), grid.index(b.0, b.1));
        let (lat, lon) = area.lat_lon(want[0], want[1]);
        let p = area.project(lat, lon);
        assert!((p[0] - m[0]).hypot(p[1] - m[1]) < 1e-6, "{want:?} is the middle of its block");
        let at = area.locate(lat, lon);
        assert!((at[0] - want[0]).abs() < 1e-9 && (at[1] - want[1]).abs() < 1e-9, "{at:?} vs {want:?}");
    }
    for &(r, c) in &[(-1.3, 0.2), (0.4, 3.6), (2.7, -0.8), (1.5, 1.5), (3.9, 2.2)] {
        let (lat, lon) = area.lat_lon(r, c);
        let at = area.locate(lat, lon);
        assert!((at[0] - r).abs() < 1e-9 && (at[1] - c).abs() < 1e-9, "({r}, {c}) came back as {at:?}");
    }
    // Coordinates that are not the grid's are refused (one intersection moved by about 90 m).
    let dir_guard = temp_dir("coords");
    let dir = dir_guard.path().to_path_buf();
    assert!(text.contains("23.7337272"));
    let moved = text.replace("23.7337272", "23.7347272");
    std::fs::write(dir.join("moved.csv"), moved).unwrap();
    let e = StudyArea::new(&grid, &dir.join("moved.csv"), 0.5).unwrap_err().to_string();
    assert!(e.contains("do not project onto the grid"), "{e}");
}

#[test]
fn the_pneuma_loader_recovers_known_od_counts_in_both_layouts() {
    let grid = grid();
    let labels = labels(&grid);
    let area = StudyArea::new(&grid, &coordinates(), 0.5).unwrap();
    let dir_guard = temp_dir("pneuma");
    let dir = dir_guard.path().to_path_buf();
    let (a, b) = (vehicles_a(), vehicles_b());
    let file_a = write_file(&dir, "20181024_d1_0830_0900.csv", Layout::Published, &a, &area);
    let file_b = write_file(&dir, "20181024_d1_0900_0930.csv", Layout::Sample2020, &b, &area);

    let all = LoaderOptions::default();
    let counts_a = count_file(&file_a, &area, &all).unwrap();
    assert_eq!(counts_a.layout, actor::scenarios::pneuma::Layout::Published);
    assert_eq!(counts_a.counts, expected(&a, &labels, None));
    let s = &counts_a.stats;
    assert_eq!((s.vehicles, s.trips, s.never_inside, s.same_road, s.excluded), (11, 10, 1, 1, 0));
    assert_eq!((s.started_inside, s.ended_inside), (1, 1));
    assert_eq!(counts_a.window.minutes, 30);

    let no_moto = LoaderOptions { exclude_types: vec!["motorcycle".into()] };
    let counts_a = count_file(&file_a, &area, &no_moto).unwrap();
    assert_eq!(counts_a.counts, expected(&a, &labels, Some("Motorcycle")));
    assert_eq!(counts_a.stats.excluded, 1);

    let counts_b = count_file(&file_b, &area, &all).unwrap();
    assert_eq!(counts_b.layout, actor::scenarios::pneuma::Layout::Sample2020);
    assert_eq!(counts_b.counts, expected(&b, &labels, None));

    // Two 30-minute windows: one hour; the rates are the summed counts per hour, then scaled.
    let both = PneumaCounts::from_files(&[file_a.clone(), file_b.clone()], &area, labels.clone(), &no_moto).unwrap();
    assert_eq!(both.recorded_hours(), (2, 1.0));
    let mut sum = expected(&a, &labels, Some("Motorcycle"));
    for (s, r) in sum.iter_mut().zip(expected(&b, &labels, None)) {
        for (x, y) in s.iter_mut().zip(r) {
            *x += y;
        }
    }
    assert_eq!(both.total(), sum);
    let hourly = both.hourly();
    assert_eq!(hourly[0][8], sum[0][8] as f64);
    let group = both.to_group(5000.0, 3).unwrap();
    let trips: u64 = sum.iter().flatten().sum();
    for (o, row) in group.matrix.rates.iter().enumerate() {
        for (d, &rate) in row.iter().enumerate() {
            let exact = 5000.0 * sum[o][d] as f64 / trips as f64;
            assert!((rate - exact).abs() <= 0.001, "({o}, {d}): {rate} vs {exact}");
        }
    }
    // The CLI writes a group-7 file the environment can load.
    let out = dir.join("group-7.csv");
    let report = actor(&[
        "scenarios",
        "pneuma",
        file_a.to_str().unwrap(),
        file_b.to_str().unwrap(),
        "--exclude-type",
        "Motorcycle",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(report.contains("\"trips\":15"), "{report}");
    let written = OdMatrix::load(&out, &grid).unwrap();
    assert_eq!(written.rates, group.matrix.rates);
    assert!(std::fs::read_to_string(&out).unwrap().contains("pNEUMA-based"));
}

#[test]
fn truncated_or_malformed_pneuma_rows_are_errors_naming_the_file_and_line() {
    let grid = grid();
    let area = StudyArea::new(&grid, &coordinates(), 0.5).unwrap();
    let dir_guard = temp_dir("pneuma-bad");
    let dir = dir_guard.path().to_path_buf();
    let points = polyline(&area, &[(1.0, -1.5), (1.0, 3.5)], 0.5);
    let good = row(1, "Car", &points, Layout::Published);
    let check = |name: &str, text: String, wanted: &[&str]| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let e = count_file(&path, &area, &LoaderOptions::default()).unwrap_err().to_string();
        for w in wanted {
            assert!(e.contains(w), "`{e}` should contain `{w}`");
        }
    };
    // A row cut in the middle of a point (the last two values missing).
    let cut = good.trim_end().trim_end_matches(';').rsplitn(3, "; ").nth(2).unwrap().to_owned() + "; \n";
    check(
        "20181024_d2_0830_0900.csv",
        format!("{}{good}{cut}", header(Layout::Published)),
        &["20181024_d2_0830_0900.csv:3", "truncated row", "not a whole number of points"],
    );
    // A latitude that is not a number.
    let bad = good.replacen("37.9", "37.x", 1);
    check(
        "20181024_d3_0830_0900.csv",
        format!("{}{bad}", header(Layout::Published)),
        &["20181024_d3_0830_0900.csv:2", "lat", "37.x"],
    );
    // Only the vehicle fields.
    check(
        "20181024_d4_0830_0900.csv",
        format!("{}7; Car; 1.0; 2.0; \n", header(Layout::Published)),
        &[":2", "truncated row"],
    );
    // Time going back.
    let back = good.replacen("0.040000", "-1.000000", 1);
    check("20181024_d5_0830_0900.csv", format!("{}{back}", header(Layout::Published)), &[":2", "goes back"]);
    // Not a pNEUMA header.
    check(
        "20181024_d6_0830_0900.csv",
        format!("id; type\n{good}"),
        &["20181024_d6_0830_0900.csv:1", "not a pNEUMA header"],
    );
    // A file name that does not say its window.
    check(
        "trajectories.csv",
        format!("{}{good}", header(Layout::Published)),
        &["trajectories.csv", "YYYYMMDD_dN_HHMM_HHMM"],
    );
    // The same window twice.
    let path = dir.join("20181024_d7_0830_0900.csv");
    std::fs::write(&path, format!("{}{good}", header(Layout::Published))).unwrap();
    let copy = dir.join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    std::fs::copy(&path, copy.join("20181024_d7_0830_0900.csv")).unwrap();
    let e = PneumaCounts::from_files(
        &[path, copy.join("20181024_d7_0830_0900.csv")],
        &area,
        labels(&grid),
        &LoaderOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("same drone and window"), "{e}");
}
