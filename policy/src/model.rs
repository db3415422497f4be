//! The shared actor–critic network. It has no training dependencies: actors load it for
//! inference only (see [`crate::inference`]).
//!
//! - Actor π_θ(a | o): the agent's local observation `[obs_dim]` → `action_count` logits. Every
//!   intersection uses the same actor (parameter sharing) and sees only its own observation
//!   (decentralised execution).
//! - Critic V(·): a separate MLP whose input is chosen by [`CriticInput`]: either the local
//!   observation, or `[o_i ‖ mean_j o_j]` with the mean over all agents of the same environment
//!   at the same step (centralised training; the mean keeps the input size independent of the
//!   number of agents, so one model serves any grid size), or `[o_i ‖ o_1 ‖ … ‖ o_N]` for a fixed
//!   N (joint).

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::nn::Linear;
use burn::prelude::*;

use crate::config::{CriticInput, ModelConfig};
use crate::error::PolicyError;
use crate::layout::{Layout, MOVEMENT_FEATURES, PHASE_FEATURES, VALID};
use crate::rng::Rng;

/// A multi-layer perceptron with tanh between layers and a linear output.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Builds layers `sizes[0] → sizes[1] → … → sizes[n]`, orthogonally initialised with
    /// `hidden_gain` for every layer but the last, which uses `output_gain`; biases start at 0.
    fn init(sizes: &[usize], hidden_gain: f64, output_gain: f64, device: &Device, rng: &mut Rng) -> Self {
        let count = sizes.len() - 1;
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, pair)| {
                let gain = if i + 1 == count { output_gain } else { hidden_gain };
                orthogonal_linear(pair[0], pair[1], gain, device, rng)
            })
            .collect();
        Self { layers }
    }

    /// `[batch, in] → [batch, out]`.
    fn forward(&self, input: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut x = input;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x); // [batch, width_i]
            if i != last {
                x = x.tanh();
            }
        }
        x
    }
}

impl Mlp {
    /// Layers `from..` over `input` (any rank: each layer acts on the last dimension), tanh
    /// between them and none after the last.
    fn forward_from<const D: usize>(&self, from: usize, input: Tensor<D>) -> Tensor<D> {
        let last = self.layers.len() - 1;
        let mut x = input;
        for (i, layer) in self.layers.iter().enumerate().skip(from) {
            x = layer.forward(x);
            if i != last {
                x = x.tanh();
            }
        }
        x
    }

    /// `tanh(layers[0](input))`: the movement embedding of a phase-competition network.
    fn embed<const D: usize>(&self, input: Tensor<D>) -> Tensor<D> {
        self.layers[0].forward(input).tanh()
    }
}

/// The actor and critic networks (no shared layers, as in CleanRL).
///
/// With [`Architecture::PhaseCompetition`] the same two [`Mlp`]s hold, first, a movement
/// embedding layer (`MOVEMENT_FEATURES → embedding`), then the actor's phase scorer
/// (`embedding + PHASE_FEATURES → hidden → 1`) and the critic's value head (`2·embedding` per
/// observation the critic input holds `→ hidden → 1`); see [`ActorCritic::logits`].
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// π_θ: local observation → action logits.
    pub actor: Mlp,
    /// V: critic input (see [`CriticInput`]) → scalar value.
    pub critic: Mlp,
    /// The padded layout a phase-competition network reads; none for an MLP (not saved: the
    /// model config that comes with every snapshot and checkpoint says it).
    #[module(skip)]
    pub layout: Option<Layout>,
}

/// A padded phase's logit: far below any real one, so it is never sampled (its probability is
/// exactly 0 in f32 and adds nothing to the entropy or a KL).
const PADDED_LOGIT: f32 = -1e9;
/// Scale of a phase's summed movement embeddings (up to some 40 movements of tanh values).
const PHASE_SUM_SCALE: f32 = 0.25;
/// Scale of the critic's summed movement embeddings.
const CRITIC_SUM_SCALE: f32 = 0.125;

