//! The report of a pipeline run, written into its output folder:
//! - `report.md`: the run's budget, the paper's Table 1 (queue and speed per group, MARL vs
//!   DR-MARL) and Table 2 (relative change), the worst-case sentence as the paper writes it, and
//!   the same tables with every controller (mean ± 95 % CI over rollouts; J_avg, J_worst, CVaR),
//!   the network's state per controller and group (queue, speed, throughput, teleports, the
//!   insertion backlog and collisions, so that a blocked network cannot pass for a short queue),
//!   and the controllers ranked by J_worst and J_avg of the queue;
//! - `results.csv`: every evaluation rollout;
//! - PNG figures: queue and speed over time per group under each controller (paper Figs 2–5),
//!   the worst groups of MARL and DR-MARL with min–max bands over rollouts (Figs 6–7), the
//!   CB-WCE's mean mixture weights over its training, and the training curves.
//!
//! The report only reads files (`evaluation/*.jsonl`, `*/updates.jsonl`, the estimator's
//! `training.jsonl`), so it can be rebuilt from a finished run at any time.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plumbing::events::{Event, TrainingRow};

use crate::evaluation::{
    BOOTSTRAP_RESAMPLES, BootstrapCi, MeanCi, Metric, RolloutRecord, aggregate, mean_ci, paired_difference,
    paired_diffs, relative_change, rollouts_to_resolve, sample_sd, worst_case_bootstrap,
};

use super::config::PipelineConfig;
use super::{PipelineError, StageDone, write_atomic};

/// The paper's simulated budget: 3000 × 10 × 900 s + 50 × 8 × 9600 s + 400 × 2 × 9600 s.
pub const PAPER_SIMULATED_S: u64 = 3000 * 10 * 900 + 50 * 8 * 9600 + 400 * 2 * 9600;

/// Files a report consists of, relative to the output folder (a test checks each exists).
pub const FIGURES: [&str; 6] = [
    "fig-worst-queue.png",
    "fig-worst-speed.png",
    "fig-estimator-weights.png",
    "fig-estimator-objective.png",
    "fig-training.png",
    "fig-queue-marl.png",
];

/// Evaluation records by controller, then group.
pub(crate) type Records = BTreeMap<String, BTreeMap<u32, Vec<RolloutRecord>>>;

/// Writes `report.md`, `results.csv` and the figures; returns the report's path.
pub fn write(out: &Path, config: &PipelineConfig, stages: &[StageDone]) -> Result<PathBuf, PipelineError> {
    register_font()?;
    let records = load_records(&out.join("evaluation"))?;
    write_csv(&out.join("results.csv"), &records)?;
    let mut md = String::new();
    header(&mut md, config, stages);
    let order = controller_order(&records);
    tensorboard_scalars(&out.join("tensorboard").join("evaluation"), &records, &order, config.evaluation.cvar_alpha)?;
    paper_tables(&mut md, &records, config.evaluation.cvar_alpha);
    paired_section(&mut md, &records, config.evaluation.cvar_alpha);
    for metric in Metric::ALL {
        full_table(&mut md, &records, &order, metric, config.evaluation.cvar_alpha);
    }
    state_table(&mut md, &records, &order);
    ranking_section(&mut md, &records, &order);
    selection_section(&mut md, out)?;
    let estimator = estimator_log(out)?;
    estimator_section(&mut md, &estimator);
    let mut figures = Vec::new();
    // The trips' worst group is the snapshots' (the pipeline took them there), else the learned
    // controllers'.
    let snapshots = config.evaluation.snapshots.as_ref().map(|s| (s.at_s, s.controllers.as_slice()));
    let shown: Vec<&str> = snapshots.map_or(&[][..], |s| s.1).iter().map(String::as_str).collect();
    let learned: Vec<&str> =
        order.iter().map(String::as_str).filter(|c| !super::config::CLASSICAL.contains(c)).collect();
    if let Some(worst) = worst_group_of(&records, &shown).or_else(|| worst_group_of(&records, &learned)) {
        figures.extend(super::trips::section(&mut md, out, &records, &order, worst, snapshots)?);
    }
    for name in &order {
        for metric in [Metric::Queue, Metric::Speed] {
            let file = format!("fig-{}-{name}.png", metric.key());
            group_figure(&out.join(&file), &records[name], name, metric)?;
            figures.push(file);
        }
    }
    for metric in [Metric::Queue, Metric::Speed] {
        let file = format!("fig-worst-{}.png", metric.key());
        worst_figure(&out.join(&file), &records, metric)?;
        figures.push(file);
    }
    weights_figure(&out.join("fig-estimator-weights.png"), &estimator)?;
    figures.push("fig-estimator-weights.png".into());
    objective_figure(&out.join("fig-estimator-objective.png"), &estimator)?;
    figures.push("fig-estimator-objective.png".into());
    training_figure(&out.join("fig-training.png"), out)?;
    figures.push("fig-training.png".into());
    let _ = writeln!(md, "## Figures\n");
    for f in &figures {
        let _ = writeln!(md, "![{f}]({f})\n");
    }
    let path = out.join("report.md");
    write_atomic(&path, md.as_bytes())?;
    Ok(path)
}

/// One TensorBoard run per controller, `dir/<controller>`, so that TensorBoard's run comparison
/// lines them up: per group (step = the group) its mean queue and speed over rollouts, and at
/// step 0 J_avg, J_worst and CVaR of both. A report written again adds nothing already there.
fn tensorboard_scalars(dir: &Path, records: &Records, order: &[String], alpha: f64) -> Result<(), PipelineError> {
    let groups = groups_of(records);
    for name in order {
        let mut writer = plumbing::tensorboard::EventWriter::open(&dir.join(name))
            .map_err(|e| PipelineError::Report(format!("TensorBoard scalars of {name}: {e}")))?;
        let mut write = |step: i64, values: &[(&str, f64)]| {
            writer
                .scalars(step, values)
                .map_err(|e| PipelineError::Report(format!("TensorBoard scalars of {name}: {e}")))
        };
        let mut summary: Vec<(String, f64)> = Vec::new();
        for metric in [Metric::Queue, Metric::Speed] {
            let means = group_means(records, name, &groups, metric);
            let tag = format!("eval/{}_group_mean", metric.key());
            for &(g, mean) in &means {
                write(i64::from(g), &[(tag.as_str(), mean)])?;
            }
            let values: Vec<f64> = means.iter().map(|m| m.1).collect();
            if let Some(a) = aggregate(&values, metric, alpha) {
                summary.push((format!("eval/j_avg_{}", metric.key()), a.j_avg));
                summary.push((format!("eval/j_worst_{}", metric.key()), a.j_worst));
                summary.push((format!("eval/cvar_{}", metric.key()), a.cvar));
            }
        }
        let summary: Vec<(&str, f64)> = summary.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        write(0, &summary)?;
    }
    Ok(())
}

