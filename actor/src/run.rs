//! The jobs behind the CLI: `simulate` (a controller over a demand) and `bench` (SUMO alone
//! against the actor over TraCI on the same demand and the same fixed-time plan).

use crate::config::{ActorConfig, Backend, PlanEntry};
use crate::controller::{self, ControllerKind, FixedTime};
use crate::demand::{Arrival, DemandGenerator, OdMatrix, Routes};
use crate::env::{EnvError, Environment, World};
use crate::metrics::{Accumulator, Summary};
use crate::signal::{PHASE_COUNT, Phase};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// What `actor simulate` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SimulateReport {
    pub controller: ControllerKind,
    pub seed: u64,
    pub wall_s: f64,
    pub steps_per_s: f64,
    #[serde(flatten)]
    pub summary: Summary,
}

/// Where the demand comes from.
#[derive(Debug, Clone)]
pub enum DemandSource {
    Baseline,
    File(std::path::PathBuf),
}

impl DemandSource {
    pub fn parse(text: &str) -> Self {
        if text == "baseline" { DemandSource::Baseline } else { DemandSource::File(text.into()) }
    }

    pub fn load(&self, world: &World) -> Result<OdMatrix, EnvError> {
        Ok(match self {
            DemandSource::Baseline => world.baseline_demand(),
            DemandSource::File(path) => OdMatrix::load(path, &world.network.grid)?,
        })
    }
}

/// Runs `controller` for `seconds` simulated seconds.
pub fn simulate(
    world: Arc<World>,
    kind: ControllerKind,
    demand: OdMatrix,
    seconds: u64,
    seed: u64,
) -> Result<SimulateReport, EnvError> {
    let started = Instant::now();
    let mut env = Environment::start(world, demand, seed)?;
    let mut controller = controller::build(kind, &env);
    let mut decisions = vec![None; env.signals().len()];
    let mut acc = Accumulator::default();
    for _ in 0..seconds {
        controller.decide(&env, &mut decisions);
        let out = env.step(&decisions)?;
        acc.add(&out.metrics);
    }
    env.close()?;
    let wall_s = started.elapsed().as_secs_f64();
    Ok(SimulateReport { controller: kind, seed, wall_s, steps_per_s: seconds as f64 / wall_s, summary: acc.summary() })
}

/// What `actor bench` prints.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub backend: String,
    pub seconds: u64,
    pub vehicles: u64,
    pub sumo_alone_steps_per_s: f64,
    pub actor_steps_per_s: f64,
    pub ratio_vs_sumo: f64,
    /// The same ratio in CPU time (user + system, SUMO's child processes included): steadier than
    /// wall time on a busy machine.
    pub cpu_ratio_vs_sumo: f64,
    /// Share of the actor's wall time spent inside the backend's step (SUMO + exchange).
    pub backend_share: f64,
    /// Wall time per step outside the backend (our observation, metrics, demand), microseconds.
    pub actor_us_per_step: f64,
    /// Peak resident memory of the actor process, MB (with libsumo, SUMO's memory included).
    pub actor_peak_rss_mb: f64,
    pub mean_queue: f64,
}

/// SUMO alone (route file + static programs) against the actor over TraCI, same demand and plan.
pub fn bench(
    world: Arc<World>,
    backend: Backend,
    seconds: u64,
    seed: u64,
    work_dir: &Path,
) -> Result<BenchReport, anyhow::Error> {
    let demand = world.baseline_demand();
    let plan = world.config.controllers.fixed_time.plan.clone();
    std::fs::create_dir_all(work_dir)?;
    let (routes_file, vehicles) = write_route_file(&world, &demand, seconds, seed, work_dir)?;
    let tls_file = work_dir.join("fixed-time.add.xml");
    std::fs::write(&tls_file, tls_programs(&world, &plan))?;

    let cpu_before = cpu_seconds();
    let started = Instant::now();
    let status = std::process::Command::new(world.install.sumo())
        .env("SUMO_HOME", &world.install.home)
        .args(crate::traci::process::sumo_args(
            &world.network.net_file,
            seed,
            i64::from(world.config.sumo.time_to_teleport_s),
            &[],
        ))
        .arg("--route-files")
        .arg(&routes_file)
        .arg("--additional-files")
        .arg(&tls_file)
        .args(["--end", &seconds.to_string()])
        .stdout(std::process::Stdio::null())
        .status()?;
    anyhow::ensure!(status.success(), "SUMO alone failed: {status}");
    let sumo_alone = seconds as f64 / started.elapsed().as_secs_f64();
    let sumo_alone_cpu = cpu_seconds() - cpu_before;

    let cpu_before = cpu_seconds();
    let started = Instant::now();
    let mut env = Environment::start_with(world.clone(), backend, demand, seed)?;
    let backend = env.backend();
    let mut controller = FixedTime::uniform(&plan, env.signals().len());
    let mut decisions = vec![None; env.signals().len()];
    let mut acc = Accumulator::default();
    for _ in 0..seconds {
        crate::controller::Controller::decide(&mut controller, &env, &mut decisions);
        let out = env.step(&decisions)?;
        acc.add(&out.metrics);
    }
    let backend_wall = env.backend_wall().as_secs_f64();
    env.close()?;
    let wall = started.elapsed().as_secs_f64();
    let actor_cpu = cpu_seconds() - cpu_before;
    let actor = seconds as f64 / wall;
    Ok(BenchReport {
        backend,
        seconds,
        vehicles,
        sumo_alone_steps_per_s: sumo_alone,
        actor_steps_per_s: actor,
        ratio_vs_sumo: actor / sumo_alone,
        cpu_ratio_vs_sumo: sumo_alone_cpu / actor_cpu,
        backend_share: backend_wall / wall,
        actor_us_per_step: (wall - backend_wall) / seconds as f64 * 1e6,
        actor_peak_rss_mb: peak_rss_mb(),
        mean_queue: acc.summary().mean_queue,
    })
}

