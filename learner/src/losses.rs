//! The PPO loss terms as small named functions on tensors.
//!
//! All batch tensors are `[batch]`; every function returns a one-element tensor `[1]`.
//! `mask` is 1.0 for samples whose agent could act and 0.0 for clearance-interval samples, and
//! `mask_count` is its sum (the functions divide by `max(mask_count, 1)`).

use burn::prelude::*;

/// Mean of `values` over the masked samples: `Σ m·x / max(Σ m, 1)`.
pub fn masked_mean(values: Tensor<1>, mask: Tensor<1>, mask_count: f32) -> Tensor<1> {
    (values * mask).sum().div_scalar(mask_count.max(1.0))
}

/// PPO's clipped surrogate, as a loss to minimise:
/// `mean_masked( max(−A·ρ, −A·clip(ρ, 1−ε, 1+ε)) )` with `ρ = exp(log π_new − log π_behaviour)`.
///
/// The ratio is taken against the stored behaviour log-probability, never a recomputed one.
pub fn clipped_policy_loss(
    new_log_probs: Tensor<1>,
    behaviour_log_probs: Tensor<1>,
    advantages: Tensor<1>,
    mask: Tensor<1>,
    mask_count: f32,
    clip_coef: f32,
) -> Tensor<1> {
    let ratio = (new_log_probs - behaviour_log_probs).exp(); // [batch]
    let unclipped = -advantages.clone() * ratio.clone(); // [batch]
    let clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef); // [batch]
    masked_mean(unclipped.max_pair(clipped), mask, mask_count)
}

/// Value loss `0.5 · mean((V − R)²)`, or with `clip_coef` CleanRL's clipped form
/// `0.5 · mean(max((V − R)², (V_b + clip(V − V_b, −ε, ε) − R)²))` around the behaviour values `V_b`.
///
/// Over all samples, including those whose agent could not act: the state still has a value.
pub fn value_loss(
    new_values: Tensor<1>,
    behaviour_values: Tensor<1>,
    returns: Tensor<1>,
    clip_coef: Option<f32>,
) -> Tensor<1> {
    let unclipped = (new_values.clone() - returns.clone()).powi_scalar(2); // [batch]
    let per_sample = match clip_coef {
        None => unclipped,
        Some(eps) => {
            let clipped_values = behaviour_values.clone() + (new_values - behaviour_values).clamp(-eps, eps); // [batch]
            let clipped = (clipped_values - returns).powi_scalar(2); // [batch]
            unclipped.max_pair(clipped)
        }
    };
    per_sample.mean().mul_scalar(0.5)
}

/// Entropy of each categorical distribution given its log-probabilities:
/// `log_probs: [batch, actions] → [batch]`, `H = −Σ_a p_a log p_a`.
pub fn categorical_entropy(log_probs: Tensor<2>) -> Tensor<1> {
    let probs = log_probs.clone().exp(); // [batch, actions]
    (probs * log_probs).sum_dim(1).squeeze_dim(1).neg() // [batch]
}
