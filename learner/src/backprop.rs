//! PPO's minibatch loss and its gradient, written out by hand for the actor–critic's tanh MLPs
//! and computed over blocks of rows on several threads (`ppo.gradients = "manual"`, the default).
//!
//! burn's autodiff (`ppo.gradients = "autodiff"`, kept as the reference) records some sixty
//! tensor operations per minibatch and runs them on one core; a second thread in the same process
//! gained 15 %. The network is small and fixed (linear layers, tanh between them, see
//! `policy::model::Mlp`), so its backward pass is short enough to write down:
//!
//! 1. forward both MLPs over the rows, keeping every layer's activations;
//! 2. per row, the derivative of the loss with respect to the logits and the value, from the
//!    closed forms of each term (below);
//! 3. backward through each MLP: `dW = aᵀ δ`, `db = Σ δ`, `δ_prev = (δ Wᵀ) ⊙ (1 − a²)`.
//!
//! The matrix products are `gemm`'s (the kernels burn's flex backend uses), single-threaded;
//! the threads (a [`BlockPool`] that lives with the learner) split the rows. Rows are cut into
//! fixed blocks of [`BLOCK_ROWS`]; every block's gradient is its own sum and the blocks are added
//! in block order, so the result is the same to the bit for any thread count (a resume on a
//! machine with other cores continues exactly). A minibatch names its rows of the update's
//! [`Features`]; each block copies its own rows' observations and builds their critic inputs
//! on its thread (gathered serially, those copies were a tenth of a one-thread update).
//!
//! The loss is the one `ppo.rs` builds with burn, term for term (`b` rows, `m` = could act,
//! `g` = could act and chosen by the policy, `w` = cloning weight, counts floored at 1):
//!
//! - surrogate `Σ g·max(−Â·ρ, −Â·clip(ρ, 1 ± ε)) / Σ g`, `ρ = exp(log π(a) − log π_b(a))`:
//!   `∂/∂ log π(a) = ρ·(−Â)·g / Σ g` where the unclipped term is the larger, else 0;
//! - value `vf · 0.5 · Σ max((V − R)², (V_b + clip(V − V_b, ±ε) − R)²) / b`: `∂/∂V = vf·(V − R)/b`
//!   where the unclipped term is the larger, else 0;
//! - entropy `−ent · Σ m·H / Σ m`, `H = −Σ p log p`: `∂H/∂z_j = −p_j (log p_j + H)`;
//! - cloning `Σ w·(−log π(a_e)) / #labelled`;
//! - anchor `κ · Σ m·KL(q ‖ p) / Σ m`: `∂/∂z_j = κ·m·(p_j − q_j) / Σ m`;
//! - and `∂ log π(a)/∂z_j = 1[j = a] − p_j` for the log-softmax.
//!
//! `learner/tests/backprop.rs` checks gradients and loss terms against burn's autodiff on random
//! networks and minibatches, for every critic input and both value losses, with and without the
//! anchor and the cloning term.

use std::sync::Arc;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::error::LearnerError;
use policy::config::ModelConfig;
use policy::model::{ActorCritic, parameter_values};

/// Rows per block: the unit of work of a thread and of the fixed summation order.
pub const BLOCK_ROWS: usize = 256;

/// One linear layer: `weight` is `[d_in, d_out]` row-major (burn's layout), `bias` `[d_out]`.
#[derive(Debug, Clone)]
pub struct Dense {
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    /// `[d_in, d_out]`.
    pub weight: Vec<f32>,
    /// `[d_out]`.
    pub bias: Vec<f32>,
}

/// An MLP with tanh after every layer but the last.
#[derive(Debug, Clone)]
pub struct Net {
    /// The layers, input first.
    pub layers: Vec<Dense>,
}

/// The actor's and the critic's weights, read out of a burn model.
#[derive(Debug, Clone)]
pub struct Weights {
    /// Observation → logits.
    pub actor: Net,
    /// Critic input → value.
    pub critic: Net,
}

