//! The learner reaches CartPole's classic "solved" bound within 100k steps.

use learner::cartpole::{CartpoleConfig, CartpoleRun, RunControl, train};
use policy::config::CriticInput;

/// 195 is CartPole-v0's "solved" threshold; over seeds 1–10 at 100k steps this implementation
/// scored 241–340 (and 500 at 500k steps), so the bound has a wide margin.
const BOUND: f64 = 195.0;

#[test]
fn cartpole_reaches_195_within_100k_steps() {
    for seed in [1, 2] {
        let config = CartpoleConfig::cleanrl(100_000, seed, 1, CriticInput::Centralized);
        let run = CartpoleRun::new(config).expect("valid config");
        let report = train(run, &RunControl::default()).expect("training runs");
        assert!(
            report.mean_return_last100 >= BOUND,
            "seed {seed}: mean return {} < {BOUND}",
            report.mean_return_last100
        );
    }
}
