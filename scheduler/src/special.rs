//! ln Γ and the digamma function ψ = (ln Γ)′, on scalars (f64) and on burn tensors (with
//! autodiff: they are built from `log`, `recip` and polynomials only). burn 0.22 has no lgamma.
//!
//! Both use the recurrence to shift the argument up by [`SHIFT`], then the asymptotic series:
//!
//! - ln Γ(x) = ln Γ(x + 6) − Σ_{i=0}^{5} ln(x + i), and for z = x + 6 ≥ 6 Stirling's series
//!   ln Γ(z) ≈ (z − ½) ln z − z + ½ ln 2π + 1/(12z) − 1/(360z³) + 1/(1260z⁵) − 1/(1680z⁷);
//!   the first omitted term, 1/(1188 z⁹), is below 1e-10 for z ≥ 6.
//! - ψ(x) = ψ(x + 6) − Σ_{i=0}^{5} 1/(x + i), and
//!   ψ(z) ≈ ln z − 1/(2z) − 1/(12z²) + 1/(120z⁴) − 1/(252z⁶) + 1/(240z⁸).
//!
//! Valid for x > 0 (Dirichlet concentrations are at least `alpha_min` > 0). On tensors the
//! arithmetic is f32, so the results are good to about 1e-6 relative.

use burn::prelude::*;

/// How far the argument is shifted before the asymptotic series.
const SHIFT: usize = 6;
/// ½ ln 2π.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// ln Γ(x) for x > 0.
pub fn ln_gamma(x: f64) -> f64 {
    let mut shift = 0.0;
    for i in 0..SHIFT {
        shift += (x + i as f64).ln();
    }
    let z = x + SHIFT as f64;
    let inv = 1.0 / z;
    let inv2 = inv * inv;
    let series = inv * (1.0 / 12.0 - inv2 * (1.0 / 360.0 - inv2 * (1.0 / 1260.0 - inv2 / 1680.0)));
    (z - 0.5) * z.ln() - z + HALF_LN_2PI + series - shift
}

/// ψ(x) = d/dx ln Γ(x) for x > 0.
pub fn digamma(x: f64) -> f64 {
    let mut shift = 0.0;
    for i in 0..SHIFT {
        shift += 1.0 / (x + i as f64);
    }
    let z = x + SHIFT as f64;
    let inv = 1.0 / z;
    let inv2 = inv * inv;
    let series = inv2 * (1.0 / 12.0 - inv2 * (1.0 / 120.0 - inv2 * (1.0 / 252.0 - inv2 / 240.0)));
    z.ln() - 0.5 * inv - series - shift
}

/// Element-wise ln Γ of a tensor whose entries are all positive (see the module doc).
pub fn ln_gamma_tensor<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let mut shift = x.clone().log();
    for i in 1..SHIFT {
        shift = shift + x.clone().add_scalar(i as f64).log();
    }
    let z = x.add_scalar(SHIFT as f64);
    let inv = z.clone().recip();
    let inv2 = inv.clone().powi_scalar(2);
    // 1/(12z) − 1/(360z³) + 1/(1260z⁵) − 1/(1680z⁷), in Horner form.
    let series = inv
        * (inv2.clone()
            * (inv2.clone() * (inv2.mul_scalar(-1.0 / 1680.0).add_scalar(1.0 / 1260.0))).add_scalar(-1.0 / 360.0))
        .add_scalar(1.0 / 12.0);
    z.clone().add_scalar(-0.5) * z.clone().log() - z + series.add_scalar(HALF_LN_2PI) - shift
}