impl Weights {
    /// Reads `model`'s parameters in its visiting order (actor layers, then critic layers; each
    /// weight, then bias), with the shapes `config` gives.
    pub fn of(model: &ActorCritic, config: &ModelConfig) -> Result<Self, LearnerError> {
        let mut actor_sizes = vec![config.obs_dim];
        actor_sizes.extend(&config.actor_hidden);
        actor_sizes.push(config.action_count);
        let mut critic_sizes = vec![config.critic_input_dim()];
        critic_sizes.extend(&config.critic_hidden);
        critic_sizes.push(1);
        let mut values = parameter_values(model).into_iter();
        let mut net = |sizes: &[usize]| -> Result<Net, LearnerError> {
            let layers = sizes
                .windows(2)
                .map(|pair| {
                    let (d_in, d_out) = (pair[0], pair[1]);
                    let weight = values.next().filter(|w| w.len() == d_in * d_out);
                    let bias = values.next().filter(|b| b.len() == d_out);
                    match (weight, bias) {
                        (Some(weight), Some(bias)) => Ok(Dense { d_in, d_out, weight, bias }),
                        _ => Err(LearnerError::Tensor(format!(
                            "the model's parameters do not match a {d_in}→{d_out} layer with a bias"
                        ))),
                    }
                })
                .collect::<Result<_, _>>()?;
            Ok(Net { layers })
        };
        let actor = net(&actor_sizes)?;
        let critic = net(&critic_sizes)?;
        if values.next().is_some() {
            return Err(LearnerError::Tensor("the model has more parameters than its config describes".into()));
        }
        Ok(Self { actor, critic })
    }
}

/// A gradient with the shapes of [`Weights`]: per layer, `(dW, db)`, actor first.
#[derive(Debug, Clone)]
pub struct Gradient {
    /// Per actor layer.
    pub actor: Vec<(Vec<f32>, Vec<f32>)>,
    /// Per critic layer.
    pub critic: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Gradient {
    fn zeros(weights: &Weights) -> Self {
        let zeros = |net: &Net| net.layers.iter().map(|l| (vec![0.0; l.weight.len()], vec![0.0; l.d_out])).collect();
        Self { actor: zeros(&weights.actor), critic: zeros(&weights.critic) }
    }

    fn add(&mut self, other: &Gradient) {
        for (mine, theirs) in
            self.actor.iter_mut().chain(self.critic.iter_mut()).zip(other.actor.iter().chain(&other.critic))
        {
            mine.0.iter_mut().zip(&theirs.0).for_each(|(a, b)| *a += b);
            mine.1.iter_mut().zip(&theirs.1).for_each(|(a, b)| *a += b);
        }
    }

    /// The gradient as burn's container, keyed by `model`'s parameter ids (same visiting order as
    /// [`Weights::of`]), on `device`.
    pub fn into_params(self, model: &ActorCritic, device: &Device) -> Result<GradientsParams, LearnerError> {
        #[derive(Default)]
        struct Ids(Vec<ParamId>);
        impl ModuleVisitor for Ids {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.push(param.id);
            }
        }
        let mut ids = Ids::default();
        model.visit(&mut ids);
        let layers: Vec<_> = self.actor.into_iter().chain(self.critic).collect();
        if ids.0.len() != 2 * layers.len() {
            return Err(LearnerError::Tensor("the gradient does not match the model's parameters".into()));
        }
        let mut params = GradientsParams::new();
        for ((dw, db), pair) in layers.into_iter().zip(ids.0.chunks_exact(2)) {
            let d_out = db.len();
            let d_in = dw.len() / d_out;
            params.register(pair[0], Tensor::<2>::from_data(TensorData::new(dw, [d_in, d_out]), device));
            params.register(pair[1], Tensor::<1>::from_data(TensorData::new(db, [d_out]), device));
        }
        Ok(params)
    }
}

/// The observations of every sample of one update, and what their critic inputs add to them;
/// the minibatches name their rows of it.
///
/// A critic input is the agent's observation followed by its step's context (nothing, the mean
/// of the step's observations, or all of them: `policy::model::critic_context`). The contexts
/// are kept once per step rather than once per agent, so the critic inputs, two to ten times the
/// observations' size, are never written out for the whole update: each block builds its own
/// rows'.
#[derive(Debug, Clone, Default)]
pub struct Features {
    /// Observation width.
    pub obs_dim: usize,
    /// Context width (critic input width − `obs_dim`).
    pub context_dim: usize,
    /// `[samples, obs_dim]`.
    pub observations: Vec<f32>,
    /// `[steps, context_dim]`.
    pub contexts: Vec<f32>,
    /// Per sample, its step's row of `contexts`.
    pub context_of: Vec<u32>,
}

