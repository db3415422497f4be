//! `launcher benchmark --under-shift`: every controller judged on demand no stage trained on
//! (issue 29, Deliver 4).
//!
//! Each scenario's demand groups (`DIR/groups/<scenario>/`, [`super::robust`]'s `actor network
//! derive`, made once) are group 0, the scenario's own routes, then the derived training groups
//! (the ones the CB-WCE mixes) and the evaluation groups (kept out of every training step).
//! Every controller runs `--seeds` rollouts on each: group 0's are the benchmark's usual runs
//! (`runs/<scenario>.<controller>.jsonl`), the others `actor network evaluate --routes
//! <group>.rou.xml` into `runs/<scenario>.<controller>@<group>.jsonl`. Seed s is the same SUMO seed
//! for every controller of a group, so controllers compare paired.
//!
//! The report, per scenario: RESCO's delay per group and controller; J_avg, J_worst and CVaR_0.25
//! over the training groups and over the evaluation groups; the paired, stratified bootstrap of
//! DR-MARL − MARL and DR-MARL − the best classical controller on J_worst and CVaR
//! ([`crate::evaluation::worst_case_bootstrap_pairs`]); the paired difference on group 0; and a
//! figure of delay per group (`DIR/shift/<scenario>.png`). Then one table over the scenarios
//! with the issue's goal lines.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plumbing::events::NetRolloutRecord;
use serde::Deserialize;

use super::BenchmarkError;
use super::train::Training;
use crate::evaluation::{BootstrapCi, MeanCi, aggregate_by, mean_ci, worst_case_bootstrap_pairs};
use crate::pipeline::report::{Line, chart, register_font};

/// CVaR's α over groups: the mean of the worst quarter.
pub const CVAR_ALPHA: f64 = 0.25;
/// The bootstrap's seed (fixed: the report is a function of the runs).
const BOOTSTRAP_SEED: u64 = 29;
/// Group 0's name when no groups are derived (`--under-shift` off): the spec's default.
pub const ORIGINAL: &str = "g0-original";
/// The set of the groups the CB-WCE mixes (group 0 among them).
pub const TRAINING: &str = "training";
/// The set kept out of every training and selection step.
pub const EVALUATION: &str = "evaluation";

/// One demand group of a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub name: String,
    /// [`TRAINING`] or [`EVALUATION`].
    pub set: String,
    /// Its route file; `None` for group 0 (the scenario's own routes, run as RESCO's).
    pub routes: Option<PathBuf>,
}

#[derive(Debug, Deserialize)]
struct Manifest {
    group: Vec<ManifestGroup>,
}

#[derive(Debug, Deserialize)]
struct ManifestGroup {
    name: String,
    set: String,
    file: String,
}

/// The groups of `DIR/groups/<scenario>/groups.toml` (derived first when missing), group 0 first.
pub fn groups(training: &Training, scenario: &str) -> Result<Vec<Group>, BenchmarkError> {
    let dir = training.groups(scenario)?;
    read_groups(&dir)
}

