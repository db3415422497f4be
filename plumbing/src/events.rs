//! The JSON lines one process writes and another reads, as serde types both sides share: the
//! writer serialises an [`Event`] (or a [`RolloutRecord`]), the reader parses the same type, so a
//! renamed field breaks the build, not a run.
//!
//! Every event line is an object tagged by its `event` field: `listening` and `metrics` (a
//! server's address), `update` (the learner, one per PPO update), `checkpoint`, `iteration` (the
//! scheduler, one per estimator iteration), `dropped` (decisions the scheduler dropped),
//! `stopped` (an actor's final counters). Lines of other kinds parse as [`Event::Other`].
//!
//! `actor evaluate` writes one [`RolloutRecord`] per rollout; the pipeline's report reads them
//! back. A rollout runs one controller on one demand group for a fixed horizon with a fixed
//! policy (deterministic actions); rollouts of a group differ only in their seed, and rollout r
//! uses the same seed under every controller (common random numbers).

use serde::{Deserialize, Serialize};

/// One evaluation rollout of a scenario from files (`actor network evaluate`), measured by
/// RESCO's delay: `launcher benchmark` reads these lines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetRolloutRecord {
    pub scenario: String,
    pub controller: String,
    pub seed: u64,
    /// RESCO's mean delay per vehicle, s: (Σ timeLoss + departDelay of the trips SUMO wrote +
    /// Σ end − scheduled depart of the vehicles never inserted) ÷ `vehicles`.
    pub delay_s: f64,
    /// Vehicles counted: the route files' vehicles departing in the window.
    pub vehicles: usize,
    /// Trips that arrived within the window (throughput).
    pub trips: usize,
    /// Inserted, still on their way at the end.
    pub unfinished: usize,
    /// Scheduled inside the window, never inserted.
    pub never_inserted: usize,
    /// Means over the inserted vehicles, s.
    pub trip_time_s: f64,
    pub waiting_time_s: f64,
    /// Mean over the window's seconds of the halting vehicles on the controlled incoming lanes.
    pub queue: f64,
    /// Mean over the window's seconds of the vehicles due to depart but not yet inserted.
    pub waiting_to_enter: f64,
    pub teleports: u64,
    pub wall_s: f64,
    /// The demand group (`launcher benchmark --under-shift`): `g0-original` for the scenario's
    /// own routes, else a derived group's name. The actor leaves it out; the benchmark sets it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub group: Option<String>,
    /// The group's set: `training` or `evaluation`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub set: Option<String>,
}

/// One evaluation rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRecord {
    /// Controller name: `fixed-time`, `webster`, `max-pressure`, or a policy's label
    /// (`marl`, `dr-marl`, `dr-marl-cotrain`).
    pub controller: String,
    /// Demand group index (0–8).
    pub group: u32,
    /// Rollout index within the group (0, 1, ...).
    pub rollout: u32,
    /// Seed of SUMO and the demand.
    pub seed: u64,
    /// Horizon, simulated seconds.
    pub seconds: u64,
    /// Policy version of a learned controller.
    pub policy_version: Option<u64>,
    /// Horizon-averaged number of halting vehicles (v < 0.1 m/s) in the network.
    pub mean_queue: f64,
    /// Horizon-averaged mean speed of the vehicles in the network, m/s.
    pub mean_speed: f64,
    /// Mean travel time of the completed trips, seconds (insertion to arrival).
    pub mean_travel_time_s: f64,
    /// Total waiting time of all vehicles over the horizon, vehicle-seconds.
    pub total_waiting_s: f64,
    /// Completed trips over the horizon.
    pub throughput: u64,
    /// Vehicles inserted over the horizon.
    pub inserted: u64,
    /// Vehicles SUMO teleported (jams it resolved by force).
    pub teleports: u64,
    /// Vehicles the demand generated that SUMO had not inserted by the end of the horizon (no
    /// room at their entry): a blocked network shows here, not in the queue. 0 in older records.
    #[serde(default)]
    pub backlog: u64,
    /// Horizon mean of that insertion backlog, vehicles. 0 in older records.
    #[serde(default)]
    pub mean_backlog: f64,
    /// Collisions SUMO registered over the horizon (on lanes, and at junctions when
    /// `junction_collisions_checked`). 0 in older records.
    #[serde(default)]
    pub collisions: u64,
    /// Whether SUMO checked collisions at junctions (`--collision.check-junctions`); false in
    /// older records, whose `collisions` then say nothing about junctions.
    #[serde(default)]
    pub junction_collisions_checked: bool,
    /// Wall time of the rollout, seconds.
    pub wall_s: f64,
    /// Seconds per point of the series below.
    pub series_every_s: u64,
    /// Queue averaged over each `series_every_s` seconds.
    pub queue_series: Vec<f64>,
    /// Mean speed averaged over each `series_every_s` seconds (m/s).
    pub speed_series: Vec<f64>,
    /// Horizon-averaged halting vehicles on each intersection's incoming lanes, row-major over
    /// the grid (row 0 the northmost, column 0 the westmost). Empty in older records.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub intersection_queue: Vec<f64>,
}