impl Features {
    /// The observations of `rows`, in that order (`[rows, obs_dim]`).
    pub fn gather_observations(&self, rows: &[usize]) -> Vec<f32> {
        let d = self.obs_dim;
        let mut out = Vec::with_capacity(rows.len() * d);
        for &i in rows {
            out.extend_from_slice(&self.observations[i * d..(i + 1) * d]);
        }
        out
    }

    /// The critic inputs of `rows`, in that order (`[rows, obs_dim + context_dim]`).
    pub fn gather_critic_inputs(&self, rows: &[usize]) -> Vec<f32> {
        let (d, c) = (self.obs_dim, self.context_dim);
        let mut out = Vec::with_capacity(rows.len() * (d + c));
        for &i in rows {
            let k = self.context_of[i] as usize;
            out.extend_from_slice(&self.observations[i * d..(i + 1) * d]);
            out.extend_from_slice(&self.contexts[k * c..(k + 1) * c]);
        }
        out
    }
}

/// The per-sample scalars of one update (structure of arrays, in the order of [`Features`]),
/// shared by its minibatches: each block of the backward pass reads its own rows' (gathered
/// serially for every minibatch, they were a twentieth of a two-thread update).
#[derive(Debug, Clone, Default)]
pub struct Samples {
    /// The action taken.
    pub actions: Vec<u32>,
    /// The expert's action on samples that could act and carry a label (None elsewhere).
    pub expert_actions: Vec<Option<u32>>,
    /// log π_behaviour(a).
    pub behaviour_log_probs: Vec<f32>,
    /// V_behaviour.
    pub behaviour_values: Vec<f32>,
    /// Â, before any per-minibatch normalisation.
    pub advantages: Vec<f32>,
    /// Returns R.
    pub returns: Vec<f32>,
    /// 1 where the agent could act.
    pub mask: Vec<f32>,
    /// 1 where the agent could act and the policy chose (the surrogate's samples).
    pub pg_mask: Vec<f32>,
    /// Weight of the cloning term per sample.
    pub bc_weight: Vec<f32>,
}

impl Samples {
    /// Samples.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// No samples.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// One minibatch (`b` rows): which rows of the update's [`Features`] and [`Samples`] it holds,
/// and the statistics its advantages are normalised with.
#[derive(Debug, Clone, Default)]
pub struct Minibatch {
    /// The update's observations and critic inputs.
    pub features: Arc<Features>,
    /// The update's per-sample scalars.
    pub samples: Arc<Samples>,
    /// The minibatch's rows of `features` and `samples`, in minibatch order.
    pub rows: Vec<usize>,
    /// `(mean, standard deviation + 1e-8)` of the advantages over the minibatch's surrogate
    /// rows, when they are normalised (see [`advantage_normalisation`]).
    pub advantage_norm: Option<(f64, f64)>,
}

impl Minibatch {
    /// Rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Â of the minibatch's row `r`, normalised if the minibatch says so.
    pub fn advantage(&self, r: usize) -> f32 {
        let a = self.samples.advantages[self.rows[r]];
        match self.advantage_norm {
            Some((mean, std)) => ((f64::from(a) - mean) / std) as f32,
            None => a,
        }
    }

    /// A per-sample column, gathered in minibatch order.
    pub fn column<T: Copy>(&self, column: impl Fn(&Samples) -> &[T]) -> Vec<T> {
        let values = column(&self.samples);
        self.rows.iter().map(|&k| values[k]).collect()
    }

