//! The chaos soak (`soak`, `make soak`): trains through the real launcher for a set time while
//! `kill -9` hits its processes, beside undisturbed twins of the same length and seeds, then
//! checks what must survive and draws the learning curves with the kills marked.
//!
//! The disturbed run is `launcher --restart --log-dir …` with a training scheduler. Its kills:
//! - an actor's train worker about every `--actor-kill-every-s` (±25 %, seeded), actors in turn;
//! - the scheduler once, at 30 % of the time; the learner once, at 50 % (the launcher restarts it
//!   with `--resume-latest`); one SUMO process under an actor (TraCI backend) at 70 %.
//!
//! A twin is the same launcher command without kills, on other ports, at the same time
//! (`--twin parallel`, all runs share the cores) or after it (`--twin after`, one after the
//! other). There are `--twins` of them (3 by default). Asynchronous actors make undisturbed runs
//! of the same seeds end far apart: in docs/soak-31, 19 of them ended from +0.05 to +1.10 team
//! reward per step, after gains of 1.8 to 3.0 from their first level.
//!
//! Checks, from the children's logs (`DIR/{chaos,twin-1,…}/logs/NAME.jsonl`):
//! - **complete episodes only**: every episode of every batch (the update lines' `batch`) was
//!   finished by its actor (an `episode` line of that run and number) and has the full step count,
//!   so no batch holds steps of an incarnation that died mid-episode;
//! - **versions continue**: the learner's first update after its restart is the version of the
//!   last checkpoint before the kill plus one;
//! - **rejoined**: after every kill aimed at an actor (its worker or its SUMO) a batch trains an
//!   episode that actor finished after the kill; after the scheduler's kill it listens again and
//!   finishes another estimator iteration;
//! - **learning kept across the learner's restart** ([`restart_check`]): the 8 updates after the
//!   restart lose at most half of what the run had gained, from its first 8 updates to the 8
//!   before the kill (fresh weights lose all of it);
//! - **gain at least half the smallest twin's** ([`learning_check`]): over the env steps every run reaches,
//!   the run's gain (mean reward per step over the last quarter minus over the first eighth) is at
//!   least half the gain of the twin that gained least.
//!
//! The two curve checks are as loose as undisturbed runs require: on the 19 undisturbed
//! runs of docs/soak-31, each judged against every three of the other 18 (15 504 trials) and
//! across a restart that did not happen, neither fails (the unit tests replay them). They see a
//! restart that loses the policy and a run that stops learning or collapses; they cannot see a
//! cost smaller than the spread between undisturbed runs (a run ending at +0.2 where its twins
//! end at +0.8 passes, as undisturbed runs do that).
//!
//! `--kills` picks which of these kills are made (`all`, `learner`, `actors`, `scheduler`,
//! `none`), at the same times, so that each kind of fault is measured on its own; the checks of
//! the kinds not made are left out. With `none` the "disturbed" run is one more undisturbed run,
//! and every run is also judged by both curve checks against all the others, and across a
//! restart at the learner's time that did not happen: the checks' false alarms, counted (`false
//! alarms` line, `false_alarms` in `soak.json`).
//!
//! **Pace.** The plan's times assume a machine fast enough for the curve checks: the restart
//! check needs 2 × 8 updates before the learner's kill and 8 after it, and the learning check
//! about 80 in all to raise no false alarms (docs/soak-31). On a slower machine (seen:
//! 22 updates in 20 minutes where another machine made 110) the learner's kill waits until the
//! disturbed run has made [`UPDATES_BEFORE_KILL`] updates, the rest of the plan waits with it,
//! and the soak runs on past `--minutes` until the run has made [`UPDATES_AFTER_KILL`] more
//! (without a learner kill: both counts), up to `--max-minutes`. Each wait is a JSON line, and
//! `soak.json` keeps the seconds the plan was delayed.
//!
//! Output: one JSON line per kill and per check on stdout, `DIR/soak.json`, `DIR/soak.png`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use plotters::prelude::*;
use plumbing::events::{Event, UpdateEvent};
use plumbing::process::{die_with_parent, reap, terminate};
use serde_json::{Value, json};

/// When the twins run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Twin {
    /// At the same time as the disturbed run (all share the machine).
    Parallel,
    /// After the disturbed run, one after the other.
    After,
}

/// Which processes the disturbed run's kills hit (the others run undisturbed). The times are
/// the same in every mode, so that the kinds of fault can be compared one at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kills {
    /// Every kind: the actors' train workers, one SUMO, the scheduler and the learner.
    All,
    /// The learner only, at 50 % of the time.
    Learner,
    /// The actors' train workers and one SUMO only.
    Actors,
    /// The scheduler only, at 30 % of the time.
    Scheduler,
    /// None: the "disturbed" run is one more undisturbed run, judged as a disturbed one would
    /// be. Every run is then also judged against all the others (the false alarms of the curve
    /// check, measured).
    None,
}

impl Kills {
    /// The mode as `--kills` spells it.
    fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self).map(|v| v.get_name().to_owned()).unwrap_or_default()
    }

    fn hits(self, target: Target) -> bool {
        match self {
            Kills::All => true,
            Kills::Learner => target == Target::Learner,
            Kills::Actors => matches!(target, Target::Actor(_) | Target::Sumo(_)),
            Kills::Scheduler => target == Target::Scheduler,
            Kills::None => false,
        }
    }
}

/// Options of `soak`.
#[derive(Debug, clap::Parser)]
#[command(about = "Chaos soak: train through the launcher while kill -9 hits its processes, beside undisturbed twins")]
pub struct SoakArgs {
    /// Training time of each run, minutes (longer when the disturbed run is too slow for the
    /// curve checks: see the module's "Pace").
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// The longest the soak waits for the updates its curve checks need, minutes from the start;
    /// past it, the checks judge what there is (and say how many updates they lacked).
    #[arg(long, default_value_t = 90.0)]
    pub max_minutes: f64,
    /// Output folder (replaced).
    #[arg(long, default_value = "target/soak")]
    pub out: PathBuf,
    /// Actors per run.
    #[arg(long, default_value_t = 3)]
    pub actors: usize,
    /// Seed of the kill times and of the runs (actor i gets seed + i).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Mean time between two actor kills, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub actor_kill_every_s: f64,
    /// Episode length, simulated seconds (whole windows).
    #[arg(long, default_value_t = 1200)]
    pub horizon: usize,
    /// Episodes per update.
    #[arg(long, default_value_t = 2)]
    pub rollouts: usize,
    /// The learner checkpoints every N updates.
    #[arg(long, default_value_t = 2)]
    pub checkpoint_every: u64,
    /// When the undisturbed twins run.
    #[arg(long, value_enum, default_value_t = Twin::Parallel)]
    pub twin: Twin,
    /// Which processes the kills hit.
    #[arg(long, value_enum, default_value_t = Kills::All)]
    pub kills: Kills,
    /// Undisturbed twins (same command and seeds, no kills): the learning check compares the
    /// run's gain with the smallest of theirs.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u16).range(1..=8))]
    pub twins: u16,
    /// The actor configuration (the soak runs it on the TraCI backend, so that every actor has a
    /// SUMO process to kill).
    #[arg(long, default_value = "configs/actor.toml")]
    pub actor_config: PathBuf,
    /// The learner configuration.
    #[arg(long, default_value = "configs/learner.toml")]
    pub learner_config: PathBuf,
    /// First of 2 × (1 + twins) consecutive local ports (learner and scheduler of each run).
    #[arg(long, default_value_t = 52051)]
    pub port_base: u16,
    /// Folder holding `launcher`, `learner`, `actor` and `scheduler` (default: this binary's).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

/// What a kill aimed at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Target {
    Actor(usize),
    Sumo(usize),
    Scheduler,
    Learner,
}