impl ModelConfig {
    /// Builds a freshly initialised network on `device`, drawing the weights from `rng`.
    ///
    /// The config must have passed [`ModelConfig::validate`].
    pub fn init(&self, device: &Device, rng: &mut Rng) -> ActorCritic {
        if let Some(layout) = self.layout() {
            return self.init_phase_competition(layout, device, rng);
        }
        let mut actor_sizes = vec![self.obs_dim];
        actor_sizes.extend(&self.actor_hidden);
        actor_sizes.push(self.action_count);
        let mut critic_sizes = vec![self.critic_input_dim()];
        critic_sizes.extend(&self.critic_hidden);
        critic_sizes.push(1);
        let mut actor = Mlp::init(&actor_sizes, self.hidden_init_gain, self.actor_output_init_gain, device, rng);
        if let Some(bias) = self.last_action_bias()
            && let Some(output) = actor.layers.last_mut()
        {
            let mut values = vec![0.0f32; self.action_count];
            values[self.action_count - 1] = bias;
            output.bias =
                Some(Param::from_tensor(Tensor::<1>::from_data(TensorData::new(values, [self.action_count]), device)));
        }
        ActorCritic {
            actor,
            critic: Mlp::init(&critic_sizes, self.hidden_init_gain, self.critic_output_init_gain, device, rng),
            layout: None,
        }
    }

    /// The phase-competition network: each MLP is a movement embedding layer followed by its head.
    fn init_phase_competition(&self, layout: Layout, device: &Device, rng: &mut Rng) -> ActorCritic {
        let d = self.embedding;
        let gain = self.hidden_init_gain;
        let mut actor = Mlp::init(&[MOVEMENT_FEATURES, d], gain, gain, device, rng);
        let mut head_sizes = vec![d + PHASE_FEATURES];
        head_sizes.extend(&self.actor_hidden);
        head_sizes.push(1);
        actor.layers.extend(Mlp::init(&head_sizes, gain, self.actor_output_init_gain, device, rng).layers);
        let mut critic = Mlp::init(&[MOVEMENT_FEATURES, d], gain, gain, device, rng);
        let summaries = self.critic_input_dim() / self.obs_dim;
        let mut value_sizes = vec![summaries * 2 * d];
        value_sizes.extend(&self.critic_hidden);
        value_sizes.push(1);
        critic.layers.extend(Mlp::init(&value_sizes, gain, self.critic_output_init_gain, device, rng).layers);
        ActorCritic { actor, critic, layout: Some(layout) }
    }
}

impl ActorCritic {
    /// Action logits. `observations: [batch, obs_dim] → [batch, action_count]`.
    ///
    /// Phase competition: every movement m is embedded, `e_m = tanh(W f_m + b) · valid_m`; phase
    /// p's demand is `h_p = ¼ Σ_m serves[p, m] e_m`; its logit is the scorer's output on
    /// `[h_p ‖ phase features_p]`, or [`PADDED_LOGIT`] for a padded phase.
    pub fn logits(&self, observations: Tensor<2>) -> Tensor<2> {
        let Some(layout) = self.layout else { return self.actor.forward(observations) };
        let [b, _] = observations.dims();
        let (m, p) = (layout.movements, layout.phases);
        let embedded = self.movement_embeddings(&self.actor, &layout, observations.clone()); // [b, M, d]
        let phases = observations.narrow(1, layout.movement_len(), p * layout.phase_block()).reshape([
            b,
            p,
            layout.phase_block(),
        ]); // [b, P, F_p + M]
        let features = phases.clone().narrow(2, 0, PHASE_FEATURES); // [b, P, F_p]
        let serves = phases.narrow(2, PHASE_FEATURES, m); // [b, P, M]
        let demand = serves.matmul(embedded).mul_scalar(PHASE_SUM_SCALE); // [b, P, d]
        let scores = self.actor.forward_from(1, Tensor::cat(vec![demand, features.clone()], 2)); // [b, P, 1]
        let valid = features.narrow(2, VALID, 1); // [b, P, 1]
        let padded = valid.sub_scalar(1.0).mul_scalar(-PADDED_LOGIT); // 0 or −1e9
        (scores + padded).reshape([b, p])
    }