/// The file name of `label`'s sumo-gui snapshot of `group` at `at_s` (under
/// `evaluation/snapshots/`).
pub fn snapshot_file(label: &str, group: u32, at_s: u64) -> String {
    format!("{label}-group-{group}-t{at_s}.png")
}

/// The group whose mean queue, averaged over `controllers` (those evaluated), is largest: where
/// they struggle most. None when none of them was evaluated.
pub fn worst_group_of(records: &Records, controllers: &[&str]) -> Option<u32> {
    let present: Vec<&BTreeMap<u32, Vec<RolloutRecord>>> = controllers.iter().filter_map(|c| records.get(*c)).collect();
    let groups = groups_of(records);
    groups
        .iter()
        .filter_map(|&g| {
            let means: Vec<f64> = present
                .iter()
                .filter_map(|by_group| by_group.get(&g))
                .filter(|r| !r.is_empty())
                .map(|r| group_mean(r, |x| x.mean_queue))
                .collect();
            (!means.is_empty()).then(|| (g, means.iter().sum::<f64>() / means.len() as f64))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(g, _)| g)
}

pub(crate) fn register_font() -> Result<(), PipelineError> {
    static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| PipelineError::Report("the bundled DejaVu Sans font does not load".into()))
}

pub(crate) fn load_records(dir: &Path) -> Result<Records, PipelineError> {
    let mut records = Records::new();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| PipelineError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    paths.sort();
    for path in paths {
        let text = std::fs::read_to_string(&path).map_err(|e| PipelineError::io(&path, e))?;
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let r: RolloutRecord = serde_json::from_str(line).map_err(|e| PipelineError::Record {
                path: path.clone(),
                line: i + 1,
                message: e.to_string(),
            })?;
            records.entry(r.controller.clone()).or_default().entry(r.group).or_default().push(r);
        }
    }
    if records.is_empty() {
        return Err(PipelineError::Report(format!("no evaluation records in {}", dir.display())));
    }
    Ok(records)
}

/// Classical controllers first (in the configured order they appear in), then the learned ones.
pub(crate) fn controller_order(records: &Records) -> Vec<String> {
    let rank = |name: &str| match name {
        "fixed-time" => 0,
        "webster" => 1,
        "max-pressure" => 2,
        "mp-clone" => 3,
        "marl" => 4,
        "dr-marl-tuned" => 5,
        "dr-marl-last" => 6,
        "dr-marl" => 7,
        "dr-marl-cotrain" => 8,
        _ => 9,
    };
    let mut names: Vec<String> = records.keys().cloned().collect();
    names.sort_by_key(|n| (rank(n), n.clone()));
    names
}

fn write_csv(path: &Path, records: &Records) -> Result<(), PipelineError> {
    let mut csv = String::from(
        "controller,group,rollout,seed,seconds,policy_version,mean_queue,mean_speed,mean_travel_time_s,total_waiting_s,throughput,inserted,teleports,backlog,mean_backlog,collisions,junction_collisions_checked\n",
    );
    for r in records.values().flat_map(|g| g.values()).flatten() {
        let version = r.policy_version.map(|v| v.to_string()).unwrap_or_default();
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{version},{},{},{},{},{},{},{},{},{},{},{}",
            r.controller,
            r.group,
            r.rollout,
            r.seed,
            r.seconds,
            r.mean_queue,
            r.mean_speed,
            r.mean_travel_time_s,
            r.total_waiting_s,
            r.throughput,
            r.inserted,
            r.teleports,
            r.backlog,
            r.mean_backlog,
            r.collisions,
            r.junction_collisions_checked
        );
    }
    write_atomic(path, csv.as_bytes())
}

fn header(md: &mut String, config: &PipelineConfig, stages: &[StageDone]) {
    let e = &config.evaluation;
    let _ = writeln!(md, "# DR-MARL pipeline report\n");
    let _ = writeln!(
        md,
        "Evaluation: {} rollouts of {} s per controller and group, demand fixed to the group, learned policies \
         acting greedily; rollout r uses seed {} + r under every controller. Means over rollouts with 95 % \
         confidence half-widths (Student's t). Queue = halting vehicles (v < 0.1 m/s) in the network, averaged \
         over the horizon; speed = mean speed of the vehicles in the network (m/s), averaged over the horizon.\n",
        e.rollouts, e.seconds, e.seed
    );
    if !e.rollouts_of_group.is_empty() {
        let groups: Vec<String> = e.rollouts_of_group.iter().map(|(g, n)| format!("group {g} {n}")).collect();
        let _ = writeln!(md, "Rollouts per controller where the group differs: {}.\n", groups.join(", "));
    }
    if !e.rollouts_of.is_empty() {
        let others: Vec<String> = e.rollouts_of.iter().map(|(c, n)| format!("{c} {n}")).collect();
        let _ = writeln!(md, "Rollouts per group where they differ: {}.\n", others.join(", "));
    }
    signal_timing(md, config);
    let _ = writeln!(
        md,
        "## Budget\n\n| stage | wall (s) | simulated (s) | version reached | warm-up share of each episode |\n|---|---:|---:|---:|---:|"
    );
    let mut simulated = 0;
    for s in stages {
        simulated += s.simulated_s;
        // Warm-up seconds are simulated but never trained on (nor estimated from).
        let (warmup, horizon) = match s.stage.as_str() {
            "clone" | "baseline" => (config.baseline.warmup_s, config.baseline.horizon_s),
            "estimator" => (config.run.warmup_s, config.estimator.horizon_s),
            _ => (config.run.warmup_s, config.dr_marl.horizon_s),
        };
        let share = 100.0 * warmup as f64 / (warmup + horizon).max(1) as f64;
        let _ = writeln!(md, "| {} | {:.0} | {} | {} | {share:.1} % |", s.stage, s.wall_s, s.simulated_s, s.version);
    }
    let _ = writeln!(
        md,
        "\nTraining used {simulated} simulated seconds, {:.2} % of the paper's {PAPER_SIMULATED_S} \
         (3000 × 10 × 900 s + 50 × 8 × 9600 s + 400 × 2 × 9600 s). Resolved configuration: `pipeline.toml`; \
         checkpoints under `*/checkpoints/`.\n",
        100.0 * simulated as f64 / PAPER_SIMULATED_S as f64
    );
}