    /// The normalised advantages, gathered in minibatch order.
    pub fn advantages(&self) -> Vec<f32> {
        (0..self.len()).map(|r| self.advantage(r)).collect()
    }
}

/// The mean and the unbiased (as `torch.std`) standard deviation + 1e-8 of `advantages` over
/// the `rows` whose `pg_mask` is set, in f64; None with fewer than two such rows (then the
/// advantages are left as they are). Every row is normalised with them (masked rows' policy
/// loss is masked anyway).
pub fn advantage_normalisation(advantages: &[f32], pg_mask: &[f32], rows: &[usize]) -> Option<(f64, f64)> {
    let count: f64 = rows.iter().map(|&k| f64::from(pg_mask[k])).sum();
    if count < 2.0 {
        return None;
    }
    let mean = rows.iter().map(|&k| f64::from(advantages[k]) * f64::from(pg_mask[k])).sum::<f64>() / count;
    let var = rows.iter().map(|&k| f64::from(pg_mask[k]) * (f64::from(advantages[k]) - mean).powi(2)).sum::<f64>()
        / (count - 1.0);
    Some((mean, var.sqrt() + 1e-8))
}

/// Threads that evaluate blocks of rows. They live as long as the learner, so a minibatch
/// starts no thread (a thread started per minibatch cost more than it saved).
pub struct BlockPool {
    workers: Vec<std::sync::mpsc::Sender<Job>>,
    handles: Vec<std::thread::JoinHandle<()>>,
}

type Job = Box<dyn FnOnce() + Send>;

impl BlockPool {
    /// A pool for `threads` threads in all: the caller's and `threads − 1` workers.
    pub fn new(threads: usize) -> Result<Self, LearnerError> {
        let mut workers = Vec::new();
        let mut handles = Vec::new();
        for k in 1..threads.max(1) {
            let (tx, rx) = std::sync::mpsc::channel::<Job>();
            let handle = std::thread::Builder::new()
                .name(format!("backprop-{k}"))
                .spawn(move || {
                    // Ends when the pool drops its sender.
                    while let Ok(job) = receive(&rx) {
                        job();
                    }
                })
                .map_err(|e| LearnerError::Threads(format!("cannot start thread {k}: {e}")))?;
            workers.push(tx);
            handles.push(handle);
        }
        Ok(Self { workers, handles })
    }

    /// Threads in all, the caller's included.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }
}

/// How long a thread of the pool spins for its next job or result before it sleeps: longer than
/// the serial work between two minibatches (Adam's step, the next minibatch's statistics; under
/// a millisecond), shorter than the pause between two updates. A thread that sleeps between
/// minibatches must be woken by the kernel, and on a virtual machine by the hypervisor (its idle
/// vCPU halted), which costs more than it saves.
const SPIN: std::time::Duration = std::time::Duration::from_millis(2);

/// `rx.recv()`, spinning for up to [`SPIN`] before it blocks.
fn receive<T>(rx: &std::sync::mpsc::Receiver<T>) -> Result<T, std::sync::mpsc::RecvError> {
    use std::sync::mpsc::TryRecvError;
    let start = std::time::Instant::now();
    loop {
        match rx.try_recv() {
            Ok(value) => return Ok(value),
            Err(TryRecvError::Disconnected) => return Err(std::sync::mpsc::RecvError),
            Err(TryRecvError::Empty) if start.elapsed() >= SPIN => return rx.recv(),
            Err(TryRecvError::Empty) => {
                for _ in 0..64 {
                    std::hint::spin_loop();
                }
            }
        }
    }
}

impl Drop for BlockPool {
    fn drop(&mut self) {
        self.workers.clear();
        for handle in self.handles.drain(..) {
            let _ = handle.join();
        }
    }
}

/// The loss's coefficients and the minibatch's counts.
#[derive(Debug, Clone, Copy)]
pub struct Coefficients {
    /// Surrogate clipping ε.
    pub clip: f32,
    /// ε as configured (f64), for the clip-fraction diagnostic ([`ratio_diagnostics`]).
    pub diagnostic_clip: f64,
    /// Value clipping ε, if the value loss is clipped.
    pub value_clip: Option<f32>,
    /// Entropy weight.
    pub ent_coef: f32,
    /// Value-loss weight.
    pub vf_coef: f32,
    /// Anchor weight (0: the anchor's KL is only measured).
    pub anchor_coef: f32,
    /// Σ pg_mask.
    pub pg_count: f32,
    /// Σ mask.
    pub mask_count: f32,
    /// Rows with an expert label (`Some` in `expert_actions`).
    pub bc_count: f32,
}

/// The loss terms of a minibatch (each already averaged as in the loss), in f64.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Terms {
    /// Clipped surrogate.
    pub policy: f64,
    /// Value loss (before `vf_coef`).
    pub value: f64,
    /// Mean entropy over rows that could act.
    pub entropy: f64,
    /// Weighted cloning term.
    pub cloning: f64,
    /// Mean KL(π_anchor ‖ π) over rows that could act; 0 without an anchor.
    pub anchor_kl: f64,
}

impl Terms {
    /// The loss the gradient is of.
    pub fn loss(&self, c: &Coefficients, anchored: bool) -> f64 {
        let anchor = if anchored { f64::from(c.anchor_coef) * self.anchor_kl } else { 0.0 };
        self.policy - f64::from(c.ent_coef) * self.entropy + f64::from(c.vf_coef) * self.value + self.cloning + anchor
    }

