//! Evaluation records on real SUMO cannot hide a blocked network: every record carries the
//! insertion backlog (vehicles still waiting to enter, at the end and on average) and SUMO's
//! collision count with junction checks on; a saturating demand leaves vehicles outside; and the
//! `actor evaluate` binary on libsumo writes the same record as an in-process TraCI rollout.

use actor::controller::{self, ControllerKind};
use actor::demand::{DemandGenerator, OdMatrix, Routes};
use actor::env::{Environment, World};
use actor::evaluate::{CHECK_JUNCTIONS, Evaluated, Rollout, evaluation_world, rollout};
use actor::libsumo::LibsumoSimulation;
use actor::sim::{Simulation, TraciSimulation, VehicleSink};
use integration_tests::{binary, root};
use plumbing::events::RolloutRecord;
use std::process::Command;

fn settings(seed: u64, seconds: u64) -> Rollout {
    Rollout { group: 0, rollout: 0, seed, seconds, series_every_s: 10, sample: false }
}

/// The record as its JSON line reads back (serde_json's parser may round the last bit of a
/// float), without its wall time (the only field that differs between runs).
fn comparable(r: &RolloutRecord) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(&serde_json::to_string(r).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

struct Ignore;

impl VehicleSink for Ignore {
    fn vehicle(&mut self, _: &str, _: &str, _: f64, _: f64) {}
    fn arrived(&mut self, _: &str) {}
}

/// Collisions SUMO registers (half its per-step colliding-vehicles number, as the environment
/// counts them) in `seconds` of heavy demand with every link of every signal green, so that no
/// signal separates conflicting streams.
fn all_green_collisions(sim: &mut dyn Simulation, world: &World, seconds: u32) -> u64 {
    let network = &world.network;
    let mut demand = DemandGenerator::new(Routes::new(network), OdMatrix::uniform(&network.grid, 1500.0), 11);
    for j in &network.intersections {
        sim.set_signal_state(&j.id, &"G".repeat(j.links.len())).unwrap();
    }
    let (mut arrivals, mut total) = (Vec::new(), 0);
    for _ in 0..seconds {
        demand.arrivals(1.0, &mut arrivals);
        for a in &arrivals {
            if a.new_route {
                let ids: Vec<&str> =
                    demand.route_edges(a.route).iter().map(|&e| network.edges[e].id.as_str()).collect();
                sim.add_route(&format!("r{}", a.route), &ids).unwrap();
            }
            sim.add_vehicle(&format!("v{}", a.vehicle), &format!("r{}", a.route)).unwrap();
        }
        total += u64::from(sim.step(&mut Ignore).unwrap().colliding.div_ceil(2));
    }
    total
}

#[test]
fn records_carry_backlog_and_collisions_and_a_saturating_demand_leaves_vehicles_waiting() {
    let world = integration_tests::world();
    // Training runs without junction checks; evaluation adds them on the same network.
    assert!(!world.config.sumo.extra_args.iter().any(|a| a == CHECK_JUNCTIONS));
    let eval = evaluation_world(&world);
    assert!(eval.config.sumo.extra_args.windows(2).any(|w| w == [CHECK_JUNCTIONS, "true"]));
    assert!(std::sync::Arc::ptr_eq(&eval.network, &world.network));

    // Baseline demand: traffic flows, hardly anyone waits outside.
    let light =
        rollout(&world, &Evaluated::Classical(ControllerKind::MaxPressure), world.baseline_demand(), settings(3, 300))
            .unwrap();
    assert!(light.junction_collisions_checked, "{light:?}");
    assert!(light.inserted > 200 && light.mean_queue >= 0.0, "{light:?}");
    assert!(light.backlog < 30 && (0.0..30.0).contains(&light.mean_backlog), "{light:?}");
    let json = serde_json::to_value(&light).unwrap();
    for key in ["backlog", "mean_backlog", "collisions", "junction_collisions_checked"] {
        assert!(json.get(key).is_some(), "the record lacks `{key}`: {json}");
    }
    let back: RolloutRecord = serde_json::from_value(json).unwrap();
    assert_eq!(
        (back.backlog, back.mean_backlog, back.collisions),
        (light.backlog, light.mean_backlog, light.collisions)
    );

    // 3000 veh/h per origin is several times what an entry lane takes: the queue inside cannot
    // show that, the backlog does.
    // (Written to a file and read back, as `actor evaluate` below reads it.)
    let dir_guard = tempfile::tempdir().expect("a temporary directory");
    let dir = dir_guard.path().to_path_buf();
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("heavy.csv");
    std::fs::write(&csv, OdMatrix::uniform(&world.network.grid, 3000.0).to_csv(&["3000 veh/h per origin"])).unwrap();
    let heavy = OdMatrix::load(&csv, &world.network.grid).unwrap();
    let jammed =
        rollout(&world, &Evaluated::Classical(ControllerKind::FixedTime), heavy.clone(), settings(5, 300)).unwrap();
    eprintln!(
        "baseline: backlog {} (mean {:.1}), collisions {}; saturated: backlog {} (mean {:.1}), inserted {}, \
         queue {:.1}, collisions {}, teleports {}",
        light.backlog,
        light.mean_backlog,
        light.collisions,
        jammed.backlog,
        jammed.mean_backlog,
        jammed.inserted,
        jammed.mean_queue,
        jammed.collisions,
        jammed.teleports
    );
    assert!(jammed.backlog > 100 && jammed.mean_backlog > 10.0, "{jammed:?}");
    assert!(jammed.backlog as f64 > jammed.mean_backlog, "a growing backlog ends above its mean: {jammed:?}");
    // Every generated vehicle is inserted or still waiting: ≈ 12 origins × 3000 veh/h × 300 s.
    let generated = (jammed.inserted + jammed.backlog) as f64;
    let expected = heavy.total() * 300.0 / 3600.0;
    assert!((generated - expected).abs() < 0.1 * expected, "generated {generated}, expected {expected}");

    // Step by step the backlog never exceeds the vehicles the actor tracks beside those on a lane.
    let mut env = Environment::start(eval.clone(), heavy.clone(), 5).unwrap();
    let mut c = controller::build(ControllerKind::FixedTime, &env);
    let mut decisions = vec![None; env.signals().len()];
    for _ in 0..120 {
        c.decide(&env, &mut decisions);
        let m = env.step(&decisions).unwrap().metrics.clone();
        assert!(m.pending as usize + m.running as usize <= env.traffic().tracked(), "t = {}: {m:?}", m.time);
    }
    assert!(env.output().metrics.pending > 0);
    env.close().unwrap();

    // `actor evaluate` on libsumo, in its own process, writes the same record.
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["--backend", "libsumo", "evaluate", "--controller", "fixed-time", "--group", "0", "--demand"])
        .arg(&csv)
        .args(["--rollouts", "1", "--seconds", "300", "--seed", "5"])
        .output()
        .expect("actor evaluate starts");
    assert!(out.status.success(), "actor evaluate failed: {}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout);
    let from_libsumo: RolloutRecord = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    assert_eq!(comparable(&from_libsumo), comparable(&jammed), "libsumo and TraCI records differ");

    // Collisions are counted, on both backends alike, and junctions add to them only when
    // checked: with every link green, conflicting streams meet inside the junctions.
    let (install, net) = (&world.install, &world.network.net_file);
    let mut unchecked = TraciSimulation::start(install, net, 2, &world.config.sumo).unwrap();
    let lanes_only = all_green_collisions(&mut unchecked, &world, 180);
    Box::new(unchecked).close().unwrap();
    let mut traci = TraciSimulation::start(install, net, 2, &eval.config.sumo).unwrap();
    let with_junctions = all_green_collisions(&mut traci, &eval, 180);
    Box::new(traci).close().unwrap();
    let mut libsumo = LibsumoSimulation::start(install, net, 2, &eval.config.sumo).unwrap();
    let in_process = all_green_collisions(&mut libsumo, &eval, 180);
    Box::new(libsumo).close().unwrap();
    eprintln!(
        "all green: {lanes_only} collisions on lanes only, {with_junctions} with junctions ({in_process} on libsumo)"
    );
    assert!(with_junctions > lanes_only, "junction checks found no more collisions: {with_junctions} vs {lanes_only}");
    assert_eq!(in_process, with_junctions, "libsumo and TraCI count collisions differently");
}