    /// State values. `critic_inputs: [batch, critic_input_dim] → [batch]`.
    ///
    /// Phase competition: each observation the critic input holds (the agent's own, and the
    /// agents' mean for the centralised critic) is summarised as the mean and the scaled sum of
    /// its valid movements' embeddings (the critic's own embedding layer), and the value head reads
    /// the summaries side by side.
    pub fn values(&self, critic_inputs: Tensor<2>) -> Tensor<1> {
        let Some(layout) = self.layout else {
            let values = self.critic.forward(critic_inputs); // [batch, 1]
            return values.squeeze_dim(1); // [batch]
        };
        let [b, width] = critic_inputs.dims();
        let obs_dim = layout.obs_dim();
        let summaries: Vec<Tensor<2>> = (0..width / obs_dim)
            .map(|k| {
                let observation = critic_inputs.clone().narrow(1, k * obs_dim, obs_dim);
                let valid = observation
                    .clone()
                    .narrow(1, 0, layout.movement_len())
                    .reshape([b, layout.movements, MOVEMENT_FEATURES])
                    .narrow(2, VALID, 1); // [b, M, 1]
                let count = valid.sum_dim(1).clamp_min(1.0); // [b, 1, 1]
                let sum = self.movement_embeddings(&self.critic, &layout, observation).sum_dim(1); // [b, 1, d]
                let [_, _, d] = sum.dims();
                let mean = sum.clone() / count;
                Tensor::cat(vec![mean, sum.mul_scalar(CRITIC_SUM_SCALE)], 2).reshape([b, 2 * d])
            })
            .collect();
        let values = self.critic.forward_from(1, Tensor::cat(summaries, 1)); // [batch, 1]
        values.squeeze_dim(1)
    }

    /// `tanh(W f_m + b) · valid_m` for every movement block of `observations` (`[b, obs_dim]` →
    /// `[b, M, d]`), with the embedding layer of `net`.
    fn movement_embeddings(&self, net: &Mlp, layout: &Layout, observations: Tensor<2>) -> Tensor<3> {
        let [b, _] = observations.dims();
        let movements =
            observations.narrow(1, 0, layout.movement_len()).reshape([b, layout.movements, MOVEMENT_FEATURES]);
        let valid = movements.clone().narrow(2, VALID, 1); // [b, M, 1]
        net.embed(movements) * valid
    }
}

/// Builds critic inputs for `groups` environments of `agents` agents each.
///
/// `observations` is `[groups, agents, obs_dim]` row-major; the result is
/// `[groups, agents, critic_input_dim]`. For [`CriticInput::Centralized`] each row is the agent's
/// observation followed by the mean over the agents of its group; for [`CriticInput::Joint`] it
/// is the agent's observation followed by all the group's observations in agent order.
pub fn critic_inputs(mode: CriticInput, observations: &[f32], agents: usize, obs_dim: usize) -> Vec<f32> {
    let group_len = agents * obs_dim;
    let per_row = match mode {
        CriticInput::Local => 1,
        CriticInput::Centralized => 2,
        CriticInput::Joint => 1 + agents,
    };
    let mut out = Vec::with_capacity(observations.len() * per_row);
    let mut context = Vec::new();
    for group in observations.chunks_exact(group_len.max(1)) {
        context.clear();
        critic_context(mode, group, agents, obs_dim, &mut context);
        for agent in group.chunks_exact(obs_dim) {
            out.extend_from_slice(agent);
            out.extend_from_slice(&context);
        }
    }
    out
}

