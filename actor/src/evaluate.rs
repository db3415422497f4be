//! `actor evaluate`: rollouts of one controller on one fixed demand, as the paper evaluates
//! (Section 5): the demand is fixed to a group for the whole horizon, a learned policy is fixed
//! and acts deterministically (argmax), and only the seed changes across rollouts. Rollout r runs
//! with seed `base + r` under every controller, so controllers are compared on the same vehicle
//! arrivals (common random numbers).
//!
//! Each rollout becomes one [`RolloutRecord`] (horizon averages, totals, and the queue and
//! speed series for the figures). A low queue can hide a network so blocked that vehicles
//! cannot enter it, so every record also carries the insertion backlog (at the end and its
//! horizon mean) and the collisions SUMO registered; evaluation runs SUMO with collision checks
//! at junctions (`--collision.check-junctions true`, see [`evaluation_world`]), training does not.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use plumbing::events::{RolloutRecord, TripRow};
use policy::inference::{ActionMode, Policy};
use policy::rng::Rng;

use crate::controller::{self, Controller, ControllerKind};
use crate::demand::OdMatrix;
use crate::env::{EnvError, Environment, World};
use crate::metrics::Accumulator;
use crate::signal::Phase;

/// Who decides the phases.
pub enum Evaluated {
    /// A classical controller.
    Classical(ControllerKind),
    /// A learned policy, acting greedily; `label` names it in the records.
    Policy { label: String, policy: Box<Policy> },
}

impl Evaluated {
    /// The controller's name in the records.
    pub fn label(&self) -> String {
        match self {
            Evaluated::Classical(kind) => {
                serde_json::to_value(kind).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
            }
            Evaluated::Policy { label, .. } => label.clone(),
        }
    }
}

/// Why a rollout failed.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("the policy could not act: {0}")]
    Policy(#[from] policy::PolicyError),
    #[error("`series_every_s` must be at least 1")]
    SeriesEvery,
    #[error("SUMO's trips {path}: {message}")]
    Tripinfo { path: PathBuf, message: String },
}

/// One rollout's settings.
#[derive(Debug, Clone, Copy)]
pub struct Rollout {
    pub group: u32,
    pub rollout: u32,
    pub seed: u64,
    pub seconds: u64,
    pub series_every_s: u64,
    /// Sample the policy's actions (seeded by `seed`) instead of the argmax: a diagnostic.
    pub sample: bool,
}

/// SUMO's option that adds junctions to its collision checks.
pub const CHECK_JUNCTIONS: &str = "--collision.check-junctions";

/// `world` with SUMO's collision checks at junctions on (unless its `sumo.extra_args` already
/// set the option), sharing its network: the world every evaluation rollout runs in.
pub fn evaluation_world(world: &Arc<World>) -> Arc<World> {
    if junction_option(&world.config.sumo.extra_args).is_some() {
        return world.clone();
    }
    world.with_config(|c| c.sumo.extra_args.extend([CHECK_JUNCTIONS.to_owned(), "true".to_owned()]))
}

/// The value SUMO's arguments give [`CHECK_JUNCTIONS`] (`--opt value` or `--opt=value`), if any.
fn junction_option(args: &[String]) -> Option<bool> {
    let on = |v: &str| !matches!(v, "false" | "0" | "off" | "no");
    args.iter().enumerate().find_map(|(i, a)| match a.strip_prefix(CHECK_JUNCTIONS)? {
        "" => Some(args.get(i + 1).is_some_and(|v| on(v))),
        rest => rest.strip_prefix('=').map(on),
    })
}

/// Runs one rollout of `evaluated` on `demand`, in [`evaluation_world`] of `world`.
pub fn rollout(
    world: &Arc<World>,
    evaluated: &Evaluated,
    demand: OdMatrix,
    settings: Rollout,
) -> Result<RolloutRecord, EvaluateError> {
    rollout_with_trips(world, evaluated, demand, settings, None)
}

