//! The Dirichlet distribution over the simplex Δᴷ, the estimator's action distribution.
//!
//! For concentrations α ∈ ℝᴷ₊ and w ∈ Δᴷ (w_k > 0, Σ w_k = 1):
//!
//! ```text
//! log p(w | α) = ln Γ(α₀) − Σ_k ln Γ(α_k) + Σ_k (α_k − 1) ln w_k,     α₀ = Σ_k α_k
//! E[w_k]       = α_k / α₀
//! H(α)         = Σ_k ln Γ(α_k) − ln Γ(α₀) + (α₀ − K) ψ(α₀) − Σ_k (α_k − 1) ψ(α_k)
//! ```
//!
//! Sampling: w_k = X_k / Σ_j X_j with X_k ~ Gamma(α_k, 1) drawn by Marsaglia and Tsang (2000);
//! for α < 1, X = Y · U^{1/α} with Y ~ Gamma(α + 1, 1). Everything is carried in log space
//! (ln X, then ln w = ln X − logsumexp ln X), because for small α the draws underflow: a weight
//! of 1e-60 is exactly representable as its logarithm, and the log-density only needs ln w. The
//! tensor functions take ln w for the same reason.

use burn::prelude::*;
use policy::rng::Rng;

use crate::special::{digamma, digamma_tensor, ln_gamma, ln_gamma_tensor};

/// One draw from Dirichlet(α): the weights and their logarithms.
#[derive(Debug, Clone, PartialEq)]
pub struct Draw {
    /// w, on the simplex (some entries may underflow to 0 for small α).
    pub weights: Vec<f64>,
    /// ln w, finite even where `weights` underflowed.
    pub log_weights: Vec<f64>,
}

/// ln X for X ~ Gamma(α, 1), α > 0 (Marsaglia–Tsang; the α < 1 boost in log space).
pub fn ln_gamma_sample(alpha: f64, rng: &mut Rng) -> f64 {
    if alpha < 1.0 {
        // 1 − u is in (0, 1], so its logarithm is finite.
        let u = 1.0 - rng.next_f64();
        return ln_gamma_sample(alpha + 1.0, rng) + u.ln() / alpha;
    }
    let d = alpha - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = rng.normal();
        let v = 1.0 + c * x;
        if v <= 0.0 {
            continue;
        }
        let v = v * v * v;
        let u = 1.0 - rng.next_f64();
        if u.ln() < 0.5 * x * x + d - d * v + d * v.ln() {
            return d.ln() + v.ln();
        }
    }
}

/// One draw from Dirichlet(`alpha`).
pub fn sample(alpha: &[f64], rng: &mut Rng) -> Draw {
    let ln_x: Vec<f64> = alpha.iter().map(|&a| ln_gamma_sample(a, rng)).collect();
    let max = ln_x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let ln_sum = max + ln_x.iter().map(|&l| (l - max).exp()).sum::<f64>().ln();
    let log_weights: Vec<f64> = ln_x.iter().map(|&l| l - ln_sum).collect();
    let weights = log_weights.iter().map(|&l| l.exp()).collect();
    Draw { weights, log_weights }
}

/// E[w] = α / α₀, with its logarithm (the `mean` action of frozen mode).
pub fn mean(alpha: &[f64]) -> Draw {
    let total: f64 = alpha.iter().sum();
    let weights: Vec<f64> = alpha.iter().map(|&a| a / total).collect();
    let log_weights = weights.iter().map(|&w| w.ln()).collect();
    Draw { weights, log_weights }
}

/// log p(w | α) on scalars, from ln w.
pub fn log_density(alpha: &[f64], log_weights: &[f64]) -> f64 {
    let total: f64 = alpha.iter().sum();
    ln_gamma(total) - alpha.iter().map(|&a| ln_gamma(a)).sum::<f64>()
        + alpha.iter().zip(log_weights).map(|(&a, &l)| (a - 1.0) * l).sum::<f64>()
}

/// H(α) on scalars, nats.
pub fn entropy(alpha: &[f64]) -> f64 {
    let k = alpha.len() as f64;
    let total: f64 = alpha.iter().sum();
    alpha.iter().map(|&a| ln_gamma(a)).sum::<f64>() - ln_gamma(total) + (total - k) * digamma(total)
        - alpha.iter().map(|&a| (a - 1.0) * digamma(a)).sum::<f64>()
}

/// log p(w | α) per row. `alpha: [b, K]` (positive), `log_weights: [b, K]` → `[b]`.
pub fn log_density_tensor(alpha: Tensor<2>, log_weights: Tensor<2>) -> Tensor<1> {
    let total = alpha.clone().sum_dim(1); // [b, 1]
    let normaliser = ln_gamma_tensor(total) - ln_gamma_tensor(alpha.clone()).sum_dim(1); // [b, 1]
    let kernel = (alpha.add_scalar(-1.0) * log_weights).sum_dim(1); // [b, 1]
    (normaliser + kernel).squeeze_dim(1) // [b]
}

