//! `launcher pipeline --seeds 1,2,3`: the whole pipeline once per training seed, each into
//! `DIR/seed-<s>/` (resumable stage by stage as a single run is), then `DIR/seeds.md` and
//! `DIR/seeds.csv` over all of them:
//! - per seed, the controllers ranked by J_worst and J_avg of the queue;
//! - over seeds, J_avg and J_worst with a 95 % interval whose unit is the training seed (each
//!   seed's J already averages its evaluation rollouts, so the spread between seeds holds the
//!   training seed's variance and the evaluation's);
//! - per seed, DR-MARL against MARL and against max-pressure: the J_worst difference with the
//!   seed's paired bootstrap interval, the J_avg difference, the held-out group's paired
//!   difference against MARL; and how many seeds have DR-MARL below each.
//!
//! The seed folders must differ in `run.seed` only: the report refuses otherwise.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::evaluation::{Metric, mean_ci, paired_difference, worst_case_bootstrap};

use super::config::PipelineConfig;
use super::report::{Ranked, Records, load_records, rank_by_queue};
use super::{PipelineError, write_atomic};

/// The folder of training seed `seed` inside a seeds run.
pub fn seed_dir(out: &Path, seed: u64) -> PathBuf {
    out.join(format!("seed-{seed}"))
}

/// The seeds of the `seed-<s>/` folders in `out` that hold a `pipeline.toml`, ascending.
pub fn seeds_in(out: &Path) -> Result<Vec<u64>, PipelineError> {
    let mut seeds: Vec<u64> = std::fs::read_dir(out)
        .map_err(|e| PipelineError::io(out, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("pipeline.toml").is_file())
        .filter_map(|e| e.file_name().to_str()?.strip_prefix("seed-")?.parse().ok())
        .collect();
    seeds.sort_unstable();
    Ok(seeds)
}

/// One invocation of a seed's pipeline that ran to its end, appended to `DIR/seeds.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedRun {
    pub seed: u64,
    /// Wall time of this invocation, seconds (a resumed seed: of the part after resuming).
    pub wall_s: f64,
    /// Whether it found finished stages or evaluation jobs and skipped them.
    pub resumed: bool,
}

/// The held-out group of the grid's evaluation (Sioux Falls), kept out of every training step.
const HELD_OUT_GROUP: u32 = 8;

/// What one training seed's evaluation gives.
struct SeedResult {
    seed: u64,
    records: Records,
    ranked: Vec<Ranked>,
    /// Training stages' wall seconds (their last runs) from the stages' `done.json`.
    stage_wall_s: f64,
}

impl SeedResult {
    fn ranked(&self, controller: &str) -> Option<(usize, &Ranked)> {
        self.ranked.iter().enumerate().find(|(_, r)| r.controller == controller)
    }
}

/// Reads `DIR/seed-<s>/pipeline.toml` for every seed and checks they differ in `run.seed` only;
/// returns the first one's configuration.
fn check_configs(out: &Path, seeds: &[u64]) -> Result<PipelineConfig, PipelineError> {
    let mut first: Option<(PathBuf, PipelineConfig)> = None;
    for &seed in seeds {
        let path = seed_dir(out, seed).join("pipeline.toml");
        let mut config = PipelineConfig::load(&path)?;
        if config.run.seed != seed {
            let message = format!("its run.seed is {}, its folder says {seed}", config.run.seed);
            return Err(PipelineError::Config { path, message });
        }
        config.run.seed = 0;
        match &first {
            None => first = Some((path, config)),
            Some((first_path, c)) if *c != config => {
                let message = format!("differs from {} in more than run.seed", first_path.display());
                return Err(PipelineError::Config { path, message });
            }
            Some(_) => {}
        }
    }
    first.map(|f| f.1).ok_or_else(|| PipelineError::Report("no seeds".into()))
}

