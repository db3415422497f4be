//! Mixtures of the training groups: `λ_mix(w) = Σ_k w_k λ^(k)` (paper §3.3), the demand the
//! worst-case estimator sets for each 600 s window.

use super::TRAINING_GROUPS;
use crate::demand::OdMatrix;

/// How far the weights' sum may be from 1.
pub const SUM_TOLERANCE: f64 = 1e-6;

/// Mixture weights or groups that do not form a mixture.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MixError {
    #[error("mixture weights: expected {expected} (one per training group), got {got}")]
    Count { expected: usize, got: usize },
    #[error("mixture weight w[{index}] = {value} is not finite")]
    NotFinite { index: usize, value: f64 },
    #[error("mixture weight w[{index}] = {value} is negative")]
    Negative { index: usize, value: f64 },
    #[error("mixture weights sum to {sum}, not 1 (tolerance {tolerance})")]
    Sum { sum: f64, tolerance: f64 },
    #[error("a mixture needs the {expected} training groups, got {got}")]
    Groups { expected: usize, got: usize },
    #[error("training group {index} does not have the outer roads and shape of group 0")]
    Shape { index: usize },
}

/// Checks `weights`: exactly [`TRAINING_GROUPS`] finite, non-negative entries summing to 1
/// within [`SUM_TOLERANCE`]. The error names the first problem found, in that order.
pub fn validate_weights(weights: &[f64]) -> Result<(), MixError> {
    if weights.len() != TRAINING_GROUPS {
        return Err(MixError::Count { expected: TRAINING_GROUPS, got: weights.len() });
    }
    for (index, &value) in weights.iter().enumerate() {
        if !value.is_finite() {
            return Err(MixError::NotFinite { index, value });
        }
        if value < 0.0 {
            return Err(MixError::Negative { index, value });
        }
    }
    let sum: f64 = weights.iter().sum();
    if (sum - 1.0).abs() > SUM_TOLERANCE {
        return Err(MixError::Sum { sum, tolerance: SUM_TOLERANCE });
    }
    Ok(())
}

/// `λ_mix(w) = Σ_k w_k λ^(k)` over the eight training groups (rates in veh/h; the weights are
/// used as given, not rescaled).
pub fn mix(groups: &[OdMatrix], weights: &[f64]) -> Result<OdMatrix, MixError> {
    validate_weights(weights)?;
    if groups.len() != TRAINING_GROUPS {
        return Err(MixError::Groups { expected: TRAINING_GROUPS, got: groups.len() });
    }
    let first = &groups[0];
    let shape = |m: &OdMatrix| -> Vec<usize> { m.rates.iter().map(Vec::len).collect() };
    for (index, g) in groups.iter().enumerate() {
        if g.labels != first.labels || g.rates.len() != first.labels.len() || shape(g) != shape(first) {
            return Err(MixError::Shape { index });
        }
    }
    let mut rates: Vec<Vec<f64>> = first.rates.iter().map(|row| vec![0.0; row.len()]).collect();
    for (g, &w) in groups.iter().zip(weights) {
        for (out, row) in rates.iter_mut().zip(&g.rates) {
            for (o, &v) in out.iter_mut().zip(row) {
                *o += w * v;
            }
        }
    }
    Ok(OdMatrix { labels: first.labels.clone(), rates })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn groups() -> Vec<OdMatrix> {
        (0..TRAINING_GROUPS)
            .map(|k| OdMatrix {
                labels: vec!["A".into(), "B".into()],
                rates: vec![vec![0.0, 100.0 * (k + 1) as f64], vec![10.0, 0.0]],
            })
            .collect()
    }

    #[test]
    fn a_one_hot_mixture_is_its_group_and_mixing_is_linear() {
        let g = groups();
        let mut w = [0.0; TRAINING_GROUPS];
        w[3] = 1.0;
        assert_eq!(mix(&g, &w).unwrap(), g[3]);
        let w = [0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let m = mix(&g, &w).unwrap();
        assert_eq!(m.rates[0][1], 150.0);
        assert_eq!(m.rates[1][0], 10.0);
    }

    #[test]
    fn bad_weights_are_named() {
        let g = groups();
        assert_eq!(mix(&g, &[1.0; 7]), Err(MixError::Count { expected: 8, got: 7 }));
        let mut w = [0.125; 8];
        w[2] = f64::NAN;
        assert!(matches!(mix(&g, &w), Err(MixError::NotFinite { index: 2, .. })));
        let w = [0.5, -0.25, 0.25, 0.5, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(mix(&g, &w), Err(MixError::Negative { index: 1, value: -0.25 }));
        let w = [0.25; 8];
        assert!(matches!(mix(&g, &w), Err(MixError::Sum { .. })));
        assert!(mix(&g, &w).unwrap_err().to_string().contains("sum to 2, not 1"));
        // Within the tolerance is accepted.
        let mut w = [0.125; 8];
        w[0] += 5e-7;
        assert!(mix(&g, &w).is_ok());
        assert_eq!(mix(&g[..7], &[0.125; 8]), Err(MixError::Groups { expected: 8, got: 7 }));
        let mut odd = g.clone();
        odd[5].labels[1] = "C".into();
        assert_eq!(mix(&odd, &[0.125; 8]), Err(MixError::Shape { index: 5 }));
    }
}