    fn add(&mut self, other: &Terms) {
        self.policy += other.policy;
        self.value += other.value;
        self.entropy += other.entropy;
        self.cloning += other.cloning;
        self.anchor_kl += other.anchor_kl;
    }
}

/// A minibatch's gradient, loss terms and per-row log-probabilities (for the diagnostics).
#[derive(Debug, Clone)]
pub struct Evaluated {
    /// ∂loss/∂θ.
    pub gradient: Gradient,
    /// The loss terms.
    pub terms: Terms,
    /// log π(a) per row, before the step.
    pub log_probs: Vec<f32>,
    /// log π(a_expert) per row (0 without a label).
    pub expert_log_probs: Vec<f32>,
    /// Per row, [`ratio_diagnostics`] on the surrogate's rows, `(0, false)` elsewhere.
    pub ratio_diagnostics: Vec<(f64, bool)>,
}

/// The approximate KL `(ρ − 1) − log ρ` of one surrogate row and whether its ratio lies outside
/// `1 ± clip`, in f64 (CleanRL's `approx_kl` and `clipfrac`).
pub fn ratio_diagnostics(new_log_prob: f32, behaviour_log_prob: f32, clip: f64) -> (f64, bool) {
    let log_ratio = f64::from(new_log_prob) - f64::from(behaviour_log_prob);
    let ratio = log_ratio.exp();
    ((ratio - 1.0) - log_ratio, (ratio - 1.0).abs() > clip)
}

/// The loss and its gradient on `rows`, on the pool's threads, with `anchor` as π_anchor's
/// actor when given.
pub fn evaluate(
    weights: &Arc<Weights>,
    anchor: Option<&Arc<Net>>,
    rows: &Arc<Minibatch>,
    coefficients: &Coefficients,
    pool: &BlockPool,
) -> Result<Evaluated, LearnerError> {
    let b = rows.len();
    let blocks = b.div_ceil(BLOCK_ROWS);
    let threads = pool.threads().clamp(1, blocks.max(1));
    // The threads take the next block from a shared counter until none is left, so a thread on
    // a slower (or preempted) core takes fewer blocks; the blocks are summed in block order.
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    fn run(
        weights: &Weights,
        anchor: Option<&Net>,
        rows: &Minibatch,
        c: &Coefficients,
        next: &std::sync::atomic::AtomicUsize,
    ) -> Vec<(usize, BlockOut)> {
        let b = rows.len();
        let blocks = b.div_ceil(BLOCK_ROWS);
        let mut outs = Vec::new();
        loop {
            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if k >= blocks {
                return outs;
            }
            outs.push((k, block(weights, anchor, rows, c, k * BLOCK_ROWS, ((k + 1) * BLOCK_ROWS).min(b), b)));
        }
    }
    let mut pending = Vec::new();
    for worker in pool.workers.iter().take(threads - 1) {
        let (tx, rx) = std::sync::mpsc::channel();
        let (weights, anchor, rows, c, next) =
            (weights.clone(), anchor.cloned(), rows.clone(), *coefficients, next.clone());
        let job: Job = Box::new(move || {
            let _ = tx.send(run(&weights, anchor.as_deref(), &rows, &c, &next));
        });
        worker.send(job).map_err(|_| LearnerError::Threads("a worker has stopped".into()))?;
        pending.push(rx);
    }
    let mut outs = run(weights, anchor.map(|a| &**a), rows, coefficients, &next);
    for rx in pending {
        // A worker that panicked drops its sender without sending.
        outs.extend(receive(&rx).map_err(|_| LearnerError::Threads("a worker panicked".into()))?);
    }
    outs.sort_unstable_by_key(|&(k, _)| k);
    if outs.len() != blocks {
        return Err(LearnerError::Threads(format!("{} of {blocks} blocks were evaluated", outs.len())));
    }
    let mut gradient = Gradient::zeros(weights);
    let mut terms = Terms::default();
    let mut log_probs = Vec::with_capacity(b);
    let mut expert_log_probs = Vec::with_capacity(b);
    let mut ratio_diagnostics = Vec::with_capacity(b);
    for (_, out) in &outs {
        gradient.add(&out.gradient);
        terms.add(&out.terms);
        log_probs.extend_from_slice(&out.log_probs);
        expert_log_probs.extend_from_slice(&out.expert_log_probs);
        ratio_diagnostics.extend_from_slice(&out.ratio_diagnostics);
    }
    Ok(Evaluated { gradient, terms, log_probs, expert_log_probs, ratio_diagnostics })
}

