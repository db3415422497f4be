//! GAE and the PPO losses checked against plain, obviously-correct scalar loops on random data.

use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use learner::gae::{GaeSeries, compute_gae};
use learner::losses::{categorical_entropy, clipped_policy_loss, value_loss};
use proptest::prelude::*;

/// GAE as an explicit finite sum: `A_t = Σ_{l ≥ 0} (γλ)^l δ_{t+l}` up to and including the step
/// that ends the episode (or the last step), with `δ_t = r_t + γ·V_next(t) − V_t`, where
/// `V_next(t)` is 0 after a termination, the final observation's value after a truncation, and the
/// next step's value otherwise. Computed in f64.
fn reference_gae(s: &GaeSeries<'_>, gamma: f64, lambda: f64) -> Vec<f64> {
    let n = s.rewards.len();
    let f = |x: f32| f64::from(x);
    let next_value = |t: usize| {
        if s.terminated[t] {
            0.0
        } else if s.truncated[t] {
            f(s.truncation_values[t])
        } else if t + 1 < n {
            f(s.values[t + 1])
        } else {
            f(s.last_value)
        }
    };
    let delta = |t: usize| f(s.rewards[t]) + gamma * next_value(t) - f(s.values[t]);
    (0..n)
        .map(|t| {
            let mut sum = 0.0;
            let mut weight = 1.0;
            let mut k = t;
            loop {
                sum += weight * delta(k);
                if s.terminated[k] || s.truncated[k] || k + 1 == n {
                    break;
                }
                weight *= gamma * lambda;
                k += 1;
            }
            sum
        })
        .collect()
}

/// Rewards, values, terminated, truncated, truncation values, last value.
type Series = (Vec<f32>, Vec<f32>, Vec<bool>, Vec<bool>, Vec<f32>, f32);

fn series() -> impl Strategy<Value = Series> {
    (1usize..60).prop_flat_map(|n| {
        (
            prop::collection::vec(-2.0f32..2.0, n),
            prop::collection::vec(-5.0f32..5.0, n),
            prop::collection::vec(prop::bool::weighted(0.1), n),
            prop::collection::vec(prop::bool::weighted(0.1), n),
            prop::collection::vec(-5.0f32..5.0, n),
            -5.0f32..5.0,
        )
    })
}

proptest! {
    #[test]
    fn gae_matches_the_explicit_sum(
        (r, v, term, trunc, trunc_v, last_v) in series(),
        gamma in 0.5f32..1.0,
        lambda in 0.0f32..1.0,
    ) {
        let series = GaeSeries {
            rewards: &r,
            values: &v,
            terminated: &term,
            truncated: &trunc,
            truncation_values: &trunc_v,
            last_value: last_v,
        };
        let out = compute_gae(&series, gamma, lambda);
        let expected = reference_gae(&series, f64::from(gamma), f64::from(lambda));
        for t in 0..r.len() {
            prop_assert!((f64::from(out.advantages[t]) - expected[t]).abs() < 1e-3,
                "t={t}: {} vs {}", out.advantages[t], expected[t]);
            prop_assert!((f64::from(out.returns[t]) - (expected[t] + f64::from(v[t]))).abs() < 1e-3);
        }
    }

    #[test]
    fn clipped_policy_loss_matches_a_scalar_loop(
        rows in prop::collection::vec((-3.0f32..0.0, -3.0f32..0.0, -3.0f32..3.0, prop::bool::ANY), 1..64),
        clip in 0.05f32..0.5,
    ) {
        let device = Device::flex();
        let new: Vec<f32> = rows.iter().map(|r| r.0).collect();
        let old: Vec<f32> = rows.iter().map(|r| r.1).collect();
        let adv: Vec<f32> = rows.iter().map(|r| r.2).collect();
        let mask: Vec<f32> = rows.iter().map(|r| if r.3 { 1.0 } else { 0.0 }).collect();
        let count: f32 = mask.iter().sum();
        let t = |xs: &[f32]| Tensor::<1>::from_data(TensorData::new(xs.to_vec(), [xs.len()]), &device);
        let got = clipped_policy_loss(t(&new), t(&old), t(&adv), t(&mask), count, clip).into_scalar::<f32>();

        let mut sum = 0.0f64;
        for i in 0..rows.len() {
            if mask[i] == 0.0 { continue; }
            let ratio = (f64::from(new[i]) - f64::from(old[i])).exp();
            let a = f64::from(adv[i]);
            let c = f64::from(clip);
            let clipped_ratio = ratio.clamp(1.0 - c, 1.0 + c);
            sum += (-a * ratio).max(-a * clipped_ratio);
        }
        let expected = sum / f64::from(count.max(1.0));
        prop_assert!((f64::from(got) - expected).abs() < 1e-4 * (1.0 + expected.abs()), "{got} vs {expected}");
    }

    #[test]
    fn value_loss_matches_a_scalar_loop(
        rows in prop::collection::vec((-5.0f32..5.0, -5.0f32..5.0, -5.0f32..5.0), 1..64),
        clip in prop::option::of(0.05f32..1.0),
    ) {
        let device = Device::flex();
        let new: Vec<f32> = rows.iter().map(|r| r.0).collect();
        let old: Vec<f32> = rows.iter().map(|r| r.1).collect();
        let ret: Vec<f32> = rows.iter().map(|r| r.2).collect();
        let t = |xs: &[f32]| Tensor::<1>::from_data(TensorData::new(xs.to_vec(), [xs.len()]), &device);
        let got = value_loss(t(&new), t(&old), t(&ret), clip).into_scalar::<f32>();

        let mut sum = 0.0f64;
        for i in 0..rows.len() {
            let (v, vb, r) = (f64::from(new[i]), f64::from(old[i]), f64::from(ret[i]));
            let unclipped = (v - r).powi(2);
            sum += match clip {
                None => unclipped,
                Some(c) => {
                    let c = f64::from(c);
                    let clipped = vb + (v - vb).clamp(-c, c);
                    unclipped.max((clipped - r).powi(2))
                }
            };
        }
        let expected = 0.5 * sum / rows.len() as f64;
        prop_assert!((f64::from(got) - expected).abs() < 1e-4 * (1.0 + expected), "{got} vs {expected}");
    }

    #[test]
    fn entropy_matches_a_scalar_loop(logits in prop::collection::vec(-4.0f32..4.0, 8..=8)) {
        let device = Device::flex();
        let x = Tensor::<2>::from_data(TensorData::new(logits.clone(), [1, 8]), &device);
        let got = categorical_entropy(log_softmax(x, 1)).into_scalar::<f32>();
        let max = logits.iter().copied().fold(f32::MIN, f32::max);
        let z: f64 = logits.iter().map(|&l| f64::from(l - max).exp()).sum();
        let expected: f64 = logits
            .iter()
            .map(|&l| {
                let p = f64::from(l - max).exp() / z;
                -p * p.ln()
            })
            .sum();
        prop_assert!((f64::from(got) - expected).abs() < 1e-4);
    }
}