/// What every agent's critic input in one group adds after the agent's own observation, appended
/// to `out`: nothing ([`CriticInput::Local`]), the mean of the group's observations
/// ([`CriticInput::Centralized`]) or all of them in agent order ([`CriticInput::Joint`]).
/// `group` is `[agents, obs_dim]`. [`critic_inputs`] is each agent's observation followed by it.
pub fn critic_context(mode: CriticInput, group: &[f32], agents: usize, obs_dim: usize, out: &mut Vec<f32>) {
    match mode {
        CriticInput::Local => {}
        CriticInput::Joint => out.extend_from_slice(group),
        CriticInput::Centralized => {
            let start = out.len();
            out.resize(start + obs_dim, 0.0);
            let mean = &mut out[start..];
            for agent in group.chunks_exact(obs_dim) {
                for (m, &o) in mean.iter_mut().zip(agent) {
                    *m += o;
                }
            }
            let inv = 1.0 / agents as f32;
            mean.iter_mut().for_each(|m| *m *= inv);
        }
    }
}

/// Every float parameter's values, in the module's visiting order (stable for a given config).
pub fn parameter_values<M: Module>(module: &M) -> Vec<Vec<f32>> {
    struct Collect(Vec<Vec<f32>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // Parameters are f32 on the flex backend, so the conversion cannot fail.
            let values = param.val().into_data().try_into_vec::<f32>().expect("parameters are f32");
            self.0.push(values);
        }
    }
    let mut collect = Collect(Vec::new());
    module.visit(&mut collect);
    collect.0
}

/// `module` with every float parameter's values replaced by `values` (in the visiting order of
/// [`parameter_values`]), ids and shapes kept. Errors if the count or a length differs.
pub fn with_parameter_values<M: Module>(module: M, values: Vec<Vec<f32>>) -> Result<M, PolicyError> {
    struct Replace {
        values: std::vec::IntoIter<Vec<f32>>,
        seen: usize,
        error: Option<String>,
    }
    impl ModuleMapper for Replace {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let index = self.seen;
            self.seen += 1;
            let Some(values) = self.values.next() else {
                self.error.get_or_insert(format!("no values for parameter {index}"));
                return param;
            };
            param.map(|tensor| {
                let shape = tensor.shape();
                if shape.num_elements() != values.len() {
                    self.error.get_or_insert(format!(
                        "parameter {index} has {} values, {} given",
                        shape.num_elements(),
                        values.len()
                    ));
                    return tensor;
                }
                Tensor::from_data(TensorData::new(values, shape), &tensor.device())
            })
        }
    }
    let expected = values.len();
    let mut replace = Replace { values: values.into_iter(), seen: 0, error: None };
    let module = module.map(&mut replace);
    if replace.seen != expected {
        replace.error.get_or_insert(format!("the module has {} parameters, {expected} given", replace.seen));
    }
    match replace.error {
        Some(message) => Err(PolicyError::Tensor(message)),
        None => Ok(module),
    }
}

/// The weight-space blend `base + weight · (tuned − base)` of two networks of the same shape,
/// parameter by parameter (`weight` 1: `tuned`; 0: `base`). Fine-tuned weights blended back
/// toward the weights they started from keep much of the fine-tuning's gain on the traffic it
/// trained on and lose less on traffic it never saw (the WiSE-FT recipe of Wortsman et al.,
/// "Robust fine-tuning of zero-shot models", CVPR 2022); `launcher pipeline` uses it as
/// `dr_marl.blend`.
pub fn blend(base: &ActorCritic, tuned: &ActorCritic, weight: f32) -> Result<ActorCritic, PolicyError> {
    let (a, b) = (parameter_values(base), parameter_values(tuned));
    if a.len() != b.len() || a.iter().zip(&b).any(|(x, y)| x.len() != y.len()) {
        return Err(PolicyError::Tensor("the two networks to blend do not have the same shapes".into()));
    }
    let blended =
        a.iter().zip(&b).map(|(x, y)| x.iter().zip(y).map(|(&x, &y)| x + weight * (y - x)).collect()).collect();
    with_parameter_values(tuned.clone(), blended)
}