struct BlockOut {
    gradient: Gradient,
    terms: Terms,
    log_probs: Vec<f32>,
    expert_log_probs: Vec<f32>,
    ratio_diagnostics: Vec<(f64, bool)>,
}

/// Rows `start..end` of a minibatch of `b` rows.
fn block(
    weights: &Weights,
    anchor: Option<&Net>,
    rows: &Minibatch,
    c: &Coefficients,
    start: usize,
    end: usize,
    b: usize,
) -> BlockOut {
    let n = end - start;
    let actions = weights.actor.layers.last().map_or(0, |l| l.d_out);
    // This block's rows, copied on its own thread.
    let observations = &rows.features.gather_observations(&rows.rows[start..end]);
    let critic_inputs = &rows.features.gather_critic_inputs(&rows.rows[start..end]);

    // 1. Forward.
    let actor_acts = forward(&weights.actor, observations, n);
    let critic_acts = forward(&weights.critic, critic_inputs, n);
    let anchor_logits = anchor.map(|net| forward(net, observations, n).pop().unwrap_or_default());
    let logits = actor_acts.last().map_or(&[][..], Vec::as_slice);
    let values = critic_acts.last().map_or(&[][..], Vec::as_slice);

    // 2. ∂loss/∂logits and ∂loss/∂V per row.
    let pg_count = c.pg_count.max(1.0);
    let mask_count = c.mask_count.max(1.0);
    let bc_count = c.bc_count.max(1.0);
    let mut d_logits = vec![0.0f32; n * actions];
    let mut d_values = vec![0.0f32; n];
    let mut terms = Terms::default();
    let mut log_probs = Vec::with_capacity(n);
    let mut expert_log_probs = Vec::with_capacity(n);
    let mut diagnostics = Vec::with_capacity(n);
    let mut lp = vec![0.0f32; actions];
    let mut p = vec![0.0f32; actions];
    let mut q_lp = vec![0.0f32; actions];
    let s = &*rows.samples;
    for r in 0..n {
        let i = start + r;
        let k = rows.rows[i];
        log_softmax(&logits[r * actions..(r + 1) * actions], &mut lp);
        p.iter_mut().zip(&lp).for_each(|(p, &l)| *p = l.exp());
        let a = s.actions[k] as usize;
        let new_lp = lp[a];
        log_probs.push(new_lp);
        let dz = &mut d_logits[r * actions..(r + 1) * actions];

        // Surrogate.
        let g = s.pg_mask[k];
        diagnostics.push(if g > 0.0 {
            ratio_diagnostics(new_lp, s.behaviour_log_probs[k], c.diagnostic_clip)
        } else {
            (0.0, false)
        });
        if g > 0.0 {
            let advantage = rows.advantage(i);
            let ratio = (new_lp - s.behaviour_log_probs[k]).exp();
            let unclipped = -advantage * ratio;
            let clipped = -advantage * ratio.clamp(1.0 - c.clip, 1.0 + c.clip);
            terms.policy += f64::from(g * unclipped.max(clipped) / pg_count);
            if unclipped >= clipped {
                let d_lp = -advantage * ratio * g / pg_count;
                dz.iter_mut().zip(&p).for_each(|(d, &p)| *d -= d_lp * p);
                dz[a] += d_lp;
            }
        }

        // Entropy and anchor over the rows that could act.
        let m = s.mask[k];
        let entropy = -p.iter().zip(&lp).map(|(&p, &l)| p * l).sum::<f32>();
        terms.entropy += f64::from(m * entropy / mask_count);
        if m > 0.0 {
            let scale = c.ent_coef * m / mask_count;
            for ((d, &p), &l) in dz.iter_mut().zip(&p).zip(&lp) {
                *d += scale * p * (l + entropy);
            }
        }
        if let Some(anchor_logits) = &anchor_logits {
            log_softmax(&anchor_logits[r * actions..(r + 1) * actions], &mut q_lp);
            let kl: f32 = q_lp.iter().zip(&lp).map(|(&ql, &l)| ql.exp() * (ql - l)).sum();
            terms.anchor_kl += f64::from(m * kl / mask_count);
            if c.anchor_coef > 0.0 && m > 0.0 {
                let scale = c.anchor_coef * m / mask_count;
                for ((d, &p), &ql) in dz.iter_mut().zip(&p).zip(&q_lp) {
                    *d += scale * (p - ql.exp());
                }
            }
        }

        // Cloning.
        let w = s.bc_weight[k];
        match s.expert_actions[k] {
            Some(e) => {
                let e = e as usize;
                expert_log_probs.push(lp[e]);
                terms.cloning += f64::from(w * -lp[e] / bc_count);
                if w > 0.0 {
                    let scale = w / bc_count;
                    dz.iter_mut().zip(&p).for_each(|(d, &p)| *d += scale * p);
                    dz[e] -= scale;
                }
            }
            _ => expert_log_probs.push(0.0),
        }

        // Value, over every row.
        let v = values[r];
        let ret = s.returns[k];
        let unclipped = (v - ret) * (v - ret);
        let (per_row, slope) = match c.value_clip {
            None => (unclipped, v - ret),
            Some(eps) => {
                let vb = s.behaviour_values[k];
                let vc = vb + (v - vb).clamp(-eps, eps);
                let clipped = (vc - ret) * (vc - ret);
                if unclipped >= clipped { (unclipped, v - ret) } else { (clipped, 0.0) }
            }
        };
        terms.value += f64::from(0.5 * per_row / b as f32);
        d_values[r] = c.vf_coef * slope / b as f32;
    }

    // 3. Backward.
    let gradient = Gradient {
        actor: backward(&weights.actor, observations, &actor_acts, d_logits, n),
        critic: backward(&weights.critic, critic_inputs, &critic_acts, d_values, n),
    };
    BlockOut { gradient, terms, log_probs, expert_log_probs, ratio_diagnostics: diagnostics }
}

