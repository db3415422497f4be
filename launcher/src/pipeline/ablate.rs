//! `launcher ablate --config FILE --out DIR`: the traffic ablation. Every row is one change
//! against a base pipeline configuration (`configs/quick.toml`), trained on the same shortened
//! budget and seeds: the baseline stage (and its `clone` part when the row clones max-pressure),
//! then the evaluation of the trained policy (and of max-pressure under the row's actor
//! settings, once per distinct settings) on the configured groups. The table (`ablation.md`,
//! `ablation.csv`) and a figure (`fig-ablation.png`) give J_avg and J_worst of queue and speed
//! over the groups, the can-act share at the end of training and the wall time of each row.
//!
//! Resumable like the pipeline: a row's finished stages and evaluation jobs are kept.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use clap::Args;
use plumbing::events::Event;
use serde::Deserialize;

use super::config::PipelineConfig;
use super::{Pipeline, PipelineError, random_token, write_atomic};
use crate::evaluation::{Metric, aggregate};

/// Options of `launcher ablate`.
#[derive(Debug, Args)]
pub struct AblateArgs {
    /// The ablation file (`configs/ablation.toml`).
    #[arg(long)]
    pub config: PathBuf,
    /// The output folder: one folder per row, the table and the figure.
    #[arg(long)]
    pub out: PathBuf,
    /// Only the rows with these names (default: every row).
    #[arg(long, value_delimiter = ',')]
    pub rows: Vec<String>,
    /// Folder holding the `actor` and `scheduler` binaries (default: this binary's folder).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

/// The ablation file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AblationFile {
    /// The pipeline configuration every row starts from, relative to this file.
    base: PathBuf,
    /// Dotted-key overrides of the base for every row (the shortened budget).
    #[serde(default)]
    budget: toml::Table,
    /// The rows, in table order.
    row: Vec<Row>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Row {
    /// Name in the table (and the row's folder).
    name: String,
    /// Dotted-key overrides of this row, after the budget.
    #[serde(default)]
    set: toml::Table,
}

/// One row's figures.
#[derive(Debug, Clone)]
struct RowResult {
    name: String,
    change: String,
    queue: (f64, f64),
    speed: (f64, f64),
    reference_queue: (f64, f64),
    can_act: f64,
    wall_s: f64,
}

impl RowResult {
    /// The numbers of a table row, in column order.
    fn figures(&self) -> [f64; 8] {
        let (q, v, m) = (self.queue, self.speed, self.reference_queue);
        [q.0, q.1, v.0, v.1, m.0, m.1, self.can_act, self.wall_s]
    }
}

/// Runs every row (or `args.rows`) and writes the table; returns the path of `ablation.md`.
pub fn run(args: AblateArgs, stop: &AtomicBool) -> Result<PathBuf, PipelineError> {
    let file_err = |message: String| PipelineError::Config { path: args.config.clone(), message };
    let text = std::fs::read_to_string(&args.config).map_err(|e| PipelineError::io(&args.config, e))?;
    let file: AblationFile = toml::from_str(&text).map_err(|e| file_err(e.to_string()))?;
    let base_path = args.config.parent().unwrap_or(Path::new(".")).join(&file.base);
    let base = PipelineConfig::load(&base_path)?;
    let unknown: Vec<&String> = args.rows.iter().filter(|n| !file.row.iter().any(|r| &r.name == *n)).collect();
    if !unknown.is_empty() {
        return Err(file_err(format!("no row named {unknown:?}")));
    }
    std::fs::create_dir_all(&args.out).map_err(|e| PipelineError::io(&args.out, e))?;
    let bin_dir = super::bin_dir(args.bin_dir.as_deref())?;
    let token = random_token()?;
    let mut results = Vec::new();
    for row in file.row.iter().filter(|r| args.rows.is_empty() || args.rows.contains(&r.name)) {
        let config = row_config(&base, &file.budget, &row.set)
            .map_err(|message| file_err(format!("row `{}`: {message}", row.name)))?;
        let out = args.out.join(slug(&row.name));
        std::fs::create_dir_all(&out).map_err(|e| PipelineError::io(&out, e))?;
        let p = Pipeline { config, out: out.clone(), bin_dir: bin_dir.clone(), token: token.clone() };
        p.check_resolved()?;
        eprintln!("[ablate] row `{}`", row.name);
        let started = std::time::Instant::now();
        let clone = p.config.baseline.init == super::config::BaselineInit::MaxPressure;
        if clone {
            p.stage("clone", stop, |p, stop| p.baseline(true, stop))?;
        }
        p.stage("baseline", stop, |p, stop| p.baseline(false, stop))?;
        let policy = vec![("marl".to_owned(), Some(p.dir("baseline").join("checkpoints")))];
        p.evaluate(&policy, stop)?;
        // Max-pressure once per distinct signal timing, in a folder named after it (the
        // observation, action and reward settings do not change its decisions).
        let reference_dir = args.out.join(format!("reference-{}", slug(&p.config.actor.signal_overrides().join(" "))));
        let reference = Pipeline { out: reference_dir.clone(), ..p.clone() };
        std::fs::create_dir_all(&reference_dir).map_err(|e| PipelineError::io(&reference_dir, e))?;
        reference.evaluate(&[("max-pressure".to_owned(), None)], stop)?;
        eprintln!("[ablate] row `{}` done in {:.0} s", row.name, started.elapsed().as_secs_f64());
        // Training wall time as the stages recorded it (a resumed row keeps its first run's).
        let mut wall_s = 0.0;
        for stage in ["clone", "baseline"] {
            if let Ok(done) = super::read_done(&p.dir(stage)) {
                wall_s += done.wall_s;
            }
        }
        results.push(row_result(row, &out, &reference_dir, wall_s)?);
    }
    write_table(&args.out, &args.config, &results)
}

/// The base with the budget and the row's overrides applied, checked.
fn row_config(base: &PipelineConfig, budget: &toml::Table, set: &toml::Table) -> Result<PipelineConfig, String> {
    let mut table = toml::Table::try_from(base).map_err(|e| e.to_string())?;
    for (key, value) in budget.iter().chain(set) {
        plumbing::overrides::toml_set(&mut table, key, value.clone())?;
    }
    let config: PipelineConfig = table.try_into().map_err(|e: toml::de::Error| e.to_string())?;
    config.validate()?;
    Ok(config)
}

fn slug(name: &str) -> String {
    let s: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect();
    let s = s.split('-').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("-");
    if s.is_empty() { "base".to_owned() } else { s }
}

/// J_avg and J_worst of `metric` for `controller` over the groups it was evaluated on.
fn j(records: &super::report::Records, controller: &str, metric: Metric) -> Result<(f64, f64), PipelineError> {
    let groups = records.get(controller).ok_or_else(|| PipelineError::Report(format!("no records of {controller}")))?;
    let means: Vec<f64> =
        groups.values().map(|rs| rs.iter().map(|r| metric.of(r)).sum::<f64>() / rs.len().max(1) as f64).collect();
    let a = aggregate(&means, metric, 1.0).ok_or_else(|| PipelineError::Report(format!("{controller}: no group")))?;
    Ok((a.j_avg, a.j_worst))
}

fn row_result(row: &Row, out: &Path, reference: &Path, wall_s: f64) -> Result<RowResult, PipelineError> {
    let records = super::report::load_records(&out.join("evaluation"))?;
    let reference = super::report::load_records(&reference.join("evaluation"))?;
    let updates_path = out.join("baseline/updates.jsonl");
    let updates = std::fs::read_to_string(&updates_path).map_err(|e| PipelineError::io(&updates_path, e))?;
    let last = updates.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("");
    let Some(Event::Update(update)) = Event::parse(last) else {
        return Err(PipelineError::Record {
            path: updates_path.clone(),
            line: updates.lines().count(),
            message: "the last line is not an update event".into(),
        });
    };
    let line = &update.stats;
    let change = if row.set.is_empty() {
        "(none)".to_owned()
    } else {
        row.set.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ")
    };
    Ok(RowResult {
        name: row.name.clone(),
        change,
        queue: j(&records, "marl", Metric::Queue)?,
        speed: j(&records, "marl", Metric::Speed)?,
        reference_queue: j(&reference, "max-pressure", Metric::Queue)?,
        can_act: line.samples_can_act as f64 / line.samples.max(1) as f64,
        wall_s,
    })
}

fn write_table(out: &Path, config: &Path, rows: &[RowResult]) -> Result<PathBuf, PipelineError> {
    let mut md = String::from("# Traffic ablation\n\n");
    let _ = writeln!(
        md,
        "Made by `launcher ablate --config {}`. Each row trains the baseline (cloning max-pressure first where \
         the row does) on the shortened budget of the file and evaluates the greedy policy on every group; \
         J_avg = mean over groups of the group's mean over rollouts, J_worst = the worst group (largest queue, \
         lowest speed). Max-pressure is evaluated under the row's own signal timing.\n",
        config.display()
    );
    md.push_str(
        "| row | change | J_avg queue | J_worst queue | J_avg speed (m/s) | J_worst speed (m/s) | max-pressure J_avg / J_worst queue | can act at the end | training wall (s) |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let mut csv = String::from(
        "row,change,j_avg_queue,j_worst_queue,j_avg_speed,j_worst_speed,mp_j_avg_queue,mp_j_worst_queue,can_act,training_wall_s\n",
    );
    for r in rows {
        let [qa, qw, sa, sw, ma, mw, can_act, wall] = r.figures();
        let _ = writeln!(
            md,
            "| {} | {} | {qa:.1} | {qw:.1} | {sa:.2} | {sw:.2} | {ma:.1} / {mw:.1} | {can_act:.3} | {wall:.0} |",
            r.name, r.change
        );
        let numbers: Vec<String> = r.figures().iter().map(f64::to_string).collect();
        let _ = writeln!(csv, "{},\"{}\",{}", r.name, r.change.replace('"', "'"), numbers.join(","));
    }
    md.push_str("\n![fig-ablation.png](fig-ablation.png)\n");
    write_atomic(&out.join("ablation.csv"), csv.as_bytes())?;
    figure(&out.join("fig-ablation.png"), rows)?;
    let path = out.join("ablation.md");
    write_atomic(&path, md.as_bytes())?;
    Ok(path)
}

/// J_avg and J_worst queue per row as grouped bars, max-pressure's J_avg as a mark per row.
fn figure(path: &Path, rows: &[RowResult]) -> Result<(), PipelineError> {
    use plotters::prelude::*;
    super::report::register_font()?;
    let err = |e: &dyn std::fmt::Display| PipelineError::Report(format!("{}: {e}", path.display()));
    let top = rows.iter().flat_map(|r| [r.queue.1, r.reference_queue.1]).fold(1.0, f64::max) * 1.1;
    let root = BitMapBackend::new(path, (1100, 620)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let n = rows.len().max(1) as f64;
    let mut c = ChartBuilder::on(&root)
        .caption(
            "Traffic ablation: queue over groups 0–8 (bars: J_avg, J_worst; dots: max-pressure)",
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(90)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..n, 0.0..top)
        .map_err(|e| err(&e))?;
    let names: BTreeMap<usize, String> = rows.iter().enumerate().map(|(i, r)| (i, r.name.clone())).collect();
    c.configure_mesh()
        .disable_x_mesh()
        .x_labels(rows.len().max(1))
        .x_label_formatter(&|x| names.get(&(x.floor() as usize)).cloned().unwrap_or_default())
        .y_desc("halting vehicles")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    let avg = rows
        .iter()
        .enumerate()
        .map(|(i, r)| Rectangle::new([(i as f64 + 0.15, 0.0), (i as f64 + 0.48, r.queue.0)], BLUE.filled()));
    c.draw_series(avg)
        .map_err(|e| err(&e))?
        .label("J_avg")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], BLUE.filled()));
    let worst = rows
        .iter()
        .enumerate()
        .map(|(i, r)| Rectangle::new([(i as f64 + 0.52, 0.0), (i as f64 + 0.85, r.queue.1)], RED.filled()));
    c.draw_series(worst)
        .map_err(|e| err(&e))?
        .label("J_worst")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], RED.filled()));
    let mp = rows.iter().enumerate().flat_map(|(i, r)| {
        [
            Circle::new((i as f64 + 0.315, r.reference_queue.0), 5, BLACK.filled()),
            Circle::new((i as f64 + 0.685, r.reference_queue.1), 5, BLACK.filled()),
        ]
    });
    c.draw_series(mp)
        .map_err(|e| err(&e))?
        .label("max-pressure")
        .legend(|(x, y)| Circle::new((x + 7, y), 5, BLACK.filled()));
    c.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw().map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_override_the_base_and_bad_keys_are_named() {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
        let base = PipelineConfig::load(&root.join("configs/quick.toml")).unwrap();
        let budget: toml::Table = toml::from_str("\"baseline.updates\" = 30\n").unwrap();
        let set: toml::Table = toml::from_str("\"actor.min_green_s\" = 5\n\"baseline.init\" = \"scratch\"\n").unwrap();
        let c = row_config(&base, &budget, &set).unwrap();
        assert_eq!((c.baseline.updates, c.actor.min_green_s), (30, Some(5)));
        assert_eq!(c.baseline.init, super::super::config::BaselineInit::Scratch);
        assert_eq!(c.dr_marl, base.dr_marl);
        let bad: toml::Table = toml::from_str("\"baseline.updatez\" = 3\n").unwrap();
        assert!(row_config(&base, &budget, &bad).unwrap_err().contains("updatez"));
        let file: AblationFile =
            toml::from_str(&std::fs::read_to_string(root.join("configs/ablation.toml")).unwrap()).unwrap();
        for row in &file.row {
            row_config(&base, &file.budget, &row.set).unwrap_or_else(|e| panic!("row {}: {e}", row.name));
        }
        assert_eq!(slug("min green 5 s"), "min-green-5-s");
    }
}