/// The one signal timing every controller ran under (the actor file with the `[actor]`
/// settings applied) and the policy's encodings.
fn signal_timing(md: &mut String, config: &PipelineConfig) {
    let file = &config.run.actor_config;
    let table: Option<toml::Table> = std::fs::read_to_string(file).ok().and_then(|t| toml::from_str(&t).ok());
    let signal = table.as_ref().and_then(|t| t.get("signal")).and_then(|s| s.as_table());
    let value = |key: &str| signal.and_then(|s| s.get(key)).and_then(|v| v.as_integer());
    let min_green = config.actor.min_green_s.map(i64::from).or_else(|| value("min_green_s"));
    let show = |v: Option<i64>| v.map_or_else(|| "the actor's default".to_owned(), |v| format!("{v} s"));
    let _ = writeln!(
        md,
        "Signal timing, the same for every controller (fixed-time, Webster, max-pressure and the learned \
         policies): minimum green {}, yellow {}, all-red {} (`{}` with the `[actor]` settings). Policy \
         actions: {}; own phase: {}; pressure features: {}. Baseline start: {}.\n",
        show(min_green),
        show(value("yellow_s")),
        show(value("all_red_s")),
        file.display(),
        config.actor.actions.as_deref().unwrap_or("phases"),
        config.actor.phase_encoding.as_deref().unwrap_or("ordinal"),
        if config.actor.pressure_features == Some(true) { "yes" } else { "no" },
        match config.baseline.init {
            super::config::BaselineInit::Scratch => "from scratch".to_owned(),
            super::config::BaselineInit::MaxPressure => format!(
                "cloned from max-pressure ({} demonstration updates, then a cloning weight of {} decaying to 0 over {} updates)",
                config.baseline.demonstration_updates, config.baseline.bc_coef, config.baseline.bc_decay_updates
            ),
        },
    );
    let set = config.actor.set_overrides();
    if !set.is_empty() {
        let _ = writeln!(md, "Other actor settings (`[actor.set]`): {}.\n", set.join(", "));
    }
    let estimator = &config.estimator.settings;
    let settings = if estimator.is_empty() {
        "the paper's (REINFORCE, running-mean baseline, waiting-time reward)".to_owned()
    } else {
        estimator.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ")
    };
    let _ = writeln!(
        md,
        "Estimator settings (`[estimator.settings]`): {settings}. DR-MARL windows given the even demand \
         (`dr_marl.even_share`): {:.0} %. Anchor to the baseline, the weight of KL(π_baseline ‖ π) in the \
         fine-tuning loss (`dr_marl.anchor_coef`): {}.\n",
        100.0 * config.dr_marl.even_share,
        config.dr_marl.anchor_coef
    );
    if config.dr_marl.held_share > 0.0 {
        let _ = writeln!(
            md,
            "DR-MARL episodes held on one training group for every window (`dr_marl.held_share`): {:.0} %, \
             the group drawn by how hard its held windows were so far (softmax temperature {}).\n",
            100.0 * config.dr_marl.held_share,
            config.dr_marl.held_temperature.unwrap_or(0.1)
        );
    }
    if let Some(sel) = &config.dr_marl.selection {
        let _ = writeln!(
            md,
            "DR-MARL as evaluated (`dr_marl.selection`): the candidate with the lowest J_worst queue on the held-in \
             groups over {} validation rollouts each (seeds from {}), among {} (the blend: θ_MARL + {} · \
             (θ_fine-tuned − θ_MARL)); the last checkpoint runs as `dr-marl-tuned` (see the section on the \
             selection). The rule was set before the evaluation, never from group 8.\n",
            sel.rollouts,
            sel.seed,
            sel.candidates.described(),
            config.dr_marl.blend
        );
    } else if config.dr_marl.blend < 1.0 {
        let _ = writeln!(
            md,
            "DR-MARL as evaluated (`dr_marl.blend`): the weights θ_MARL + {b} · (θ_fine-tuned − θ_MARL), \
             blended back toward the baseline they were fine-tuned from (WiSE-FT); the fine-tuned weights as they \
             are run as `dr-marl-tuned`. The weight was set before the evaluation, never from group 8.\n",
            b = config.dr_marl.blend
        );
    }
    if config.dr_marl.average_last > 1 && config.dr_marl.selection.is_none() {
        let _ = writeln!(
            md,
            "θ_fine-tuned (`dr_marl.average_last`): the parameter mean of the fine-tuning's last {n} checkpoints, \
             one every {every} updates (tail averaging); `dr-marl-last` is the same blend of the last checkpoint \
             alone, the rule before.\n",
            n = config.dr_marl.average_last,
            every = config.learner.service.checkpoint_every
        );
    }
}

fn stats(records: &Records, controller: &str, group: u32, metric: Metric) -> Option<MeanCi> {
    let rollouts = records.get(controller)?.get(&group)?;
    Some(mean_ci(&rollouts.iter().map(|r| metric.of(r)).collect::<Vec<_>>()))
}

fn groups_of(records: &Records) -> Vec<u32> {
    let mut groups: Vec<u32> = records.values().flat_map(|g| g.keys().copied()).collect();
    groups.sort_unstable();
    groups.dedup();
    groups
}

fn fmt_ci(ci: Option<MeanCi>) -> String {
    match ci {
        Some(c) if c.n > 1 => format!("{:.2} ± {:.2}", c.mean, c.half_width),
        Some(c) => format!("{:.2}", c.mean),
        None => "–".into(),
    }
}

/// Per-group means of a controller over `groups` (groups it lacks are skipped).
fn group_means(records: &Records, controller: &str, groups: &[u32], metric: Metric) -> Vec<(u32, f64)> {
    groups.iter().filter_map(|&g| stats(records, controller, g, metric).map(|s| (g, s.mean))).collect()
}

fn paper_tables(md: &mut String, records: &Records, alpha: f64) {
    let groups = groups_of(records);
    let (a, b) = ("marl", "dr-marl");
    if !records.contains_key(a) || !records.contains_key(b) {
        let _ = writeln!(md, "(MARL or DR-MARL was not evaluated: no paper tables.)\n");
        return;
    }
    let _ = writeln!(
        md,
        "## Table 1 — MARL vs DR-MARL per group (horizon- and rollout-averaged)\n\n\
         | Group | MARL queue | DR-MARL queue | MARL speed (m/s) | DR-MARL speed (m/s) |\n|---|---:|---:|---:|---:|"
    );
    for &g in &groups {
        let _ = writeln!(
            md,
            "| {g} | {} | {} | {} | {} |",
            fmt_ci(stats(records, a, g, Metric::Queue)),
            fmt_ci(stats(records, b, g, Metric::Queue)),
            fmt_ci(stats(records, a, g, Metric::Speed)),
            fmt_ci(stats(records, b, g, Metric::Speed)),
        );
    }
    let _ =
        writeln!(md, "\n## Table 2 — relative change of DR-MARL vs MARL\n\n| Group | queue | speed |\n|---|---:|---:|");
    for &g in &groups {
        let change = |m| match (stats(records, a, g, m), stats(records, b, g, m)) {
            (Some(x), Some(y)) => format!("{:+.1} %", relative_change(x.mean, y.mean)),
            _ => "–".into(),
        };
        let _ = writeln!(md, "| {g} | {} | {} |", change(Metric::Queue), change(Metric::Speed));
    }
    let _ = writeln!(md, "\n{}\n", worst_case_sentence(records, &groups, alpha));
}