/// tanh in f32 within a few ulp of libm's, branch-free so that the loop over a layer vectorises
/// (libm's `tanhf` through `expm1f` was 60 % of an update). Cephes' odd polynomial below 0.625,
/// `1 − 2 / (e^{2|x|} + 1)` above, with `e^y` as `2^n · p(r)` (Cephes' expf polynomial).
#[inline]
fn tanh(x: f32) -> f32 {
    let a = x.abs();
    // Small |x|: x + x³·P(x²).
    let z = x * x;
    let poly =
        ((((-5.704_989e-3 * z + 2.063_909e-2) * z - 5.373_971_5e-2) * z + 1.333_144_2e-1) * z - 3.333_328e-1) * z;
    let small = x + x * poly;
    // Large |x|: e^{2a} with 2a ≤ 40 (tanh is 1 in f32 from |x| ≈ 9.01; e^40 is finite).
    let y = (2.0 * a).min(40.0);
    // y ≥ 0, so truncation is the floor (and, unlike `floor`, vectorises without SSE4.1).
    let n = ((y * std::f32::consts::LOG2_E + 0.5) as i32) as f32;
    let r = y - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_6e-1)
        * r
        + 5e-1)
        * r
        * r)
        + r
        + 1.0;
    let exp = p * f32::from_bits(((n as i32 + 127) as u32) << 23);
    let large = (1.0 - 2.0 / (exp + 1.0)).copysign(x);
    // NaN takes the polynomial, which keeps it NaN.
    if a.is_nan() || a < 0.625 { small } else { large }
}

/// `out = log_softmax(z)`, as burn computes it (shifted by the maximum).
fn log_softmax(z: &[f32], out: &mut [f32]) {
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = z.iter().map(|&x| (x - max).exp()).sum();
    let log_sum = sum.ln();
    out.iter_mut().zip(z).for_each(|(o, &x)| *o = x - max - log_sum);
}

/// Every layer's output for `n` rows of `input` (tanh applied to all but the last).
fn forward(net: &Net, input: &[f32], n: usize) -> Vec<Vec<f32>> {
    let last = net.layers.len() - 1;
    let mut outs: Vec<Vec<f32>> = Vec::with_capacity(net.layers.len());
    for (l, layer) in net.layers.iter().enumerate() {
        let x = if l == 0 { input } else { &outs[l - 1] };
        let mut z = Vec::with_capacity(n * layer.d_out);
        for _ in 0..n {
            z.extend_from_slice(&layer.bias);
        }
        // z += x · W
        matmul(&mut z, n, layer.d_out, layer.d_in, x, (layer.d_in, 1), &layer.weight, (layer.d_out, 1), true);
        if l != last {
            z.iter_mut().for_each(|v| *v = tanh(*v));
        }
        outs.push(z);
    }
    outs
}