fn load_seed(out: &Path, seed: u64) -> Result<SeedResult, PipelineError> {
    let dir = seed_dir(out, seed);
    let records = load_records(&dir.join("evaluation"))?;
    let order: Vec<String> = super::report::controller_order(&records);
    let (ranked, _) = rank_by_queue(&records, &order);
    let mut stage_wall_s = 0.0;
    for stage in ["clone", "baseline", "estimator", "dr-marl", "dr-marl-cotrain", "selection"] {
        if dir.join(stage).join("done.json").is_file() {
            stage_wall_s += super::read_done(&dir.join(stage))?.wall_s;
        }
    }
    Ok(SeedResult { seed, records, ranked, stage_wall_s })
}

/// The invocations recorded in `DIR/seeds.jsonl` (none when the file is missing).
fn seed_runs(out: &Path) -> Result<Vec<SeedRun>, PipelineError> {
    use crate::benchmark::BenchmarkError;
    crate::benchmark::read_jsonl(&out.join("seeds.jsonl")).map_err(|e| match e {
        BenchmarkError::Io { path, source } => PipelineError::Io { path, source },
        BenchmarkError::Record { path, line, message } => PipelineError::Record { path, line, message },
        other => PipelineError::Report(other.to_string()),
    })
}

/// Appends one finished invocation to `DIR/seeds.jsonl`.
pub fn record_run(out: &Path, run: &SeedRun) -> Result<(), PipelineError> {
    use std::io::Write;
    let path = out.join("seeds.jsonl");
    let line = serde_json::to_string(run).map_err(|e| PipelineError::Report(e.to_string()))?;
    let mut file =
        std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| PipelineError::io(&path, e))?;
    writeln!(file, "{line}").map_err(|e| PipelineError::io(&path, e))
}

/// Controllers ranked on every seed, in the first seed's report order.
fn common_controllers(results: &[SeedResult]) -> Vec<String> {
    let Some(first) = results.first() else { return Vec::new() };
    let order = super::report::controller_order(&first.records);
    order.into_iter().filter(|c| results.iter().all(|r| r.ranked(c).is_some())).collect()
}

/// Writes `DIR/seeds.md` and `DIR/seeds.csv` from the seed folders; returns the report's path.
pub fn write(out: &Path, seeds: &[u64]) -> Result<PathBuf, PipelineError> {
    let config = check_configs(out, seeds)?;
    let results: Vec<SeedResult> = seeds.iter().map(|&s| load_seed(out, s)).collect::<Result<_, _>>()?;
    let runs = seed_runs(out)?;
    let controllers = common_controllers(&results);
    let mut md = String::new();
    header(&mut md, &config, &results, &runs);
    per_seed_tables(&mut md, &results, &controllers);
    over_seeds_table(&mut md, &results, &controllers);
    for tuned in controllers.iter().filter(|c| c.starts_with("dr-marl")) {
        against_section(&mut md, &results, tuned, config.evaluation.cvar_alpha);
    }
    write_csv(&out.join("seeds.csv"), &results, &controllers)?;
    let path = out.join("seeds.md");
    write_atomic(&path, md.as_bytes())?;
    Ok(path)
}

fn header(md: &mut String, config: &PipelineConfig, results: &[SeedResult], runs: &[SeedRun]) {
    let seeds: Vec<String> = results.iter().map(|r| r.seed.to_string()).collect();
    let _ = writeln!(
        md,
        "# The pipeline over {} training seed{}\n\n\
         One configuration, run once per training seed (`run.seed` = {}; every other field the same, \
         checked), each into `seed-<s>/` with its own `report.md`. The evaluation's seeds are the same \
         in every run (from {}), so within a seed every comparison is paired. J_worst = max over groups \
         of the group's mean queue, J_avg = mean over groups; lower is better.\n",
        results.len(),
        if results.len() == 1 { "" } else { "s" },
        seeds.join(", "),
        config.evaluation.seed,
    );
    let _ = writeln!(md, "| seed | training stages' wall (s) | invocations that finished (wall s) |\n|---:|---:|---|");
    let mut total = 0.0;
    for r in results {
        let mine: Vec<String> = runs
            .iter()
            .filter(|x| x.seed == r.seed)
            .map(|x| format!("{:.0}{}", x.wall_s, if x.resumed { " (resumed)" } else { "" }))
            .collect();
        total += runs.iter().filter(|x| x.seed == r.seed).map(|x| x.wall_s).sum::<f64>();
        let shown = if mine.is_empty() { "not recorded".to_owned() } else { mine.join(", ") };
        let _ = writeln!(md, "| {} | {:.0} | {shown} |", r.seed, r.stage_wall_s);
    }
    let _ = writeln!(md, "\nRecorded wall time of all invocations: {total:.0} s ({:.1} min).\n", total / 60.0);
}