impl Target {
    fn label(self) -> String {
        match self {
            Target::Actor(i) => format!("actor-{i}"),
            Target::Sumo(i) => format!("sumo of actor-{i}"),
            Target::Scheduler => "scheduler".into(),
            Target::Learner => "learner".into(),
        }
    }
}

/// A kill that was made.
#[derive(Debug, Clone)]
struct Kill {
    t: f64,
    target: Target,
    pid: u32,
    /// The actor run it ended (actor kills), or the run whose SUMO died.
    run_id: Option<u64>,
}

/// A line of a child's log, with the soak's clock when it was read.
#[derive(Debug, Clone)]
struct Line {
    t: f64,
    from: String,
    value: Value,
}

/// Follows the growing `*.jsonl` files of one log folder.
struct Logs {
    dir: PathBuf,
    offsets: HashMap<PathBuf, (u64, String)>,
    lines: Vec<Line>,
}

impl Logs {
    fn new(dir: PathBuf) -> Self {
        Self { dir, offsets: HashMap::new(), lines: Vec::new() }
    }

    /// Reads what was appended since the last call.
    fn poll(&mut self, t: f64) -> anyhow::Result<()> {
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return Ok(()) };
        let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        for path in paths.into_iter().filter(|p| p.extension().is_some_and(|e| e == "jsonl")) {
            let from = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let (offset, partial) = self.offsets.entry(path.clone()).or_default();
            let mut file = std::fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
            file.seek(SeekFrom::Start(*offset))?;
            let mut text = String::new();
            let read = file.read_to_string(&mut text).with_context(|| format!("reading {}", path.display()))?;
            *offset += read as u64;
            partial.push_str(&text);
            while let Some(end) = partial.find('\n') {
                let line: String = partial.drain(..=end).collect();
                if let Ok(value) = serde_json::from_str::<Value>(line.trim()) {
                    self.lines.push(Line { t, from: from.clone(), value });
                }
            }
        }
        Ok(())
    }

    fn events<'a>(&'a self, kind: &'a str) -> impl Iterator<Item = &'a Line> + 'a {
        self.lines.iter().filter(move |l| l.value["event"] == kind)
    }

    /// The newest train-worker pid and run id of `actor`.
    fn current_worker(&self, actor: &str) -> Option<(u32, u64)> {
        self.events("started")
            .filter(|l| l.from == actor)
            .last()
            .and_then(|l| Some((u32::try_from(l.value["pid"].as_u64()?).ok()?, l.value["run_id"].as_u64()?)))
    }

    /// Run id → actor name, over every incarnation.
    fn run_owners(&self) -> HashMap<u64, String> {
        self.events("started").filter_map(|l| Some((l.value["run_id"].as_u64()?, l.from.clone()))).collect()
    }

    /// The learner's update lines so far, over every incarnation.
    fn update_count(&self) -> usize {
        self.lines.iter().filter(|l| l.from == "learner" && l.value["event"] == "update").count()
    }

    fn updates(&self) -> Vec<(f64, UpdateEvent)> {
        self.lines
            .iter()
            .filter(|l| l.from == "learner")
            .filter_map(|l| match serde_json::from_value::<Event>(l.value.clone()) {
                Ok(Event::Update(u)) => Some((l.t, u)),
                _ => None,
            })
            .collect()
    }
}

/// One launcher run (disturbed or twin).
struct Run {
    name: String,
    dir: PathBuf,
    child: Child,
    logs: Logs,
}

impl Run {
    fn start(name: &str, args: &SoakArgs, bin_dir: &Path, ports: (u16, u16)) -> anyhow::Result<Self> {
        let dir = args.out.join(name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let log = std::fs::File::create(dir.join("launcher.log")).context("creating launcher.log")?;
        let mut cmd = Command::new(bin_dir.join("launcher"));
        cmd.arg("--restart")
            .arg("--log-dir")
            .arg(dir.join("logs"))
            .arg("--checkpoint-dir")
            .arg(dir.join("checkpoints"))
            .args(["--checkpoint-every", &args.checkpoint_every.to_string()])
            .args(["--actors", &args.actors.to_string(), "--horizon", &args.horizon.to_string()])
            .args(["--rollouts", &args.rollouts.to_string(), "--seed", &args.seed.to_string()])
            .args(["--listen", &format!("127.0.0.1:{}", ports.0)])
            .args(["--scheduler-listen", &format!("127.0.0.1:{}", ports.1), "--scheduler-mode", "training"])
            .arg("--scheduler-args")
            .arg(format!(
                "--batch-tuples 8 --iterations 1000000 --seed {} --resume-latest --checkpoint-dir {}",
                args.seed,
                dir.join("scheduler").display()
            ))
            .arg("--actor-config")
            .arg(&args.actor_config)
            // Every actor on the TraCI backend, so that each has a SUMO process to kill.
            .args(["--actor-args", "--backend traci"])
            .arg("--learner-config")
            .arg(&args.learner_config)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log);
        die_with_parent(&mut cmd);
        let child = cmd.spawn().context("starting the launcher")?;
        Ok(Self { name: name.to_string(), logs: Logs::new(dir.join("logs")), dir, child })
    }

    fn stop(&mut self, t: f64) -> anyhow::Result<()> {
        terminate(&self.child);
        if reap(&mut self.child, Duration::from_secs(180)).is_none() {
            eprintln!("[soak] the {} launcher did not stop in 180 s and was killed", self.name);
        }
        self.logs.poll(t)
    }
}

/// A small deterministic generator for the kill times (xorshift64*).
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The kills of a run of `seconds`, in time order.
fn plan(args: &SoakArgs, seconds: f64) -> Vec<(f64, Target)> {
    let mut rng = Rng(args.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let sumo_actor = args.actors.saturating_sub(1);
    let services = [
        (0.3 * seconds, Target::Scheduler),
        (learner_at(seconds), Target::Learner),
        (0.7 * seconds, Target::Sumo(sumo_actor)),
    ];
    let sumo_at = services[2].0;
    let mut plan = services.to_vec();
    let mut t = 0.0;
    let mut actor = 0;
    loop {
        t += args.actor_kill_every_s * (0.75 + 0.5 * rng.uniform());
        // The last minute is left quiet, so that the last victim can be seen to rejoin.
        if t > seconds - 60.0 {
            break;
        }
        // Each kill's recovery is seen on its own: no actor kill within 20 s of a service kill,
        // and none of the actor whose SUMO was killed for 90 s after (it restarts SUMO itself, as
        // the same run, and the check wants that run's next episode).
        let victim = actor % args.actors.max(1);
        actor += 1;
        let near_service = services.iter().any(|&(at, _)| (t - at).abs() < 20.0);
        if near_service || (victim == sumo_actor && t > sumo_at && t < sumo_at + 90.0) {
            continue;
        }
        plan.push((t, Target::Actor(victim)));
    }
    plan.retain(|&(_, target)| args.kills.hits(target));
    plan.sort_by(|a, b| a.0.total_cmp(&b.0));
    plan
}

/// Processes whose parent is `parent`, with their command's first word.
fn children_of(parent: u32) -> Vec<(u32, String)> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter_map(|pid| {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
            // The fields after the command (which is in parentheses and may hold spaces).
            let rest = &stat[stat.rfind(')')? + 2..];
            let ppid: u32 = rest.split(' ').nth(1)?.parse().ok()?;
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
            let first = cmdline.split(|&b| b == 0).next()?;
            let name = Path::new(std::str::from_utf8(first).ok()?).file_name()?.to_string_lossy().into_owned();
            (ppid == parent).then_some((pid, name))
        })
        .collect()
}