/// The paper's worst-case comparison (Section 5.1), from this run's numbers.
pub fn worst_case_sentence(records: &Records, groups: &[u32], alpha: f64) -> String {
    let worst = |controller: &str, metric: Metric| {
        let means = group_means(records, controller, groups, metric);
        let values: Vec<f64> = means.iter().map(|m| m.1).collect();
        aggregate(&values, metric, alpha).map(|a| (means[a.worst].0, a.j_worst))
    };
    let (Some((mq_g, mq)), Some((dq_g, dq)), Some((ms_g, ms)), Some((ds_g, ds))) = (
        worst("marl", Metric::Queue),
        worst("dr-marl", Metric::Queue),
        worst("marl", Metric::Speed),
        worst("dr-marl", Metric::Speed),
    ) else {
        return String::new();
    };
    let q = relative_change(mq, dq);
    let s = relative_change(ms, ds);
    let verb = |x: f64, down: &str, up: &str| {
        if x <= 0.0 { format!("{down} by about {:.1} %", -x) } else { format!("{up} by about {x:.1} %") }
    };
    format!(
        "**Worst case.** Under the baseline MARL controller, group {mq_g} is the worst-performing group in terms of \
         average queue length ({mq:.2}) and group {ms_g} the worst for average speed ({ms:.2} m/s), whereas group \
         {dq_g} is the worst for queue ({dq:.2}) and group {ds_g} for speed ({ds:.2} m/s) under DR-MARL. Comparing \
         these worst cases, the DR-MARL controller {} (baseline group {mq_g} vs. DR-MARL group {dq_g}) and {} \
         (baseline group {ms_g} vs. DR-MARL group {ds_g}). The paper reports −51.2 % queue and +38.4 % speed.",
        verb(q, "reduces the worst observed average queue length", "increases the worst observed average queue length"),
        verb(s, "decreases the worst observed average speed", "increases the worst observed average speed"),
    )
}

/// The pairs compared seed by seed: (a, b) for the difference b − a.
const PAIRS: [(&str, &str); 7] = [
    ("marl", "dr-marl"),
    ("max-pressure", "dr-marl"),
    ("max-pressure", "marl"),
    ("marl", "dr-marl-tuned"),
    ("dr-marl-tuned", "dr-marl"),
    ("dr-marl-last", "dr-marl"),
    ("marl", "dr-marl-cotrain"),
];

/// The relative worst-case difference the evaluation should resolve (issue 15: 15 %).
const RESOLVE: f64 = 0.15;

fn fmt_boot(b: &BootstrapCi) -> String {
    format!(
        "{:+.2} [{:+.2}, {:+.2}]{}",
        b.point,
        b.low,
        b.high,
        if b.separates() { " (separates from 0)" } else { " (does not separate from 0)" }
    )
}

/// Per-group paired differences (same seeds) for each pair of [`PAIRS`] that was evaluated, and
/// the bootstrap intervals of the J_worst and CVaR differences.
fn paired_section(md: &mut String, records: &Records, alpha: f64) {
    let pairs: Vec<(&str, &str)> =
        PAIRS.iter().copied().filter(|(a, b)| records.contains_key(*a) && records.contains_key(*b)).collect();
    if pairs.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "## Paired differences over the same seeds\n\n\
         Rollout r of every controller runs the same seed, so each difference below is taken seed by seed \
         (b − a, then averaged; 95 % Student-t intervals over the seeds both ran). **Bold** marks a queue difference \
         whose interval excludes 0. J_worst and CVaR_{alpha} differences carry 95 % intervals from a paired, \
         stratified bootstrap ({BOOTSTRAP_RESAMPLES} resamples of the seeds within each group, both controllers \
         keeping the drawn seeds). With few seeds per group (under about 10) the percentile bootstrap is too \
         narrow, most of all when one seed gridlocks and the others do not: read it beside the t-interval of the \
         worst group in the table, and trust a difference when both exclude 0.\n"
    );
    let groups = groups_of(records);
    for (a, b) in pairs {
        let _ = writeln!(md, "### {b} − {a}\n\n| Group | queue (veh) | speed (m/s) | seeds |\n|---|---:|---:|---:|");
        for &g in &groups {
            let (Some(ra), Some(rb)) = (records[a].get(&g), records[b].get(&g)) else { continue };
            let (q, v) = (paired_difference(ra, rb, Metric::Queue), paired_difference(ra, rb, Metric::Speed));
            let cell = |d: Option<MeanCi>, bold: bool| match d {
                Some(d) if bold && d.n > 1 && (d.mean - d.half_width > 0.0 || d.mean + d.half_width < 0.0) => {
                    format!("**{:+.2} ± {:.2}**", d.mean, d.half_width)
                }
                Some(d) if d.n > 1 => format!("{:+.2} ± {:.2}", d.mean, d.half_width),
                Some(d) => format!("{:+.2}", d.mean),
                None => "–".into(),
            };
            let n = q.map_or(0, |d| d.n);
            let _ = writeln!(md, "| {g} | {} | {} | {n} |", cell(q, true), cell(v, false));
        }
        let _ = writeln!(md);
        for (metric, name) in [(Metric::Queue, "queue"), (Metric::Speed, "speed")] {
            match worst_case_bootstrap(&records[a], &records[b], metric, alpha, 0x5eed) {
                Some(w) => {
                    let (worst, cvar) = (fmt_boot(&w.j_worst), fmt_boot(&w.cvar));
                    let _ = writeln!(md, "- J_worst {name}: {worst}; CVaR_{alpha} {name}: {cvar}.");
                }
                None => {
                    let _ = writeln!(md, "- J_worst {name}: no bootstrap (a group has fewer than 2 shared seeds).");
                }
            }
        }
        let _ = writeln!(md);
    }
    let _ = writeln!(md, "{}\n", resolution_sentence(records, &groups));
}