/// H(α) per row, nats. `alpha: [b, K]` (positive) → `[b]`.
pub fn entropy_tensor(alpha: Tensor<2>) -> Tensor<1> {
    let k = alpha.dims()[1] as f64;
    let total = alpha.clone().sum_dim(1); // [b, 1]
    let ln_beta = ln_gamma_tensor(alpha.clone()).sum_dim(1) - ln_gamma_tensor(total.clone()); // [b, 1]
    let pull = total.clone().add_scalar(-k) * digamma_tensor(total); // [b, 1]
    let spread = (alpha.clone().add_scalar(-1.0) * digamma_tensor(alpha)).sum_dim(1); // [b, 1]
    (ln_beta + pull - spread).squeeze_dim(1) // [b]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensor(rows: &[Vec<f64>]) -> Tensor<2> {
        let k = rows[0].len();
        let flat: Vec<f32> = rows.iter().flatten().map(|&x| x as f32).collect();
        Tensor::<2>::from_data(TensorData::new(flat, [rows.len(), k]), &Device::flex())
    }

    fn values(t: Tensor<1>) -> Vec<f64> {
        t.into_data().try_into_vec::<f32>().expect("f32").into_iter().map(f64::from).collect()
    }

    #[test]
    fn log_density_matches_closed_forms() {
        // Dirichlet(1, …, 1) over Δ⁸ is uniform with density Γ(8) = 7! = 5040 everywhere.
        let ones = [1.0; 8];
        let w = [0.3, 0.1, 0.05, 0.05, 0.2, 0.1, 0.1, 0.1];
        let lw: Vec<f64> = w.iter().map(|x: &f64| x.ln()).collect();
        assert!((log_density(&ones, &lw) - 5040f64.ln()).abs() < 1e-9);
        // K = 2 is a Beta: Beta(2, 3) at x = 0.4 has density x(1 − x)² / B(2, 3) = 12 · 0.4 · 0.36.
        let beta = log_density(&[2.0, 3.0], &[0.4f64.ln(), 0.6f64.ln()]);
        assert!((beta - (12.0 * 0.4 * 0.36f64).ln()).abs() < 1e-9, "{beta}");
        // The tensor version agrees, row by row.
        let alpha = vec![vec![0.5, 1.0, 2.0, 3.0, 0.2, 1.5, 4.0, 0.8], ones.to_vec()];
        let t = values(log_density_tensor(tensor(&alpha), tensor(&[lw.clone(), lw.clone()])));
        for (row, got) in alpha.iter().zip(&t) {
            let expected = log_density(row, &lw);
            assert!((got - expected).abs() < 1e-4 * expected.abs().max(1.0), "{got} vs {expected}");
        }
    }

    #[test]
    fn entropy_matches_closed_forms_and_the_tensor_version() {
        // Uniform on Δ⁸: H = −ln 7!.  Beta(1, 1): H = 0.
        assert!((entropy(&[1.0; 8]) + 5040f64.ln()).abs() < 1e-9);
        assert!(entropy(&[1.0, 1.0]).abs() < 1e-9);
        // Beta(2, 2) entropy by quadrature of −∫ p ln p.
        let n = 200_000;
        let mut h = 0.0;
        for i in 0..n {
            let x = (i as f64 + 0.5) / n as f64;
            let p = 6.0 * x * (1.0 - x);
            h -= p * p.ln() / n as f64;
        }
        assert!((entropy(&[2.0, 2.0]) - h).abs() < 1e-6, "{} vs {h}", entropy(&[2.0, 2.0]));
        let alpha = vec![vec![0.5, 1.0, 2.0, 3.0, 0.2, 1.5, 4.0, 0.8], vec![30.0; 8]];
        let t = values(entropy_tensor(tensor(&alpha)));
        for (row, got) in alpha.iter().zip(&t) {
            let expected = entropy(row);
            assert!((got - expected).abs() < 2e-4 * expected.abs().max(1.0), "{got} vs {expected}");
        }
    }

    #[test]
    fn samples_have_the_dirichlet_moments_and_mean_log_density_is_minus_entropy() {
        let alpha = [0.3, 1.0, 2.5, 0.7, 5.0, 1.2, 0.1, 3.0];
        let total: f64 = alpha.iter().sum();
        let mut rng = Rng::seed_from_u64(9);
        let n = 40_000;
        let mut sums = [0.0; 8];
        let mut sum_sq0 = 0.0;
        let mut mean_log_p = 0.0;
        for _ in 0..n {
            let d = sample(&alpha, &mut rng);
            assert!((d.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(d.log_weights.iter().all(|l| l.is_finite() && *l <= 0.0));
            for (s, w) in sums.iter_mut().zip(&d.weights) {
                *s += w;
            }
            sum_sq0 += d.weights[4] * d.weights[4];
            mean_log_p += log_density(&alpha, &d.log_weights) / n as f64;
        }
        for (k, s) in sums.iter().enumerate() {
            let (got, expected) = (s / n as f64, alpha[k] / total);
            // Standard error of the mean is below 0.003 for every component here.
            assert!((got - expected).abs() < 0.01, "E[w_{k}] = {got}, expected {expected}");
        }
        // Var[w_k] = a_k (α₀ − a_k) / (α₀² (α₀ + 1)).
        let a = alpha[4];
        let var = a * (total - a) / (total * total * (total + 1.0));
        let got_var = sum_sq0 / n as f64 - (sums[4] / n as f64).powi(2);
        assert!((got_var - var).abs() < 0.1 * var, "Var[w_4] = {got_var}, expected {var}");
        // E[log p(w)] = −H: ties the sampler, the density and the entropy together.
        assert!((mean_log_p + entropy(&alpha)).abs() < 0.05, "{mean_log_p} vs {}", -entropy(&alpha));
    }

    #[test]
    fn gamma_samples_have_mean_and_variance_alpha() {
        let mut rng = Rng::seed_from_u64(4);
        for alpha in [0.2, 1.0, 3.5, 40.0] {
            let n = 50_000;
            let xs: Vec<f64> = (0..n).map(|_| ln_gamma_sample(alpha, &mut rng).exp()).collect();
            let m = xs.iter().sum::<f64>() / n as f64;
            let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64;
            assert!((m - alpha).abs() < 0.03 * alpha.max(1.0), "Gamma({alpha}) mean {m}");
            assert!((v - alpha).abs() < 0.1 * alpha.max(1.0), "Gamma({alpha}) variance {v}");
        }
    }
}
