//! `launcher benchmark --suite resco`: the classical controllers on RESCO's scenarios, measured
//! by RESCO's delay over ≥ 10 SUMO seeds each, beside RESCO's published figures.
//!
//! Each rollout is one `actor network evaluate --seeds S` process; its JSON line
//! ([`NetRolloutRecord`]) is appended to `DIR/runs/<scenario>.<controller>.jsonl` as soon as it
//! ends, so Ctrl-C loses at most the rollouts running then and the same command resumes. Then
//! `DIR/results.csv` (every rollout) and `DIR/report.md` (per scenario: ours with 95 % intervals
//! and the worst seed, RESCO's published best episode and last-10 mean, the calibration of our
//! fixed-time and max-pressure against RESCO's FIXED and MAXPRESSURE) are written from the runs.
//!
//! The learned controllers (`marl`: PPO from scratch, `marl-warm`: from a max-pressure warm
//! start) are trained first, one scenario at a time, through the real service ([`train`]), to
//! the `--budget`; their evaluation rollouts (`actor network evaluate --policy`, deterministic)
//! then join the classical ones. The report adds the training budget against RESCO's and the
//! learning curves (`DIR/curves/<scenario>.png`: delay per training episode, RESCO's published
//! last-10 levels drawn in).

pub mod robust;
pub mod select;
pub mod shift;
pub mod train;

use crate::evaluation::mean_ci;
use plumbing::events::NetRolloutRecord;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};

/// RESCO's published per-scenario figures (see its header for the source).
const PUBLISHED: &str = include_str!("../../../configs/resco/published-delays.csv");

/// The suite's scenarios, in RESCO's order.
pub const RESCO: [&str; 8] =
    ["grid4x4", "arterial4x4", "cologne1", "cologne3", "cologne8", "ingolstadt1", "ingolstadt7", "ingolstadt21"];

/// The classical controllers, as `actor network evaluate --controller` names them.
pub const CLASSICAL: [&str; 3] = ["fixed-time", "max-pressure", "greedy"];
/// `--transfer-to`'s default: the scenario `marl-transfer` is judged on.
pub const DEFAULT_TRANSFER_TO: &str = "cologne8";

/// Where two of ours and RESCO's are called different, relative.
const CALIBRATION_TOLERANCE: f64 = 0.15;