fn per_seed_tables(md: &mut String, results: &[SeedResult], controllers: &[String]) {
    let seeds: Vec<String> = results.iter().map(|r| format!("seed {}", r.seed)).collect();
    let _ = writeln!(md, "## The ranking of each seed\n");
    for (title, worst) in [("J_worst queue (group) · rank", true), ("J_avg queue · rank", false)] {
        let _ = writeln!(md, "{title}:\n\n| controller | {} |", seeds.join(" | "));
        let _ = writeln!(md, "|---|{}", "---:|".repeat(results.len()));
        for c in controllers {
            let cells: Vec<String> = results
                .iter()
                .map(|r| {
                    let Some((rank, x)) = r.ranked(c) else { return "—".into() };
                    if worst {
                        format!("{:.2} ({}) · {}", x.j_worst, x.worst_group, rank + 1)
                    } else {
                        let mut by_avg: Vec<&Ranked> = r.ranked.iter().collect();
                        by_avg.sort_by(|a, b| a.j_avg.total_cmp(&b.j_avg));
                        let rank = by_avg.iter().position(|y| y.controller == *c).map_or(0, |p| p + 1);
                        format!("{:.2} · {rank}", x.j_avg)
                    }
                })
                .collect();
            let _ = writeln!(md, "| {c} | {} |", cells.join(" | "));
        }
        md.push('\n');
    }
}

fn over_seeds_table(md: &mut String, results: &[SeedResult], controllers: &[String]) {
    let _ = writeln!(
        md,
        "## Over the training seeds\n\n\
         Mean over the {} seeds ± the 95 % interval with the training seed as the unit (Student's t, \
         {} degrees of freedom), and the worst seed's value.\n\n\
         | controller | J_avg queue | J_worst queue | worst seed's J_worst (seed) |\n|---|---:|---:|---:|",
        results.len(),
        results.len().saturating_sub(1),
    );
    for c in controllers {
        let rows: Vec<(u64, &Ranked)> = results.iter().filter_map(|r| r.ranked(c).map(|x| (r.seed, x.1))).collect();
        let avg = mean_ci(&rows.iter().map(|x| x.1.j_avg).collect::<Vec<_>>());
        let worst = mean_ci(&rows.iter().map(|x| x.1.j_worst).collect::<Vec<_>>());
        let Some(max) = rows.iter().max_by(|a, b| a.1.j_worst.total_cmp(&b.1.j_worst)) else { continue };
        let _ = writeln!(
            md,
            "| {c} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.2} ({}) |",
            avg.mean, avg.half_width, worst.mean, worst.half_width, max.1.j_worst, max.0
        );
    }
    md.push('\n');
}