/// The parameter-by-parameter mean of networks of the same shape (tail averaging: the mean of
/// the last checkpoints of one training run, which started from the same weights, sits where
/// the run's last updates wandered around rather than where the last one happened to stop; the
/// stochastic weight averaging of Izmailov et al., "Averaging weights leads to wider optima and
/// better generalization", UAI 2018). `launcher pipeline` uses it as `dr_marl.average_last`.
pub fn average(networks: &[ActorCritic]) -> Result<ActorCritic, PolicyError> {
    let Some((first, rest)) = networks.split_first() else {
        return Err(PolicyError::Tensor("no network to average".into()));
    };
    let mut sums: Vec<Vec<f64>> =
        parameter_values(first).into_iter().map(|p| p.into_iter().map(f64::from).collect()).collect();
    for network in rest {
        let values = parameter_values(network);
        if values.len() != sums.len() || values.iter().zip(&sums).any(|(x, y)| x.len() != y.len()) {
            return Err(PolicyError::Tensor("the networks to average do not have the same shapes".into()));
        }
        for (sum, value) in sums.iter_mut().zip(values) {
            sum.iter_mut().zip(value).for_each(|(s, v)| *s += f64::from(v));
        }
    }
    let n = networks.len() as f64;
    let mean = sums.into_iter().map(|p| p.into_iter().map(|s| (s / n) as f32).collect()).collect();
    with_parameter_values(first.clone(), mean)
}