/// The groups a derive folder's manifest lists; its first is the scenario's own routes.
pub fn read_groups(dir: &Path) -> Result<Vec<Group>, BenchmarkError> {
    let path = dir.join("groups.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| BenchmarkError::Io { path: path.clone(), source: e })?;
    let manifest: Manifest = toml::from_str(&text).map_err(|e| BenchmarkError::Record {
        path: path.clone(),
        line: e.span().map_or(0, |s| text[..s.start].lines().count().max(1)),
        message: e.message().to_owned(),
    })?;
    let mut out = Vec::new();
    for (k, g) in manifest.group.into_iter().enumerate() {
        if g.set != TRAINING && g.set != EVALUATION {
            return Err(BenchmarkError::Record {
                path: path.clone(),
                line: 0,
                message: format!("group {}: set `{}` is neither training nor evaluation", g.name, g.set),
            });
        }
        let routes = (k > 0).then(|| dir.join(&g.file));
        out.push(Group { name: g.name, set: g.set, routes });
    }
    if out.first().is_none_or(|g| g.set != TRAINING) {
        return Err(BenchmarkError::Record {
            path,
            line: 0,
            message: "the first group must be the scenario's own routes, in the training set".to_owned(),
        });
    }
    Ok(out)
}

/// The runs file of one (scenario, controller, group): group 0's is the benchmark's usual one.
pub fn runs_file(runs: &Path, scenario: &str, controller: &str, group: &Group) -> PathBuf {
    match group.routes {
        None => runs.join(format!("{scenario}.{controller}.jsonl")),
        Some(_) => runs.join(format!("{scenario}.{controller}@{}.jsonl", group.name)),
    }
}

/// One scenario's records, by controller then group name.
type Table<'a> = BTreeMap<&'a str, BTreeMap<&'a str, Vec<&'a NetRolloutRecord>>>;

fn table<'a>(records: &'a [NetRolloutRecord], scenario: &str) -> Table<'a> {
    let mut t: Table<'a> = BTreeMap::new();
    for r in records.iter().filter(|r| r.scenario == scenario) {
        let group = r.group.as_deref().unwrap_or_default();
        t.entry(r.controller.as_str()).or_default().entry(group).or_default().push(r);
    }
    t
}

/// J_avg, J_worst (and which group) and CVaR of one controller's mean delay over `groups`.
#[derive(Debug, Clone, PartialEq)]
pub struct SetAggregate {
    pub j_avg: f64,
    pub j_worst: f64,
    pub worst_group: String,
    pub cvar: f64,
    /// Means over the set's rollouts.
    pub never_inserted: f64,
    pub trips: f64,
    pub teleports: f64,
    /// Rollouts per group (the smallest).
    pub seeds: usize,
}

fn set_aggregate(by_group: &BTreeMap<&str, Vec<&NetRolloutRecord>>, groups: &[&Group]) -> Option<SetAggregate> {
    let rollouts: Vec<&Vec<&NetRolloutRecord>> =
        groups.iter().map(|g| by_group.get(g.name.as_str()).filter(|r| !r.is_empty())).collect::<Option<_>>()?;
    let means: Vec<f64> =
        rollouts.iter().map(|rs| rs.iter().map(|r| r.delay_s).sum::<f64>() / rs.len() as f64).collect();
    let a = aggregate_by(&means, false, CVAR_ALPHA)?;
    let all: Vec<&NetRolloutRecord> = rollouts.iter().flat_map(|rs| rs.iter().copied()).collect();
    let mean = |f: fn(&NetRolloutRecord) -> f64| all.iter().map(|r| f(r)).sum::<f64>() / all.len() as f64;
    Some(SetAggregate {
        j_avg: a.j_avg,
        j_worst: a.j_worst,
        worst_group: groups[a.worst].name.clone(),
        cvar: a.cvar,
        never_inserted: mean(|r| r.never_inserted as f64),
        trips: mean(|r| r.trips as f64),
        teleports: mean(|r| r.teleports as f64),
        seeds: rollouts.iter().map(|r| r.len()).min().unwrap_or(0),
    })
}

/// Per group, the (a, b) delays of every seed both controllers ran, in seed order.
fn paired(
    a: &BTreeMap<&str, Vec<&NetRolloutRecord>>,
    b: &BTreeMap<&str, Vec<&NetRolloutRecord>>,
    groups: &[&Group],
) -> Vec<Vec<(f64, f64)>> {
    groups
        .iter()
        .map(|g| {
            let (ra, rb) = (a.get(g.name.as_str()), b.get(g.name.as_str()));
            let (Some(ra), Some(rb)) = (ra, rb) else { return Vec::new() };
            let mut pairs: Vec<(u64, f64, f64)> = ra
                .iter()
                .filter_map(|x| rb.iter().find(|y| y.seed == x.seed).map(|y| (x.seed, x.delay_s, y.delay_s)))
                .collect();
            pairs.sort_by_key(|p| p.0);
            pairs.into_iter().map(|(_, x, y)| (x, y)).collect()
        })
        .collect()
}