/// One vehicle's trip in an evaluation rollout, from SUMO's tripinfo output: a row of the
/// rollout's `*.trips.csv` beside its record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TripRow {
    /// Simulated second it entered the network.
    pub depart_s: f64,
    /// Insertion to arrival, or to the end of the horizon when it had not arrived, seconds.
    pub travel_time_s: f64,
    /// Seconds it stood (speed below 0.1 m/s) on the way.
    pub waiting_time_s: f64,
    /// Seconds lost against driving at its desired speed.
    pub time_loss_s: f64,
    /// Whether it reached its destination within the horizon.
    pub arrived: bool,
}

/// One JSON line on a process's stdout, tagged by `event`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// A gRPC server listens (learner, scheduler).
    Listening(Address),
    /// A Prometheus endpoint listens (learner, scheduler, actor).
    Metrics(Address),
    /// The learner finished a PPO update.
    Update(UpdateEvent),
    /// The learner or the scheduler wrote a checkpoint.
    Checkpoint(CheckpointEvent),
    /// The scheduler finished an estimator iteration.
    Iteration(IterationEvent),
    /// The scheduler received the report that closes a window it chose the demand of.
    Window(WindowEvent),
    /// The scheduler dropped open decisions (a restart, a later episode, or silence).
    Dropped(DroppedEvent),
    /// An actor's train worker started.
    Started(Started),
    /// An actor's train worker acts with a new policy version.
    Policy(PolicyEvent),
    /// An actor's train worker stopped.
    Stopped(WorkerReport),
    /// `launcher pipeline` or `launcher report` wrote a report.
    Report(PathEvent),
    /// `launcher ablate` wrote its table.
    Ablation(PathEvent),
    /// A line of another kind (episodes, policies, …).
    #[serde(other)]
    Other,
}

impl Event {
    /// Parses one line; `None` when it is not a JSON object with a known shape.
    pub fn parse(line: &str) -> Option<Self> {
        serde_json::from_str(line).ok()
    }

    /// The line as JSON (`{"event": …, …}`).
    pub fn to_line(&self) -> String {
        // Every field is a number, a string, a list or an option: serialisation cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// Where a server listens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Address {
    /// `host:port`.
    pub addr: String,
    /// The scheduler's mode (`listening` of a scheduler).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// The actor's run id (`metrics` of an actor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_id: Option<u64>,
}

impl Address {
    /// Just an address.
    pub fn of(addr: impl ToString) -> Self {
        Self { addr: addr.to_string(), mode: None, run_id: None }
    }
}

/// An actor's train worker started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Started {
    /// The run's id (new for every start).
    pub run_id: u64,
    /// The actor's name.
    pub actor_id: String,
    /// The process id.
    pub pid: u32,
}

/// The policy an actor acts with from now on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyEvent {
    /// The run's id.
    pub run_id: u64,
    /// The policy version.
    pub version: u64,
    /// A frozen policy (a checkpoint, never updated).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub frozen: bool,
}

/// Open decisions the scheduler dropped at once, never to be trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DroppedEvent {
    /// How many.
    pub decisions: u64,
    /// Why (the actor restarted, the run started a later episode, or it fell silent).
    pub reason: String,
}

/// A file written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathEvent {
    /// The file.
    pub path: std::path::PathBuf,
}

/// A checkpoint written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointEvent {
    /// Its directory.
    pub path: std::path::PathBuf,
    /// The learner's policy version it holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_version: Option<u64>,
    /// The scheduler's estimator version it holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator_version: Option<u64>,
}

/// The learner's line after each PPO update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpdateEvent {
    /// Episodes in the batch.
    pub episodes: usize,
    /// Summed team reward of an episode, averaged over the batch's episodes.
    pub mean_episode_reward: f64,
    /// Steps of an episode, averaged over the batch's episodes.
    pub mean_episode_steps: f64,
    /// Environment steps received per second since the learner started.
    pub env_steps_per_s: f64,
    /// Wall time of the update itself (the epochs over the batch), s; 0 in lines written before
    /// it was recorded.
    #[serde(default)]
    pub update_s: f64,
    /// The batch's digest, hexadecimal (equal for equal batches, whatever the transport).
    pub batch_digest: String,
    /// The episodes in the batch, by run and number, with their step counts: what a check
    /// compares against the episodes the actors finished (`launcher/src/soak.rs`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub batch: Vec<BatchEpisode>,
    /// The update's diagnostics.
    #[serde(flatten)]
    pub stats: UpdateStats,
}