fn kill9(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else { return false };
    // SAFETY: kill(2) with a pid read from /proc a moment ago, of a process of this soak's tree.
    unsafe { libc::kill(pid, libc::SIGKILL) == 0 }
}

/// Makes the kill aimed at `target` in `run`, if its process exists now.
fn strike(run: &Run, target: Target, actors: usize, t: f64) -> Option<Kill> {
    let launcher = run.child.id();
    match target {
        Target::Actor(i) => {
            let (pid, run_id) = run.logs.current_worker(&format!("actor-{i}"))?;
            // Only a live child of this launcher (the newest incarnation may not have started).
            children_of(launcher).iter().any(|&(p, _)| p == pid).then_some(())?;
            kill9(pid).then_some(Kill { t, target, pid, run_id: Some(run_id) })
        }
        Target::Sumo(want) => (0..actors).map(|k| (want + k) % actors).find_map(|i| {
            let (worker, run_id) = run.logs.current_worker(&format!("actor-{i}"))?;
            let (pid, _) = children_of(worker).into_iter().find(|(_, name)| name.starts_with("sumo"))?;
            kill9(pid).then_some(Kill { t, target: Target::Sumo(i), pid, run_id: Some(run_id) })
        }),
        Target::Scheduler | Target::Learner => {
            let name = if target == Target::Learner { "learner" } else { "scheduler" };
            let (pid, _) = children_of(launcher).into_iter().find(|(_, n)| n == name)?;
            kill9(pid).then_some(Kill { t, target, pid, run_id: None })
        }
    }
}

/// Runs the soak; `Ok(true)` when every check passed.
pub fn run(args: SoakArgs, stop: &AtomicBool) -> anyhow::Result<bool> {
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => std::env::current_exe()?.parent().context("the soak binary has a folder")?.to_path_buf(),
    };
    if args.out.exists() {
        std::fs::remove_dir_all(&args.out).with_context(|| format!("removing {}", args.out.display()))?;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let seconds = args.minutes * 60.0;
    let p = args.port_base;

    // Run k (0 the disturbed one, 1.. the twins) listens on ports p + 2k and p + 2k + 1.
    let twin_ports = |k: u16| (p + 2 * k, p + 2 * k + 1);
    let twin_name = |k: u16| format!("twin-{k}");

    let started = Instant::now();
    let mut chaos = Run::start("chaos", &args, &bin_dir, (p, p + 1))?;
    let mut twins = Vec::new();
    if args.twin == Twin::Parallel {
        for k in 1..=args.twins {
            twins.push(Run::start(&twin_name(k), &args, &bin_dir, twin_ports(k))?);
        }
    }
    let planned = plan(&args, seconds);
    let mut learner_planned = planned.iter().any(|&(_, target)| target == Target::Learner);
    let mut pending = planned.into_iter().peekable();
    let mut kills = Vec::new();
    // How far the plan has been pushed back waiting for the disturbed run's updates (see "Pace"),
    // and how many updates it had made when its learner was killed.
    let mut delay = 0.0;
    let mut updates_at_learner_kill = None;
    // Each wait is said once.
    let (mut said_kill_waits, mut said_running_on) = (false, false);
    let cap = args.max_minutes.max(args.minutes) * 60.0;
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(250));
        let t = started.elapsed().as_secs_f64();
        chaos.logs.poll(t)?;
        for twin in &mut twins {
            twin.logs.poll(t)?;
        }
        if let Some(status) = chaos.child.try_wait()? {
            bail!(
                "the disturbed run's launcher exited at {t:.0} s ({status}): see {}",
                chaos.dir.join("launcher.log").display()
            );
        }
        let made = chaos.logs.update_count();
        if t >= seconds + delay {
            if may_end(made, learner_planned, updates_at_learner_kill) {
                break;
            }
            if !said_running_on {
                said_running_on = true;
                println!(
                    "{}",
                    json!({"soak": "running on", "t_s": round1(t), "updates": made, "why": "the curve checks need more of the disturbed run's updates", "until_s": cap})
                );
            }
        }
        if t >= cap {
            println!("{}", json!({"soak": "max minutes reached", "t_s": round1(t), "updates": made}));
            break;
        }
        while let Some(&(at, target)) = pending.peek() {
            match due(at + delay, t, target, made) {
                Due::Later => break,
                Due::Wait => {
                    if !said_kill_waits {
                        said_kill_waits = true;
                        println!(
                            "{}",
                            json!({"soak": "learner kill waits", "t_s": round1(t), "updates": made, "needed": UPDATES_BEFORE_KILL})
                        );
                    }
                    delay = t - at;
                    break;
                }
                Due::Now => {}
            }
            let at = at + delay;
            // A target that is down (restarting) is tried again on the next tick, up to 30 s late.
            match strike(&chaos, target, args.actors, t) {
                Some(kill) => {
                    println!(
                        "{}",
                        json!({"soak": "kill", "t_s": round1(kill.t), "target": kill.target.label(), "pid": kill.pid, "run_id": kill.run_id})
                    );
                    if target == Target::Learner {
                        updates_at_learner_kill = Some(made);
                    }
                    kills.push(kill);
                    pending.next();
                }
                None if t - at > 30.0 => {
                    println!(
                        "{}",
                        json!({"soak": "kill skipped", "t_s": round1(t), "target": target.label(), "why": "no such process for 30 s"})
                    );
                    // Nothing to wait for after a learner kill that was not made.
                    learner_planned &= target != Target::Learner;
                    pending.next();
                }
                None => break,
            }
        }
    }
    let t = started.elapsed().as_secs_f64();
    chaos.stop(t)?;
    for twin in &mut twins {
        twin.stop(t)?;
    }
    if args.twin == Twin::After {
        for k in 1..=args.twins {
            let twin_start = Instant::now();
            let mut twin = Run::start(&twin_name(k), &args, &bin_dir, twin_ports(k))?;
            // As long as the disturbed run ran.
            while twin_start.elapsed().as_secs_f64() < t && !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(500));
                twin.logs.poll(twin_start.elapsed().as_secs_f64())?;
            }
            twin.stop(twin_start.elapsed().as_secs_f64())?;
            twins.push(twin);
        }
    }
    let verdict = judge(&args, &chaos, &twins, &kills);
    draw(&args.out.join("soak.png"), &chaos, &twins, &kills, &verdict)?;
    let all = verdict.checks.iter().all(|c| c.passed);
    let summary = json!({
        "soak": "summary",
        "passed": all,
        "minutes": args.minutes,
        "seconds_run": round1(t),
        "plan_delayed_s": round1(delay),
        "updates_at_learner_kill": updates_at_learner_kill,
        "kills_mode": args.kills.name(),
        "kills": kills.iter().map(|k| json!({"t_s": round1(k.t), "target": k.target.label(), "pid": k.pid, "run_id": k.run_id})).collect::<Vec<_>>(),
        "checks": verdict.checks.iter().map(|c| json!({"check": c.name, "passed": c.passed, "detail": c.detail})).collect::<Vec<_>>(),
        "chaos": verdict.chaos_summary,
        "twins": verdict.twin_summaries,
        "false_alarms": verdict.false_alarms,
        "figure": args.out.join("soak.png"),
    });
    for check in &verdict.checks {
        println!("{}", json!({"soak": "check", "check": check.name, "passed": check.passed, "detail": check.detail}));
    }
    println!("{}", json!({"soak": "runs", "chaos": verdict.chaos_summary, "twins": verdict.twin_summaries}));
    if let Some(false_alarms) = &verdict.false_alarms {
        println!("{}", json!({"soak": "false alarms", "detail": false_alarms}));
    }
    std::fs::write(args.out.join("soak.json"), serde_json::to_string_pretty(&summary)?)?;
    Ok(all)
}

fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

struct Check {
    name: &'static str,
    passed: bool,
    detail: Value,
}

struct Verdict {
    checks: Vec<Check>,
    chaos_summary: Value,
    twin_summaries: Vec<Value>,
    /// With `--kills none`: every undisturbed run judged against the others ([`false_alarms`]).
    false_alarms: Option<Value>,
}

/// A point of a learning curve: (trained env steps so far, mean episode reward per step, wall
/// time of the update, s).
type Point = (f64, f64, f64);

/// (trained env steps so far, mean episode reward per step) after each update.
fn curve(updates: &[(f64, UpdateEvent)]) -> Vec<Point> {
    let mut steps = 0.0;
    updates
        .iter()
        .map(|(t, u)| {
            steps += u.episodes as f64 * u.mean_episode_steps;
            (steps, u.mean_episode_reward / u.mean_episode_steps.max(1.0), *t)
        })
        .collect()
}

fn run_summary(run: &Run) -> Value {
    let updates = run.logs.updates();
    let last = curve(&updates).last().map(|p| p.0).unwrap_or(0.0);
    json!({
        "run": run.name,
        "updates": updates.len(),
        "last_version": updates.last().map(|(_, u)| u.stats.policy_version),
        "trained_env_steps": last,
        "actor_runs": run.logs.events("started").count(),
        "episodes_finished": run.logs.events("episode").count(),
        "stale_samples_dropped": updates.iter().map(|(_, u)| u.stats.dropped_stale).sum::<usize>(),
    })
}

fn judge(args: &SoakArgs, chaos: &Run, twins: &[Run], kills: &[Kill]) -> Verdict {
    let mut checks = Vec::new();
    let updates = chaos.logs.updates();
    let owners = chaos.logs.run_owners();

    // Kills made.
    let count = |f: fn(&Target) -> bool| kills.iter().filter(|k| f(&k.target)).count();
    let (actor_kills, sumo_kills) = (count(|t| matches!(t, Target::Actor(_))), count(|t| matches!(t, Target::Sumo(_))));
    let (scheduler_kills, learner_kills) = (count(|t| *t == Target::Scheduler), count(|t| *t == Target::Learner));
    let hits = |target| usize::from(args.kills.hits(target));
    let wanted_actor_kills = hits(Target::Actor(0))
        * ((args.minutes * 60.0 - 60.0) / args.actor_kill_every_s * 0.7).floor().max(1.0) as usize;
    let actors_as_planned = if wanted_actor_kills == 0 { actor_kills == 0 } else { actor_kills >= wanted_actor_kills };
    checks.push(Check {
        name: "kills made",
        passed: actors_as_planned
            && sumo_kills == hits(Target::Sumo(0))
            && scheduler_kills == hits(Target::Scheduler)
            && learner_kills == hits(Target::Learner),
        detail: json!({"kills": args.kills.name(), "actor": actor_kills, "sumo": sumo_kills,
            "scheduler": scheduler_kills, "learner": learner_kills, "actor_kills_wanted_at_least": wanted_actor_kills}),
    });

    // Complete episodes only.
    let finished: HashMap<(u64, u64), u64> = chaos
        .logs
        .events("episode")
        .filter_map(|l| {
            Some(((l.value["run_id"].as_u64()?, l.value["episode_id"].as_u64()?), l.value["steps"].as_u64()?))
        })
        .collect();
    let mut step_counts: BTreeMap<usize, usize> = BTreeMap::new();
    for (_, u) in &updates {
        for e in &u.batch {
            *step_counts.entry(e.steps).or_default() += 1;
        }
    }
    let full = step_counts.iter().max_by_key(|(_, n)| **n).map(|(s, _)| *s).unwrap_or(0);
    let killed_runs: BTreeSet<u64> =
        kills.iter().filter(|k| matches!(k.target, Target::Actor(_))).filter_map(|k| k.run_id).collect();
    let mut unfinished = Vec::new();
    let mut short = Vec::new();
    let (mut trained, mut from_killed_runs, mut unlisted) = (0usize, 0usize, 0usize);
    for (_, u) in &updates {
        if u.batch.is_empty() {
            unlisted += 1;
        }
        for e in &u.batch {
            trained += 1;
            if !finished.contains_key(&(e.run_id, e.episode_id)) {
                unfinished.push(json!([e.run_id, e.episode_id, u.stats.policy_version]));
            }
            if e.steps != full {
                short.push(json!([e.run_id, e.episode_id, e.steps]));
            }
            from_killed_runs += usize::from(killed_runs.contains(&e.run_id));
        }
    }
    checks.push(Check {
        name: "complete episodes only",
        passed: unfinished.is_empty() && short.is_empty() && unlisted == 0 && trained > 0,
        detail: json!({"episodes_trained": trained, "full_steps": full, "from_runs_later_killed": from_killed_runs,
            "not_finished_by_their_actor": unfinished, "short": short, "updates_without_batch_list": unlisted}),
    });

    // Versions continue across the learner's restart (when the learner is one of the targets).
    let learner_kill = kills.iter().find(|k| k.target == Target::Learner);
    let versions = match learner_kill {
        Some(kill) => {
            // The learner's lines in the order it printed them, cut into incarnations at each
            // `listening` line (the clock of a line is only when the soak read it).
            let mut incarnations: Vec<Vec<&Line>> = Vec::new();
            for line in chaos.logs.lines.iter().filter(|l| l.from == "learner") {
                if line.value["event"] == "listening" || incarnations.is_empty() {
                    incarnations.push(Vec::new());
                }
                if let Some(incarnation) = incarnations.last_mut() {
                    incarnation.push(line);
                }
            }
            let killed = incarnations.iter().rposition(|i| i.first().is_some_and(|l| l.t <= kill.t));
            let version_of = |l: &&Line, kind: &str| {
                (l.value["event"] == kind).then(|| l.value["policy_version"].as_u64()).flatten()
            };
            let old = killed.map(|k| &incarnations[k]);
            let new = killed.and_then(|k| incarnations.get(k + 1));
            let checkpoint_before = old.and_then(|i| i.iter().filter_map(|l| version_of(l, "checkpoint")).max());
            let before = old.and_then(|i| i.iter().filter_map(|l| version_of(l, "update")).max());
            let after: Vec<u64> =
                new.map(|i| i.iter().filter_map(|l| version_of(l, "update")).collect()).unwrap_or_default();
            let first_after = after.first().copied();
            let passed = checkpoint_before.is_some_and(|c| c >= 1 && first_after == Some(c + 1))
                && after.last().copied() > before;
            Check {
                name: "versions continue",
                passed,
                detail: json!({"last_version_before_kill": before, "last_checkpoint_before_kill": checkpoint_before,
                    "first_version_after_restart": first_after, "last_version": after.last(),
                    "learner_incarnations": incarnations.len()}),
            }
        }
        None => {
            Check { name: "versions continue", passed: false, detail: json!({"why": "the learner was never killed"}) }
        }
    };
    if args.kills.hits(Target::Learner) {
        checks.push(versions);
    }

    // Every victim rejoined.
    let mut rejoins = Vec::new();
    let mut all_rejoined = true;
    for kill in kills {
        let (rejoined, detail) = match kill.target {
            Target::Actor(i) | Target::Sumo(i) => {
                let actor = format!("actor-{i}");
                let later_episodes: BTreeSet<(u64, u64)> = chaos
                    .logs
                    .events("episode")
                    // A second's margin: a line printed just before the kill is read after it.
                    .filter(|l| l.from == actor && l.t > kill.t + 1.0)
                    .filter_map(|l| Some((l.value["run_id"].as_u64()?, l.value["episode_id"].as_u64()?)))
                    .collect();
                let trained_at = updates
                    .iter()
                    .filter(|(t, _)| *t > kill.t)
                    .find(|(_, u)| u.batch.iter().any(|e| later_episodes.contains(&(e.run_id, e.episode_id))))
                    .map(|(t, _)| *t);
                let new_run = chaos
                    .logs
                    .events("started")
                    .find(|l| l.from == actor && l.t > kill.t)
                    .and_then(|l| l.value["run_id"].as_u64());
                // An actor comes back as a new run; an actor whose SUMO died restarts SUMO itself
                // and goes on as the same run.
                let same_run_trained = updates.iter().filter(|(t, _)| *t > kill.t).any(|(_, u)| {
                    u.batch
                        .iter()
                        .any(|e| Some(e.run_id) == kill.run_id && later_episodes.contains(&(e.run_id, e.episode_id)))
                });
                let ok = trained_at.is_some()
                    && match kill.target {
                        Target::Sumo(_) => same_run_trained,
                        _ => new_run.is_some_and(|r| Some(r) != kill.run_id),
                    };
                (
                    ok,
                    json!({"new_run_id": new_run, "same_run_trained_again": same_run_trained,
                        "trained_again_after_s": trained_at.map(|t| round1(t - kill.t))}),
                )
            }
            Target::Scheduler => {
                let back = chaos.logs.events("listening").find(|l| l.from == "scheduler" && l.t > kill.t).map(|l| l.t);
                let iteration = chaos
                    .logs
                    .events("iteration")
                    .find(|l| l.from == "scheduler" && back.is_some_and(|b| l.t >= b))
                    .map(|l| (l.t, l.value["iteration"].as_u64()));
                (
                    back.is_some() && iteration.is_some(),
                    json!({"listening_again_after_s": back.map(|b| round1(b - kill.t)),
                        "next_iteration": iteration.map(|i| json!({"after_s": round1(i.0 - kill.t), "iteration": i.1}))}),
                )
            }
            Target::Learner => {
                let back = chaos.logs.events("listening").find(|l| l.from == "learner" && l.t > kill.t).map(|l| l.t);
                let trained = updates.iter().find(|(t, _)| *t > kill.t).map(|(t, _)| *t);
                let runs_after: BTreeSet<String> = updates
                    .iter()
                    .filter(|(t, _)| *t > kill.t)
                    .flat_map(|(_, u)| u.batch.iter().filter_map(|e| owners.get(&e.run_id).cloned()))
                    .collect();
                (
                    back.is_some() && trained.is_some() && runs_after.len() == args.actors,
                    json!({"listening_again_after_s": back.map(|b| round1(b - kill.t)),
                        "first_update_after_s": trained.map(|t| round1(t - kill.t)), "actors_trained_after": runs_after}),
                )
            }
        };
        all_rejoined &= rejoined;
        rejoins.push(
            json!({"target": kill.target.label(), "t_s": round1(kill.t), "rejoined": rejoined, "detail": detail}),
        );
    }
    if args.kills != Kills::None {
        checks.push(Check {
            name: "every victim rejoined",
            passed: all_rejoined && !kills.is_empty(),
            detail: json!(rejoins),
        });
    }

    // The learning curve: kept across the learner's restart, and as much learned as the twins.
    let c = curve(&updates);
    let w: Vec<_> = twins.iter().map(|twin| curve(&twin.logs.updates())).collect();
    if let Some(kill) = learner_kill {
        checks.push(restart_check(&c, kill.t));
    }
    checks.push(learning_check(&c, &w));
    let false_alarms = (args.kills == Kills::None).then(|| {
        let mut all = vec![c.clone()];
        all.extend(w.iter().cloned());
        let names: Vec<&str> =
            std::iter::once(chaos.name.as_str()).chain(twins.iter().map(|t| t.name.as_str())).collect();
        false_alarms(&all, &names, learner_at(args.minutes * 60.0))
    });
    Verdict {
        checks,
        chaos_summary: run_summary(chaos),
        twin_summaries: twins.iter().map(run_summary).collect(),
        false_alarms,
    }
}

