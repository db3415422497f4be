//! Signal safety on real SUMO: random decisions every second for an hour, with the state SUMO
//! actually shows read back every step and checked against SUMO's own conflict matrix.

use actor::env::Environment;
use actor::rng::SplitMix64;
use actor::signal::{Interval, PHASE_COUNT, Phase};

fn green(c: u8) -> bool {
    c == b'G' || c == b'g'
}

#[test]
fn random_decisions_for_an_hour_never_show_conflicting_greens_and_keep_full_clearances() {
    let world = integration_tests::world();
    let timing = world.config.signal.clone();
    let n = world.intersections();
    let mut env = Environment::start(world.clone(), world.baseline_demand(), 11).unwrap();
    let mut rng = SplitMix64::new(99);
    // Per intersection and link: the states shown so far (one byte per second).
    let mut history: Vec<Vec<Vec<u8>>> =
        world.network.intersections.iter().map(|j| vec![Vec::new(); j.links.len()]).collect();
    let (mut switches, mut carryover_checks, mut ignored) = (0u32, 0u64, 0u64);
    for _ in 0..3600 {
        let decisions: Vec<Option<Phase>> =
            (0..n).map(|_| Phase::from_index(rng.below(PHASE_COUNT as u64) as usize)).collect();
        let before: Vec<Interval> = env.signals().iter().map(|s| s.interval()).collect();
        let applied = env.step(&decisions).unwrap().applied.clone();
        ignored += applied.iter().filter(|a| !**a).count() as u64;
        for j in 0..n {
            let intersection = &world.network.intersections[j];
            let state = env.shown_signal_state(j).unwrap().into_bytes();
            assert_eq!(state.len(), intersection.links.len(), "one state character per link");
            // No two conflicting links green together.
            for a in 0..state.len() {
                for b in 0..state.len() {
                    assert!(
                        !(green(state[a]) && green(state[b]) && intersection.foes[a][b]),
                        "{}: links {a} and {b} conflict and are both green in {}",
                        intersection.id,
                        String::from_utf8_lossy(&state)
                    );
                }
            }
            // Carryover: during a clearance from p to q, links green in both phases stay green.
            if let Interval::Clearance { from, to, .. } = before[j] {
                let table = &world.phases[j];
                for (k, &shown) in state.iter().enumerate() {
                    if table.green[from.index()][k] && table.green[to.index()][k] {
                        assert_eq!(shown, b'G', "{}: carryover link {k} must stay green", intersection.id);
                        carryover_checks += 1;
                    }
                }
            }
            if matches!(before[j], Interval::Green { .. })
                && matches!(env.signals()[j].interval(), Interval::Clearance { .. })
            {
                switches += 1;
            }
            for (k, &c) in state.iter().enumerate() {
                history[j][k].push(c);
            }
        }
    }
    // Every yellow run lasts exactly yellow_s, follows green and is followed by red; every link
    // turning green had all its conflicting links red for at least all_red_s seconds before.
    for (j, links) in history.iter().enumerate() {
        let intersection = &world.network.intersections[j];
        let len = links[0].len();
        for (k, h) in links.iter().enumerate() {
            let mut t = 0;
            while t < len {
                if h[t] == b'y' {
                    let start = t;
                    while t < len && h[t] == b'y' {
                        t += 1;
                    }
                    assert!(
                        start > 0 && h[start - 1] == b'G',
                        "{} link {k}: yellow at {start} not after green",
                        intersection.id
                    );
                    if t < len {
                        assert_eq!(
                            t - start,
                            timing.yellow_s as usize,
                            "{} link {k}: yellow from {start} lasted {}",
                            intersection.id,
                            t - start
                        );
                        assert_eq!(
                            h[t], b'r',
                            "{} link {k}: yellow at {start} must end in red (a carryover link never goes yellow)",
                            intersection.id
                        );
                    }
                } else {
                    t += 1;
                }
            }
            for t in 1..len {
                if green(h[t]) && !green(h[t - 1]) {
                    for (f, foe) in links.iter().enumerate() {
                        if intersection.foes[k][f] {
                            let window = &foe[t.saturating_sub(timing.all_red_s as usize)..t];
                            assert!(
                                window.iter().all(|&c| c == b'r'),
                                "{} link {k} turned green at {t} while conflicting link {f} was not red for {} s",
                                intersection.id,
                                timing.all_red_s
                            );
                        }
                    }
                }
            }
        }
    }
    env.close().unwrap();
    assert!(switches > 1000, "random decisions should switch often, got {switches}");
    assert!(carryover_checks > 1000, "carryover was exercised {carryover_checks} times");
    assert!(ignored > 0, "some decisions fell inside clearances and were ignored");
}

#[test]
fn every_phase_is_conflict_free_by_sumos_own_foes() {
    let world = integration_tests::world();
    for (j, intersection) in world.network.intersections.iter().enumerate() {
        for phase in Phase::ALL {
            let g = &world.phases[j].green[phase.index()];
            assert!(g.iter().any(|&x| x), "{phase:?} turns something green");
            for a in 0..g.len() {
                for b in 0..g.len() {
                    assert!(
                        !(g[a] && g[b] && intersection.foes[a][b]),
                        "{}: {phase:?} greens conflicting links {a} and {b}",
                        intersection.id
                    );
                }
            }
        }
    }
}
