//! Demand fidelity on real SUMO, and the uniform tie-breaking of routes.

use actor::controller::{self, ControllerKind};
use actor::demand::Routes;
use actor::env::Environment;
use actor::rng::SplitMix64;
use std::collections::HashMap;

/// Upper quantile of χ² with `k` degrees of freedom (Wilson–Hilferty), for z standard deviations.
fn chi2_quantile(k: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

#[test]
fn an_hour_of_baseline_demand_inserts_4800_vehicles_spread_as_the_matrix_says() {
    let world = integration_tests::world();
    let matrix = world.baseline_demand();
    let mut env = Environment::start(world.clone(), matrix.clone(), 21).unwrap();
    let mut c = controller::build(ControllerKind::MaxPressure, &env);
    let mut decisions = vec![None; env.signals().len()];
    let mut max_pending = 0;
    for _ in 0..3600 {
        c.decide(&env, &mut decisions);
        let out = env.step(&decisions).unwrap();
        max_pending = max_pending.max(out.metrics.pending);
    }
    let m = env.output().metrics.clone();
    assert!(
        max_pending < 50 && m.teleports < 20,
        "no gridlock: pending up to {max_pending}, {} teleports",
        m.teleports
    );
    let inserted = m.inserted as f64;
    assert!((inserted - 4800.0).abs() <= 0.03 * 4800.0, "inserted {inserted} veh in 1 h");
    // Per-OD counts against the matrix: Pearson's χ² over the 132 off-diagonal pairs, each a
    // Poisson count with mean rate × 1 h, must stay below the 0.999 quantile.
    let counts = env.traffic().inserted_by_od().to_vec();
    let (mut chi2, mut cells) = (0.0, 0.0);
    for (o, row) in matrix.rates.iter().enumerate() {
        for (d, &rate) in row.iter().enumerate() {
            if rate > 0.0 {
                let expected = rate;
                chi2 += (counts[o][d] as f64 - expected).powi(2) / expected;
                cells += 1.0;
            } else {
                assert_eq!(counts[o][d], 0, "no trips where the matrix has none ({o}, {d})");
            }
        }
    }
    let limit = chi2_quantile(cells, 3.09);
    assert!(chi2 < limit, "χ² = {chi2:.1} over {cells} cells exceeds {limit:.1}");
    assert_eq!(counts.iter().flatten().sum::<u64>(), m.inserted, "every inserted vehicle was counted once");
    env.close().unwrap();
}

#[test]
fn tied_shortest_paths_are_drawn_uniformly() {
    let world = integration_tests::world();
    let routes = Routes::new(&world.network);
    // N0 (north-west) to S2 (south-east): 2 steps east and 3 edges down the grid tie.
    let (o, d) = (0, 8);
    let n = routes.path_count(o, d);
    assert!(n >= 3.0, "{n} tied paths");
    let mut rng = SplitMix64::new(5);
    let mut seen: HashMap<Vec<usize>, u32> = HashMap::new();
    let mut path = Vec::new();
    let draws = 30_000;
    let length = {
        routes.sample(o, d, &mut rng, &mut path);
        path.len()
    };
    for _ in 0..draws {
        routes.sample(o, d, &mut rng, &mut path);
        assert_eq!(path.len(), length, "all drawn paths are shortest");
        *seen.entry(path.clone()).or_default() += 1;
    }
    assert_eq!(seen.len() as f64, n, "every tied path is drawn");
    let expected = draws as f64 / n;
    let chi2: f64 = seen.values().map(|&c| (c as f64 - expected).powi(2) / expected).sum();
    assert!(chi2 < chi2_quantile(n - 1.0, 3.09), "χ² {chi2:.2} over {n} paths");
}
