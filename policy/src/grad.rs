//! Global gradient-norm clipping over all parameters of a module together.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::error::PolicyError;

/// The float parameters of a module with their ranks.
#[derive(Default)]
struct ParamRanks(Vec<(ParamId, usize)>);

impl ModuleVisitor for ParamRanks {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((param.id, D));
    }
}

/// Clips the gradients of all parameters together to a global L2 norm of at most `max_norm`, like
/// PyTorch's `clip_grad_norm_` (burn's own `GradientClipping::Norm` clips each tensor apart).
/// Returns the gradients and the norm before clipping.
pub fn clip_global_grad_norm<M: Module>(
    mut grads: GradientsParams,
    module: &M,
    max_norm: Option<f64>,
) -> Result<(GradientsParams, f64), PolicyError> {
    let mut params = ParamRanks::default();
    module.visit(&mut params);
    let mut sum_squares = 0.0f64;
    for &(id, rank) in &params.0 {
        let square = match rank {
            1 => grads.get::<1>(id).map(|g| g.powi_scalar(2).sum().into_scalar::<f32>()),
            2 => grads.get::<2>(id).map(|g| g.powi_scalar(2).sum().into_scalar::<f32>()),
            other => return Err(PolicyError::UnsupportedParamRank(other)),
        };
        sum_squares += f64::from(square.unwrap_or(0.0));
    }
    let norm = sum_squares.sqrt();
    if let Some(max_norm) = max_norm {
        let coef = max_norm / (norm + 1e-6);
        if coef < 1.0 {
            for &(id, rank) in &params.0 {
                match rank {
                    1 => {
                        if let Some(g) = grads.remove::<1>(id) {
                            grads.register(id, g.mul_scalar(coef));
                        }
                    }
                    2 => {
                        if let Some(g) = grads.remove::<2>(id) {
                            grads.register(id, g.mul_scalar(coef));
                        }
                    }
                    other => return Err(PolicyError::UnsupportedParamRank(other)),
                }
            }
        }
    }
    Ok((grads, norm))
}