/// With no kills every run is undisturbed: each one judged by both curve checks, as the disturbed
/// run would be, against all the other runs as its twins, and across a learner restart that did
/// not happen, at `restart_at` on its own clock. Every failure is a false alarm.
fn false_alarms(curves: &[Vec<Point>], names: &[&str], restart_at: f64) -> Value {
    let trials: Vec<Value> = (0..curves.len())
        .map(|i| {
            let others: Vec<Vec<Point>> =
                curves.iter().enumerate().filter(|&(k, _)| k != i).map(|(_, c)| c.clone()).collect();
            let (restart, learning) = (restart_check(&curves[i], restart_at), learning_check(&curves[i], &others));
            json!({"judged": names[i], "against": others.len(),
                "restart_passed": restart.passed, "restart_margin": restart.detail["margin"],
                "learning_passed": learning.passed, "learning_margin": learning.detail["margin"]})
        })
        .collect();
    let failed = |key: &str| trials.iter().filter(|t| t[key] == false).count();
    json!({"trials": trials.len(), "restart_failed": failed("restart_passed"), "learning_failed": failed("learning_passed"),
        "restart_at_s": restart_at, "each": trials})
}

/// Updates averaged at a run's start and on either side of the learner's restart.
const WINDOW: usize = 8;

/// The share of a run's learning that each curve check lets the faults take away. Measured
/// (docs/soak-31): undisturbed runs of the same seeds end from +0.05 to +1.10 reward per step,
/// after gains of 1.8 to 3.0, so a much tighter rule fails runs that nothing disturbed.
const MAY_LOSE: f64 = 0.5;

/// When the learner is killed in a run of `seconds` (the plan's time, also where the false-alarm
/// trials put a restart that did not happen).
fn learner_at(seconds: f64) -> f64 {
    0.5 * seconds
}

/// Updates the disturbed run must have made before its learner is killed. The restart check
/// needs 2 × [`WINDOW`]; the learning check needs about 80 in all to raise no false alarms
/// (docs/soak-31, session 27: the 19 undisturbed runs cut to 36 updates fail 5.4 % of its
/// trials, to 64 0.1 %, to 80 none). The fast machine's soaks killed the learner at 42 to 48.
const UPDATES_BEFORE_KILL: usize = 40;
/// Updates it must make after the learner's kill (80 in all with the 40 before).
const UPDATES_AFTER_KILL: usize = 40;

/// What the soak does with the next kill of its plan, now due at `at` (its planned time plus the
/// plan's delay so far), at `t`, with `made` updates of the disturbed run.
#[derive(Debug, PartialEq, Eq)]
enum Due {
    /// Not yet.
    Later,
    /// The learner's kill is due but the run has fewer than [`UPDATES_BEFORE_KILL`] updates:
    /// the kill, and the rest of the plan with it, waits.
    Wait,
    Now,
}

fn due(at: f64, t: f64, target: Target, made: usize) -> Due {
    if at > t {
        Due::Later
    } else if target == Target::Learner && made < UPDATES_BEFORE_KILL {
        Due::Wait
    } else {
        Due::Now
    }
}

