//! `actor`: runs the SUMO grid with a classical controller, or benchmarks the TraCI path.

use actor::config::Backend;
use actor::controller::ControllerKind;
use actor::env::World;
use actor::run::{self, DemandSource};
use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "actor", version, about = "Drives one SUMO simulation of the signalized grid")]
struct Cli {
    /// Actor configuration (TOML); defaults to configs/actor.toml when it exists.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Overrides the configuration's `sumo.backend` (`auto` prefers libsumo).
    #[arg(long, global = true, value_enum)]
    backend: Option<Backend>,
    /// Overrides one configuration value, `TABLE.FIELD=VALUE` (repeatable), e.g.
    /// `--set signal.min_green_s=10 --set observation.phase_encoding=one-hot`.
    #[arg(long = "set", global = true, value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: the size of its largest variant (the network commands') costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Runs `actor ARGS…` as a child and restarts it whenever it dies abnormally.
    Supervise {
        /// Restarts before giving up.
        #[arg(long, default_value_t = 10)]
        max_restarts: u32,
        /// The actor command line to supervise, after `--`.
        #[arg(last = true, required = true)]
        args: Vec<String>,
    },
    /// A synthetic actor without SUMO: replays chunks recorded by `train-worker --record` to the
    /// learner from many concurrent runs, as fast as the learner takes them; prints one JSON line.
    Replay {
        /// The learner's URL.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        learner: String,
        /// File holding the bearer token; without it the token is read from `LEARNER_TOKEN`.
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// The recording (`train-worker --record FILE`).
        #[arg(long)]
        chunks: PathBuf,
        /// Concurrent runs, each on its own connection.
        #[arg(long, default_value_t = 1)]
        runs: usize,
        /// How long to push, wall seconds.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Prefix of the runs' actor ids.
        #[arg(long, default_value = "replay")]
        actor_id: String,
        /// Push episodes without asking `AdmitEpisode` first (actors before admission).
        #[arg(long)]
        no_admission: bool,
        /// TLS towards the learner (with an `https://` URL).
        #[command(flatten)]
        tls: plumbing::tls::ClientTlsArgs,
    },
    /// Any SUMO network: a RESCO scenario by name or a net with its route files, checked, and
    /// run under the net's own signal programs with RESCO's delay metric.
    Network {
        #[command(subcommand)]
        command: actor::network_cli::NetworkCommand,
    },
    /// Builds the demand groups under configs/scenarios (no SUMO needed).
    Scenarios {
        #[command(subcommand)]
        command: actor::scenarios::cli::ScenariosCommand,
    },
    /// Commands that run on the built network.
    #[command(flatten)]
    World(WorldCommand),
}