/// How many rollouts per group resolve a [`RESOLVE`] difference on MARL's worst group, from the
/// measured spread of the DR-MARL − MARL differences there.
fn resolution_sentence(records: &Records, groups: &[u32]) -> String {
    let (Some(ma), Some(mb)) = (records.get("marl"), records.get("dr-marl")) else { return String::new() };
    let means = group_means(records, "marl", groups, Metric::Queue);
    let values: Vec<f64> = means.iter().map(|m| m.1).collect();
    let Some(worst) = aggregate(&values, Metric::Queue, 1.0) else { return String::new() };
    let (g, base) = means[worst.worst];
    let (Some(ra), Some(rb)) = (ma.get(&g), mb.get(&g)) else { return String::new() };
    let diffs = paired_diffs(ra, rb, Metric::Queue);
    let sd = sample_sd(&diffs);
    let seeds = diffs.len();
    match rollouts_to_resolve(sd, base, RESOLVE) {
        Some(n) => format!(
            "**Rollouts needed.** On MARL's worst group ({g}, mean queue {base:.2}) the DR-MARL − MARL differences \
             have a standard deviation of {sd:.2} over {seeds} seeds; a {:.0} % difference ({:.2} vehicles) is \
             resolved by a 95 % paired interval from {n} rollouts per group on.",
            100.0 * RESOLVE,
            RESOLVE * base
        ),
        None => format!(
            "**Rollouts needed.** On MARL's worst group ({g}) the paired differences have no measurable spread \
             ({seeds} seeds)."
        ),
    }
}

fn full_table(md: &mut String, records: &Records, order: &[String], metric: Metric, alpha: f64) {
    let groups = groups_of(records);
    let _ = writeln!(md, "## All controllers — {}\n", metric.name());
    let _ = writeln!(md, "| Group | {} |", order.join(" | "));
    let _ = writeln!(md, "|---|{}", "---:|".repeat(order.len()));
    for &g in &groups {
        let cells: Vec<String> = order.iter().map(|c| fmt_ci(stats(records, c, g, metric))).collect();
        let _ = writeln!(md, "| {g} | {} |", cells.join(" | "));
    }
    let aggregates: Vec<_> = order
        .iter()
        .map(|c| {
            let means = group_means(records, c, &groups, metric);
            let values: Vec<f64> = means.iter().map(|m| m.1).collect();
            aggregate(&values, metric, alpha).map(|a| (a, means[a.worst].0))
        })
        .collect();
    let row = |label: &str, f: &dyn Fn(&(crate::evaluation::GroupAggregate, u32)) -> String| {
        let cells: Vec<String> = aggregates.iter().map(|a| a.as_ref().map(f).unwrap_or_else(|| "–".into())).collect();
        format!("| {label} | {} |", cells.join(" | "))
    };
    let _ = writeln!(md, "{}", row("J_avg", &|a| format!("{:.2}", a.0.j_avg)));
    let _ = writeln!(md, "{}", row("J_worst (group)", &|a| format!("{:.2} ({})", a.0.j_worst, a.1)));
    let _ = writeln!(md, "{}\n", row(&format!("CVaR {alpha}"), &|a| format!("{:.2}", a.0.cvar)));
}

/// Mean over a group's rollouts of `f`.
fn group_mean(rollouts: &[RolloutRecord], f: impl Fn(&RolloutRecord) -> f64) -> f64 {
    rollouts.iter().map(f).sum::<f64>() / rollouts.len().max(1) as f64
}

/// Per controller and group: queue, speed, throughput, teleports, backlog and collisions, each
/// a mean over rollouts.
fn state_table(md: &mut String, records: &Records, order: &[String]) {
    let _ = writeln!(
        md,
        "## Network state per controller and group\n\n\
         Means over rollouts. Backlog = vehicles the demand generated that SUMO could not insert yet (no room \
         at their entry): at the end of the horizon, and averaged over it. A blocked network keeps its queue \
         short by keeping vehicles out, so read the queue together with the backlog. Collisions = collisions \
         SUMO registered, at junctions too where marked `j` (evaluation runs `--collision.check-junctions`); \
         SUMO's default reaction to a collision teleports its vehicles.\n\n\
         | Controller | Group | queue | speed (m/s) | throughput | teleports | backlog (end) | backlog (mean) \
         | collisions |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for name in order {
        for (g, rollouts) in &records[name] {
            let m = |f: &dyn Fn(&RolloutRecord) -> f64| group_mean(rollouts, f);
            let junctions = if rollouts.iter().all(|r| r.junction_collisions_checked) { " j" } else { "" };
            let _ = writeln!(
                md,
                "| {name} | {g} | {:.2} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1}{junctions} |",
                m(&|r| r.mean_queue),
                m(&|r| r.mean_speed),
                m(&|r| r.throughput as f64),
                m(&|r| r.teleports as f64),
                m(&|r| r.backlog as f64),
                m(&|r| r.mean_backlog),
                m(&|r| r.collisions as f64),
            );
        }
    }
    let _ = writeln!(md);
}

/// The classical controllers; every other label is a learned policy.
const CLASSICAL: [&str; 3] = ["fixed-time", "webster", "max-pressure"];

/// One controller's place in the queue ranking.
#[derive(Debug, Clone, PartialEq)]
pub struct Ranked {
    pub controller: String,
    /// Max over groups of the group's mean queue, and that group.
    pub j_worst: f64,
    pub worst_group: u32,
    /// Mean over groups of the group's mean queue.
    pub j_avg: f64,
    /// The largest group mean of the end-of-horizon insertion backlog, and that group.
    pub worst_backlog: f64,
    pub worst_backlog_group: u32,
    pub learned: bool,
}

/// The controllers evaluated on every group, ranked by J_worst of the queue (ties by J_avg);
/// the second list holds the controllers that lack a group (not ranked: their J would cover
/// other groups).
pub fn rank_by_queue(records: &Records, order: &[String]) -> (Vec<Ranked>, Vec<String>) {
    let groups = groups_of(records);
    let (mut ranked, mut partial) = (Vec::new(), Vec::new());
    for name in order {
        let Some(by_group) = records.get(name) else { continue };
        if groups.iter().any(|g| !by_group.contains_key(g)) || groups.is_empty() {
            partial.push(name.clone());
            continue;
        }
        let means = group_means(records, name, &groups, Metric::Queue);
        let values: Vec<f64> = means.iter().map(|m| m.1).collect();
        let Some(a) = aggregate(&values, Metric::Queue, 1.0) else { continue };
        let (worst_backlog_group, worst_backlog) = by_group
            .iter()
            .map(|(&g, rollouts)| (g, group_mean(rollouts, |r| r.backlog as f64)))
            .fold((groups[0], f64::NEG_INFINITY), |best, x| if x.1 > best.1 { x } else { best });
        ranked.push(Ranked {
            controller: name.clone(),
            j_worst: a.j_worst,
            worst_group: means[a.worst].0,
            j_avg: a.j_avg,
            worst_backlog,
            worst_backlog_group,
            learned: !CLASSICAL.contains(&name.as_str()),
        });
    }
    ranked.sort_by(|a, b| a.j_worst.total_cmp(&b.j_worst).then(a.j_avg.total_cmp(&b.j_avg)));
    (ranked, partial)
}