/// What one scenario shows under shift, for the summary and the goals.
#[derive(Debug, Clone)]
pub struct ScenarioShift {
    pub scenario: String,
    /// J_worst of delay over the evaluation groups, per controller.
    pub j_worst_evaluation: BTreeMap<String, f64>,
    /// DR-MARL − MARL, J_worst over the evaluation groups (paired bootstrap).
    pub dr_minus_marl: Option<BootstrapCi>,
    /// The best classical controller by J_worst over the evaluation groups, and DR-MARL − it.
    pub best_classical: Option<(String, f64)>,
    pub dr_minus_classical: Option<BootstrapCi>,
    /// DR-MARL − MARL on group 0 (paired over seeds).
    pub group0: Option<MeanCi>,
}

fn interval(ci: &BootstrapCi) -> String {
    format!("{:+.2} [{:+.2}, {:+.2}]", ci.point, ci.low, ci.high)
}

/// The report's sections and `DIR/shift/<scenario>.png`.
pub fn markdown(
    out: &Path,
    scenarios: &[String],
    controllers: &[String],
    groups: &BTreeMap<String, Vec<Group>>,
    records: &[NetRolloutRecord],
) -> Result<String, BenchmarkError> {
    let mut md = String::new();
    let mut summary = Vec::new();
    let figures = out.join("shift");
    std::fs::create_dir_all(&figures).map_err(|e| BenchmarkError::Io { path: figures.clone(), source: e })?;
    for scenario in scenarios {
        let Some(gs) = groups.get(scenario) else { continue };
        let t = table(records, scenario);
        let present: Vec<&String> = controllers.iter().filter(|c| t.contains_key(c.as_str())).collect();
        if present.is_empty() {
            continue;
        }
        let set = |name: &str| gs.iter().filter(|g| g.set == name).collect::<Vec<&Group>>();
        let (train, eval) = (set(TRAINING), set(EVALUATION));
        md += &format!("## {scenario} under demand shift\n\n");
        md += "RESCO's delay (s), mean ± 95 % interval over the seeds, per group; in brackets the mean of the \
               vehicles never inserted. Group 0 is the scenario's own routes; the training groups are what the \
               CB-WCE mixed, the evaluation groups no stage saw.\n\n";
        md += "| group | set |";
        for c in &present {
            md += &format!(" {c} |");
        }
        md += "\n|---|---|";
        md += &"---:|".repeat(present.len());
        md += "\n";
        for g in gs {
            md += &format!("| {} | {} |", g.name, g.set);
            for c in &present {
                match t[c.as_str()].get(g.name.as_str()) {
                    Some(rs) if !rs.is_empty() => {
                        let d = mean_ci(&rs.iter().map(|r| r.delay_s).collect::<Vec<_>>());
                        let never = rs.iter().map(|r| r.never_inserted as f64).sum::<f64>() / rs.len() as f64;
                        md += &format!(" {:.2} ± {:.2} ({never:.0}) |", d.mean, d.half_width);
                    }
                    _ => md += " – |",
                }
            }
            md += "\n";
        }
        md += "\n| controller | J_avg train | J_worst train | CVaR₀.₂₅ train | J_avg eval | J_worst eval | \
               CVaR₀.₂₅ eval | never inserted (eval) | trips (eval) | teleports (eval) | seeds |\n";
        md += "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
        let mut worst_eval = BTreeMap::new();
        for c in &present {
            let (a, b) = (set_aggregate(&t[c.as_str()], &train), set_aggregate(&t[c.as_str()], &eval));
            let cells = |x: &Option<SetAggregate>| match x {
                Some(x) => format!("{:.2} | {:.2} ({}) | {:.2}", x.j_avg, x.j_worst, x.worst_group, x.cvar),
                None => "– | – | –".to_owned(),
            };
            let extra = match &b {
                Some(b) => format!("{:.1} | {:.0} | {:.1} | {}", b.never_inserted, b.trips, b.teleports, b.seeds),
                None => "– | – | – | –".to_owned(),
            };
            md += &format!("| {c} | {} | {} | {extra} |\n", cells(&a), cells(&b));
            if let Some(b) = &b {
                worst_eval.insert(c.to_string(), b.j_worst);
            }
        }
        let classical = worst_eval
            .iter()
            .filter(|(c, _)| super::CLASSICAL.contains(&c.as_str()))
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(c, v)| (c.clone(), *v));
        let dr = t.get(super::robust::DR_MARL);
        let versus = |other: &str, groups: &[&Group]| -> Option<crate::evaluation::WorstCaseDifference> {
            let (dr, o) = (dr?, t.get(other)?);
            worst_case_bootstrap_pairs(&paired(o, dr, groups), false, CVAR_ALPHA, BOOTSTRAP_SEED)
        };
        let mut s = ScenarioShift {
            scenario: scenario.clone(),
            j_worst_evaluation: worst_eval.clone(),
            dr_minus_marl: None,
            best_classical: classical.clone(),
            dr_minus_classical: None,
            group0: None,
        };
        if dr.is_some() {
            md += "\nDR-MARL's paired differences (negative: DR-MARL has less delay), stratified bootstrap over \
                   seeds within each group, 2.5–97.5 % of 2000 resamples:\n\n";
            md += "| against | J_worst train | CVaR₀.₂₅ train | J_worst eval | CVaR₀.₂₅ eval |\n|---|---:|---:|---:|---:|\n";
            let mut against: Vec<String> = vec!["marl".to_owned()];
            if let Some((c, _)) = &classical {
                against.push(c.clone());
            }
            for other in &against {
                let (tr, ev) = (versus(other, &train), versus(other, &eval));
                let cell = |d: &Option<crate::evaluation::WorstCaseDifference>| match d {
                    Some(d) => format!("{} | {}", interval(&d.j_worst), interval(&d.cvar)),
                    None => "– | –".to_owned(),
                };
                let label = if other == "marl" { "marl".to_owned() } else { format!("{other} (best classical)") };
                md += &format!("| {label} | {} | {} |\n", cell(&tr), cell(&ev));
                if other == "marl" {
                    s.dr_minus_marl = ev.map(|d| d.j_worst);
                } else {
                    s.dr_minus_classical = ev.map(|d| d.j_worst);
                }
            }
            if let (Some(dr), Some(m)) = (dr, t.get("marl")) {
                let pairs = paired(m, dr, &gs[..1].iter().collect::<Vec<_>>());
                let diffs: Vec<f64> = pairs[0].iter().map(|(a, b)| b - a).collect();
                if !diffs.is_empty() {
                    let d = mean_ci(&diffs);
                    md += &format!(
                        "\nOn group 0 (the scenario's own routes) DR-MARL − MARL is {:+.2} ± {:.2} s over {} paired seeds.\n",
                        d.mean, d.half_width, d.n
                    );
                    s.group0 = Some(d);
                }
            }
        }
        let path = figures.join(format!("{scenario}.png"));
        figure(&path, scenario, gs, &present, &t)?;
        md += &format!("\n![{scenario} under shift](shift/{scenario}.png)\n\n");
        summary.push(s);
    }
    if summary.is_empty() {
        return Ok(String::new());
    }
    Ok(summary_markdown(&summary, controllers) + &md)
}