/// Whether the disturbed run, with `made` updates, has what the curve checks need: with a
/// learner kill in the plan, [`UPDATES_AFTER_KILL`] updates after it (`None`: not made yet);
/// without one, both counts (the false-alarm trials put a restart where the kill would be).
fn may_end(made: usize, learner_planned: bool, updates_at_learner_kill: Option<usize>) -> bool {
    match (learner_planned, updates_at_learner_kill) {
        (true, Some(at_kill)) => made >= at_kill + UPDATES_AFTER_KILL,
        (true, None) => false,
        (false, _) => made >= UPDATES_BEFORE_KILL + UPDATES_AFTER_KILL,
    }
}

fn mean_of(ys: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = ys.fold((0.0, 0usize), |(s, n), y| (s + y, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// The learner's restart kept what the run had learned: over the `WINDOW` updates after the
/// restart (`at`, seconds on the run's clock) the mean reward per step is at most `MAY_LOSE` of
/// the run's gain below the `WINDOW` updates before it, the gain being the level before the kill
/// minus the level of the run's first `WINDOW` updates. A restart from fresh weights falls back
/// to about the first level (a loss of all the gain); one from an older checkpoint loses part.
fn restart_check(c: &[Point], at: f64) -> Check {
    const NAME: &str = "learning kept across the learner's restart";
    let k = c.iter().take_while(|p| p.2 <= at).count();
    let tolerates = format!(
        "a fall over the {WINDOW} updates after the restart of up to {MAY_LOSE} of what the run had gained since its first {WINDOW}"
    );
    if k < 2 * WINDOW || c.len() < k + WINDOW {
        return Check {
            name: NAME,
            passed: false,
            detail: json!({"why": format!("{} updates before the restart and {} after; {} and {WINDOW} needed",
                k, c.len() - k, 2 * WINDOW), "tolerates": tolerates}),
        };
    }
    let level = |points: &[Point]| points.iter().map(|p| p.1).sum::<f64>() / points.len() as f64;
    let (first, before, after) = (level(&c[..WINDOW]), level(&c[k - WINDOW..k]), level(&c[k..k + WINDOW]));
    let gained = before - first;
    let threshold = before - MAY_LOSE * gained.max(0.0);
    Check {
        name: NAME,
        passed: after >= threshold,
        detail: json!({"first_level": first, "level_before": before, "level_after": after, "gained": gained,
            "lowest_allowed": threshold, "margin": after - threshold, "updates_before_restart": k,
            "tolerates": tolerates}),
    }
}

/// The run learned at least `1 - MAY_LOSE` of what the twin that learned least did: over the
/// trained env steps every run reaches, a run's gain is its mean reward per step over the last
/// quarter minus its mean over the first eighth. It sees a run that stopped learning early or
/// collapsed; it cannot see one that learned somewhat less than its twins, because undisturbed
/// runs of the same seeds end far apart (see [`MAY_LOSE`]).
fn learning_check(c: &[Point], w: &[Vec<Point>]) -> Check {
    const NAME: &str = "gain at least half the smallest twin's";
    let last = |points: &[Point]| points.last().map(|p| p.0).unwrap_or(0.0);
    let reach = w.iter().map(|points| last(points)).fold(last(c), f64::min);
    let gain = |points: &[Point]| -> Option<(f64, f64)> {
        let first = mean_of(points.iter().filter(|p| p.0 <= reach / 8.0).map(|p| p.1))?;
        let end = mean_of(points.iter().filter(|p| p.0 > 0.75 * reach && p.0 <= reach).map(|p| p.1))?;
        Some((first, end))
    };
    let tolerates = format!("a gain down to {} of the smallest twin's", 1.0 - MAY_LOSE);
    let twins: Option<Vec<(f64, f64)>> = w.iter().map(|points| gain(points)).collect();
    match (gain(c), twins) {
        (Some((first, end)), Some(twins)) if !twins.is_empty() => {
            let least = twins.iter().map(|(a, b)| b - a).fold(f64::INFINITY, f64::min);
            let threshold = (1.0 - MAY_LOSE) * least;
            let gained = end - first;
            Check {
                name: NAME,
                passed: gained >= threshold,
                detail: json!({"env_steps_compared": reach, "first_level": first, "final_level": end, "gained": gained,
                    "twins_gained": twins.iter().map(|(a, b)| b - a).collect::<Vec<_>>(),
                    "twins_final_level": twins.iter().map(|t| t.1).collect::<Vec<_>>(),
                    "lowest_allowed": threshold, "margin": gained - threshold, "tolerates": tolerates}),
            }
        }
        _ => Check {
            name: NAME,
            passed: false,
            detail: json!({"why": "a run has no update in the first eighth or the last quarter of the env steps all reach",
                "env_steps_compared": reach, "twins": w.len(), "tolerates": tolerates}),
        },
    }
}

/// A kind of kill in the figure: its legend, its colour, and which targets it covers.
type KillKind = (&'static str, RGBColor, fn(&Target) -> bool);

fn draw(path: &Path, chaos: &Run, twins: &[Run], kills: &[Kill], verdict: &Verdict) -> anyhow::Result<()> {
    crate::pipeline::report::register_font().map_err(|e| anyhow::anyhow!("{e}"))?;
    let c = curve(&chaos.logs.updates());
    let w: Vec<_> = twins.iter().map(|twin| curve(&twin.logs.updates())).collect();
    let x1 = c.iter().chain(w.iter().flatten()).map(|p| p.0).fold(1.0, f64::max);
    let ys = c.iter().chain(w.iter().flatten()).map(|p| p.1);
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    let (y0, y1) = if y0.is_finite() && y1 > y0 { (y0 - 0.05 * (y1 - y0), y1 + 0.05 * (y1 - y0)) } else { (-1.0, 1.0) };
    // Where the disturbed run was, in trained env steps, when each kill was made.
    let x_at = |t: f64| c.iter().take_while(|p| p.2 <= t).last().map(|p| p.0).unwrap_or(0.0);
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("{}: {e}", path.display());
    let failed: Vec<&str> = verdict.checks.iter().filter(|c| !c.passed).map(|c| c.name).collect();
    let root = BitMapBackend::new(path, (1100, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Chaos soak: mean episode reward per step against trained env steps (kills as lines); {}",
                if failed.is_empty() {
                    "every check passed".to_string()
                } else {
                    format!("failed: {}", failed.join(", "))
                }
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .light_line_style(WHITE)
        .x_desc("trained env steps")
        .y_desc("team reward / step")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    // The twins' envelope: in each of 8 bins of the env steps all reach, their lowest and
    // highest bin mean (shown; the checks are the lines of `verdict`).
    let band = RGBColor(31, 119, 180);
    let reach = w.iter().map(|points| points.last().map_or(0.0, |p| p.0)).fold(f64::INFINITY, f64::min);
    for b in 0..8 {
        let (bx0, bx1) = (reach * b as f64 / 8.0, reach * (b + 1) as f64 / 8.0);
        let means: Vec<f64> = w
            .iter()
            .filter_map(|points| mean_of(points.iter().filter(|p| p.0 > bx0 && p.0 <= bx1).map(|p| p.1)))
            .collect();
        let (lo, hi) = means.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| (a.min(y), b.max(y)));
        if !reach.is_finite() || !lo.is_finite() {
            continue;
        }
        chart
            .draw_series(std::iter::once(Rectangle::new([(bx0, lo), (bx1, hi)], band.mix(0.12).filled())))
            .map_err(|e| err(&e))?;
    }
    let kinds: [KillKind; 4] = [
        ("actor killed", RGBColor(255, 127, 14), |t| matches!(t, Target::Actor(_))),
        ("SUMO killed", RGBColor(148, 103, 189), |t| matches!(t, Target::Sumo(_))),
        ("scheduler killed", RGBColor(44, 160, 44), |t| *t == Target::Scheduler),
        ("learner killed", RGBColor(214, 39, 40), |t| *t == Target::Learner),
    ];
    for (label, color, is) in kinds {
        let xs: Vec<f64> = kills.iter().filter(|k| is(&k.target)).map(|k| x_at(k.t)).collect();
        if xs.is_empty() {
            continue;
        }
        chart
            .draw_series(xs.iter().map(|&x| PathElement::new(vec![(x, y0), (x, y1)], color.stroke_width(1))))
            .map_err(|e| err(&e))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    // Twins in shades of the band's blue, the disturbed run in black.
    let shades = [band, RGBColor(23, 190, 207), RGBColor(106, 61, 154), RGBColor(127, 127, 127)];
    let mut lines: Vec<(String, &Vec<Point>, RGBColor)> = w
        .iter()
        .zip(twins)
        .enumerate()
        .map(|(k, (points, twin))| (format!("undisturbed {}", twin.name), points, shades[k % shades.len()]))
        .collect();
    if let Some(first) = lines.first_mut() {
        first.0.push_str(" (band: the twins' lowest to highest mean per bin)");
    }
    lines.push(("disturbed".to_string(), &c, RGBColor(0, 0, 0)));
    for (label, points, color) in lines {
        chart
            .draw_series(LineSeries::new(points.iter().map(|p| (p.0, p.1)), color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn the_plan_kills_each_service_once_and_an_actor_about_every_interval_in_turn() {
        let args = SoakArgs::parse_from(["soak", "--minutes", "20", "--actors", "3"]);
        let plan = plan(&args, 1200.0);
        let actors: Vec<usize> =
            plan.iter().filter_map(|(_, t)| if let Target::Actor(i) = t { Some(*i) } else { None }).collect();
        assert!((14..=24).contains(&actors.len()), "{} actor kills in 20 min at one per ~60 s", actors.len());
        assert_eq!(&actors[..4], &[0, 1, 2, 0], "actors in turn");
        for once in [Target::Scheduler, Target::Learner, Target::Sumo(2)] {
            assert_eq!(plan.iter().filter(|(_, t)| *t == once).count(), 1, "{once:?}");
        }
        assert!(plan.windows(2).all(|w| w[0].0 <= w[1].0), "in time order");
        assert!(plan.iter().all(|(t, _)| *t > 0.0 && *t <= 1140.0), "the last minute is quiet");
        for &(at, service) in &[(360.0, Target::Scheduler), (600.0, Target::Learner), (840.0, Target::Sumo(2))] {
            assert!(plan.iter().any(|&(t, s)| t == at && s == service), "{service:?} at {at}");
            let near: Vec<f64> = plan
                .iter()
                .filter(|(t, s)| matches!(s, Target::Actor(_)) && (t - at).abs() < 20.0)
                .map(|p| p.0)
                .collect();
            assert!(near.is_empty(), "actor kills {near:?} within 20 s of the {service:?} kill");
        }
        assert!(
            !plan.iter().any(|&(t, s)| s == Target::Actor(2) && t > 840.0 && t < 930.0),
            "the actor whose SUMO was killed is left alone long enough to show it restarted SUMO"
        );
    }

    #[test]
    fn each_kind_of_kill_keeps_its_times_and_the_others_are_left_out() {
        let with = |kills: &str| plan(&SoakArgs::parse_from(["soak", "--minutes", "20", "--kills", kills]), 1200.0);
        let all = with("all");
        assert_eq!(with("learner"), vec![(600.0, Target::Learner)]);
        assert_eq!(with("scheduler"), vec![(360.0, Target::Scheduler)]);
        assert!(with("none").is_empty());
        let actors = with("actors");
        let expected: Vec<(f64, Target)> =
            all.iter().copied().filter(|(_, t)| matches!(t, Target::Actor(_) | Target::Sumo(_))).collect();
        assert_eq!(actors, expected, "the actor kills of `all`, at the same times");
        assert!(actors.len() >= 15 && actors.iter().any(|(_, t)| matches!(t, Target::Sumo(_))), "{actors:?}");
        let error = SoakArgs::try_parse_from(["soak", "--kills", "some"]).unwrap_err().to_string();
        assert!(error.contains("--kills"), "{error}");
    }

    /// A learning curve: `n` updates of 2400 env steps, one a second, rising from -2 to 0 over
    /// the first half and flat after, with an alternating wobble of 0.1.
    fn rising(n: usize) -> Vec<Point> {
        (1..=n)
            .map(|i| {
                let level = -2.0 + 2.0 * (2.0 * i as f64 / n as f64).min(1.0);
                (2400.0 * i as f64, level + if i % 2 == 0 { 0.1 } else { -0.1 }, i as f64)
            })
            .collect()
    }

    #[test]
    fn the_restart_check_fails_a_restart_from_fresh_weights_and_tolerates_half_the_gain() {
        let run = rising(80);
        let ok = restart_check(&run, 60.0);
        assert!(ok.passed, "{}", ok.detail);
        // From the first 8 updates' level (-2 + 0.05 x 4.5; the wobble cancels) to the plateau's 0.
        assert!((ok.detail["gained"].as_f64().unwrap() - 1.775).abs() < 1e-9, "{}", ok.detail);
        // Fresh weights at the restart: the run falls back to its first level and climbs again.
        let fresh: Vec<Point> = run[..60]
            .iter()
            .copied()
            .chain(rising(80)[..20].iter().map(|p| (p.0 + 144_000.0, p.1, p.2 + 60.0)))
            .collect();
        let lost = restart_check(&fresh, 60.0);
        assert!(!lost.passed, "{}", lost.detail);
        // A fall of 40 % of the gain is tolerated, one of 70 % is not.
        let fall = |share: f64| -> Vec<Point> {
            run.iter().map(|&(x, y, t)| (x, if t > 60.0 { y - share * 2.0 } else { y }, t)).collect()
        };
        assert!(restart_check(&fall(0.4), 60.0).passed);
        assert!(!restart_check(&fall(0.7), 60.0).passed);
        // Too few updates on either side to judge: a failure that says why.
        let early = restart_check(&run, 10.0);
        assert!(!early.passed && early.detail["why"].is_string(), "{}", early.detail);
        let late = restart_check(&run, 78.0);
        assert!(!late.passed && late.detail["why"].is_string(), "{}", late.detail);
    }

    #[test]
    fn the_learning_check_fails_a_run_that_learned_less_than_half_of_the_smallest_twins_gain() {
        let twin = |scale: f64| -> Vec<Point> {
            rising(64).iter().map(|&(x, y, t)| (x, -2.0 + scale * (y + 2.0), t)).collect()
        };
        let twins = [twin(1.0), twin(0.8)];
        for (scale, passes) in [(1.1, true), (0.6, true), (0.3, false), (0.0, false)] {
            let check = learning_check(&twin(scale), &twins);
            assert_eq!(check.passed, passes, "gain x{scale}: {}", check.detail);
        }
        let detail = learning_check(&twin(0.6), &twins).detail;
        // The smallest twin's gain is 0.8 x about 1.95; half of it is allowed.
        let least =
            detail["twins_gained"].as_array().unwrap().iter().filter_map(Value::as_f64).fold(f64::INFINITY, f64::min);
        assert!((detail["lowest_allowed"].as_f64().unwrap() - 0.5 * least).abs() < 1e-9, "{detail}");
        // Only the env steps every run reaches count: a longer twin does not move the window.
        let longer = twin(1.0).into_iter().chain((65..=96).map(|i| (2400.0 * i as f64, 5.0, i as f64))).collect();
        let same = learning_check(&twin(0.6), &[longer, twin(0.8)]);
        assert_eq!(same.detail["env_steps_compared"], detail["env_steps_compared"]);
        assert_eq!(same.detail["gained"], detail["gained"]);
        // A twin without updates in the windows compared cannot judge.
        let none = learning_check(&twin(1.0), &[Vec::new()]);
        assert!(!none.passed && none.detail["why"].is_string(), "{}", none.detail);
    }

    /// The undisturbed runs of docs/soak-31 (same command and seeds, six soaks): their learner
    /// logs as curves, the clock being the update's index (the saved logs hold no read times).
    fn measured_undisturbed_runs() -> Vec<(String, Vec<Point>)> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/soak-31");
        let mut runs = Vec::new();
        for (soak, names) in [
            ("none-1", &["chaos", "twin-1", "twin-2", "twin-3"][..]),
            ("learner-1", &["twin-1", "twin-2", "twin-3"]),
            ("actors-1", &["twin-1", "twin-2", "twin-3"]),
            ("make-1", &["twin-1", "twin-2", "twin-3"]),
            ("make-2", &["twin-1", "twin-2", "twin-3"]),
            ("make-3", &["twin-1", "twin-2", "twin-3"]),
        ] {
            for name in names {
                let path = root.join(soak).join(format!("{name}-learner.jsonl"));
                let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let updates: Vec<(f64, UpdateEvent)> = text
                    .lines()
                    .filter_map(|l| match Event::parse(l) {
                        Some(Event::Update(u)) => Some(u),
                        _ => None,
                    })
                    .enumerate()
                    .map(|(i, u)| ((i + 1) as f64, u))
                    .collect();
                runs.push((format!("{soak}/{name}"), curve(&updates)));
            }
        }
        runs
    }

    #[test]
    fn a_slow_run_delays_the_learner_kill_and_runs_on_until_the_restart_check_has_its_updates() {
        let (before, after) = (UPDATES_BEFORE_KILL, UPDATES_AFTER_KILL);
        assert!(before >= 2 * WINDOW && after >= WINDOW, "the restart check's windows fit");
        // The learner's kill at its time waits while the run has too few updates; others do not.
        assert_eq!(due(600.0, 599.0, Target::Learner, before), Due::Later);
        assert_eq!(due(600.0, 600.5, Target::Learner, before - 1), Due::Wait);
        assert_eq!(due(600.0, 600.5, Target::Learner, before), Due::Now);
        assert_eq!(due(600.0, 600.5, Target::Actor(1), 0), Due::Now);
        assert_eq!(due(600.0, 600.5, Target::Scheduler, 0), Due::Now);
        // With a learner kill planned, the soak ends only once the kill was made and followed
        // by enough updates; without one, once it has both counts.
        assert!(!may_end(10_000, true, None));
        assert!(!may_end(before + after - 1, true, Some(before)));
        assert!(may_end(before + after, true, Some(before)));
        assert!(may_end(40 + after, true, Some(40)));
        assert!(!may_end(before + after - 1, false, None));
        assert!(may_end(before + after, false, None));
        // The fast machine's soaks (docs/soak-31/make-*: 110 and more updates, the learner
        // killed at 42 to 48) never waited.
        assert!(may_end(110, true, Some(48)));
        assert_eq!(due(600.0, 600.5, Target::Learner, 42), Due::Now);
        assert!(before + after >= 80, "the learning check's measured need");
        let args = SoakArgs::parse_from(["soak"]);
        assert_eq!((args.minutes, args.max_minutes), (20.0, 90.0));
    }

    #[test]
    fn the_measured_undisturbed_runs_raise_no_false_alarm_and_a_lost_restart_or_a_collapse_still_fails() {
        let runs = measured_undisturbed_runs();
        assert_eq!(runs.len(), 19);
        assert!(runs.iter().all(|(_, c)| c.len() > 100), "every run has its ~130 updates");
        // Every run against every three of the others as its twins, and across a restart at half
        // its updates that did not happen.
        let mut trials = 0;
        for (i, (name, c)) in runs.iter().enumerate() {
            let restart = restart_check(c, (c.len() / 2) as f64);
            assert!(restart.passed, "{name}: {}", restart.detail);
            let others: Vec<&Vec<Point>> =
                runs.iter().enumerate().filter(|&(k, _)| k != i).map(|(_, r)| &r.1).collect();
            for a in 0..others.len() {
                for b in a + 1..others.len() {
                    for d in b + 1..others.len() {
                        let check = learning_check(c, &[others[a].clone(), others[b].clone(), others[d].clone()]);
                        assert!(check.passed, "{name} against {a}, {b}, {d}: {}", check.detail);
                        trials += 1;
                    }
                }
            }
            // The same run with fresh weights at the restart, or collapsed to its first level for
            // its last half: both fail.
            let half = c.len() / 2;
            let fresh: Vec<Point> = c[..half]
                .iter()
                .copied()
                .chain(c.iter().take(c.len() - half).map(|p| (p.0 + c[half - 1].0, p.1, p.2 + half as f64)))
                .collect();
            assert!(!restart_check(&fresh, half as f64).passed, "{name} from fresh weights");
            let first = c[0].1;
            let collapsed: Vec<Point> =
                c.iter().map(|&(x, y, t)| (x, if t > half as f64 { first } else { y }, t)).collect();
            let against: Vec<Vec<Point>> = others.iter().take(3).map(|o| (*o).clone()).collect();
            assert!(!learning_check(&collapsed, &against).passed, "{name} collapsed");
        }
        assert_eq!(trials, 19 * 816, "each of 19 runs against every 3 of the other 18");
    }

    #[test]
    fn the_curve_accumulates_trained_env_steps_and_divides_the_reward_by_the_episode_length() {
        let update = |episodes, reward| UpdateEvent {
            episodes,
            mean_episode_reward: reward,
            mean_episode_steps: 100.0,
            env_steps_per_s: 0.0,
            update_s: 0.0,
            batch_digest: String::new(),
            batch: Vec::new(),
            stats: Default::default(),
        };
        let c = curve(&[(1.0, update(2, -50.0)), (2.0, update(3, -20.0))]);
        assert_eq!(c, vec![(200.0, -0.5, 1.0), (500.0, -0.2, 2.0)]);
    }

    #[test]
    fn logs_are_followed_across_partial_lines_and_appends() {
        let dir = std::env::temp_dir().join(format!("soak-logs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("actor-0.jsonl");
        std::fs::write(&path, "{\"event\":\"started\",\"run_id\":7,\"pid\":42}\n{\"event\":\"epi").unwrap();
        let mut logs = Logs::new(dir.clone());
        logs.poll(1.0).unwrap();
        assert_eq!(logs.lines.len(), 1);
        assert_eq!(logs.current_worker("actor-0"), Some((42, 7)));
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
        writeln!(f, "sode\",\"run_id\":7,\"episode_id\":0,\"steps\":9}}").unwrap();
        writeln!(f, "{{\"event\":\"started\",\"run_id\":8,\"pid\":43}}").unwrap();
        logs.poll(2.0).unwrap();
        assert_eq!(logs.events("episode").count(), 1);
        assert_eq!(logs.events("episode").next().map(|l| l.t), Some(2.0));
        assert_eq!(logs.current_worker("actor-0"), Some((43, 8)));
        assert_eq!(logs.run_owners().len(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