/// Element-wise ψ of a tensor whose entries are all positive (see the module doc).
pub fn digamma_tensor<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let mut shift = x.clone().recip();
    for i in 1..SHIFT {
        shift = shift + x.clone().add_scalar(i as f64).recip();
    }
    let z = x.add_scalar(SHIFT as f64);
    let inv = z.clone().recip();
    let inv2 = inv.clone().powi_scalar(2);
    // 1/(12z²) − 1/(120z⁴) + 1/(252z⁶) − 1/(240z⁸), in Horner form.
    let series = inv2.clone()
        * (inv2.clone()
            * (inv2.clone() * (inv2.mul_scalar(-1.0 / 240.0).add_scalar(1.0 / 252.0))).add_scalar(-1.0 / 120.0))
        .add_scalar(1.0 / 12.0);
    z.log() - inv.mul_scalar(0.5) - series - shift
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (x, ln Γ(x)) from tables (Abramowitz & Stegun 6.1; ln Γ(½) = ½ ln π).
    const LN_GAMMA: [(f64, f64); 8] = [
        (0.1, 2.252_712_651_734_206),
        (0.5, 0.572_364_942_924_700_1),
        (1.0, 0.0),
        (1.5, -0.120_782_237_635_245_2),
        (2.0, 0.0),
        (3.7, 1.428_072_326_665_388_3),
        (10.0, 12.801_827_480_081_469), // ln 9!
        (100.0, 359.134_205_369_575_4),
    ];

    /// (x, ψ(x)): ψ(1) = −γ, ψ(½) = −γ − 2 ln 2, ψ(2) = 1 − γ, ψ(10) = H₉ − γ.
    const DIGAMMA: [(f64, f64); 5] = [
        (0.1, -10.423_754_940_411_076),
        (0.5, -1.963_510_026_021_423_5),
        (1.0, -0.577_215_664_901_532_9),
        (2.0, 0.422_784_335_098_467_1),
        (10.0, 2.251_752_589_066_721),
    ];

    #[test]
    fn ln_gamma_matches_tabulated_values() {
        for (x, expected) in LN_GAMMA {
            let got = ln_gamma(x);
            assert!((got - expected).abs() < 1e-9 * expected.abs().max(1.0), "ln Γ({x}) = {got}, not {expected}");
        }
        // The recurrence Γ(x + 1) = x Γ(x) holds across the shift boundary.
        for x in [0.3, 2.9, 5.5, 6.1] {
            assert!((ln_gamma(x + 1.0) - ln_gamma(x) - f64::ln(x)).abs() < 1e-10);
        }
    }

    #[test]
    fn digamma_matches_tabulated_values_and_the_derivative_of_ln_gamma() {
        for (x, expected) in DIGAMMA {
            let got = digamma(x);
            assert!((got - expected).abs() < 1e-9 * expected.abs().max(1.0), "ψ({x}) = {got}, not {expected}");
        }
        for x in [0.2, 1.3, 7.0, 40.0] {
            let h = 1e-5;
            let numeric = (ln_gamma(x + h) - ln_gamma(x - h)) / (2.0 * h);
            assert!((digamma(x) - numeric).abs() < 1e-6, "ψ({x})");
        }
    }

    #[test]
    fn tensor_versions_agree_with_the_scalar_ones() {
        let device = Device::flex();
        let xs: Vec<f32> = vec![0.05, 0.1, 0.5, 1.0, 1.5, 3.7, 10.0, 100.0, 1000.0];
        let t = Tensor::<1>::from_data(TensorData::new(xs.clone(), [xs.len()]), &device);
        let lg = ln_gamma_tensor(t.clone()).into_data().try_into_vec::<f32>().expect("f32");
        let dg = digamma_tensor(t).into_data().try_into_vec::<f32>().expect("f32");
        for (i, &x) in xs.iter().enumerate() {
            let (el, ed) = (ln_gamma(f64::from(x)), digamma(f64::from(x)));
            // f32 arithmetic: a few ulps of the largest intermediate term.
            let tol = |v: f64| 2e-5 * v.abs().max(1.0) + 1e-5 * f64::from(x).ln().abs() * f64::from(x);
            assert!((f64::from(lg[i]) - el).abs() < tol(el), "ln Γ({x}): {} vs {el}", lg[i]);
            assert!((f64::from(dg[i]) - ed).abs() < tol(ed), "ψ({x}): {} vs {ed}", dg[i]);
        }
    }
}