/// One episode of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BatchEpisode {
    /// The actor run that produced it.
    pub run_id: u64,
    /// Its number within the run.
    pub episode_id: u64,
    /// Its steps.
    pub steps: usize,
}

/// The scheduler's line after each estimator iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationEvent {
    /// The iteration's statistics.
    #[serde(flatten)]
    pub stats: IterationStats,
    /// A training scheduler reached its iterations.
    pub done: bool,
}

/// The scheduler's line when a window it handed out a demand for is reported: which demand the
/// window got and what it cost, so that the windows a stage trained on can be read back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowEvent {
    pub actor_id: String,
    pub run_id: u64,
    pub episode_id: u64,
    pub window_index: u32,
    /// The mixture's weights over the demand groups; empty when the window got the even
    /// baseline demand.
    pub weights: Vec<f32>,
    /// The window's reward as the estimator counts it (its waiting time, seconds).
    pub reward_s: f64,
    /// Of that, the waiting of vehicles not yet inserted (seconds).
    pub entry_waiting_s: f64,
    /// The training group the window's episode was held on (`held_share`), if it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_group: Option<usize>,
}

/// Diagnostics of one update. Losses and KL are means over the minibatches that ran.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Index of this update (1-based: the first update is 1).
    pub update: u64,
    /// The learner's policy version after the update.
    pub policy_version: u64,
    /// Samples trained on (after dropping stale ones).
    pub samples: usize,
    /// Samples whose agent could act (the ones in the policy loss).
    pub samples_can_act: usize,
    /// Samples dropped because their policy was more than `max_policy_lag` versions old.
    pub dropped_stale: usize,
    /// Mean of (learner version − behaviour version) over the samples trained on.
    pub policy_lag_mean: f64,
    /// Largest policy lag among the samples trained on.
    pub policy_lag_max: u64,
    /// Learning rate used.
    pub learning_rate: f64,
    /// Epochs that ran (fewer than `update_epochs` after a KL early stop).
    pub epochs: usize,
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Value loss (without the `vf_coef` weight).
    pub value_loss: f64,
    /// Mean policy entropy over samples that could act.
    pub entropy: f64,
    /// Approximate KL(behaviour ‖ new), the `(ρ − 1) − log ρ` estimator.
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was outside `[1 − ε, 1 + ε]`.
    pub clip_fraction: f64,
    /// `1 − Var(R − V_b) / Var(R)` of the behaviour values against the return targets.
    pub explained_variance: f64,
    /// Global gradient norm before clipping, mean over minibatches.
    pub grad_norm: f64,
    /// Samples that could act and were demonstrations (the expert acted; cloned, no surrogate).
    pub samples_demonstration: usize,
    /// Behaviour-cloning weight of the samples the policy chose (`ppo.bc_coef_at`).
    pub bc_coef: f64,
    /// Cross-entropy `−log π(a_expert | o)` over the samples that could act and carry an
    /// expert action, before weighting; mean over minibatches.
    pub bc_loss: f64,
    /// Share of the samples that could act and carry an expert action whose most probable
    /// action under the policy that receives the batch is the expert's: measured before the
    /// update's first step, so on decisions the policy was not trained on. None without an expert.
    pub expert_agreement: Option<f64>,
    /// `KL(π_anchor ‖ π)` over the samples that could act, mean over minibatches, measured before
    /// each step: how far the policy is from the checkpoint an `--init` run started from (trained
    /// on with weight `ppo.anchor_coef`). None without an anchor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor_kl: Option<f64>,
}

/// What one iteration did. Also one row of `training.csv` (see `scheduler::checkpoint`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationStats {
    /// Iteration number (1-based) = the estimator version after it.
    pub iteration: u64,
    /// New tuples this iteration took in.
    pub tuples: usize,
    /// Tuples trained on (the replay buffer).
    pub trained_on: usize,
    /// Mean reward of the new tuples, vehicle-seconds.
    pub mean_reward_s: f64,
    /// Mean mixture weights of the new tuples (the decisions since the last iteration).
    pub mean_weights: Vec<f64>,
    /// Mean Dirichlet entropy over the minibatches (before each step), nats.
    pub entropy: f64,
    /// Mean loss over the minibatches.
    pub loss: f64,
    /// Running reward mean and standard deviation after step 1, vehicle-seconds.
    pub reward_mean_s: f64,
    /// See `reward_mean_s`.
    pub reward_std_s: f64,
    /// Mean global gradient norm before clipping.
    pub grad_norm: f64,
}