/// Delay per group (mean, with its 95 % band) for each controller.
fn figure(
    path: &Path,
    scenario: &str,
    groups: &[Group],
    controllers: &[&String],
    t: &Table<'_>,
) -> Result<(), BenchmarkError> {
    register_font().map_err(|e| BenchmarkError::Published(e.to_string()))?;
    let lines: Vec<Line> = controllers
        .iter()
        .map(|c| {
            let mut points = Vec::new();
            let mut band = Vec::new();
            for (k, g) in groups.iter().enumerate() {
                if let Some(rs) = t[c.as_str()].get(g.name.as_str()).filter(|r| !r.is_empty()) {
                    let d = mean_ci(&rs.iter().map(|r| r.delay_s).collect::<Vec<_>>());
                    points.push((k as f64, d.mean));
                    band.push((k as f64, d.mean - d.half_width, d.mean + d.half_width));
                }
            }
            Line { label: c.to_string(), points, band: Some(band) }
        })
        .collect();
    let first_eval = groups.iter().position(|g| g.set == EVALUATION).unwrap_or(groups.len());
    chart(
        path,
        &format!("{scenario}: delay per demand group (groups {first_eval}– are the evaluation set)"),
        "group (0: own routes)",
        "delay (s)",
        &lines,
    )
    .map_err(|e| BenchmarkError::Published(e.to_string()))
}

