//! The environment on real SUMO: determinism, observations, grid sizes other than 3 × 3.

use actor::config::Geometry;
use actor::controller::{self, ControllerKind};
use actor::env::{Environment, World};
use actor::metrics::StepMetrics;
use actor::observation::OBSERVATION_DIM;

fn run(seed: u64, seconds: u64) -> (Vec<StepMetrics>, Vec<Vec<f32>>) {
    let world = integration_tests::world();
    let mut env = Environment::start(world.clone(), world.baseline_demand(), seed).unwrap();
    let mut c = controller::build(ControllerKind::MaxPressure, &env);
    let mut decisions = vec![None; env.signals().len()];
    let mut metrics = Vec::new();
    let mut observations = Vec::new();
    for _ in 0..seconds {
        c.decide(&env, &mut decisions);
        let out = env.step(&decisions).unwrap();
        metrics.push(out.metrics.clone());
        observations.push(out.observations.clone());
    }
    env.close().unwrap();
    (metrics, observations)
}

#[test]
fn same_seed_gives_identical_metrics_and_another_seed_does_not() {
    let (a, obs_a) = run(5, 600);
    let (b, obs_b) = run(5, 600);
    let (c, _) = run(6, 600);
    assert_eq!(a, b, "same seed, same metrics at every step");
    assert_eq!(obs_a, obs_b, "same seed, same observations at every step");
    assert_ne!(a, c, "another seed gives other traffic");
    assert!(a.last().unwrap().inserted > 500, "traffic flowed: {:?}", a.last());
}

#[test]
fn observations_have_79_bounded_features_and_edge_neighbours_are_zero() {
    let world = integration_tests::world();
    let mut env = Environment::start(world.clone(), world.baseline_demand(), 3).unwrap();
    let n = world.intersections();
    let mut saw_vehicle = false;
    for t in 0..400 {
        let decisions = vec![None; n];
        let out = env.step(&decisions).unwrap();
        assert_eq!(out.observations.len(), n * OBSERVATION_DIM);
        for (j, o) in out.observations.chunks(OBSERVATION_DIM).enumerate() {
            for (k, &f) in o.iter().enumerate() {
                assert!((0.0..=1.0).contains(&f), "t={t} intersection {j} feature {k} = {f}");
            }
            for m in 0..8 {
                assert_eq!(o[m * 8], (m % 2) as f32, "movement id of movement {m}");
                saw_vehicle |= o[m * 8 + 1] < 1.0;
            }
            // Self signal features: a real phase is at least 1/8.
            assert!(o[65] >= 0.125);
        }
        // J0_0 (north-west corner) has no north and no west neighbour: features 67..70 and 76..79.
        let corner = &out.observations[..OBSERVATION_DIM];
        assert_eq!(&corner[67..70], &[0.0, 0.0, 0.0]);
        assert_eq!(&corner[76..79], &[0.0, 0.0, 0.0]);
        assert!(corner[71] >= 0.125, "J0_0 has an east neighbour");
        let team: f32 = out.rewards.iter().sum();
        assert!((team - out.team_reward).abs() < 1e-5);
        assert_eq!(out.metrics.intersections.len(), n);
    }
    assert!(saw_vehicle, "vehicles approached some stop line");
    env.close().unwrap();
}

#[test]
fn a_two_by_three_regular_grid_runs_with_ten_outer_roads() {
    let mut config = integration_tests::config();
    config.network.rows = 2;
    config.network.cols = 3;
    config.network.geometry = Geometry::Regular { spacing_m: 120.0 };
    let world = World::build(config).unwrap();
    assert_eq!(world.intersections(), 6);
    assert_eq!(world.network.inbound.len(), 10);
    let demand = actor::demand::OdMatrix::uniform(&world.network.grid, 300.0);
    let mut env = Environment::start(world.clone(), demand, 1).unwrap();
    let mut c = controller::build(ControllerKind::MaxPressure, &env);
    let mut decisions = vec![None; 6];
    for _ in 0..300 {
        c.decide(&env, &mut decisions);
        let out = env.step(&decisions).unwrap();
        assert_eq!(out.observations.len(), 6 * OBSERVATION_DIM);
    }
    assert!(env.output().metrics.inserted > 100);
    env.close().unwrap();
}

