//! One minimum green for every controller, on real SUMO: fixed-time, Webster, max-pressure and a
//! policy's decisions (random ones, through the same decision path) all run under
//! `signal.min_green_s` = 10 on the even demand, and no green that ends in a switch lasted less,
//! while what SUMO shows during every green is the phase's state string.

use actor::controller::{self, ControllerKind};
use actor::env::{Environment, World};
use actor::rng::SplitMix64;
use actor::signal::{Interval, PHASE_COUNT, Phase};

const MIN_GREEN_S: u32 = 10;

/// Who decides in a run.
enum Decider {
    Classical(ControllerKind),
    /// A decision every second, as a learned policy's (here drawn at random over the 9 actions of
    /// the keep-or-phase encoding: index 8 keeps).
    Random(SplitMix64),
}

/// Runs `seconds` under `decider`; returns (greens that ended in a switch, shortest of them).
fn run(world: &std::sync::Arc<World>, mut decider: Decider, seconds: u32) -> (u32, u32) {
    let n = world.intersections();
    let demand = world.baseline_demand();
    let mut env = Environment::start(world.clone(), demand, 7).unwrap();
    let mut classical = match &decider {
        Decider::Classical(kind) => Some(controller::build(*kind, &env)),
        Decider::Random(_) => None,
    };
    let mut decisions: Vec<Option<Phase>> = vec![None; n];
    let (mut switches, mut shortest) = (0u32, u32::MAX);
    for _ in 0..seconds {
        match (&mut classical, &mut decider) {
            (Some(c), _) => c.decide(&env, &mut decisions),
            (None, Decider::Random(rng)) => {
                for d in decisions.iter_mut() {
                    *d = Phase::from_index(rng.below(PHASE_COUNT as u64 + 1) as usize);
                }
            }
            (None, Decider::Classical(_)) => unreachable!("a classical decider has its controller"),
        }
        let before: Vec<Interval> = env.signals().iter().map(|s| s.interval()).collect();
        env.step(&decisions).unwrap();
        for (j, &was) in before.iter().enumerate() {
            let after = env.signals()[j].interval();
            if let (Interval::Green { phase, elapsed }, Interval::Clearance { .. }) = (was, after) {
                // `elapsed` seconds of green were shown before the decision that ended it.
                switches += 1;
                shortest = shortest.min(elapsed);
                assert!(
                    elapsed >= MIN_GREEN_S,
                    "intersection {j}: phase {phase:?} ended after {elapsed} s of green, below {MIN_GREEN_S}"
                );
            }
            // A green held through the step was on show during it (the state of a second is set
            // before it is simulated).
            if let (Interval::Green { phase, .. }, Interval::Green { phase: still, .. }) = (was, after)
                && phase == still
            {
                let shown = env.shown_signal_state(j).unwrap();
                assert_eq!(shown, world.phases[j].green_state(phase), "intersection {j} shows its green");
            }
        }
    }
    env.close().unwrap();
    (switches, shortest)
}

#[test]
fn every_controller_keeps_the_one_minimum_green() {
    let mut config = integration_tests::config();
    config.signal.min_green_s = MIN_GREEN_S;
    let world = World::build(config).unwrap();
    let deciders = [
        ("fixed-time", Decider::Classical(ControllerKind::FixedTime)),
        ("webster", Decider::Classical(ControllerKind::Webster)),
        ("max-pressure", Decider::Classical(ControllerKind::MaxPressure)),
        ("policy decisions", Decider::Random(SplitMix64::new(5))),
    ];
    for (name, decider) in deciders {
        let (switches, shortest) = run(&world, decider, 900);
        eprintln!("{name}: {switches} switches, shortest green {shortest} s");
        assert!(switches >= 9, "{name} should switch at every intersection within 900 s, got {switches}");
        assert!(shortest >= MIN_GREEN_S, "{name}: shortest green {shortest} s");
    }
}