/// [`rollout`], and with `trips` also every vehicle's trip ([`TripRow`], from SUMO's tripinfo
/// output, vehicles still on their way at the end included) written to that CSV file.
pub fn rollout_with_trips(
    world: &Arc<World>,
    evaluated: &Evaluated,
    demand: OdMatrix,
    settings: Rollout,
    trips: Option<&Path>,
) -> Result<RolloutRecord, EvaluateError> {
    let started = Instant::now();
    let mut world = evaluation_world(world);
    // SUMO writes its tripinfo XML when it closes; it becomes the CSV, then goes.
    let tripinfo = trips.map(|csv| csv.with_extension("tripinfo.xml"));
    if let Some(xml) = &tripinfo {
        world = world.with_config(|c| {
            c.sumo.extra_args.extend([
                "--tripinfo-output".to_owned(),
                xml.display().to_string(),
                "--tripinfo-output.write-unfinished".to_owned(),
                "true".to_owned(),
            ])
        });
    }
    let env = Environment::start(world.clone(), demand, settings.seed)?;
    let record = drive(&world, env, evaluated, settings, started, &mut |_| {})?;
    if let (Some(xml), Some(csv)) = (&tripinfo, trips) {
        let rows = read_tripinfo(xml)?;
        write_trips(csv, &rows)?;
        let _ = std::fs::remove_file(xml);
    }
    Ok(record)
}

/// The trips of SUMO's tripinfo output `path` (`<tripinfo>` elements; unfinished vehicles have
/// `arrival="-1"`).
pub fn read_tripinfo(path: &Path) -> Result<Vec<TripRow>, EvaluateError> {
    let trips =
        crate::delay::read_tripinfo(path).map_err(|e| EvaluateError::Tripinfo { path: e.path, message: e.message })?;
    Ok(trips
        .into_iter()
        .map(|t| TripRow {
            depart_s: t.depart_s,
            travel_time_s: t.duration_s,
            waiting_time_s: t.waiting_time_s,
            time_loss_s: t.time_loss_s,
            arrived: t.arrived,
        })
        .collect())
}

fn write_trips(path: &Path, rows: &[TripRow]) -> Result<(), EvaluateError> {
    let bad = |e: csv::Error| EvaluateError::Tripinfo { path: path.to_owned(), message: e.to_string() };
    let mut w = csv::Writer::from_path(path).map_err(bad)?;
    for row in rows {
        w.serialize(row).map_err(bad)?;
    }
    w.flush().map_err(|e| bad(e.into()))
}

/// Runs a started rollout environment of `world` (an [`evaluation_world`]) for
/// `settings.seconds` under `evaluated`, closes it and returns the record (`started`: when the
/// rollout began, for its wall time). `each_step` sees the environment after every step.
/// `actor evaluate` and `actor watch` both drive their rollouts through here, so a watched
/// rollout takes the decisions the measured one took.
pub fn drive(
    world: &Arc<World>,
    mut env: Environment,
    evaluated: &Evaluated,
    settings: Rollout,
    started: Instant,
    each_step: &mut dyn FnMut(&Environment),
) -> Result<RolloutRecord, EvaluateError> {
    if settings.series_every_s == 0 {
        return Err(EvaluateError::SeriesEvery);
    }
    let n = env.signals().len();
    let mut decider = match evaluated {
        Evaluated::Classical(kind) => Decider::Classical(controller::build(*kind, &env)),
        Evaluated::Policy { policy, .. } => Decider::Policy(policy),
    };
    // Deterministic actions never draw from it.
    let mode = if settings.sample { ActionMode::Stochastic } else { ActionMode::Deterministic };
    let mut rng = Rng::seed_from_u64(settings.seed);
    let mut decisions: Vec<Option<Phase>> = vec![None; n];
    let mut acc = Accumulator::default();
    let mut series = Series::new(settings.series_every_s);
    let mut intersection_queue = vec![0.0; n];
    for _ in 0..settings.seconds {
        match &mut decider {
            Decider::Classical(c) => c.decide(&env, &mut decisions),
            Decider::Policy(policy) => {
                let d = policy.act(&env.output().observations, n, mode, &mut rng)?;
                for (slot, &a) in decisions.iter_mut().zip(&d.actions) {
                    *slot = Phase::from_index(a as usize);
                }
            }
        }
        let out = env.step(&decisions)?;
        acc.add(&out.metrics);
        series.add(f64::from(out.metrics.queue), out.metrics.mean_speed);
        add_intersection_queues(&env, &mut intersection_queue);
        each_step(&env);
    }
    let steps = settings.seconds.max(1) as f64;
    intersection_queue.iter_mut().for_each(|q| *q /= steps);
    env.close()?;
    let summary = acc.summary();
    let (queue_series, speed_series) = series.finish();
    Ok(RolloutRecord {
        controller: evaluated.label(),
        group: settings.group,
        rollout: settings.rollout,
        seed: settings.seed,
        seconds: settings.seconds,
        policy_version: match evaluated {
            Evaluated::Policy { policy, .. } => Some(policy.version()),
            Evaluated::Classical(_) => None,
        },
        mean_queue: summary.mean_queue,
        mean_speed: summary.mean_speed,
        mean_travel_time_s: summary.mean_travel_time_s,
        total_waiting_s: summary.total_waiting_s,
        throughput: summary.trips,
        inserted: summary.inserted,
        teleports: summary.teleports,
        backlog: u64::from(summary.pending),
        mean_backlog: summary.mean_pending,
        collisions: summary.collisions,
        junction_collisions_checked: junction_option(&world.config.sumo.extra_args) == Some(true),
        wall_s: started.elapsed().as_secs_f64(),
        series_every_s: settings.series_every_s,
        queue_series,
        speed_series,
        intersection_queue,
    })
}

