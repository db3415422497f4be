//! Mixtures of the demand groups on real SUMO: a mixture switched at a window boundary (600 s)
//! in a running simulation governs the vehicles inserted from then on.

use actor::controller::{self, ControllerKind};
use actor::demand::OdMatrix;
use actor::env::Environment;
use actor::scenarios::ScenarioSet;

/// Upper quantile of χ² with `k` degrees of freedom (Wilson–Hilferty), for z standard deviations.
fn chi2_quantile(k: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

/// Pearson's χ² of Poisson counts against `seconds` of `matrix`, per origin and per destination.
fn chi2(counts: &[Vec<u64>], matrix: &OdMatrix, seconds: f64) -> (f64, f64) {
    let n = matrix.rates.len();
    let pearson = |seen: u64, expected: f64| (seen as f64 - expected).powi(2) / expected;
    let scale = seconds / 3600.0;
    let by_origin = (0..n).map(|o| pearson(counts[o].iter().sum(), matrix.rates[o].iter().sum::<f64>() * scale)).sum();
    let by_destination = (0..n)
        .map(|d| pearson((0..n).map(|o| counts[o][d]).sum(), (0..n).map(|o| matrix.rates[o][d]).sum::<f64>() * scale))
        .sum();
    (by_origin, by_destination)
}

#[test]
fn a_mixture_switched_at_600_s_governs_the_inserted_flows_from_then_on() {
    const WINDOW: usize = 600;
    let world = integration_tests::world();
    let set = ScenarioSet::load(&integration_tests::root().join("configs/scenarios"), &world.network.grid).unwrap();
    // Window 1 leans north–south (group 3), window 2 east–west (group 4).
    let wa = [0.4, 0.0, 0.0, 0.6, 0.0, 0.0, 0.0, 0.0];
    let wb = [0.0, 0.0, 0.3, 0.0, 0.7, 0.0, 0.0, 0.0];
    let (ma, mb) = (set.mix(&wa).unwrap(), set.mix(&wb).unwrap());
    let mut env = Environment::start(world.clone(), ma.clone(), 47).unwrap();
    let mut c = controller::build(ControllerKind::MaxPressure, &env);
    let mut decisions = vec![None; env.signals().len()];
    let mut run = |env: &mut Environment| {
        let mut max_pending = 0;
        for _ in 0..WINDOW {
            c.decide(env, &mut decisions);
            max_pending = max_pending.max(env.step(&decisions).unwrap().metrics.pending);
        }
        max_pending
    };
    let pending_a = run(&mut env);
    let first: Vec<Vec<u64>> = env.traffic().inserted_by_od().to_vec();
    env.set_demand(mb.clone()).unwrap();
    let pending_b = run(&mut env);
    let total = env.traffic().inserted_by_od().to_vec();
    let second: Vec<Vec<u64>> =
        total.iter().zip(&first).map(|(t, f)| t.iter().zip(f).map(|(a, b)| a - b).collect()).collect();
    // Few vehicles wait to enter, so insertions follow the generated demand closely.
    assert!(pending_a < 15 && pending_b < 15, "pending up to {pending_a} and {pending_b}");

    let limit = chi2_quantile(12.0, 3.09);
    let w = WINDOW as f64;
    let (o1, d1) = chi2(&first, &ma, w);
    let (o2, d2) = chi2(&second, &mb, w);
    assert!(o1 < limit && d1 < limit, "window 1 against mixture A: χ² {o1:.1} / {d1:.1} (limit {limit:.1})");
    assert!(o2 < limit && d2 < limit, "window 2 against mixture B: χ² {o2:.1} / {d2:.1} (limit {limit:.1})");
    // And each window is far from the other mixture: the switch took effect at the boundary.
    let (o2a, _) = chi2(&second, &ma, w);
    let (o1b, _) = chi2(&first, &mb, w);
    eprintln!(
        "per-origin χ² (12 cells, 0.999 quantile {limit:.1}): window 1 vs A {o1:.1}, window 2 vs B {o2:.1}, \
         window 2 vs A {o2a:.1}, window 1 vs B {o1b:.1}; per destination {d1:.1} and {d2:.1}"
    );
    assert!(o2a > 2.0 * limit && o1b > 2.0 * limit, "window 2 vs A: χ² {o2a:.1}; window 1 vs B: χ² {o1b:.1}");
    // No trips where a mixture has none (the diagonal).
    assert!(total.iter().enumerate().all(|(k, row)| row[k] == 0));
    let inserted: u64 = second.iter().flatten().sum();
    let expected = 5000.0 * w / 3600.0;
    assert!((inserted as f64 - expected).abs() < 4.0 * expected.sqrt() + 15.0, "{inserted} vehicles in window 2");
    env.close().unwrap();
}

#[test]
fn shortest_routes_on_the_real_network_are_the_lattice_paths_the_patterns_assume() {
    // The inbound and outbound patterns weigh each OD pair by the share of its shortest routes
    // through the central intersection, counted as monotone lattice paths; Routes must see the
    // same number of tied routes on the generated network.
    let world = integration_tests::world();
    let routes = actor::demand::Routes::new(&world.network);
    let outer = &world.network.grid.outer;
    let binomial = |n: usize, k: usize| (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64);
    for (o, a) in outer.iter().enumerate() {
        for (d, b) in outer.iter().enumerate() {
            if o == d {
                continue;
            }
            let (dr, dc) = (a.row.abs_diff(b.row), a.col.abs_diff(b.col));
            assert!(routes.connected(o, d));
            assert_eq!(routes.path_count(o, d), binomial(dr + dc, dr), "{} → {}", a.label(), b.label());
        }
    }
}