/// `tuned` against MARL and max-pressure on every seed, and the counts over seeds.
fn against_section(md: &mut String, results: &[SeedResult], tuned: &str, alpha: f64) {
    let _ = writeln!(
        md,
        "## {tuned} against marl and max-pressure\n\n\
         Per seed: {tuned} − other, J_worst with its paired bootstrap 95 % interval over the seed's \
         evaluation rollouts (as in the seed's report), J_avg, and on the held-out group {HELD_OUT_GROUP} \
         the mean queue's paired difference against marl (mean ± 95 % t interval over shared evaluation seeds).\n\n\
         | seed | J_worst − marl | J_worst − max-pressure | J_avg − marl | J_avg − max-pressure | group {HELD_OUT_GROUP} − marl |\n\
         |---:|---:|---:|---:|---:|---:|"
    );
    let (mut below_marl, mut below_mp, mut avg_ok, mut held_worse) = (0, 0, 0, 0);
    let mut diffs: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for r in results {
        let (Some((_, t)), Some((_, m)), Some((_, p))) = (r.ranked(tuned), r.ranked("marl"), r.ranked("max-pressure"))
        else {
            continue;
        };
        let boot = |other: &str| {
            let seed = 0x5EED ^ r.seed;
            match worst_case_bootstrap(&r.records[other], &r.records[tuned], Metric::Queue, alpha, seed) {
                Some(w) => format!("[{:+.2}, {:+.2}]", w.j_worst.low, w.j_worst.high),
                None => "no bootstrap".into(),
            }
        };
        let held = match (r.records[tuned].get(&HELD_OUT_GROUP), r.records["marl"].get(&HELD_OUT_GROUP)) {
            (Some(a), Some(b)) => paired_difference(b, a, Metric::Queue),
            _ => None,
        };
        let held_text = match held {
            Some(d) => {
                if d.mean - d.half_width > 0.0 {
                    held_worse += 1;
                }
                format!("{:+.2} ± {:.2}", d.mean, d.half_width)
            }
            None => "—".into(),
        };
        below_marl += usize::from(t.j_worst < m.j_worst);
        below_mp += usize::from(t.j_worst < p.j_worst);
        avg_ok += usize::from(t.j_avg <= m.j_avg && t.j_avg <= p.j_avg);
        diffs.entry("worst-marl").or_default().push(t.j_worst - m.j_worst);
        diffs.entry("worst-mp").or_default().push(t.j_worst - p.j_worst);
        diffs.entry("avg-marl").or_default().push(t.j_avg - m.j_avg);
        diffs.entry("avg-mp").or_default().push(t.j_avg - p.j_avg);
        let _ = writeln!(
            md,
            "| {} | {:+.2} {} | {:+.2} {} | {:+.2} | {:+.2} | {held_text} |",
            r.seed,
            t.j_worst - m.j_worst,
            boot("marl"),
            t.j_worst - p.j_worst,
            boot("max-pressure"),
            t.j_avg - m.j_avg,
            t.j_avg - p.j_avg,
        );
    }
    let over = |key: &str| {
        let d = mean_ci(diffs.get(key).map_or(&[][..], Vec::as_slice));
        format!("{:+.2} ± {:.2}", d.mean, d.half_width)
    };
    let n = results.len();
    let _ = writeln!(
        md,
        "| over seeds | {} | {} | {} | {} | |\n\n\
         Over seeds (mean ± 95 % t interval, the training seed as the unit). {tuned}'s J_worst below marl's on \
         {below_marl} of {n} seeds and below max-pressure's on {below_mp} of {n}; its J_avg at or below both on \
         {avg_ok} of {n}; on group {HELD_OUT_GROUP} worse than marl beyond the paired interval on {held_worse} of {n}.\n",
        over("worst-marl"),
        over("worst-mp"),
        over("avg-marl"),
        over("avg-mp"),
    );
}