/// The sentence naming the best controller by J_worst (and by J_avg when another), and the best
/// classical controller beside the best learned one; empty without a ranked controller.
pub fn ranking_sentence(ranked: &[Ranked]) -> String {
    let Some(best) = ranked.first() else { return String::new() };
    let by_avg = ranked.iter().min_by(|a, b| a.j_avg.total_cmp(&b.j_avg)).unwrap_or(best);
    let describe = |r: &Ranked| {
        format!(
            "{} (J_worst {:.2} in group {}, J_avg {:.2}; backlog up to {:.1} vehicles, group {})",
            r.controller, r.j_worst, r.worst_group, r.j_avg, r.worst_backlog, r.worst_backlog_group
        )
    };
    let mut s = format!("**Ranking.** By the worst group's queue (J_worst) the best controller is {}", describe(best));
    if by_avg.controller != best.controller {
        let _ = write!(s, "; by the mean over groups (J_avg) it is {} ({:.2})", by_avg.controller, by_avg.j_avg);
    } else {
        s.push_str(", also the best by the mean over groups (J_avg)");
    }
    s.push('.');
    let classical = ranked.iter().find(|r| !r.learned);
    let learned = ranked.iter().find(|r| r.learned);
    match (classical, learned) {
        (Some(c), Some(l)) => {
            let _ = write!(
                s,
                " The best classical controller is {}; the best learned one is {} ({:+.1} % J_worst against it).",
                describe(c),
                describe(l),
                relative_change(c.j_worst, l.j_worst)
            );
        }
        (Some(c), None) => {
            let _ = write!(s, " The best classical controller is {}; no learned controller was ranked.", describe(c));
        }
        (None, Some(l)) => {
            let _ = write!(s, " The best learned controller is {}; no classical controller was ranked.", describe(l));
        }
        (None, None) => {}
    }
    s
}

fn ranking_section(md: &mut String, records: &Records, order: &[String]) {
    let (ranked, partial) = rank_by_queue(records, order);
    let _ = writeln!(
        md,
        "## Ranking by queue\n\n\
         J_worst = max over groups of the group's mean queue, J_avg = mean over groups; lower is better. \
         Backlog = the largest group mean of the vehicles still waiting to enter at the end.\n\n\
         | Rank | Controller | J_worst queue (group) | J_avg queue | rank by J_avg | backlog (end, group) |\n\
         |---:|---|---:|---:|---:|---:|"
    );
    let mut by_avg: Vec<&Ranked> = ranked.iter().collect();
    by_avg.sort_by(|a, b| a.j_avg.total_cmp(&b.j_avg));
    for (i, r) in ranked.iter().enumerate() {
        let avg_rank = by_avg.iter().position(|x| x.controller == r.controller).map_or(0, |p| p + 1);
        let _ = writeln!(
            md,
            "| {} | {}{} | {:.2} ({}) | {:.2} | {avg_rank} | {:.1} ({}) |",
            i + 1,
            r.controller,
            if r.learned { "" } else { " (classical)" },
            r.j_worst,
            r.worst_group,
            r.j_avg,
            r.worst_backlog,
            r.worst_backlog_group
        );
    }
    if !partial.is_empty() {
        let _ = writeln!(md, "\nNot ranked (not evaluated on every group): {}.", partial.join(", "));
    }
    let _ = writeln!(md, "\n{}\n", ranking_sentence(&ranked));
}

/// With `[dr_marl.selection]`: the candidates' validation figures and the one chosen.
fn selection_section(md: &mut String, out: &Path) -> Result<(), PipelineError> {
    let dir = out.join("selection");
    if !dir.join(super::CHOSEN_FILE).is_file() {
        return Ok(());
    }
    let chosen = super::read_chosen(&dir)?;
    let records = load_records(&dir.join("validation"))?;
    let mut order: Vec<String> = records.keys().cloned().collect();
    order.sort();
    let (ranked, _) = rank_by_queue(&records, &order);
    let groups: Vec<String> = chosen.groups.iter().map(u32::to_string).collect();
    let _ = writeln!(
        md,
        "## Selection of the evaluated DR-MARL\n\n\
         `dr-marl` is the candidate with the lowest J_worst queue (ties: J_avg) on the held-in groups {} over {} \
         validation rollouts each (seeds {}–{}, none of them an evaluation seed); the candidates are {}. \
         `dr-marl-tuned` is the last checkpoint. Group 8 plays no part.\n\n\
         | candidate | version | validation J_worst queue (group) | validation J_avg queue | |\n|---|---:|---:|---:|---|",
        groups.join(", "),
        chosen.rollouts,
        chosen.seed,
        chosen.seed + u64::from(chosen.rollouts) - 1,
        chosen.candidates.described(),
    );
    for r in &ranked {
        let version = records[&r.controller]
            .values()
            .flatten()
            .find_map(|x| x.policy_version)
            .map_or(String::new(), |v| v.to_string());
        let mark = if r.controller == chosen.label { "chosen" } else { "" };
        let _ = writeln!(
            md,
            "| {} | {version} | {:.2} ({}) | {:.2} | {mark} |",
            r.controller, r.j_worst, r.worst_group, r.j_avg
        );
    }
    md.push('\n');
    Ok(())
}

pub(crate) const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One line of a chart, with an optional (low, high) band.
pub(crate) struct Line {
    pub(crate) label: String,
    pub(crate) points: Vec<(f64, f64)>,
    pub(crate) band: Option<Vec<(f64, f64, f64)>>,
}