/// FNV-1a over the bits of every parameter, to tell runs apart or prove them identical.
pub fn parameter_fingerprint<M: Module>(module: &M) -> u64 {
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for tensor in parameter_values(module) {
        for value in tensor {
            for byte in value.to_bits().to_le_bytes() {
                hash ^= u64::from(byte);
                hash = hash.wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    hash
}

/// A linear layer `d_in → d_out` whose weight is a (semi-)orthogonal matrix times `gain` and whose
/// bias is zero, like `torch.nn.init.orthogonal_` with CleanRL's `layer_init`.
fn orthogonal_linear(d_in: usize, d_out: usize, gain: f64, device: &Device, rng: &mut Rng) -> Linear {
    let weight = orthogonal(d_in, d_out, gain, rng); // [d_in, d_out], burn's layout
    let weight = Tensor::<2>::from_data(TensorData::new(weight, [d_in, d_out]), device);
    let bias = Tensor::<1>::zeros([d_out], device);
    Linear { weight: Param::from_tensor(weight), bias: Some(Param::from_tensor(bias)) }
}

/// A `rows × cols` row-major matrix with orthonormal columns (if rows ≥ cols) or rows (otherwise),
/// scaled by `gain`: Gram–Schmidt on a standard normal matrix, which is QR with a positive R
/// diagonal, the sign convention of `orthogonal_`.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut Rng) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // `basis[k]` is the k-th orthonormal vector of length `tall`.
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(short);
    while basis.len() < short {
        let mut v: Vec<f64> = (0..tall).map(|_| rng.normal()).collect();
        // Modified Gram–Schmidt, twice for numerical orthogonality.
        for _ in 0..2 {
            for b in &basis {
                let dot: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(b).for_each(|(x, y)| *x -= dot * y);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        // A draw that is (numerically) in the span of the previous ones is redrawn.
        if norm > 1e-6 {
            basis.push(v.into_iter().map(|x| x / norm).collect());
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let value = if rows >= cols { basis[c][r] } else { basis[r][c] };
            out[r * cols + c] = (gain * value) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gram(m: &[f32], rows: usize, cols: usize) -> Vec<f64> {
        // Gram matrix of the shorter side: columns if tall, rows if wide.
        let short = rows.min(cols);
        let mut g = vec![0.0; short * short];
        for i in 0..short {
            for j in 0..short {
                g[i * short + j] = if rows >= cols {
                    (0..rows).map(|r| f64::from(m[r * cols + i]) * f64::from(m[r * cols + j])).sum()
                } else {
                    (0..cols).map(|c| f64::from(m[i * cols + c]) * f64::from(m[j * cols + c])).sum()
                };
            }
        }
        g
    }

    #[test]
    fn orthogonal_matrices_are_orthonormal_on_the_short_side() {
        let mut rng = Rng::seed_from_u64(5);
        for (rows, cols) in [(79, 64), (64, 64), (64, 8), (4, 64)] {
            let m = orthogonal(rows, cols, 1.0, &mut rng);
            let g = gram(&m, rows, cols);
            let short = rows.min(cols);
            for i in 0..short {
                for j in 0..short {
                    let expected = if i == j { 1.0 } else { 0.0 };
                    assert!((g[i * short + j] - expected).abs() < 1e-5, "{rows}x{cols} [{i},{j}]");
                }
            }
        }
    }

    #[test]
    fn an_average_is_the_mean_of_its_networks_parameter_by_parameter() {
        let config = ModelConfig::default();
        let device = Device::flex();
        let nets: Vec<ActorCritic> = (1..=3).map(|s| config.init(&device, &mut Rng::seed_from_u64(s))).collect();
        let values: Vec<Vec<f32>> = nets.iter().map(|n| parameter_values(n).concat()).collect();
        let mean = parameter_values(&average(&nets).expect("same shapes")).concat();
        assert_eq!(mean.len(), values[0].len());
        for (i, m) in mean.iter().enumerate() {
            let expected = (values[0][i] as f64 + values[1][i] as f64 + values[2][i] as f64) / 3.0;
            assert!((*m as f64 - expected).abs() <= 1e-7, "parameter value {i}: {m} against {expected}");
        }
        // One network averages to itself; none, or another shape, is refused.
        assert!(parameter_values(&average(&nets[..1]).expect("one")) == parameter_values(&nets[0]));
        assert!(average(&[]).is_err());
        let wide =
            ModelConfig { actor_hidden: vec![32], ..ModelConfig::default() }.init(&device, &mut Rng::seed_from_u64(4));
        assert!(average(&[nets[0].clone(), wide]).is_err());
    }

    #[test]
    fn a_blend_is_the_weighted_mean_of_two_networks_parameter_by_parameter() {
        let config = ModelConfig::default();
        let device = Device::flex();
        let a = config.init(&device, &mut Rng::seed_from_u64(1));
        let b = config.init(&device, &mut Rng::seed_from_u64(2));
        let (va, vb) = (parameter_values(&a), parameter_values(&b));
        let half = parameter_values(&blend(&a, &b, 0.5).expect("same shapes"));
        for ((x, y), z) in va.iter().flatten().zip(vb.iter().flatten()).zip(half.iter().flatten()) {
            assert_eq!(*z, x + 0.5 * (y - x));
        }
        // Weight 1 is the tuned network up to rounding, weight 0 the base exactly.
        let one = parameter_values(&blend(&a, &b, 1.0).expect("same shapes"));
        let off = one.iter().flatten().zip(vb.iter().flatten()).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(off <= 1e-7, "weight 1 is off the tuned network by {off}");
        assert!(parameter_values(&blend(&a, &b, 0.0).expect("same shapes")) == va, "weight 0 is not the base");
        // A network of another shape is refused, and so is a wrong number of values.
        let wide =
            ModelConfig { actor_hidden: vec![32], ..ModelConfig::default() }.init(&device, &mut Rng::seed_from_u64(3));
        assert!(blend(&a, &wide, 0.5).is_err());
        assert!(with_parameter_values(a.clone(), va[..va.len() - 1].to_vec()).is_err());
        let mut short = va.clone();
        short[0].pop();
        assert!(with_parameter_values(a, short).is_err());
    }

    #[test]
    fn centralized_critic_input_appends_the_group_mean() {
        // Two groups of two agents with 2-dim observations.
        let obs = [1.0, 2.0, 3.0, 4.0, /* group 2 */ 0.0, 0.0, 2.0, 2.0];
        let x = critic_inputs(CriticInput::Centralized, &obs, 2, 2);
        assert_eq!(x, vec![1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 2.0, 3.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 1.0, 1.0]);
        assert_eq!(critic_inputs(CriticInput::Local, &obs, 2, 2), obs.to_vec());
        let joint = critic_inputs(CriticInput::Joint, &obs, 2, 2);
        assert_eq!(&joint[..6], &[1.0, 2.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(&joint[6..12], &[3.0, 4.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(joint.len(), 4 * 6);
    }

    /// One light's observation in `layout`: `movements` random movement blocks, and `serves` (one
    /// row per phase) with the phase features `[1, current, time, 0]`.
    fn light(layout: Layout, features: &[[f32; MOVEMENT_FEATURES]], serves: &[Vec<bool>], current: usize) -> Vec<f32> {
        let mut o = vec![0.0f32; layout.obs_dim()];
        for (m, f) in features.iter().enumerate() {
            o[layout.movement(m)..layout.movement(m) + MOVEMENT_FEATURES].copy_from_slice(f);
        }
        for (p, row) in serves.iter().enumerate() {
            let at = layout.phase(p);
            o[at] = 1.0;
            o[at + 1] = f32::from(u8::from(p == current));
            o[at + 2] = if p == current { 0.5 } else { 0.0 };
            for (m, &s) in row.iter().enumerate() {
                o[at + PHASE_FEATURES + m] = f32::from(u8::from(s));
            }
        }
        o
    }

    fn random_movements(count: usize, rng: &mut Rng) -> Vec<[f32; MOVEMENT_FEATURES]> {
        (0..count)
            .map(|_| {
                let mut f = [0.0f32; MOVEMENT_FEATURES];
                f[0] = 1.0;
                f.iter_mut().skip(1).for_each(|x| *x = rng.normal().abs() as f32);
                f
            })
            .collect()
    }

    fn outputs(model: &ActorCritic, config: &ModelConfig, rows: Vec<f32>, agents: usize) -> (Vec<f32>, Vec<f32>) {
        let device = Device::flex();
        let n = rows.len() / config.obs_dim;
        let critic_in = critic_inputs(config.critic, &rows, agents, config.obs_dim);
        let obs = Tensor::<2>::from_data(TensorData::new(rows, [n, config.obs_dim]), &device);
        let critic_in = Tensor::<2>::from_data(TensorData::new(critic_in, [n, config.critic_input_dim()]), &device);
        let read = |t: TensorData| t.try_into_vec::<f32>().expect("f32");
        let log_probs = burn::tensor::activation::log_softmax(model.logits(obs), 1);
        (read(log_probs.into_data()), read(model.values(critic_in).into_data()))
    }

    #[test]
    fn phase_competition_never_picks_a_padded_phase_and_ignores_padding() {
        let device = Device::flex();
        let mut rng = Rng::seed_from_u64(9);
        let small = ModelConfig { critic: CriticInput::Local, ..ModelConfig::phase_competition(5, 4) };
        small.validate().expect("valid");
        let model = small.init(&device, &mut rng);
        // A T-junction: 4 movements, 3 phases.
        let features = random_movements(4, &mut rng);
        let serves =
            vec![vec![true, true, false, false], vec![false, false, true, false], vec![false, true, false, true]];
        let obs = light(model.layout.expect("layout"), &features, &serves, 1);
        let (log_probs, values) = outputs(&model, &small, obs, 1);
        assert_eq!(log_probs.len(), 4);
        assert_eq!(log_probs[3].exp(), 0.0, "the padded phase has probability {}", log_probs[3].exp());
        let total: f32 = log_probs[..3].iter().map(|lp| lp.exp()).sum();
        assert!((total - 1.0).abs() < 1e-5, "the three phases sum to {total}");

        // The same weights laid out for bigger lights give the same policy and value: no
        // parameter depends on the padded counts.
        let big_layout = Layout { movements: 9, phases: 7 };
        let big = ModelConfig { obs_dim: big_layout.obs_dim(), action_count: 7, movements: 9, ..small.clone() };
        big.validate().expect("valid");
        let relaid = ActorCritic { layout: Some(big_layout), ..model.clone() };
        let (big_log_probs, big_values) = outputs(&relaid, &big, light(big_layout, &features, &serves, 1), 1);
        for p in 0..3 {
            assert!(
                (big_log_probs[p] - log_probs[p]).abs() < 1e-5,
                "phase {p}: {} vs {}",
                big_log_probs[p],
                log_probs[p]
            );
        }
        assert!(big_log_probs[3..].iter().all(|lp| lp.exp() == 0.0));
        assert!((big_values[0] - values[0]).abs() < 1e-5, "value {} vs {}", big_values[0], values[0]);

        // Listing the movements in another order (with the serve flags) changes nothing.
        let order = [2, 0, 3, 1];
        let shuffled: Vec<_> = order.iter().map(|&m| features[m]).collect();
        let shuffled_serves: Vec<Vec<bool>> =
            serves.iter().map(|row| order.iter().map(|&m| row[m]).collect()).collect();
        let (lp2, v2) =
            outputs(&model, &small, light(model.layout.expect("layout"), &shuffled, &shuffled_serves, 1), 1);
        for p in 0..3 {
            assert!((lp2[p] - log_probs[p]).abs() < 1e-5, "phase {p} after reordering: {} vs {}", lp2[p], log_probs[p]);
        }
        assert!((v2[0] - values[0]).abs() < 1e-5);
    }

    #[test]
    fn phase_competition_batches_lights_of_different_shapes_with_a_centralized_critic() {
        let device = Device::flex();
        let mut rng = Rng::seed_from_u64(4);
        let config = ModelConfig::phase_competition(6, 5);
        config.validate().expect("valid");
        let model = config.init(&device, &mut rng);
        let layout = model.layout.expect("layout");
        let t = light(
            layout,
            &random_movements(4, &mut rng),
            &[vec![true, false, true, false], vec![false, true, false, true], vec![true, true, false, false]],
            0,
        );
        let five = light(
            layout,
            &random_movements(6, &mut rng),
            &(0..5).map(|p| (0..6).map(|m| m % 5 == p).collect()).collect::<Vec<_>>(),
            2,
        );
        let (log_probs, values) = outputs(&model, &config, [t, five].concat(), 2);
        assert_eq!(values.len(), 2);
        assert!(values.iter().all(|v| v.is_finite()));
        assert!(log_probs[3..5].iter().all(|lp| lp.exp() == 0.0), "the T-junction's padded phases");
        assert!(log_probs[5..].iter().all(|lp| lp.exp() > 0.0), "the five-arm junction's phases");
        // Refused: a layout that does not match obs_dim, and the joint critic.
        assert!(ModelConfig { obs_dim: 10, ..config.clone() }.validate().is_err());
        assert!(ModelConfig { critic: CriticInput::Joint, ..config }.validate().is_err());
    }

    #[test]
    fn network_shapes_follow_the_config() {
        let device = Device::flex();
        let config = ModelConfig::default();
        let model = config.init(&device, &mut Rng::seed_from_u64(1));
        let obs = Tensor::<2>::zeros([9, config.obs_dim], &device);
        assert_eq!(model.logits(obs).dims(), [9, config.action_count]);
        let critic_in = Tensor::<2>::zeros([9, config.critic_input_dim()], &device);
        assert_eq!(model.values(critic_in).dims(), [9]);
    }
}
