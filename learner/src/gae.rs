//! Generalised advantage estimation with terminated and truncated kept apart.
//!
//! For one agent's series of T steps, with `next_value_t` the value of the state after step t:
//! - terminated after t: `next_value_t = 0` (a terminal state has no future reward);
//! - truncated after t (time limit): `next_value_t = V(final observation)` (the episode was cut
//!   off, not finished, so its future is bootstrapped);
//! - otherwise: `next_value_t = values[t+1]`, or `last_value` after the last step.
//!
//! `δ_t = r_t + γ·next_value_t − V_t`, `A_t = δ_t + γλ·A_{t+1}` within an episode (the recursion
//! restarts at every episode end), and the return target is `A_t + V_t`.

/// One agent's series, as the GAE recursion reads it.
#[derive(Debug, Clone, Copy)]
pub struct GaeSeries<'a> {
    /// `r_t`, `[T]`.
    pub rewards: &'a [f32],
    /// `V(o_t)`, `[T]`.
    pub values: &'a [f32],
    /// The episode terminated after step t, `[T]`.
    pub terminated: &'a [bool],
    /// The episode was truncated after step t, `[T]`.
    pub truncated: &'a [bool],
    /// `V(final observation after t)`, `[T]`; read only where `truncated && !terminated`.
    pub truncation_values: &'a [f32],
    /// `V(observation after the last step)`; read only if the last step did not end an episode.
    pub last_value: f32,
}

/// Advantages and return targets of one series.
#[derive(Debug, Clone, PartialEq)]
pub struct GaeOutput {
    /// `A_t`, `[T]`.
    pub advantages: Vec<f32>,
    /// `A_t + V_t`, the value-loss targets, `[T]`.
    pub returns: Vec<f32>,
}

/// The value of the state after step t, per the module doc's three cases.
pub fn next_value(series: &GaeSeries<'_>, t: usize) -> f32 {
    if series.terminated[t] {
        0.0
    } else if series.truncated[t] {
        series.truncation_values[t]
    } else if t + 1 < series.values.len() {
        series.values[t + 1]
    } else {
        series.last_value
    }
}

/// GAE(λ) over one series (all slices of length T).
pub fn compute_gae(series: &GaeSeries<'_>, gamma: f32, lambda: f32) -> GaeOutput {
    let steps = series.rewards.len();
    let mut advantages = vec![0.0f32; steps];
    let mut next_advantage = 0.0f32;
    for t in (0..steps).rev() {
        let episode_ended = series.terminated[t] || series.truncated[t];
        if episode_ended {
            // The next step belongs to another episode: its advantage does not flow back.
            next_advantage = 0.0;
        }
        let delta = series.rewards[t] + gamma * next_value(series, t) - series.values[t];
        next_advantage = delta + gamma * lambda * next_advantage;
        advantages[t] = next_advantage;
    }
    let returns = advantages.iter().zip(series.values).map(|(a, v)| a + v).collect();
    GaeOutput { advantages, returns }
}