#[derive(Debug, Clone, clap::Args)]
pub struct BenchmarkArgs {
    /// The suite: `resco` (its eight scenarios).
    #[arg(long, default_value = "resco")]
    pub suite: String,
    /// A subset of the suite's scenarios, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub scenarios: Vec<String>,
    /// Controllers, comma-separated: the classical fixed-time, max-pressure, greedy; the learned
    /// marl (PPO from scratch) and marl-warm (from a max-pressure warm start), trained per
    /// scenario; marl-all (one policy trained on the whole suite at once) and marl-transfer
    /// (trained on the suite but `--transfer-to`, evaluated there), trained once; dr-marl
    /// (marl fine-tuned under the scenario's CB-WCE over its derived demand groups, then blended
    /// halfway back to marl; marl is trained first).
    #[arg(long, value_delimiter = ',', default_value = "fixed-time,max-pressure,greedy,marl,marl-warm")]
    pub controllers: Vec<String>,
    /// The learned controllers' training per scenario: quick (20 episodes of the window) or
    /// full (100, RESCO's IDQN budget).
    #[arg(long, value_enum, default_value = "quick")]
    pub budget: train::Budget,
    /// Training episodes per learned controller and scenario, instead of the budget's.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Actors (SUMO instances) per training run; one episode from each per update.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// The learned controllers' training reward: κ_b, the weight of the vehicles waiting to
    /// enter the network (`actor network train-worker --kappa-backlog`: −κ_b·b/100 of team
    /// reward per second with b of them). 0 is the paper's reward, which cannot see them. The
    /// evaluation's delay counts them whatever it is.
    #[arg(long, default_value_t = 0.0)]
    pub kappa_backlog: f64,
    /// Every controlled light but fixed-time's (the net's programs) holds the red on the links
    /// losing their green, after RESCO's 3 s yellow, while a vehicle of theirs is still inside
    /// the junction: at most this many seconds more (`actor network … --clearance-extension`),
    /// in training and in evaluation alike. 0 is RESCO's fixed clearance. The folder keeps it in
    /// `timing.json`; resuming it with another is refused.
    #[arg(long, default_value_t = 0)]
    pub clearance_extension: u32,
    /// dr-marl: the demand groups' spec (`actor network derive --spec`).
    #[arg(long, default_value = "configs/network/groups.toml")]
    pub groups_spec: PathBuf,
    /// dr-marl: CB-WCE iterations per scenario (default: 16 at the quick budget, 50 at full).
    #[arg(long)]
    pub estimator_iterations: Option<u64>,
    /// dr-marl: fine-tuning episodes per scenario after marl's (default: the budget's, or
    /// `--episodes`).
    #[arg(long)]
    pub fine_tune_episodes: Option<u64>,
    /// dr-marl: the fine-tuning's constant learning rate (default: the learner config's).
    /// `marl` ends its training with the rate annealed to nearly 0.
    #[arg(long)]
    pub fine_tune_learning_rate: Option<f64>,
    /// dr-marl: the fine-tuning's KL anchor to marl's policy (`ppo.anchor_coef`; default 0).
    #[arg(long)]
    pub fine_tune_anchor: Option<f64>,
    /// dr-marl: choose the evaluated blend weight on the training groups instead of the fixed
    /// 0.5: each of `marl + α (fine-tuned − marl)`, α in 0, 0.25, 0.5, 0.75, 1, runs N seeds
    /// (1001..=1000+N) on every training group; the lowest J_worst of delay is evaluated
    /// (`DIR/train/<scenario>.dr-marl/selected/`, `selection.json`). No evaluation group is run.
    #[arg(long, value_name = "N")]
    pub select_blend: Option<u64>,
    /// Evaluate every controller also on each of the scenario's derived demand groups
    /// (`DIR/groups/<scenario>/`, training and evaluation sets), `--seeds` each; the report adds
    /// J_avg, J_worst and CVaR₀.₂₅ of delay per set, DR-MARL's paired differences against MARL
    /// and the best classical controller, and a figure per scenario (`DIR/shift/`).
    #[arg(long)]
    pub under_shift: bool,
    /// The learner's base configuration for the learned controllers.
    #[arg(long, default_value = "configs/network/learner.toml")]
    pub learner_config: PathBuf,
    /// The scenario `marl-transfer` is evaluated on, trained on the suite's seven others.
    #[arg(long, default_value = DEFAULT_TRANSFER_TO)]
    pub transfer_to: String,
    /// The training runs' seed (the learner's and the first actor's).
    #[arg(long, default_value_t = 1)]
    pub train_seed: u64,
    /// SUMO seeds per scenario and controller: 1..=N.
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Output folder (resumable).
    #[arg(long, default_value = "results/resco")]
    pub out: PathBuf,
    /// Rollouts run at once.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Where the `actor` binary is (default: beside this one).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum BenchmarkError {
    #[error("unknown suite `{0}` (known: resco)")]
    Suite(String),
    #[error("`{0}` is not a scenario of the RESCO suite (known: {known})", known = RESCO.join(", "))]
    Scenario(String),
    #[error("unknown controller `{0}` (known: {known}, {learned})", known = CLASSICAL.join(", "), learned = train::LEARNED.join(", "))]
    Controller(String),
    #[error("--seeds, --jobs, --actors, --episodes, --fine-tune-episodes and --select-blend must be at least 1")]
    Counts,
    #[error("--kappa-backlog: {0} is not a finite weight of at least 0")]
    KappaBacklog(f64),
    #[error("training {controller} on {scenario}: {message}")]
    Training { scenario: String, controller: String, message: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("TensorBoard scalars: {0}")]
    Tensorboard(#[from] plumbing::tensorboard::TensorboardError),
    #[error("{path}, line {line}: {message}")]
    Record { path: PathBuf, line: usize, message: String },
    #[error("actor network evaluate on {scenario} (group {group}), {controller}, seeds {seeds} failed: {message}")]
    Rollout { scenario: String, group: String, controller: String, seeds: String, message: String },
    #[error("stopped by a signal; run the same command again to resume")]
    Stopped,
    #[error("{0}")]
    Published(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BenchmarkError + '_ {
    move |source| BenchmarkError::Io { path: path.to_owned(), source }
}

/// Runs what is missing, then writes the CSV and the report; returns the report's path.
pub fn run(args: BenchmarkArgs, stop: &AtomicBool) -> Result<PathBuf, BenchmarkError> {
    if args.suite != "resco" {
        return Err(BenchmarkError::Suite(args.suite));
    }
    if args.seeds == 0
        || args.jobs == 0
        || args.actors == 0
        || args.episodes == Some(0)
        || args.fine_tune_episodes == Some(0)
        || args.select_blend == Some(0)
    {
        return Err(BenchmarkError::Counts);
    }
    if !(args.kappa_backlog >= 0.0 && args.kappa_backlog.is_finite()) {
        return Err(BenchmarkError::KappaBacklog(args.kappa_backlog));
    }
    let scenarios: Vec<String> =
        if args.scenarios.is_empty() { RESCO.iter().map(|s| s.to_string()).collect() } else { args.scenarios.clone() };
    if let Some(bad) = scenarios.iter().chain([&args.transfer_to]).find(|s| !RESCO.contains(&s.as_str())) {
        return Err(BenchmarkError::Scenario(bad.clone()));
    }
    let known = |c: &str| CLASSICAL.contains(&c) || train::LEARNED.contains(&c);
    if let Some(bad) = args.controllers.iter().find(|c| !known(c.as_str())) {
        return Err(BenchmarkError::Controller(bad.clone()));
    }
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    let runs = args.out.join("runs");
    check_timing(&args.out, args.clearance_extension)?;
    std::fs::create_dir_all(&runs).map_err(io(&runs))?;
    write_timing(&args.out, args.clearance_extension)?;
    let training = train::Training {
        bin_dir: bin_dir.clone(),
        out: args.out.clone(),
        learner_config: args.learner_config.clone(),
        budget: args.budget,
        groups_spec: args.groups_spec.clone(),
        estimator_iterations: args.estimator_iterations.unwrap_or(match args.budget {
            train::Budget::Quick => 16,
            train::Budget::Full => 50,
        }),
        episodes: args.episodes.unwrap_or(args.budget.episodes()),
        fine_tune_episodes: args.fine_tune_episodes.or(args.episodes).unwrap_or(args.budget.episodes()),
        fine_tune_learning_rate: args.fine_tune_learning_rate,
        fine_tune_anchor: args.fine_tune_anchor,
        select_blend: args.select_blend,
        actors: args.actors,
        kappa_backlog: args.kappa_backlog,
        clearance_extension: args.clearance_extension,
        seed: args.train_seed,
        transfer_to: args.transfer_to.clone(),
    };
    // The learned controllers train first, one run at a time (each takes the machine's cores):
    // the per-scenario ones on each scenario, `marl-all` once on the whole suite, and
    // `marl-transfer` once on the suite without `--transfer-to` (when that one is asked for).
    let suite: Vec<String> = RESCO.iter().map(|s| s.to_string()).collect();
    let mut wanted: Vec<(String, Vec<String>, String)> = Vec::new();
    for scenario in &scenarios {
        for controller in args.controllers.iter().filter(|c| train::LEARNED.contains(&c.as_str())) {
            // DR-MARL starts from the scenario's marl: that trains first.
            let needs: &[&str] =
                if controller == robust::DR_MARL { &["marl", robust::DR_MARL] } else { &[controller.as_str()] };
            for controller in needs {
                if let Some((run, on)) = train::run_of(controller, scenario, &suite, &args.transfer_to)
                    && !wanted.iter().any(|(r, _, c)| *r == run && c == controller)
                {
                    wanted.push((run, on, controller.to_string()));
                }
            }
        }
    }
    for (run, on, controller) in &wanted {
        match training.done(run, controller)? {
            Some(done) if done.budget_episodes == training.episodes_for(controller) => continue,
            Some(done) => {
                return Err(BenchmarkError::Training {
                    scenario: run.clone(),
                    controller: controller.clone(),
                    message: format!(
                        "{} was trained for {} episodes per scenario, not {}; use another --out",
                        training.dir(run, controller).display(),
                        done.budget_episodes,
                        training.episodes_for(controller)
                    ),
                });
            }
            None => {}
        }
        if stop.load(Ordering::SeqCst) {
            return Err(BenchmarkError::Stopped);
        }
        eprintln!("[benchmark] training {controller} on {} ({:?} budget)", on.join(", "), args.budget);
        let done = training.train(run, on, controller, stop)?;
        eprintln!(
            "[benchmark] {run} {controller}: version {} after {} episodes ({} simulated s) in {:.0} s",
            done.version, done.episodes, done.simulated_s, done.wall_s
        );
    }
    // DR-MARL's blend, chosen on the training groups before any evaluation group runs.
    if let Some(n) = args.select_blend
        && args.controllers.iter().any(|c| c == robust::DR_MARL)
    {
        for scenario in &scenarios {
            training.select_blend(scenario, n, args.jobs, stop)?;
        }
    }
    // The groups each scenario is evaluated on: its own routes, and with --under-shift its
    // derived training and evaluation groups.
    let mut groups: BTreeMap<String, Vec<shift::Group>> = BTreeMap::new();
    for scenario in &scenarios {
        let gs = if args.under_shift {
            shift::groups(&training, scenario)?
        } else {
            vec![shift::Group { name: shift::ORIGINAL.into(), set: shift::TRAINING.into(), routes: None }]
        };
        groups.insert(scenario.clone(), gs);
    }
    // Every (scenario, group, controller) with seeds not yet recorded: one `actor network
    // evaluate` over those seeds, each record appended as it arrives.
    let mut todo = Vec::new();
    for scenario in &scenarios {
        for group in &groups[scenario] {
            for controller in &args.controllers {
                if train::run_of(controller, scenario, &suite, &args.transfer_to).is_none() {
                    continue;
                }
                let file = shift::runs_file(&runs, scenario, controller, group);
                let done: Vec<u64> = read_records(&file)?.iter().map(|r| r.seed).collect();
                let seeds: Vec<u64> = (1..=args.seeds).filter(|s| !done.contains(s)).collect();
                if !seeds.is_empty() {
                    let policy = train::LEARNED
                        .contains(&controller.as_str())
                        .then(|| train::run_of(controller, scenario, &suite, &args.transfer_to))
                        .flatten()
                        .map(|(run, _)| training.checkpoints(&run, controller));
                    todo.push(Job {
                        scenario: scenario.clone(),
                        controller: controller.clone(),
                        group: group.clone(),
                        seeds,
                        file,
                        policy,
                        clearance_extension: args.clearance_extension,
                    });
                }
            }
        }
    }
    eprintln!(
        "[benchmark] {} rollouts ({} processes) to run into {}",
        todo.iter().map(|j| j.seeds.len()).sum::<usize>(),
        todo.len(),
        runs.display()
    );
    run_jobs(&bin_dir, todo, &runs.join("logs"), args.jobs, stop)?;
    let mut records = Vec::new();
    for scenario in &scenarios {
        for group in &groups[scenario] {
            for controller in &args.controllers {
                let mut r = read_records(&shift::runs_file(&runs, scenario, controller, group))?;
                r.retain(|r| r.seed <= args.seeds);
                r.sort_by_key(|r| r.seed);
                for record in &mut r {
                    record.group = Some(group.name.clone());
                    record.set = Some(group.set.clone());
                }
                records.extend(r);
            }
        }
    }
    write_csv(&args.out.join("results.csv"), &records)?;
    // The tables of the scenario's own routes (RESCO's protocol) read group 0's rollouts.
    let own: Vec<NetRolloutRecord> = records
        .iter()
        .filter(|r| groups.get(&r.scenario).and_then(|g| g.first()).is_some_and(|g| r.group.as_ref() == Some(&g.name)))
        .cloned()
        .collect();
    tensorboard_scalars(&args.out.join("tensorboard").join("evaluation"), &scenarios, &args.controllers, &own)?;
    let report = args.out.join("report.md");
    let published = published()?;
    let mut text = report_markdown(&scenarios, &args.controllers, &own, &published);
    if args.clearance_extension > 0 {
        text += &format!(
            "**Timing beyond RESCO's:** every controller but fixed-time held the red on the links losing \
             their green, after the yellow, while a vehicle of theirs was inside the junction, at most {} s \
             more (`--clearance-extension`), in training and evaluation.\n\n",
            args.clearance_extension
        );
    }
    text += &train::training_markdown(&training, &scenarios, &args.controllers, &own, &published)?;
    text += &robust::estimator_markdown(&training, &scenarios)?;
    text += &select::markdown(&training, &scenarios)?;
    if args.under_shift {
        text += &shift::markdown(&args.out, &scenarios, &args.controllers, &groups, &records)?;
    }
    std::fs::write(&report, text).map_err(io(&report))?;
    Ok(report)
}

/// One TensorBoard run per controller, `dir/<controller>`, so that TensorBoard's run comparison
/// lines them up: per scenario the mean delay over the seeds, the worst seed's and the mean of
/// the vehicles never inserted (`eval/<scenario>/…`, at step 0). A report written again adds
/// nothing already there.
fn tensorboard_scalars(
    dir: &Path,
    scenarios: &[String],
    controllers: &[String],
    records: &[NetRolloutRecord],
) -> Result<(), BenchmarkError> {
    for controller in controllers {
        let mut values: Vec<(String, f64)> = Vec::new();
        for scenario in scenarios {
            let rs: Vec<&NetRolloutRecord> =
                records.iter().filter(|r| &r.scenario == scenario && &r.controller == controller).collect();
            if rs.is_empty() {
                continue;
            }
            let n = rs.len() as f64;
            values.push((format!("eval/{scenario}/delay_mean_s"), rs.iter().map(|r| r.delay_s).sum::<f64>() / n));
            values.push((
                format!("eval/{scenario}/delay_worst_seed_s"),
                rs.iter().map(|r| r.delay_s).fold(f64::MIN, f64::max),
            ));
            values.push((
                format!("eval/{scenario}/never_inserted_mean"),
                rs.iter().map(|r| r.never_inserted as f64).sum::<f64>() / n,
            ));
        }
        if values.is_empty() {
            continue;
        }
        let values: Vec<(&str, f64)> = values.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        plumbing::tensorboard::EventWriter::open(&dir.join(controller))?.scalars(0, &values)?;
    }
    Ok(())
}

/// One (scenario, group, controller) and the seeds it still needs.
struct Job {
    scenario: String,
    controller: String,
    group: shift::Group,
    seeds: Vec<u64>,
    /// Its runs file.
    file: PathBuf,
    /// A learned controller's checkpoints (`None`: a classical controller by its name).
    policy: Option<PathBuf>,
    /// `--clearance-extension` (0: RESCO's fixed clearance).
    clearance_extension: u32,
}

/// The file of a benchmark folder that names the timing its rollouts and training ran under.
const TIMING_FILE: &str = "timing.json";

/// `timing.json`: the signal timing's option beyond RESCO's protocol.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct BenchmarkTiming {
    clearance_extension_s: u32,
}

/// Refuses a folder whose rollouts or training ran under another clearance than
/// `--clearance-extension` asks for. A folder without `timing.json` (written before the option
/// existed) ran RESCO's fixed clearance; an empty or new one takes any.
fn check_timing(out: &Path, clearance_extension: u32) -> Result<(), BenchmarkError> {
    let path = out.join(TIMING_FILE);
    let recorded = match train::read_done::<BenchmarkTiming>(&path)? {
        Some(timing) => timing.clearance_extension_s,
        None => {
            let used = ["runs", "train"]
                .iter()
                .any(|d| std::fs::read_dir(out.join(d)).is_ok_and(|mut entries| entries.any(|e| e.is_ok())));
            if !used {
                return Ok(());
            }
            0
        }
    };
    if recorded != clearance_extension {
        return Err(BenchmarkError::Record {
            path,
            line: 1,
            message: format!(
                "this folder ran with clearance_extension_s {recorded} and the command asks for {clearance_extension}: \
                 give the same --clearance-extension, or another --out"
            ),
        });
    }
    Ok(())
}

fn write_timing(out: &Path, clearance_extension: u32) -> Result<(), BenchmarkError> {
    let path = out.join(TIMING_FILE);
    let text = serde_json::to_string(&BenchmarkTiming { clearance_extension_s: clearance_extension })
        .map_err(|e| BenchmarkError::Published(e.to_string()))?;
    std::fs::write(&path, text + "\n").map_err(io(&path))
}

/// Runs `todo`, `jobs` at a time, each record appended to its job's runs file as it arrives and
/// each process's stderr into `logs/`; the first failure stops the others from starting.
fn run_jobs(bin_dir: &Path, todo: Vec<Job>, logs: &Path, jobs: usize, stop: &AtomicBool) -> Result<(), BenchmarkError> {
    std::fs::create_dir_all(logs).map_err(io(logs))?;
    let queue = std::sync::Mutex::new(todo.into_iter());
    let failure: std::sync::Mutex<Option<BenchmarkError>> = std::sync::Mutex::new(None);
    let append = std::sync::Mutex::new(());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    if stop.load(Ordering::SeqCst) || failure.lock().expect("not poisoned").is_some() {
                        return;
                    }
                    let Some(job) = queue.lock().expect("not poisoned").next() else {
                        return;
                    };
                    let log = logs.join(format!("{}.{}@{}.log", job.scenario, job.controller, job.group.name));
                    let result = rollouts(bin_dir, &job, job.policy.as_deref(), &log, stop, |line| {
                        let _guard = append.lock().expect("not poisoned");
                        std::fs::OpenOptions::new()
                            .create(true)
                            .append(true)
                            .open(&job.file)
                            .and_then(|mut f| writeln!(f, "{line}"))
                            .map_err(io(&job.file))
                    });
                    match result {
                        Ok(()) => eprintln!(
                            "[benchmark] {} {} {}: seeds {:?} done",
                            job.scenario, job.group.name, job.controller, job.seeds
                        ),
                        Err(_) if stop.load(Ordering::SeqCst) => return,
                        Err(e) => {
                            *failure.lock().expect("not poisoned") = Some(e);
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().expect("not poisoned") {
        return Err(e);
    }
    if stop.load(Ordering::SeqCst) {
        return Err(BenchmarkError::Stopped);
    }
    Ok(())
}

/// The job's rollouts through one `actor network evaluate --seeds …` (its stderr into `log`);
/// `each` gets every record's JSON line (renamed `controller`; its group and set come from the
/// runs file it is read from) as the actor prints it. `policy`: a learned controller's
/// checkpoints. When `stop` is set the actor is asked to stop (SIGTERM); it also dies with the
/// thread that started it.
fn rollouts(
    bin_dir: &Path,
    job: &Job,
    policy: Option<&Path>,
    log: &Path,
    stop: &AtomicBool,
    mut each: impl FnMut(&str) -> Result<(), BenchmarkError> + Send,
) -> Result<(), BenchmarkError> {
    use std::io::BufRead;
    let seeds: Vec<String> = job.seeds.iter().map(u64::to_string).collect();
    let fail = |message: String| BenchmarkError::Rollout {
        scenario: job.scenario.clone(),
        group: job.group.name.clone(),
        controller: job.controller.clone(),
        seeds: seeds.join(","),
        message,
    };
    let actor = bin_dir.join("actor");
    let mut command = Command::new(&actor);
    command.args(["network", "evaluate", "--resco", &job.scenario, "--seeds", &seeds.join(",")]);
    if let Some(routes) = &job.group.routes {
        command.arg("--routes").arg(routes);
    }
    match policy {
        Some(dir) => command.arg("--policy").arg(dir),
        None => command.args(["--controller", &job.controller]),
    };
    if job.clearance_extension > 0 {
        command.args(["--clearance-extension", &job.clearance_extension.to_string()]);
    }
    let stderr = std::fs::File::create(log).map_err(io(log))?;
    command.stdin(std::process::Stdio::null()).stdout(std::process::Stdio::piped()).stderr(stderr);
    plumbing::process::die_with_parent(&mut command);
    let mut child = command.spawn().map_err(|e| fail(format!("cannot start {}: {e}", actor.display())))?;
    let stdout = child.stdout.take().ok_or_else(|| fail("its stdout is not piped".to_owned()))?;
    let mut got = 0;
    let read = std::thread::scope(|scope| {
        let reader = scope.spawn(|| -> Result<(), BenchmarkError> {
            for line in std::io::BufReader::new(stdout).lines() {
                let line = line.map_err(|e| fail(format!("reading its output: {e}")))?;
                if !line.starts_with('{') {
                    continue;
                }
                let mut record: NetRolloutRecord =
                    serde_json::from_str(&line).map_err(|e| fail(format!("its line {line}: {e}")))?;
                record.controller = job.controller.clone();
                each(&serde_json::to_string(&record).map_err(|e| fail(e.to_string()))?)?;
                got += 1;
            }
            Ok(())
        });
        // The reader ends when the actor closes its stdout (it exits); a stop asks it to.
        let mut asked = false;
        while !reader.is_finished() {
            if !asked && stop.load(Ordering::SeqCst) {
                asked = plumbing::process::terminate(&child);
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        reader.join().unwrap_or_else(|_| Err(fail("its output's reader panicked".to_owned())))
    });
    let status = child.wait().map_err(|e| fail(format!("waiting for it: {e}")))?;
    read?;
    if status.success() && got == job.seeds.len() {
        return Ok(());
    }
    let text = std::fs::read_to_string(log).unwrap_or_default();
    // The actor's own error line, else the log's last line.
    let last = text
        .lines()
        .find(|l| l.starts_with("Error"))
        .or_else(|| text.lines().rev().find(|l| !l.trim().is_empty()))
        .unwrap_or("(no output)");
    Err(fail(format!("{status}, {got} of {} records; {}: {last}", job.seeds.len(), log.display())))
}

/// The records of one runs file (none when it does not exist yet).
pub fn read_records(path: &Path) -> Result<Vec<NetRolloutRecord>, BenchmarkError> {
    read_jsonl(path)
}

/// The JSON lines of `path`, one `T` each (none when the file does not exist yet); a bad line
/// is named by its number.
pub(crate) fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>, BenchmarkError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path)(e)),
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(k, l)| {
            serde_json::from_str(l).map_err(|e| BenchmarkError::Record {
                path: path.to_owned(),
                line: k + 1,
                message: e.to_string(),
            })
        })
        .collect()
}

fn write_csv(path: &Path, records: &[NetRolloutRecord]) -> Result<(), BenchmarkError> {
    let mut w =
        csv::Writer::from_path(path).map_err(|e| BenchmarkError::Io { path: path.to_owned(), source: e.into() })?;
    for r in records {
        w.serialize(r).map_err(|e| BenchmarkError::Io { path: path.to_owned(), source: e.into() })?;
    }
    w.flush().map_err(io(path))
}

/// One published row: (best episode, last-10 mean, episodes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Published {
    pub best: f64,
    pub last10: f64,
    pub episodes: u32,
}