impl IterationStats {
    /// The mean weights as `[0.125, 0.250, …]`, three decimals each.
    pub fn mean_weights_text(&self) -> String {
        let weights: Vec<String> = self.mean_weights.iter().map(|w| format!("{w:.3}")).collect();
        format!("[{}]", weights.join(", "))
    }
}

/// The grid's groups an estimator mixes (its weights per decision): `w0`…`w7` of its
/// [`TrainingRow`]s. An estimator over a scenario's derived groups has as many as it has groups.
pub const MIXED_GROUPS: usize = 8;

/// One row of the scheduler's `training.csv`: an [`IterationStats`] with the mean weights as the
/// columns `w0`…`w{K-1}` (K = 8 on the grid). The scheduler writes it and the pipeline's report
/// reads it ([`TrainingRow::header`], [`TrainingRow::fields`], [`read_training_log`]); numbers
/// are written as the `csv` crate writes them. The fields mean what [`IterationStats`]' do.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingRow {
    pub iteration: u64,
    pub tuples: usize,
    pub trained_on: usize,
    pub mean_reward_s: f64,
    pub weights: Vec<f64>,
    pub entropy: f64,
    pub loss: f64,
    pub reward_mean_s: f64,
    pub reward_std_s: f64,
    pub grad_norm: f64,
}

const FIRST_COLUMNS: [&str; 4] = ["iteration", "tuples", "trained_on", "mean_reward_s"];
const LAST_COLUMNS: [&str; 5] = ["entropy", "loss", "reward_mean_s", "reward_std_s", "grad_norm"];

impl TrainingRow {
    /// The row of `stats`.
    pub fn of(stats: &IterationStats) -> Self {
        Self {
            iteration: stats.iteration,
            tuples: stats.tuples,
            trained_on: stats.trained_on,
            mean_reward_s: stats.mean_reward_s,
            weights: stats.mean_weights.clone(),
            entropy: stats.entropy,
            loss: stats.loss,
            reward_mean_s: stats.reward_mean_s,
            reward_std_s: stats.reward_std_s,
            grad_norm: stats.grad_norm,
        }
    }

    /// The mean weights of groups 0…K−1.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The header of a log over `groups` groups.
    pub fn header(groups: usize) -> Vec<String> {
        let weights = (0..groups).map(|k| format!("w{k}"));
        FIRST_COLUMNS
            .iter()
            .map(|c| c.to_string())
            .chain(weights)
            .chain(LAST_COLUMNS.iter().map(|c| c.to_string()))
            .collect()
    }

    /// The row's fields, in [`TrainingRow::header`]'s order.
    pub fn fields(&self) -> Vec<String> {
        let number = |v: f64| ryu::Buffer::new().format(v).to_owned();
        let mut out = vec![self.iteration.to_string(), self.tuples.to_string(), self.trained_on.to_string()];
        out.push(number(self.mean_reward_s));
        out.extend(self.weights.iter().map(|&w| number(w)));
        out.extend([self.entropy, self.loss, self.reward_mean_s, self.reward_std_s, self.grad_norm].map(number));
        out
    }

    /// A row of a log whose header has `groups` weight columns.
    fn parse(record: &csv::StringRecord, groups: usize) -> Result<Self, String> {
        let field = |i: usize| record.get(i).unwrap_or("");
        let int =
            |i: usize| field(i).parse::<u64>().map_err(|_| format!("column {} is `{}`, not a count", i + 1, field(i)));
        let float =
            |i: usize| field(i).parse::<f64>().map_err(|_| format!("column {} is `{}`, not a number", i + 1, field(i)));
        if record.len() != FIRST_COLUMNS.len() + groups + LAST_COLUMNS.len() {
            return Err(format!(
                "{} fields, the header has {}",
                record.len(),
                FIRST_COLUMNS.len() + groups + LAST_COLUMNS.len()
            ));
        }
        let last = FIRST_COLUMNS.len() + groups;
        Ok(Self {
            iteration: int(0)?,
            tuples: int(1)? as usize,
            trained_on: int(2)? as usize,
            mean_reward_s: float(3)?,
            weights: (4..last).map(float).collect::<Result<_, _>>()?,
            entropy: float(last)?,
            loss: float(last + 1)?,
            reward_mean_s: float(last + 2)?,
            reward_std_s: float(last + 3)?,
            grad_norm: float(last + 4)?,
        })
    }
}