/// The table over scenarios and the issue's goal lines.
fn summary_markdown(rows: &[ScenarioShift], controllers: &[String]) -> String {
    let shown: Vec<&String> =
        controllers.iter().filter(|c| rows.iter().any(|r| r.j_worst_evaluation.contains_key(*c))).collect();
    let mut md = String::from("## Under demand shift: the scenarios\n\n");
    md += "J_worst of RESCO's delay (s) over the evaluation groups, per controller; DR-MARL's paired bootstrap \
           differences on it; DR-MARL − MARL on group 0 (mean ± 95 % over paired seeds).\n\n";
    md += "| scenario |";
    for c in &shown {
        md += &format!(" {c} |");
    }
    md += " DR-MARL − MARL | DR-MARL − best classical | group 0: DR-MARL − MARL |\n|---|";
    md += &"---:|".repeat(shown.len() + 3);
    md += "\n";
    let (mut below_marl, mut below_classical, mut g0_ok, mut counted) = (0, 0, 0, 0);
    for r in rows {
        md += &format!("| {} |", r.scenario);
        for c in &shown {
            match r.j_worst_evaluation.get(*c) {
                Some(v) => md += &format!(" {v:.2} |"),
                None => md += " – |",
            }
        }
        let ci = |c: &Option<BootstrapCi>| c.as_ref().map_or("–".to_owned(), interval);
        let classical = match (&r.best_classical, &r.dr_minus_classical) {
            (Some((who, _)), Some(d)) => format!("{} ({who})", interval(d)),
            _ => "–".to_owned(),
        };
        let g0 = r.group0.map_or("–".to_owned(), |d| format!("{:+.2} ± {:.2}", d.mean, d.half_width));
        md += &format!(" {} | {classical} | {g0} |\n", ci(&r.dr_minus_marl));
        if let (Some(m), Some(c), Some(g)) = (&r.dr_minus_marl, &r.dr_minus_classical, &r.group0) {
            counted += 1;
            below_marl += usize::from(m.high < 0.0);
            below_classical += usize::from(c.point < 0.0);
            g0_ok += usize::from(g.mean - g.half_width <= 0.0);
        }
    }
    if counted > 0 {
        md += &format!(
            "\nGoals (issue 29), over the {counted} scenarios with DR-MARL, MARL and a classical controller:\n\
             - DR-MARL's J_worst over the evaluation groups below MARL's with the paired interval excluding 0: \
             **{below_marl} of {counted}** (goal: 6 of 8);\n\
             - below the best classical controller's: **{below_classical} of {counted}** (goal: 5 of 8);\n\
             - on group 0 no worse than MARL beyond its interval: **{g0_ok} of {counted}** (goal: all).\n\n"
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(controller: &str, group: &str, seed: u64, delay_s: f64) -> NetRolloutRecord {
        NetRolloutRecord {
            group: Some(group.into()),
            ..crate::benchmark::tests::record("cologne1", controller, seed, delay_s)
        }
    }

    fn group(name: &str, set: &str, k: usize) -> Group {
        Group { name: name.into(), set: set.into(), routes: (k > 0).then(|| PathBuf::from(format!("{name}.rou.xml"))) }
    }

    #[test]
    fn the_manifest_gives_group_0_as_the_own_routes_and_names_a_bad_set() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("groups.toml"),
            "scenario = \"cologne1\"\n[[group]]\nname = \"g0-original\"\nset = \"training\"\nfile = \"g0-original.rou.xml\"\n\
             [[group]]\nname = \"e0\"\nset = \"evaluation\"\nfile = \"e0.rou.xml\"\n",
        )
        .unwrap();
        let gs = read_groups(dir.path()).unwrap();
        assert_eq!(gs[0], Group { name: "g0-original".into(), set: TRAINING.into(), routes: None });
        assert_eq!(gs[1].routes.as_deref(), Some(dir.path().join("e0.rou.xml").as_path()));
        assert_eq!(runs_file(Path::new("r"), "cologne1", "marl", &gs[1]), Path::new("r/cologne1.marl@e0.jsonl"));
        assert_eq!(runs_file(Path::new("r"), "cologne1", "marl", &gs[0]), Path::new("r/cologne1.marl.jsonl"));
        std::fs::write(
            dir.path().join("groups.toml"),
            "[[group]]\nname = \"g0\"\nset = \"held\"\nfile = \"g0.rou.xml\"\n",
        )
        .unwrap();
        let e = read_groups(dir.path()).unwrap_err().to_string();
        assert!(e.contains("groups.toml") && e.contains("set `held`"), "{e}");
    }

    #[test]
    fn the_report_aggregates_each_set_and_pairs_dr_marl_by_seed() {
        let gs = vec![
            group("g0", TRAINING, 0),
            group("g1", TRAINING, 1),
            group("e0", EVALUATION, 2),
            group("e1", EVALUATION, 3),
        ];
        // marl: worst evaluation group e1 (40 + seed); dr-marl 10 s less there, 1 s more on the
        // training groups; max-pressure's worst is e1 too. Each controller's worst group is the
        // same in every resample, so the bootstrap intervals are points.
        let mut records = Vec::new();
        for seed in 1..=4 {
            let s = seed as f64;
            for (c, d) in [("marl", 0.0), ("dr-marl", 1.0), ("max-pressure", 5.0)] {
                records.push(record(c, "g0", seed, 20.0 + s + d));
                records.push(record(c, "g1", seed, 25.0 + s + d));
            }
            for (c, e0, e1) in [("marl", 30.0, 40.0), ("dr-marl", 20.0, 30.0), ("max-pressure", 20.0, 35.0)] {
                records.push(record(c, "e0", seed, e0 + s));
                records.push(record(c, "e1", seed, e1 + s));
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let controllers: Vec<String> = ["max-pressure", "marl", "dr-marl"].map(String::from).to_vec();
        let groups = BTreeMap::from([("cologne1".to_owned(), gs)]);
        let md = markdown(dir.path(), &["cologne1".into()], &controllers, &groups, &records).unwrap();
        // marl over evaluation: means 32.5 and 42.5 → J_avg 37.5, J_worst 42.5 (e1), CVaR (1 of 2) 42.5.
        assert!(
            md.contains("| marl | 25.00 | 27.50 (g1) | 27.50 | 37.50 | 42.50 (e1) | 42.50 | 2.0 | 90 | 0.0 | 4 |"),
            "{md}"
        );
        assert!(md.contains("| dr-marl | 26.00 | 28.50 (g1) | 28.50 | 27.50 | 32.50 (e1) | 32.50 |"), "{md}");
        assert!(
            md.contains("| marl | +1.00 [+1.00, +1.00] | +1.00 [+1.00, +1.00] | -10.00 [-10.00, -10.00] | -10.00 [-10.00, -10.00] |"),
            "{md}"
        );
        assert!(md.contains("| max-pressure (best classical) |"), "{md}");
        assert!(
            md.contains("| cologne1 | 37.50 | 42.50 | 32.50 | -10.00 [-10.00, -10.00] | -5.00 [-5.00, -5.00] (max-pressure) | +1.00 ± 0.00 |"),
            "{md}"
        );
        assert!(md.contains("**1 of 1** (goal: 6 of 8)") && md.contains("**0 of 1** (goal: all)"), "{md}");
        assert!(md.contains("| g1 | training | 32.50 ± "), "max-pressure's g1 cell: {md}");
        assert!(dir.path().join("shift/cologne1.png").is_file());
    }
}