/// The same arrivals the environment would insert, as a SUMO route file.
fn write_route_file(
    world: &World,
    demand: &OdMatrix,
    seconds: u64,
    seed: u64,
    dir: &Path,
) -> std::io::Result<(std::path::PathBuf, u64)> {
    let mut generator = DemandGenerator::new(Routes::new(&world.network), demand.clone(), seed);
    let mut arrivals: Vec<Arrival> = Vec::new();
    let mut xml = String::from("<routes>\n");
    let mut vehicles = 0;
    for t in 0..seconds {
        generator.arrivals(1.0, &mut arrivals);
        for a in &arrivals {
            if a.new_route {
                let edges: Vec<&str> =
                    generator.route_edges(a.route).iter().map(|&e| world.network.edges[e].id.as_str()).collect();
                let _ = writeln!(xml, r#"    <route id="r{}" edges="{}"/>"#, a.route, edges.join(" "));
            }
            let _ = writeln!(
                xml,
                r#"    <vehicle id="v{}" route="r{}" depart="{t}" departLane="best" departPos="base" departSpeed="max"/>"#,
                a.vehicle, a.route
            );
            vehicles += 1;
        }
    }
    xml.push_str("</routes>\n");
    let path = dir.join("bench.rou.xml");
    std::fs::write(&path, xml)?;
    Ok((path, vehicles))
}

/// Static `tlLogic` programs that show exactly what the fixed-time controller shows.
pub fn tls_programs(world: &World, plan: &[PlanEntry]) -> String {
    let timing = &world.config.signal;
    let mut xml = String::from("<additional>\n");
    for (j, intersection) in world.network.intersections.iter().enumerate() {
        let table = &world.phases[j];
        let _ = writeln!(xml, r#"    <tlLogic id="{}" type="static" programID="fixed" offset="0">"#, intersection.id);
        for (k, entry) in plan.iter().enumerate() {
            let phase = Phase::from_index(entry.phase.min(PHASE_COUNT - 1)).unwrap_or(Phase::NorthSouthStraightRight);
            let next = Phase::from_index(plan[(k + 1) % plan.len()].phase.min(PHASE_COUNT - 1)).unwrap_or(phase);
            let _ =
                writeln!(xml, r#"        <phase duration="{}" state="{}"/>"#, entry.green_s, table.green_state(phase));
            if next != phase {
                let _ = writeln!(
                    xml,
                    r#"        <phase duration="{}" state="{}"/>"#,
                    timing.yellow_s,
                    table.clearance_state(phase, next, true)
                );
                if timing.all_red_s > 0 {
                    let _ = writeln!(
                        xml,
                        r#"        <phase duration="{}" state="{}"/>"#,
                        timing.all_red_s,
                        table.clearance_state(phase, next, false)
                    );
                }
            }
        }
        xml.push_str("    </tlLogic>\n");
    }
    xml.push_str("</additional>\n");
    xml
}

/// CPU seconds (user + system) used so far by this process and its waited-for children.
pub(crate) fn cpu_seconds() -> f64 {
    let usage = |who| {
        // SAFETY: getrusage writes one plain struct that we own; both `who` values are valid.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        unsafe { libc::getrusage(who, &mut u) };
        let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
        t(u.ru_utime) + t(u.ru_stime)
    };
    usage(libc::RUSAGE_SELF) + usage(libc::RUSAGE_CHILDREN)
}

/// Peak resident set size of this process (VmHWM), MB; 0 where /proc is absent.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Loads the configuration: the given file, else `configs/actor.toml` if present, else defaults.
pub fn load_config(path: Option<&Path>, overrides: &[String]) -> Result<ActorConfig, crate::config::ConfigError> {
    match path {
        Some(p) => ActorConfig::load_with(Some(p), overrides),
        None if Path::new("configs/actor.toml").is_file() => {
            ActorConfig::load_with(Some(Path::new("configs/actor.toml")), overrides)
        }
        None => ActorConfig::load_with(None, overrides),
    }
}