pub(crate) fn chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[Line],
) -> Result<(), PipelineError> {
    let err = |e: &dyn std::fmt::Display| PipelineError::Report(format!("{}: {e}", path.display()));
    let xs = lines.iter().flat_map(|l| l.points.iter().map(|p| p.0));
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let ys =
        lines.iter().flat_map(|l| l.points.iter().map(|p| p.1).chain(l.band.iter().flatten().flat_map(|b| [b.1, b.2])));
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
    let (y0, y1) = if y0.is_finite() && y1 > y0 { (y0.min(0.0), y1 * 1.05) } else { (0.0, 1.0) };
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    c.configure_mesh().x_desc(x_label).y_desc(y_label).label_style(("sans-serif", 15)).draw().map_err(|e| err(&e))?;
    for (i, line) in lines.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        if let Some(band) = &line.band {
            let upper = band.iter().map(|b| (b.0, b.2));
            let lower = band.iter().rev().map(|b| (b.0, b.1));
            c.draw_series(std::iter::once(Polygon::new(upper.chain(lower).collect::<Vec<_>>(), color.mix(0.2))))
                .map_err(|e| err(&e))?;
        }
        c.draw_series(LineSeries::new(line.points.clone(), color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(line.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Mean (and min, max) over rollouts of a series, per point.
fn series_stats(rollouts: &[RolloutRecord], metric: Metric) -> Vec<(f64, f64, f64, f64)> {
    let series =
        |r: &RolloutRecord| if metric == Metric::Queue { r.queue_series.clone() } else { r.speed_series.clone() };
    let all: Vec<Vec<f64>> = rollouts.iter().map(series).collect();
    let len = all.iter().map(Vec::len).min().unwrap_or(0);
    let every = rollouts.first().map(|r| r.series_every_s as f64).unwrap_or(1.0);
    (0..len)
        .map(|i| {
            let values: Vec<f64> = all.iter().map(|s| s[i]).collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            ((i as f64 + 1.0) * every, mean, lo, hi)
        })
        .collect()
}

fn y_label(metric: Metric) -> &'static str {
    if metric == Metric::Queue { "queue (halting vehicles)" } else { "mean speed (m/s)" }
}

fn group_figure(
    path: &Path,
    groups: &BTreeMap<u32, Vec<RolloutRecord>>,
    controller: &str,
    metric: Metric,
) -> Result<(), PipelineError> {
    let lines: Vec<Line> = groups
        .iter()
        .map(|(g, rollouts)| Line {
            label: format!("group {g}"),
            points: series_stats(rollouts, metric).iter().map(|p| (p.0, p.1)).collect(),
            band: None,
        })
        .collect();
    let what = if metric == Metric::Queue { "Queue" } else { "Speed" };
    chart(
        path,
        &format!("{what} over time per group — {controller} (mean over rollouts)"),
        "time (s)",
        y_label(metric),
        &lines,
    )
}

fn worst_figure(path: &Path, records: &Records, metric: Metric) -> Result<(), PipelineError> {
    let groups = groups_of(records);
    let mut lines = Vec::new();
    for controller in ["marl", "dr-marl"] {
        let means = group_means(records, controller, &groups, metric);
        let values: Vec<f64> = means.iter().map(|m| m.1).collect();
        let Some(a) = aggregate(&values, metric, 1.0) else { continue };
        let g = means[a.worst].0;
        let s = series_stats(&records[controller][&g], metric);
        lines.push(Line {
            label: format!("{controller}, worst group {g}"),
            points: s.iter().map(|p| (p.0, p.1)).collect(),
            band: Some(s.iter().map(|p| (p.0, p.2, p.3)).collect()),
        });
    }
    let what = if metric == Metric::Queue { "Queue" } else { "Speed" };
    chart(
        path,
        &format!("{what} in the worst group: MARL vs DR-MARL (band: min–max over rollouts)"),
        "time (s)",
        y_label(metric),
        &lines,
    )
}

/// The estimator's per-iteration rows: the scheduler's `training.csv` (its objective
/// `mean_reward_s` and mean weights `w0`…`w7`), from stage 2 and, when present, the co-trained run.
fn estimator_log(out: &Path) -> Result<Vec<(String, Vec<TrainingRow>)>, PipelineError> {
    let mut logs = Vec::new();
    for (label, path) in [
        ("stage 2", out.join("estimator/checkpoints/training.csv")),
        ("co-train", out.join("dr-marl-cotrain/estimator/training.csv")),
    ] {
        if !path.exists() {
            continue;
        }
        let rows = plumbing::events::read_training_log(&path).map_err(|(line, message)| PipelineError::Record {
            path: path.clone(),
            line,
            message,
        })?;
        logs.push((label.to_owned(), rows));
    }
    Ok(logs)
}

fn weights_figure(path: &Path, logs: &[(String, Vec<TrainingRow>)]) -> Result<(), PipelineError> {
    let Some((_, rows)) = logs.first() else {
        return chart(path, "CB-WCE mean mixture weights (no training log found)", "iteration", "weight", &[]);
    };
    let groups = rows.first().map_or(0, |r| r.weights().len());
    let lines: Vec<Line> = (0..groups)
        .map(|j| Line {
            label: format!("group {j}"),
            points: rows.iter().map(|r| (r.iteration as f64, r.weights()[j])).collect(),
            band: None,
        })
        .collect();
    chart(path, "CB-WCE mean mixture weights over its training (stage 2)", "iteration", "mean weight", &lines)
}

/// The estimator's objective (mean window reward of each iteration's fresh decisions) per
/// iteration, one line per training log.
fn objective_figure(path: &Path, logs: &[(String, Vec<TrainingRow>)]) -> Result<(), PipelineError> {
    let lines: Vec<Line> = logs
        .iter()
        .map(|(label, rows)| Line {
            label: label.clone(),
            points: rows.iter().map(|r| (r.iteration as f64, r.mean_reward_s)).collect(),
            band: None,
        })
        .collect();
    chart(path, "CB-WCE objective: mean window reward per iteration", "iteration", "window reward (veh·s)", &lines)
}

/// Means of `values` over four consecutive quarters (the last ones take the remainder);
/// `None` with fewer than four values.
pub fn quarter_means(values: &[f64]) -> Option<[f64; 4]> {
    let n = values.len();
    if n < 4 {
        return None;
    }
    let bound = |q: usize| q * n / 4;
    let mut out = [0.0; 4];
    for (q, m) in out.iter_mut().enumerate() {
        let part = &values[bound(q)..bound(q + 1)];
        *m = part.iter().sum::<f64>() / part.len() as f64;
    }
    Some(out)
}

/// The estimator's objective by quarter of its iterations, and how far the last quarter is
/// from the best (a collapse shows as a last quarter well below the best).
fn estimator_section(md: &mut String, logs: &[(String, Vec<TrainingRow>)]) {
    if logs.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "## CB-WCE training\n\nObjective = mean window reward of an iteration's fresh decisions (the \
         estimator maximises it); by quarter of the iterations. `fig-estimator-objective.png` and \
         `fig-estimator-weights.png` show it and the mean weights per iteration.\n\n\
         | log | iterations | Q1 | Q2 | Q3 | Q4 | last vs best quarter | final mean weights (w0…w7) |\n\
         |---|---:|---:|---:|---:|---:|---:|---|"
    );
    for (label, rows) in logs {
        let objective: Vec<f64> = rows.iter().map(|r| r.mean_reward_s).collect();
        let last = rows
            .last()
            .map_or(String::new(), |r| r.weights().iter().map(|w| format!("{w:.2}")).collect::<Vec<_>>().join(" "));
        match quarter_means(&objective) {
            Some(q) => {
                let best = q.iter().copied().fold(f64::MIN, f64::max);
                let gap = 100.0 * (q[3] - best) / best.abs().max(f64::MIN_POSITIVE);
                let _ = writeln!(
                    md,
                    "| {label} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {gap:+.1} % | {last} |",
                    rows.len(),
                    q[0],
                    q[1],
                    q[2],
                    q[3]
                );
            }
            None => {
                let _ = writeln!(md, "| {label} | {} | | | | | (fewer than 4 iterations) | {last} |", rows.len());
            }
        }
    }
    md.push('\n');
}

fn training_figure(path: &Path, out: &Path) -> Result<(), PipelineError> {
    let mut lines = Vec::new();
    for stage in ["baseline", "dr-marl", "dr-marl-cotrain"] {
        let file = out.join(stage).join("updates.jsonl");
        let Ok(text) = std::fs::read_to_string(&file) else { continue };
        let mut points = Vec::new();
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let event = Event::parse(line).ok_or_else(|| PipelineError::Record {
                path: file.clone(),
                line: i + 1,
                message: "not an event line".into(),
            })?;
            if let Event::Update(update) = event {
                // Per simulated second, so that 900 s and 9600 s episodes share an axis.
                let steps = update.mean_episode_steps.max(1.0);
                points.push((update.stats.policy_version as f64, update.mean_episode_reward / steps));
            }
        }
        lines.push(Line { label: stage.to_owned(), points, band: None });
    }
    chart(
        path,
        "Training: mean team reward per simulated second of the batch's episodes",
        "policy version",
        "team reward / s",
        &lines,
    )
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A rollout record with queue `queue` and end backlog `backlog`, seed 1 + `rollout`.
    pub(crate) fn record(controller: &str, group: u32, rollout: u32, queue: f64, backlog: u64) -> RolloutRecord {
        RolloutRecord {
            controller: controller.into(),
            group,
            rollout,
            seed: 1 + u64::from(rollout),
            seconds: 60,
            policy_version: None,
            mean_queue: queue,
            mean_speed: 5.0,
            mean_travel_time_s: 60.0,
            total_waiting_s: 0.0,
            throughput: 10,
            inserted: 20,
            teleports: 0,
            backlog,
            mean_backlog: backlog as f64 / 2.0,
            collisions: 1,
            junction_collisions_checked: true,
            wall_s: 0.1,
            series_every_s: 10,
            queue_series: vec![queue],
            speed_series: vec![5.0],
            intersection_queue: Vec::new(),
        }
    }

    fn records(rows: &[(&str, u32, f64, u64)]) -> Records {
        let mut records = Records::new();
        for (i, &(c, g, q, b)) in rows.iter().enumerate() {
            records.entry(c.into()).or_default().entry(g).or_default().push(record(c, g, i as u32, q, b));
        }
        records
    }

    #[test]
    fn controllers_rank_by_worst_group_queue_and_the_sentence_names_the_best_of_each_kind() {
        // Group means: webster (10, 30) → J_worst 30, J_avg 20; max-pressure (24, 26) → 26, 25;
        // marl (rollouts 2 and 6 → 4, and 40) → 40, 22; dr-marl (20, 28) → 28, 24; fixed-time lacks group 1.
        let r = records(&[
            ("webster", 0, 10.0, 0),
            ("webster", 1, 30.0, 7),
            ("max-pressure", 0, 24.0, 3),
            ("max-pressure", 1, 26.0, 1),
            ("marl", 0, 2.0, 50),
            ("marl", 0, 6.0, 70),
            ("marl", 1, 40.0, 0),
            ("dr-marl", 0, 20.0, 0),
            ("dr-marl", 1, 28.0, 0),
            ("fixed-time", 0, 1.0, 0),
        ]);
        let order = controller_order(&r);
        let (ranked, partial) = rank_by_queue(&r, &order);
        assert_eq!(partial, vec!["fixed-time".to_string()]);
        let names: Vec<&str> = ranked.iter().map(|x| x.controller.as_str()).collect();
        assert_eq!(names, ["max-pressure", "dr-marl", "webster", "marl"]);
        let marl = &ranked[3];
        assert_eq!((marl.j_worst, marl.worst_group, marl.j_avg, marl.learned), (40.0, 1, 22.0, true));
        assert_eq!((marl.worst_backlog, marl.worst_backlog_group), (60.0, 0));
        assert!(!ranked[0].learned && ranked[1].learned);

        let sentence = ranking_sentence(&ranked);
        assert!(sentence.starts_with("**Ranking.** By the worst group's queue (J_worst) the best controller is max-pressure (J_worst 26.00 in group 1, J_avg 25.00"), "{sentence}");
        assert!(sentence.contains("by the mean over groups (J_avg) it is webster (20.00)"), "{sentence}");
        assert!(sentence.contains("The best classical controller is max-pressure"), "{sentence}");
        assert!(
            sentence.contains("the best learned one is dr-marl (J_worst 28.00 in group 1, J_avg 24.00"),
            "{sentence}"
        );
        assert!(sentence.contains("+7.7 % J_worst against it"), "{sentence}");

        let mut md = String::new();
        ranking_section(&mut md, &r, &order);
        assert!(md.contains("| 1 | max-pressure (classical) | 26.00 (1) | 25.00 | 4 | 3.0 (0) |"), "{md}");
        assert!(md.contains("| 4 | marl | 40.00 (1) | 22.00 | 2 | 60.0 (0) |"), "{md}");
        assert!(md.contains("Not ranked (not evaluated on every group): fixed-time."), "{md}");
        let mut state = String::new();
        state_table(&mut state, &r, &order);
        assert!(state.contains("| marl | 0 | 4.00 | 5.00 | 10.0 | 0.0 | 60.0 | 30.0 | 1.0 j |"), "{state}");
        assert!(ranking_sentence(&[]).is_empty());
    }

    #[test]
    fn quarters_split_the_iterations_in_order_and_the_section_reports_the_gap_to_the_best() {
        assert_eq!(quarter_means(&[1.0, 2.0, 3.0]), None);
        assert_eq!(quarter_means(&[1.0, 2.0, 3.0, 4.0]), Some([1.0, 2.0, 3.0, 4.0]));
        // 6 values: quarters of 1, 2, 1, 2 (bounds 0, 1, 3, 4, 6).
        assert_eq!(quarter_means(&[1.0, 2.0, 4.0, 5.0, 6.0, 8.0]), Some([1.0, 3.0, 5.0, 7.0]));
        let row = |iteration: u64, objective: f64| TrainingRow {
            iteration,
            tuples: 8,
            trained_on: 8,
            mean_reward_s: objective,
            weights: vec![0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            entropy: 0.0,
            loss: 0.0,
            reward_mean_s: 0.0,
            reward_std_s: 0.0,
            grad_norm: 0.0,
        };
        // Best quarter 200 (Q2), last quarter 150: 25 % below it.
        let rows = vec![row(1, 100.0), row(2, 200.0), row(3, 180.0), row(4, 150.0)];
        let mut md = String::new();
        estimator_section(&mut md, &[("stage 2".into(), rows)]);
        assert!(md.contains("| stage 2 | 4 | 100 | 200 | 180 | 150 | -25.0 % | 0.50 0.50 0.00"), "{md}");
    }
}