/// The weight and bias gradients of `net` for `n` rows, given the input, the layers' outputs and
/// `delta` = ∂loss/∂output of the last layer.
fn backward(net: &Net, input: &[f32], outs: &[Vec<f32>], mut delta: Vec<f32>, n: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut grads = vec![(Vec::new(), Vec::new()); net.layers.len()];
    for l in (0..net.layers.len()).rev() {
        let layer = &net.layers[l];
        let x = if l == 0 { input } else { &outs[l - 1] };
        // dW = xᵀ · δ
        let mut dw = vec![0.0f32; layer.d_in * layer.d_out];
        matmul(&mut dw, layer.d_in, layer.d_out, n, x, (1, layer.d_in), &delta, (layer.d_out, 1), false);
        let mut db = vec![0.0f32; layer.d_out];
        for row in delta.chunks_exact(layer.d_out) {
            db.iter_mut().zip(row).for_each(|(g, &d)| *g += d);
        }
        if l > 0 {
            // δ_prev = (δ · Wᵀ) ⊙ (1 − a²)
            let mut prev = vec![0.0f32; n * layer.d_in];
            matmul(
                &mut prev,
                n,
                layer.d_in,
                layer.d_out,
                &delta,
                (layer.d_out, 1),
                &layer.weight,
                (1, layer.d_out),
                false,
            );
            prev.iter_mut().zip(x).for_each(|(d, &a)| *d *= 1.0 - a * a);
            delta = prev;
        }
        grads[l] = (dw, db);
    }
    grads
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]`, `dst` row-major and dense; `lhs` and `rhs` given by
/// their (row, column) strides.
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    lhs: &[f32],
    lhs_strides: (usize, usize),
    rhs: &[f32],
    rhs_strides: (usize, usize),
    accumulate: bool,
) {
    let extent = |rows: usize, cols: usize, (rs, cs): (usize, usize)| {
        if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 }
    };
    assert!(dst.len() >= m * n, "matmul: destination too small");
    assert!(lhs.len() >= extent(m, k, lhs_strides), "matmul: left operand too small");
    assert!(rhs.len() >= extent(k, n, rhs_strides), "matmul: right operand too small");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return;
    }
    // SAFETY: the asserts above keep every element gemm reads or writes inside the slices, and
    // `dst` does not alias the operands (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_strides.1 as isize,
            lhs_strides.0 as isize,
            rhs.as_ptr(),
            rhs_strides.1 as isize,
            rhs_strides.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_is_libms_to_a_few_ulp() {
        let mut worst_ulp = 0u32;
        let mut worst_abs = 0.0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4; // [-20, 20]
            let (got, want) = (tanh(x), x.tanh());
            worst_abs = worst_abs.max((got - want).abs());
            if want != 0.0 {
                worst_ulp = worst_ulp.max((got.to_bits() as i64 - want.to_bits() as i64).unsigned_abs() as u32);
            }
        }
        assert!(worst_ulp <= 4, "{worst_ulp} ulp");
        assert!(worst_abs <= 2.5e-7, "{worst_abs}");
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(40.0), 1.0);
        assert_eq!(tanh(-40.0), -1.0);
        assert!(tanh(f32::NAN).is_nan());
    }

    #[test]
    fn matmul_matches_a_loop_for_every_stride_layout() {
        let (m, n, k) = (5, 3, 4);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 3.0).collect(); // [m, k] row-major
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.25).collect(); // [k, n] row-major
        let expected: Vec<f32> =
            (0..m * n).map(|ij| (0..k).map(|p| a[(ij / n) * k + p] * b[p * n + ij % n]).sum()).collect();
        let mut c = vec![7.0; m * n];
        matmul(&mut c, m, n, k, &a, (k, 1), &b, (n, 1), false);
        assert_eq!(c, expected);
        // Transposed storage of both operands: aᵀ stored [k, m], bᵀ stored [n, k].
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let mut c2 = vec![1.0; m * n];
        matmul(&mut c2, m, n, k, &at, (1, m), &bt, (1, k), true);
        let plus_one: Vec<f32> = expected.iter().map(|v| v + 1.0).collect();
        assert_eq!(c2, plus_one);
    }
}