/// Adds the halting vehicles on each intersection's incoming lanes to `sums`, row-major.
fn add_intersection_queues(env: &Environment, sums: &mut [f64]) {
    let network = &env.world().network;
    for j in &network.intersections {
        let halting: u32 = j
            .incoming
            .iter()
            .flat_map(|&edge| &network.edges[edge].lanes)
            .map(|&lane| env.traffic().lane(lane).halting)
            .sum();
        sums[network.grid.index(j.row, j.col)] += f64::from(halting);
    }
}

enum Decider<'a> {
    Classical(Box<dyn Controller>),
    Policy(&'a Policy),
}

/// Block averages of the queue and the speed (steps without vehicles have no speed and are left
/// out of the speed's average; a block without any speed reads 0).
struct Series {
    every: u64,
    count: u64,
    queue: f64,
    speed: f64,
    speed_n: u64,
    out: (Vec<f64>, Vec<f64>),
}

impl Series {
    fn new(every: u64) -> Self {
        Self { every, count: 0, queue: 0.0, speed: 0.0, speed_n: 0, out: (Vec::new(), Vec::new()) }
    }

    fn add(&mut self, queue: f64, speed: Option<f64>) {
        self.count += 1;
        self.queue += queue;
        if let Some(s) = speed {
            self.speed += s;
            self.speed_n += 1;
        }
        if self.count == self.every {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.count == 0 {
            return;
        }
        self.out.0.push(self.queue / self.count as f64);
        self.out.1.push(if self.speed_n == 0 { 0.0 } else { self.speed / self.speed_n as f64 });
        (self.count, self.queue, self.speed, self.speed_n) = (0, 0.0, 0.0, 0);
    }

    fn finish(mut self) -> (Vec<f64>, Vec<f64>) {
        self.flush();
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::{Series, junction_option};

    #[test]
    fn the_junction_check_option_is_read_in_both_forms() {
        let args = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(junction_option(&args(&["--seed", "1"])), None);
        assert_eq!(junction_option(&args(&["--collision.check-junctions", "true"])), Some(true));
        assert_eq!(junction_option(&args(&["--collision.check-junctions=false"])), Some(false));
        assert_eq!(junction_option(&args(&["--collision.check-junctions.mingap", "1"])), None);
    }

    #[test]
    fn series_averages_blocks_and_keeps_a_partial_last_block() {
        let mut s = Series::new(2);
        s.add(1.0, Some(2.0));
        s.add(3.0, None);
        s.add(5.0, Some(4.0));
        let (q, v) = s.finish();
        assert_eq!(q, vec![2.0, 5.0]);
        assert_eq!(v, vec![2.0, 4.0]);
    }
}