fn write_csv(path: &Path, results: &[SeedResult], controllers: &[String]) -> Result<(), PipelineError> {
    let mut csv = String::from("seed,controller,j_avg_queue,j_worst_queue,worst_group,rank_by_j_worst\n");
    for r in results {
        for c in controllers {
            if let Some((rank, x)) = r.ranked(c) {
                let _ = writeln!(csv, "{},{c},{},{},{},{}", r.seed, x.j_avg, x.j_worst, x.worst_group, rank + 1);
            }
        }
    }
    write_atomic(path, csv.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::report::tests::record;

    /// A seed folder with its resolved configuration and, per (controller, group), the queues
    /// of rollouts 0, 1, ….
    fn seed_folder(out: &Path, seed: u64, evaluation_seed: u64, rows: &[(&str, u32, [f64; 2])]) {
        let mut config = PipelineConfig::load(Path::new("../configs/quick.toml")).unwrap();
        config.run.seed = seed;
        config.evaluation.seed = evaluation_seed;
        let dir = seed_dir(out, seed);
        std::fs::create_dir_all(dir.join("evaluation")).unwrap();
        std::fs::write(dir.join("pipeline.toml"), toml::to_string(&config).unwrap()).unwrap();
        for (controller, group, queues) in rows {
            let lines: Vec<String> = queues
                .iter()
                .enumerate()
                .map(|(i, &q)| serde_json::to_string(&record(controller, *group, i as u32, q, 0)).unwrap())
                .collect();
            let file = dir.join("evaluation").join(format!("{controller}-group-{group}.jsonl"));
            std::fs::write(file, lines.join("\n") + "\n").unwrap();
        }
    }

    #[test]
    fn the_report_over_seeds_ranks_each_seed_and_counts_where_dr_marl_wins() {
        let out = tempfile::tempdir().unwrap();
        let mp = [("max-pressure", 0, [10.0, 12.0]), ("max-pressure", 8, [20.0, 22.0])];
        // Seed 1: DR-MARL best (J_worst 19 against marl 31 and max-pressure 21), 12 below marl on group 8.
        let mut one = mp.to_vec();
        one.extend([("marl", 0, [9.0, 11.0]), ("marl", 8, [30.0, 32.0])]);
        one.extend([("dr-marl", 0, [8.0, 10.0]), ("dr-marl", 8, [18.0, 20.0])]);
        seed_folder(out.path(), 1, 1000, &one);
        // Seed 2: DR-MARL worst (26 against 16 and 21), 10 above marl on group 8 on both seeds.
        let mut two = mp.to_vec();
        two.extend([("marl", 0, [9.0, 11.0]), ("marl", 8, [15.0, 17.0])]);
        two.extend([("dr-marl", 0, [8.0, 10.0]), ("dr-marl", 8, [25.0, 27.0])]);
        seed_folder(out.path(), 2, 1000, &two);
        record_run(out.path(), &SeedRun { seed: 1, wall_s: 100.0, resumed: false }).unwrap();
        record_run(out.path(), &SeedRun { seed: 2, wall_s: 50.0, resumed: true }).unwrap();

        assert_eq!(seeds_in(out.path()).unwrap(), vec![1, 2]);
        let md = std::fs::read_to_string(write(out.path(), &[1, 2]).unwrap()).unwrap();
        assert!(md.contains("| dr-marl | 19.00 (8) · 1 | 26.00 (8) · 3 |"), "{md}");
        assert!(md.contains("| marl | 31.00 (8) · 3 | 16.00 (8) · 1 |"), "{md}");
        // J_worst over seeds: dr-marl (19, 26) → 22.5 ± 12.706 · 4.95 / √2.
        assert!(md.contains("| dr-marl | 15.75 ± 22.24 | 22.50 ± 44.47 | 26.00 (2) |"), "{md}");
        assert!(md.contains("| 1 | -12.00 [-12.00, -12.00] | -2.00"), "{md}");
        assert!(md.contains("| -12.00 ± 0.00 |"), "{md}");
        assert!(md.contains("| +10.00 ± 0.00 |"), "{md}");
        assert!(
            md.contains(
                "dr-marl's J_worst below marl's on 1 of 2 seeds and below max-pressure's on 1 of 2; its J_avg at \
                 or below both on 1 of 2; on group 8 worse than marl beyond the paired interval on 1 of 2."
            ),
            "{md}"
        );
        assert!(md.contains("Recorded wall time of all invocations: 150 s"), "{md}");
        assert!(md.contains("| 2 | 0 | 50 (resumed) |"), "{md}");
        let csv = std::fs::read_to_string(out.path().join("seeds.csv")).unwrap();
        assert!(csv.lines().any(|l| l == "2,dr-marl,17.5,26,8,3"), "{csv}");
    }

    #[test]
    fn seed_folders_that_differ_beyond_the_seed_are_refused() {
        let out = tempfile::tempdir().unwrap();
        let rows = [("max-pressure", 0, [10.0, 12.0])];
        seed_folder(out.path(), 1, 1000, &rows);
        seed_folder(out.path(), 2, 2000, &rows);
        let error = write(out.path(), &[1, 2]).unwrap_err().to_string();
        assert!(error.contains("seed-2/pipeline.toml") && error.contains("differs from"), "{error}");
        assert!(error.contains("in more than run.seed"), "{error}");
    }
}
