//! The estimator's network π_ψ(w | s): the normalised window context → Dirichlet
//! concentrations over the K = 8 groups. No training code (see [`crate::estimator`]).
//!
//! ```text
//! s (18: speed, density per intersection)
//!   → x = [speed / speed_scale_mps, density / density_scale_veh_per_km] per intersection
//!   → Linear 18→64, tanh → Linear 64→64, tanh → Linear 64→8 (the head h)
//!   → α = softplus(h) + alpha_min                          (every α_k > alpha_min > 0)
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
    /// [`normalise_contexts`]) → `[batch, groups]`, every entry > `alpha_min`.
    pub fn concentrations(&self, inputs: Tensor<2>, alpha_min: f64) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut x = inputs;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x); // [batch, width_i]
            if i != last {
                x = x.tanh();
            }
        }
        softplus(x, 1.0).add_scalar(alpha_min) // [batch, groups]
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
        let alpha = net.concentrations(x, config.alpha_min).into_data().try_into_vec::<f32>().expect("f32");
        assert_eq!(alpha.len(), 5 * 8);
        for a in alpha {
            assert!((f64::from(a) - config.alpha_init).abs() < 0.05, "α = {a}");
        }
        assert!((inverse_softplus(0.9).exp().ln_1p() - 0.9).abs() < 1e-12);
    }
}