/// Every row of a `training.csv`, or the line (1-based) and what is wrong with it.
pub fn read_training_log(path: &std::path::Path) -> Result<Vec<TrainingRow>, (usize, String)> {
    let mut reader = csv::Reader::from_path(path).map_err(|e| (0, e.to_string()))?;
    let headers = reader.headers().map_err(|e| (1, e.to_string()))?.clone();
    let names: Vec<&str> = headers.iter().collect();
    let groups = names.len().saturating_sub(FIRST_COLUMNS.len() + LAST_COLUMNS.len());
    let expected = TrainingRow::header(groups);
    if names != expected.iter().map(String::as_str).collect::<Vec<_>>() {
        return Err((1, format!("the header is `{}`, not `{}`", names.join(","), expected.join(","))));
    }
    let mut rows = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| (e.position().map_or(0, |p| p.line() as usize), e.to_string()))?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        rows.push(TrainingRow::parse(&record, groups).map_err(|m| (line, m))?);
    }
    Ok(rows)
}

/// What an actor's train worker prints when it stops (`"event": "stopped"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerReport {
    /// The worker's run id (new for every start).
    pub run_id: u64,
    /// The actor's name.
    pub actor_id: String,
    /// Wall time of the run, seconds.
    pub wall_s: f64,
    /// Simulated seconds stepped.
    pub steps: u64,
    /// `steps / wall_s`.
    pub steps_per_s: f64,
    /// Trajectory chunks sent.
    pub chunks: u64,
    /// Complete episodes.
    pub episodes: u64,
    /// Episodes cut short (SUMO failed or the worker stopped).
    pub partial_episodes: u64,
    /// SUMO restarts after a failure.
    pub sumo_restarts: u64,
    /// Chunks not sent (the learner was gone).
    pub skipped_chunks: u64,
    /// Wall seconds the environment waited for the learner to admit an episode.
    #[serde(default)]
    pub admission_wait_s: f64,
    /// Reconnections to the learner.
    pub reconnects: u64,
    /// The last policy version acted with.
    pub policy_version: u64,
    /// Window reports the scheduler took.
    pub scheduler_reports: u64,
    /// Scheduler calls retried.
    pub scheduler_retries: u64,
    /// Windows that kept their demand because the scheduler had not answered in time.
    #[serde(default)]
    pub scheduler_unanswered: u64,
    /// Scheduler replies that came after their window had passed (discarded).
    #[serde(default)]
    pub scheduler_late_replies: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip_and_unknown_kinds_are_other() {
        let update = Event::Update(UpdateEvent {
            episodes: 2,
            mean_episode_reward: -3.5,
            mean_episode_steps: 900.0,
            env_steps_per_s: 410.0,
            update_s: 1.25,
            batch_digest: "00ff".into(),
            batch: vec![BatchEpisode { run_id: 11, episode_id: 3, steps: 900 }],
            stats: UpdateStats { update: 7, policy_version: 7, expert_agreement: Some(0.8), ..UpdateStats::default() },
        });
        let line = update.to_line();
        assert!(line.starts_with(r#"{"event":"update","episodes":2"#), "{line}");
        assert!(line.contains(r#""policy_version":7"#), "the stats are flattened: {line}");
        assert!(line.contains(r#""batch":[{"run_id":11,"episode_id":3,"steps":900}]"#), "{line}");
        assert_eq!(Event::parse(&line), Some(update));
        let listening = Event::parse(r#"{"event":"listening","addr":"127.0.0.1:5","mode":"fixed"}"#);
        assert_eq!(
            listening,
            Some(Event::Listening(Address { addr: "127.0.0.1:5".into(), mode: Some("fixed".into()), run_id: None }))
        );
        assert_eq!(Event::parse(r#"{"event":"episode","run_id":1}"#), Some(Event::Other));
        let policy = Event::Policy(PolicyEvent { run_id: 3, version: 9, frozen: false });
        assert_eq!(policy.to_line(), r#"{"event":"policy","run_id":3,"version":9}"#);
        // The scheduler's dropped decisions keep the line they had before they were typed.
        let dropped = Event::Dropped(DroppedEvent { decisions: 2, reason: "the actor restarted (new run id)".into() });
        assert_eq!(
            dropped.to_line(),
            r#"{"event":"dropped","decisions":2,"reason":"the actor restarted (new run id)"}"#
        );
        assert_eq!(Event::parse(&dropped.to_line()), Some(dropped));
        assert_eq!(Event::parse("not json"), None);
        assert_eq!(Event::parse(r#"{"event":"update","episodes":"two"}"#), None);
    }
}