/// The commands that need the network (and SUMO).
#[derive(Subcommand)]
#[allow(clippy::large_enum_variant, reason = "parsed once at start; boxing buys nothing")]
enum WorldCommand {
    /// Runs a classical controller and prints one JSON line of metrics.
    Simulate {
        #[arg(long, value_enum, default_value = "max-pressure")]
        controller: ControllerKind,
        /// `baseline` (400 veh/h per origin) or an OD matrix CSV file.
        #[arg(long, default_value = "baseline")]
        demand: String,
        /// Simulated seconds.
        #[arg(long, default_value_t = 3600)]
        seconds: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Rollouts of one controller on one fixed demand group, as the paper evaluates (a learned
    /// policy acts greedily); one JSON line (`learner::evaluation::RolloutRecord`) per rollout.
    Evaluate {
        #[command(flatten)]
        rollout: RolloutOf,
        #[arg(long, default_value_t = 10)]
        rollouts: u32,
        /// Horizon of each rollout, simulated seconds.
        #[arg(long, default_value_t = 3600)]
        seconds: u64,
        /// Rollout r uses seed `seed + r` (the same under every controller).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds per point of the queue and speed series.
        #[arg(long, default_value_t = 10)]
        series_every: u64,
        /// Sample the policy's actions instead of taking the most probable phase (a diagnostic:
        /// the paper evaluates deterministic actions).
        #[arg(long)]
        sample: bool,
        /// Write every rollout's trips (SUMO's tripinfo: travel time, waiting time, time loss
        /// per vehicle) to `DIR/<label>-group-<K>-r<R>.trips.csv`.
        #[arg(long, value_name = "DIR")]
        trips: Option<PathBuf>,
    },
    /// One evaluation rollout shown in sumo-gui: the world, demand, signal timing and decisions
    /// of `evaluate`, each intersection's phase beside it; prints the rollout's record (the same
    /// as `evaluate`'s for the seed) unless the window is closed first. Needs a display
    /// (`xvfb-run -a actor watch …` gives a virtual one).
    Watch {
        #[command(flatten)]
        rollout: RolloutOf,
        /// Simulated seconds.
        #[arg(long, default_value_t = 3600)]
        seconds: u64,
        /// The rollout's seed (`evaluate`'s rollout r runs seed + r).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Milliseconds sumo-gui waits between steps.
        #[arg(long, default_value_t = 100)]
        delay: u32,
        /// Save a screenshot of the view here (PNG by the extension).
        #[arg(long)]
        screenshot: Option<PathBuf>,
        /// The simulated second the screenshot shows (default: the last).
        #[arg(long, requires = "screenshot")]
        screenshot_at: Option<u64>,
    },
    /// Prints the Webster plan of every intersection for a demand, as JSON.
    WebsterPlan {
        #[arg(long, default_value = "baseline")]
        demand: String,
    },
    /// SUMO alone against the actor on the same demand and fixed-time plan; one JSON line.
    Bench {
        #[arg(long, default_value_t = 3600)]
        seconds: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Where the route and program files for SUMO alone are written.
        #[arg(long, default_value = "target/bench")]
        work_dir: PathBuf,
    },
    /// Prints the grid as the learner's `Describe` reports it (JSON): its intersections, their
    /// movements and phases, and the observation's feature names. Give the file to `learner
    /// serve-train --describe`.
    Describe,
    /// Runs episodes with the learner's current policy and streams them to the learner (gRPC).
    TrainWorker {
        #[command(flatten)]
        worker: actor::worker::WorkerArgs,
    },
}

fn main() -> anyhow::Result<()> {
    // PROJ_LIB for the PROJ the wheel links, PROJ_DATA for PROJ 9.1 and later.
    if ["PROJ_LIB", "PROJ_DATA"].iter().all(|v| std::env::var_os(v).is_none())
        && let Some(dir) = actor::install::SumoInstall::locate(None).ok().and_then(|i| i.proj_data())
    {
        for variable in ["PROJ_LIB", "PROJ_DATA"] {
            // SAFETY: no other thread runs yet. SUMO in this process (libsumo) and its
            // children read them from here.
            unsafe { std::env::set_var(variable, &dir) };
        }
    }
    let tuned = plumbing::alloc::keep_large_buffers();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    if !tuned {
        tracing::warn!("malloc settings refused; large buffers are mmap'd per allocation");
    }
    let cli = Cli::parse();
    let command = match cli.command {
        // Supervision needs no configuration: it only runs this binary again.
        Command::Supervise { max_restarts, args } => return supervise(max_restarts, &args),
        // The synthetic actor needs neither the network nor SUMO.
        Command::Replay { learner, token_file, chunks, runs, seconds, actor_id, no_admission, tls } => {
            anyhow::ensure!(runs > 0, "--runs must be positive");
            anyhow::ensure!(seconds > 0.0 && seconds.is_finite(), "--seconds must be positive");
            let token = plumbing::auth::Token::load(token_file.as_deref())?;
            let config = actor::worker::replay::ReplayConfig {
                learner,
                token,
                tls,
                chunks,
                runs,
                seconds,
                actor_id,
                admission: !no_admission,
            };
            let report = actor::worker::replay::run(config)?;
            println!("{}", serde_json::to_string(&report)?);
            return Ok(());
        }
        command => command,
    };
    let mut config = run::load_config(cli.config.as_deref(), &cli.overrides).context("loading the configuration")?;
    if let Some(backend) = cli.backend {
        config.sumo.backend = backend;
    }
    let command = match command {
        // Handled above.
        Command::Supervise { .. } | Command::Replay { .. } => return Ok(()),
        Command::Network { command } => {
            // The grid's configuration does not apply: the scenario's files say everything.
            actor::network_cli::run(command, cli.backend.unwrap_or_default(), &mut |line| println!("{line}"))?;
            return Ok(());
        }
        Command::Scenarios { command } => {
            // The scenario tools need no network and never start SUMO.
            let report = actor::scenarios::cli::run(command, &config)?;
            println!("{}", serde_json::to_string(&report)?);
            return Ok(());
        }
        Command::World(command) => command,
    };
    let world = World::build(config).context("building the network")?;
    match command {
        WorldCommand::Simulate { controller, demand, seconds, seed } => {
            let matrix = DemandSource::parse(&demand).load(&world)?;
            let report = run::simulate(world, controller, matrix, seconds, seed)?;
            println!("{}", serde_json::to_string(&report)?);
        }
        WorldCommand::Evaluate {
            rollout: RolloutOf { controller, policy, label, group, demand },
            rollouts,
            seconds,
            seed,
            series_every,
            sample,
            trips,
        } => {
            use actor::evaluate::Rollout;
            let evaluated = evaluated(controller, policy, label)?;
            let matrix = group_demand(&world, group, demand)?;
            if let Some(dir) = &trips {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
            for r in 0..rollouts {
                let settings = Rollout {
                    group,
                    rollout: r,
                    seed: seed + u64::from(r),
                    seconds,
                    series_every_s: series_every,
                    sample,
                };
                let file =
                    trips.as_ref().map(|d| d.join(format!("{}-group-{group}-r{r}.trips.csv", evaluated.label())));
                let record =
                    actor::evaluate::rollout_with_trips(&world, &evaluated, matrix.clone(), settings, file.as_deref())?;
                println!("{}", serde_json::to_string(&record)?);
            }
        }
        WorldCommand::Watch {
            rollout: RolloutOf { controller, policy, label, group, demand },
            seconds,
            seed,
            delay,
            screenshot,
            screenshot_at,
        } => {
            use actor::watch::{WatchOptions, Watched};
            let evaluated = evaluated(controller, policy, label)?;
            let matrix = group_demand(&world, group, demand)?;
            let settings =
                actor::evaluate::Rollout { group, rollout: 0, seed, seconds, series_every_s: 10, sample: false };
            let options = WatchOptions {
                delay_ms: delay,
                screenshot: screenshot.clone(),
                screenshot_at_s: screenshot_at,
                ..WatchOptions::default()
            };
            match actor::watch::watch(&world, &evaluated, matrix, settings, &options)? {
                Watched::Finished(record) => {
                    if let Some(path) = &screenshot {
                        eprintln!("screenshot: {}", path.display());
                    }
                    println!("{}", serde_json::to_string(&record)?);
                }
                Watched::Closed { at_s } => {
                    eprintln!("sumo-gui was closed at t = {at_s} s: the rollout stopped there (no record)");
                }
            }
        }
        WorldCommand::WebsterPlan { demand } => {
            let matrix = DemandSource::parse(&demand).load(&world)?;
            let c = &world.config;
            let routes = actor::demand::Routes::new(&world.network);
            let plans =
                actor::controller::webster_plan(&world.network, &routes, &matrix, &c.controllers.webster, &c.signal);
            let named: Vec<_> = world.network.intersections.iter().map(|j| &j.id).zip(&plans).collect();
            println!("{}", serde_json::to_string(&named)?);
        }
        WorldCommand::Bench { seconds, seed, work_dir } => {
            let backend = world.config.sumo.backend;
            let report = run::bench(world, backend, seconds, seed, &work_dir)?;
            println!("{}", serde_json::to_string(&report)?);
        }
        WorldCommand::Describe => {
            println!("{}", serde_json::to_string(&actor::describe::grid(&world))?);
        }
        WorldCommand::TrainWorker { worker } => {
            let (config, episodes) = worker.into_config()?;
            let report = actor::worker::run(actor::worker::Scenario::Grid(world), config, episodes)?;
            println!("{}", plumbing::events::Event::Stopped(report).to_line());
        }
    }
    Ok(())
}

/// Who decides, on which demand: the arguments `evaluate` and `watch` share.
#[derive(clap::Args)]
struct RolloutOf {
    #[arg(long, value_enum)]
    controller: EvalController,
    /// The learner checkpoint (root or `update-*` directory) of `--controller policy`.
    #[arg(long, required_if_eq("controller", "policy"))]
    policy: Option<PathBuf>,
    /// Name of the policy in the records and the window (e.g. `marl`, `dr-marl`).
    #[arg(long, default_value = "policy")]
    label: String,
    /// Demand group (0–8): `configs/scenarios/group-<K>.csv` unless `--demand` is given.
    #[arg(long)]
    group: u32,
    /// An OD matrix CSV to use instead of the group's file.
    #[arg(long)]
    demand: Option<PathBuf>,
}

/// The controllers `actor evaluate` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EvalController {
    FixedTime,
    Webster,
    MaxPressure,
    /// A learned policy from a checkpoint (`--policy`).
    Policy,
}

/// Who `evaluate` and `watch` run: a classical controller, or the policy of a checkpoint.
fn evaluated(
    controller: EvalController,
    policy: Option<PathBuf>,
    label: String,
) -> anyhow::Result<actor::evaluate::Evaluated> {
    use actor::evaluate::Evaluated;
    Ok(match (controller, policy) {
        (EvalController::Policy, Some(dir)) => {
            let policy = policy::checkpoint::load_policy(&dir)
                .with_context(|| format!("loading the policy of {}", dir.display()))?;
            Evaluated::Policy { label, policy: Box::new(policy) }
        }
        (EvalController::Policy, None) => anyhow::bail!("--controller policy needs --policy DIR"),
        (EvalController::FixedTime, _) => Evaluated::Classical(ControllerKind::FixedTime),
        (EvalController::Webster, _) => Evaluated::Classical(ControllerKind::Webster),
        (EvalController::MaxPressure, _) => Evaluated::Classical(ControllerKind::MaxPressure),
    })
}

/// The demand of `group` (`configs/scenarios/group-<K>.csv`), or the file given instead.
fn group_demand(world: &World, group: u32, file: Option<PathBuf>) -> anyhow::Result<actor::demand::OdMatrix> {
    let path = file.unwrap_or_else(|| PathBuf::from(format!("configs/scenarios/group-{group}.csv")));
    DemandSource::File(path.clone())
        .load(world)
        .with_context(|| format!("loading the demand of group {group} from {}", path.display()))
}

/// Supervision needs no world: it only runs this same binary again.
fn supervise(max_restarts: u32, args: &[String]) -> anyhow::Result<()> {
    use actor::supervise::{Outcome, Policy};
    let policy = Policy {
        max_restarts,
        backoff: std::time::Duration::from_millis(200),
        max_backoff: std::time::Duration::from_secs(10),
    };
    let me = std::env::current_exe().context("finding the actor binary")?;
    match actor::supervise::supervise(&me, args, &policy)? {
        Outcome::Finished { restarts } | Outcome::Stopped { restarts } => {
            eprintln!("supervise: done after {restarts} restarts");
            Ok(())
        }
        Outcome::GaveUp { restarts, last } => anyhow::bail!("supervise: gave up after {restarts} restarts ({last})"),
    }
}