/// scenario → agent → figures.
pub fn published() -> Result<BTreeMap<String, BTreeMap<String, Published>>, BenchmarkError> {
    let mut out: BTreeMap<String, BTreeMap<String, Published>> = BTreeMap::new();
    for (k, line) in PUBLISHED.lines().enumerate().filter(|(_, l)| !l.starts_with('#')).skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let bad = || BenchmarkError::Published(format!("configs/resco/published-delays.csv line {}: {line}", k + 1));
        if f.len() != 6 {
            return Err(bad());
        }
        let number = |s: &str| s.parse::<f64>().map_err(|_| bad());
        out.entry(f[0].to_owned()).or_default().insert(
            f[1].to_owned(),
            Published { best: number(f[3])?, last10: number(f[4])?, episodes: f[2].parse().map_err(|_| bad())? },
        );
    }
    Ok(out)
}

/// The report: per scenario our controllers and RESCO's, then the calibration.
pub fn report_markdown(
    scenarios: &[String],
    controllers: &[String],
    records: &[NetRolloutRecord],
    published: &BTreeMap<String, BTreeMap<String, Published>>,
) -> String {
    let mut md = String::new();
    md += "# RESCO benchmark\n\n";
    md += "RESCO's delay (s per vehicle: timeLoss + departDelay of every trip, unfinished ones \
           included, plus end − scheduled depart of every vehicle never inserted), over the whole \
           window of each scenario, `--time-to-teleport -1`, SUMO's seed 1..N. Ours: mean ± 95 % \
           interval (Student's t) over the seeds, and the worst seed. RESCO's: best episode and the \
           mean of the last 10 (Ault & Sharon 2021, SUMO 1.9; `configs/resco/published-delays.csv`). \
           Published MAXWAVE is RESCO's greedy, FIXED its fixed time.\n\n";
    let ours = |scenario: &str, controller: &str| -> Vec<&NetRolloutRecord> {
        records.iter().filter(|r| r.scenario == scenario && r.controller == controller).collect()
    };
    let mut calibration = Vec::new();
    for scenario in scenarios {
        md += &format!("## {scenario}\n\n");
        md += "| controller | delay (s) | worst seed | trips | never inserted | queue | teleports | seeds |\n";
        md += "|---|---:|---:|---:|---:|---:|---:|---:|\n";
        let mut best: Option<(f64, &str)> = None;
        for controller in controllers {
            let rs = ours(scenario, controller);
            if rs.is_empty() {
                continue;
            }
            let delay = mean_ci(&rs.iter().map(|r| r.delay_s).collect::<Vec<_>>());
            let worst = rs.iter().map(|r| r.delay_s).fold(f64::MIN, f64::max);
            let mean = |f: fn(&NetRolloutRecord) -> f64| rs.iter().map(|r| f(r)).sum::<f64>() / rs.len() as f64;
            md += &format!(
                "| {controller} | {:.2} ± {:.2} | {worst:.2} | {:.0} | {:.1} | {:.1} | {:.1} | {} |\n",
                delay.mean,
                delay.half_width,
                mean(|r| r.trips as f64),
                mean(|r| r.never_inserted as f64),
                mean(|r| r.queue),
                mean(|r| r.teleports as f64),
                rs.len()
            );
            if best.is_none_or(|(b, _)| delay.mean < b) {
                best = Some((delay.mean, controller));
            }
            let theirs = match controller.as_str() {
                "fixed-time" => "FIXED",
                "max-pressure" => "MAXPRESSURE",
                "greedy" => "MAXWAVE",
                _ => continue,
            };
            if let Some(p) = published.get(scenario).and_then(|a| a.get(theirs)) {
                calibration.push((scenario.clone(), controller.clone(), theirs, delay.mean, *p));
            }
        }
        if let Some(agents) = published.get(scenario) {
            md += "\n| RESCO agent | best episode (s) | last-10 mean (s) | episodes |\n|---|---:|---:|---:|\n";
            for (agent, p) in agents {
                md += &format!("| {agent} | {:.2} | {:.2} | {} |\n", p.best, p.last10, p.episodes);
            }
            let lowest = agents.iter().min_by(|a, b| a.1.last10.total_cmp(&b.1.last10));
            if let (Some((ours_best, who)), Some((agent, p))) = (best, lowest) {
                let verdict = if ours_best <= p.last10 { "at or below" } else { "above" };
                md += &format!(
                    "\nOur best controller here is {who} ({ours_best:.2} s), {verdict} the lowest published \
                     last-10 mean ({agent}, {:.2} s).",
                    p.last10
                );
                let classical = |c: &str| CLASSICAL.contains(&c);
                let mean_of = |c: &str| {
                    let rs = ours(scenario, c);
                    (!rs.is_empty()).then(|| rs.iter().map(|r| r.delay_s).sum::<f64>() / rs.len() as f64)
                };
                let best_classical = controllers
                    .iter()
                    .filter(|c| classical(c))
                    .filter_map(|c| mean_of(c).map(|m| (m, c)))
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                for learned in controllers.iter().filter(|c| !classical(c)) {
                    if let (Some(m), Some((b, who))) = (mean_of(learned), best_classical) {
                        let word = if m <= b { "below" } else { "above" };
                        md += &format!(
                            " {learned} ({m:.2} s) is {:.1} % {word} our best classical controller ({who}, {b:.2} s).",
                            100.0 * (m - b).abs() / b
                        );
                    }
                }
                md += "\n";
            }
        }
        md += "\n";
    }
    if !calibration.is_empty() {
        md += "## Calibration against RESCO's own runs of the same rules\n\n";
        md += "| scenario | ours | RESCO | ours (s) | RESCO last-10 (s) | RESCO best (s) | difference |\n|---|---|---|---:|---:|---:|---:|\n";
        for (scenario, controller, theirs, mean, p) in &calibration {
            let rel = (mean - p.last10) / p.last10;
            let flag = if rel.abs() > CALIBRATION_TOLERANCE { " **(> 15 %)**" } else { "" };
            md += &format!(
                "| {scenario} | {controller} | {theirs} | {mean:.2} | {:.2} | {:.2} | {:+.1} %{flag} |\n",
                p.last10,
                p.best,
                100.0 * rel
            );
        }
        md += "\n";
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rollout record with fixed counts (`shift`'s tests use it too).
    pub(crate) fn record(scenario: &str, controller: &str, seed: u64, delay_s: f64) -> NetRolloutRecord {
        NetRolloutRecord {
            scenario: scenario.into(),
            controller: controller.into(),
            seed,
            delay_s,
            vehicles: 100,
            trips: 90,
            unfinished: 8,
            never_inserted: 2,
            trip_time_s: 60.0,
            waiting_time_s: 20.0,
            queue: 5.0,
            waiting_to_enter: 1.0,
            teleports: 0,
            wall_s: 1.0,
            group: None,
            set: None,
        }
    }

    #[test]
    fn the_published_table_has_every_scenario() {
        let p = published().unwrap();
        for s in RESCO {
            assert!(p.contains_key(s), "{s}");
        }
        assert_eq!(p["ingolstadt7"]["IPPO"], Published { best: 31.68, last10: 32.45, episodes: 1400 });
    }

    #[test]
    fn the_report_sets_ours_beside_rescos_and_flags_calibration_gaps() {
        let records = vec![
            record("cologne1", "fixed-time", 1, 42.0),
            record("cologne1", "fixed-time", 2, 44.0),
            record("cologne1", "greedy", 1, 17.0),
            record("cologne1", "greedy", 2, 19.0),
        ];
        let md = report_markdown(
            &["cologne1".into()],
            &["fixed-time".into(), "greedy".into()],
            &records,
            &published().unwrap(),
        );
        assert!(md.contains("| fixed-time | 43.00 ± 12.71 | 44.00 | 90 | 2.0 | 5.0 | 0.0 | 2 |"), "{md}");
        assert!(md.contains("| MAXWAVE | 25.83 | 27.59 | 30 |"), "{md}");
        assert!(
            md.contains("greedy (18.00 s), at or below the lowest published last-10 mean (MAXWAVE, 27.59 s)"),
            "{md}"
        );
        // 43.00 against FIXED's 56.53: −23.9 %, flagged.
        assert!(
            md.contains("| cologne1 | fixed-time | FIXED | 43.00 | 56.53 | 54.56 | -23.9 % **(> 15 %)** |"),
            "{md}"
        );
    }

    #[test]
    fn runs_files_resume_by_seed_and_name_a_bad_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.jsonl");
        assert!(read_records(&path).unwrap().is_empty());
        let line = serde_json::to_string(&record("cologne1", "greedy", 3, 17.0)).unwrap();
        std::fs::write(&path, format!("{line}\nnot json\n")).unwrap();
        let e = read_records(&path).unwrap_err().to_string();
        assert!(e.contains("x.jsonl, line 2"), "{e}");
        std::fs::write(&path, format!("{line}\n")).unwrap();
        assert_eq!(read_records(&path).unwrap()[0].seed, 3);
    }

    #[test]
    fn a_folder_resumes_only_under_the_clearance_it_ran_with() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        check_timing(out, 10).expect("a new folder takes any");
        std::fs::create_dir_all(out.join("runs")).unwrap();
        check_timing(out, 10).expect("an empty one too");
        std::fs::write(out.join("runs").join("cologne1.max-pressure.jsonl"), "{}\n").unwrap();
        let old = check_timing(out, 10).unwrap_err().to_string();
        assert!(
            old.contains("timing.json") && old.contains("clearance_extension_s 0 and the command asks for 10"),
            "{old}"
        );
        check_timing(out, 0).expect("a folder from before the option ran the fixed clearance");
        write_timing(out, 10).unwrap();
        check_timing(out, 10).expect("the same");
        let other = check_timing(out, 0).unwrap_err().to_string();
        assert!(other.contains("clearance_extension_s 10 and the command asks for 0"), "{other}");
        std::fs::write(out.join(TIMING_FILE), "{\"clearance_extension_s\": -1}\n").unwrap();
        let broken = check_timing(out, 10).unwrap_err().to_string();
        assert!(broken.contains("timing.json, line 1"), "{broken}");
    }
}
