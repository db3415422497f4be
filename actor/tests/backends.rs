//! The two backends are interchangeable: for the same seed, configuration and decisions, TraCI
//! and libsumo give identical observations, rewards, masks and metrics at every step.
//! (One test function: libsumo holds one simulation per process.)

use actor::config::Backend;
use actor::env::{Environment, World};
use actor::libsumo::LibsumoSimulation;
use actor::rng::SplitMix64;
use actor::signal::{PHASE_COUNT, Phase};
use actor::sim::{SimError, Simulation, VehicleSink};
use std::path::PathBuf;

fn world() -> std::sync::Arc<World> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    World::build(actor::config::ActorConfig::load(&root.join("configs/actor.toml")).unwrap()).unwrap()
}

#[test]
fn traci_and_libsumo_agree_bit_for_bit_over_900_seconds() {
    assert!(actor::libsumo::available(), "make installs SUMO before building, so libsumo must be linked");
    let world = world();
    let n = world.intersections();
    let mut traci = Environment::start_with(world.clone(), Backend::Traci, world.baseline_demand(), 8).unwrap();
    let mut libsumo = Environment::start_with(world.clone(), Backend::Libsumo, world.baseline_demand(), 8).unwrap();
    assert!(traci.backend().starts_with("traci") && libsumo.backend().starts_with("libsumo"));
    // A second in-process simulation is refused, not a crash.
    let second = Environment::start_with(world.clone(), Backend::Libsumo, world.baseline_demand(), 9);
    assert!(second.is_err_and(|e| e.to_string().contains("one simulation per process")));
    let mut rng = SplitMix64::new(4);
    for t in 0..900 {
        // Random decisions most seconds, so that clearances, carryover and queues all occur.
        let decisions: Vec<Option<Phase>> = (0..n)
            .map(|_| if rng.below(4) == 0 { Phase::from_index(rng.below(PHASE_COUNT as u64) as usize) } else { None })
            .collect();
        let a = traci.step(&decisions).unwrap().clone();
        let b = libsumo.step(&decisions).unwrap().clone();
        assert_eq!(a.observations, b.observations, "observations differ at t={t}");
        assert_eq!(a.rewards, b.rewards, "rewards differ at t={t}");
        assert_eq!(a.can_act, b.can_act, "masks differ at t={t}");
        assert_eq!(a.metrics, b.metrics, "metrics differ at t={t}");
    }
    assert!(traci.output().metrics.inserted > 900);
    traci.close().unwrap();
    libsumo.close().unwrap();

    // C++ exceptions thrown inside libsumo come back as errors, and the simulation goes on.
    let mut sim = LibsumoSimulation::start(&world.install, &world.network.net_file, 1, &world.config.sumo).unwrap();
    let unknown = sim.signal_state("no-such-light").unwrap_err();
    assert!(matches!(&unknown, SimError::Libsumo(m) if m.contains("no-such-light")), "{unknown}");
    let bad_route = sim.add_vehicle("v0", "no-such-route").unwrap_err();
    assert!(matches!(&bad_route, SimError::Libsumo(m) if m.contains("no-such-route")), "{bad_route}");
    let counts = sim.step(&mut Ignore).unwrap();
    assert_eq!(counts.time, 1.0);
    Box::new(sim).close().unwrap();
}

struct Ignore;

impl VehicleSink for Ignore {
    fn vehicle(&mut self, _: &str, _: &str, _: f64, _: f64) {}
    fn arrived(&mut self, _: &str) {}
}