/// Every step's output of `seconds` of max-pressure under 3000 veh/h per origin (a saturating
/// demand that leaves vehicles waiting to enter), with `configure` applied to the actor config.
fn saturated(configure: impl Fn(&mut actor::config::ActorConfig), seconds: u64) -> Vec<actor::env::StepOutput> {
    let mut config = integration_tests::config();
    configure(&mut config);
    let world = World::build(config).unwrap();
    let demand = actor::demand::OdMatrix::uniform(&world.network.grid, 3000.0);
    let mut env = Environment::start(world.clone(), demand, 9).unwrap();
    let mut c = controller::build(ControllerKind::MaxPressure, &env);
    let mut decisions = vec![None; env.signals().len()];
    let mut outputs = Vec::new();
    for _ in 0..seconds {
        c.decide(&env, &mut decisions);
        outputs.push(env.step(&decisions).unwrap().clone());
    }
    env.close().unwrap();
    outputs
}

#[test]
fn reward_options_penalise_the_backlog_share_rewards_and_normalise_queues_by_storage() {
    use actor::config::{QueueNormalisation, RewardSharing};
    let seconds = 250;
    let paper = saturated(|_| {}, seconds);
    let backlog = saturated(|c| c.reward.kappa_backlog = 2.0, seconds);
    let local = saturated(|c| c.reward.sharing = RewardSharing::Local, seconds);
    let beta = 0.25;
    let neighbourhood = saturated(
        |c| {
            c.reward.sharing = RewardSharing::Neighbourhood;
            c.reward.neighbour_weight = beta;
        },
        seconds,
    );
    let storage = saturated(|c| c.observation.queue_normalisation = QueueNormalisation::Storage, seconds);
    let network = &integration_tests::world().network;
    let n = network.intersections.len();
    let norm = actor::config::RewardConfig::default().backlog_norm_vehicles as f32;
    let mut max_pending = 0;
    let (mut capped, mut beyond_cap) = (0, 0);
    for t in 0..seconds as usize {
        let (p, b) = (&paper[t], &backlog[t]);
        // The reward does not change the traffic: the same simulation under every option.
        assert_eq!(p.metrics, b.metrics, "t={t}");
        assert!(p.agent_rewards.is_empty(), "the team reward sends no per-agent rewards");
        let pending = p.metrics.pending as f32;
        max_pending = max_pending.max(p.metrics.pending);
        let expected = p.team_reward - 2.0 * pending / norm;
        assert!((b.team_reward - expected).abs() < 1e-3, "t={t}: {} vs {expected}", b.team_reward);
        assert_eq!(local[t].agent_rewards, local[t].rewards, "t={t}");
        for (i, intersection) in network.intersections.iter().enumerate() {
            let r = &neighbourhood[t].rewards;
            let want = r[i] + beta as f32 * intersection.neighbours.iter().flatten().map(|&j| r[j]).sum::<f32>();
            assert!((neighbourhood[t].agent_rewards[i] - want).abs() < 1e-5, "t={t} agent {i}");
        }
        // Queue fractions (feature 7 of each movement): the paper's cap saturates, storage does not.
        for j in 0..n {
            for m in 0..8 {
                let k = j * OBSERVATION_DIM + m * 8 + 7;
                let (cap, stored) = (paper[t].observations[k], storage[t].observations[k]);
                assert!((0.0..=1.0).contains(&stored), "t={t}: storage fraction {stored}");
                if cap == 1.0 {
                    capped += 1;
                    beyond_cap += usize::from(stored < 1.0 && stored > 0.0);
                }
            }
        }
    }
    assert!(max_pending > 100, "the demand saturates the entries: at most {max_pending} waiting");
    assert!(capped > 0 && beyond_cap > 0, "capped queues {capped}, of which below storage {beyond_cap}");
}
