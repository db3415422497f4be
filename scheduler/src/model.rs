//! The estimator's network π_ψ(w | s): the normalised window context → Dirichlet
//! concentrations over the K = 8 groups. No training code (see [`crate::estimator`]).
//!
//! ```text
//! s (18: speed, density per intersection)
//!   → x = [speed / speed_scale_mps, density / density_scale_veh_per_km] per intersection
//!   → Linear 18→64, tanh → Linear 64→64, tanh → Linear 64→8 (the head h)
//!   → α = softplus(h) + alpha_min                          (every α_k > alpha_min > 0)
//!   → with alpha_max: α ← alpha_max − softplus(alpha_max − α)   (a soft cap, α_k < alpha_max)
//! π_ψ(· | s) = Dirichlet(α)
//! ```
//!
//! Hidden layers are orthogonally initialised (gain √2, as the learner's); the head has a small
//! gain and the bias softplus⁻¹(alpha_init − alpha_min), so at initialisation α ≈ alpha_init for
//! every context (Dirichlet(1, …, 1), uniform on the simplex, by default).

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::softplus;
use policy::model::orthogonal;
use policy::rng::Rng;

use crate::config::EstimatorConfig;

/// The MLP with the concentration head.
#[derive(Module, Debug)]
pub struct EstimatorNet {
    layers: Vec<Linear>,
}

impl EstimatorNet {
    /// A freshly initialised network; `config` must have passed [`EstimatorConfig::validate`].
    pub fn init(config: &EstimatorConfig, device: &Device, rng: &mut Rng) -> Self {
        let mut sizes = vec![config.context_dim];
        sizes.extend(&config.hidden);
        sizes.push(config.groups);
        let count = sizes.len() - 1;
        let head_bias = inverse_softplus(config.alpha_init - config.alpha_min);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, pair)| {
                let last = i + 1 == count;
                let gain = if last { config.output_init_gain } else { config.hidden_init_gain };
                let weight = orthogonal(pair[0], pair[1], gain, rng); // [d_in, d_out], burn's layout
                let weight = Tensor::<2>::from_data(TensorData::new(weight, [pair[0], pair[1]]), device);
                let bias = if last {
                    Tensor::<1>::full([pair[1]], head_bias, device)
                } else {
                    Tensor::<1>::zeros([pair[1]], device)
                };
                Linear { weight: Param::from_tensor(weight), bias: Some(Param::from_tensor(bias)) }
            })
            .collect();
        Self { layers }
    }

    /// Concentrations α. `inputs: [batch, context_dim]` (already normalised, see
    /// [`normalise_contexts`]) → `[batch, groups]`, every entry > `alpha_min` (up to
    /// e^−(alpha_max − alpha_min) below it with a cap) and, with `alpha_max`, below it:
    /// α = alpha_max − softplus(alpha_max − α_raw), which is α_raw to within
    /// e^−(alpha_max − α_raw) well below the cap and tends to the cap above.
    pub fn concentrations(&self, inputs: Tensor<2>, alpha_min: f64, alpha_max: Option<f64>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut x = inputs;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x); // [batch, width_i]
            if i != last {
                x = x.tanh();
            }
        }
        let alpha = softplus(x, 1.0).add_scalar(alpha_min); // [batch, groups]
        match alpha_max {
            None => alpha,
            Some(max) => softplus(alpha.neg().add_scalar(max), 1.0).neg().add_scalar(max), // [batch, groups]
        }
    }
}

/// softplus⁻¹(y) = ln(eʸ − 1) for y > 0.
fn inverse_softplus(y: f64) -> f64 {
    if y > 30.0 { y } else { y.exp_m1().ln() }
}

/// The network's inputs for raw contexts (m/s and veh/km/lane, interleaved per intersection),
/// row-major `[rows, context_dim]`.
pub fn normalise_contexts(config: &EstimatorConfig, contexts: &[f32]) -> Vec<f32> {
    let (speed, density) = (config.speed_scale_mps as f32, config.density_scale_veh_per_km as f32);
    contexts.iter().enumerate().map(|(i, &v)| if i % 2 == 0 { v / speed } else { v / density }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_untrained_network_is_close_to_alpha_init_everywhere() {
        let config = EstimatorConfig::default();
        let device = Device::flex();
        let net = EstimatorNet::init(&config, &device, &mut Rng::seed_from_u64(2));
        let mut rng = Rng::seed_from_u64(3);
        let raw: Vec<f32> =
            (0..5 * 18).map(|i| if i % 2 == 0 { 14.0 } else { 130.0 } * rng.next_f64() as f32).collect();
        let x = Tensor::<2>::from_data(TensorData::new(normalise_contexts(&config, &raw), [5, 18]), &device);
        let alpha =
            net.concentrations(x.clone(), config.alpha_min, None).into_data().try_into_vec::<f32>().expect("f32");
        assert_eq!(alpha.len(), 5 * 8);
        for a in alpha {
            assert!((f64::from(a) - config.alpha_init).abs() < 0.05, "α = {a}");
        }
        assert!((inverse_softplus(0.9).exp().ln_1p() - 0.9).abs() < 1e-12);
        // A cap far above leaves the start unchanged.
        let capped =
            net.concentrations(x, config.alpha_min, Some(20.0)).into_data().try_into_vec::<f32>().expect("f32");
        for a in capped {
            assert!((f64::from(a) - config.alpha_init).abs() < 0.05, "α = {a}");
        }
    }

    #[test]
    fn the_cap_bounds_large_concentrations_and_keeps_small_ones() {
        let config = EstimatorConfig::default();
        let device = Device::flex();
        let mut net = EstimatorNet::init(&config, &device, &mut Rng::seed_from_u64(2));
        // Push the head's bias so that the raw α of group 0 is huge and that of group 1 tiny.
        let last = net.layers.len() - 1;
        let bias = net.layers[last].bias.take().expect("the head has a bias");
        let mut b = bias.val().into_data().try_into_vec::<f32>().expect("f32");
        b[0] = 50.0;
        b[1] = -50.0;
        net.layers[last].bias =
            Some(burn::module::Param::from_tensor(Tensor::<1>::from_data(TensorData::new(b, [8]), &device)));
        let x = Tensor::<2>::zeros([1, 18], &device);
        let raw = net.concentrations(x.clone(), config.alpha_min, None).into_data().try_into_vec::<f32>().expect("f32");
        let capped =
            net.concentrations(x, config.alpha_min, Some(20.0)).into_data().try_into_vec::<f32>().expect("f32");
        assert!(raw[0] > 40.0, "{raw:?}");
        assert!(capped[0] <= 20.0 && capped[0] > 19.9, "{capped:?}");
        assert!((capped[1] - raw[1]).abs() < 1e-4 && capped[1] > 0.0, "{raw:?} {capped:?}");
    }
}
