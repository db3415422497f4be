//! The edge between the wire (`proto::v1`) and the learner's domain types.
//!
//! Nothing outside `service` (and the actor's worker, which calls these functions) sees a prost
//! type: chunks become [`Chunk`]s holding a plain [`Trajectory`], and are validated here, so a
//! malformed chunk is refused before it reaches any buffer.

use proto::v1;

use policy::config::ModelConfig;
use policy::error::BatchError;
use policy::inference::PolicySnapshot;
use policy::rollout::{FinalObservation, Trajectory};

/// Where a chunk belongs: which run, episode and window.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ChunkHeader {
    /// Stable name of the actor, for logs.
    pub actor_id: String,
    /// Random identifier drawn anew at every actor start.
    pub run_id: u64,
    /// Episode counter within the run.
    pub episode_id: u64,
    /// Index of the chunk within its episode.
    pub window_index: u32,
    /// Simulated time of the chunk's first step, seconds since the episode started.
    pub start_time_s: f64,
    /// The chunk ends its episode.
    pub last_in_episode: bool,
}

/// A slice of one episode: its header and its steps.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Chunk {
    /// Run, episode and window.
    pub header: ChunkHeader,
    /// The steps, as the PPO update consumes them.
    pub trajectory: Trajectory,
}

/// Why a chunk from the wire was refused.
#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    /// The chunk has no step.
    #[error("chunk has no step")]
    Empty,
    /// The steps do not have the shape the learner needs (lengths, non-finite values, actions).
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// A step before the chunk's last one ends an episode: a chunk holds one episode's steps.
    #[error("step {step} ends the episode but is not the chunk's last step")]
    EpisodeEndInside {
        /// The offending step.
        step: usize,
    },
    /// A little-endian f32 array field's length is not a multiple of 4 bytes.
    #[error("{field} has {bytes} bytes, which is not a whole number of 4-byte floats")]
    NotF32 {
        /// The field.
        field: &'static str,
        /// Its length.
        bytes: usize,
    },
    /// A shared-memory frame could not be read.
    #[error("shared-memory frame: {0}")]
    Frame(#[from] proto::shm::FrameError),
    /// `last_in_episode` disagrees with the last step's terminated/truncated flags.
    #[error("last_in_episode is {flag} but the last step {} the episode", if *flag { "does not end" } else { "ends" })]
    LastFlag {
        /// The header's flag.
        flag: bool,
    },
}

/// Converts a domain chunk to its wire form.
pub fn chunk_to_wire(chunk: &Chunk) -> v1::TrajectoryChunk {
    let (h, t) = (&chunk.header, &chunk.trajectory);
    v1::TrajectoryChunk {
        actor_id: h.actor_id.clone(),
        run_id: h.run_id,
        episode_id: h.episode_id,
        window_index: h.window_index,
        start_time_s: h.start_time_s,
        last_in_episode: h.last_in_episode,
        num_agents: t.num_agents as u32,
        obs_dim: t.obs_dim as u32,
        observations: proto::f32s_to_le(&t.observations),
        actions: t.actions.clone(),
        expert_actions: t.expert_actions.clone(),
        demonstration: t.demonstration,
        behaviour_log_probs: t.behaviour_log_probs.clone(),
        values: t.values.clone(),
        team_rewards: t.team_rewards.clone(),
        agent_rewards: t.agent_rewards.clone(),
        terminated: t.terminated.clone(),
        truncated: t.truncated.clone(),
        can_act: t.can_act.clone(),
        policy_versions: t.policy_versions.clone(),
        final_observations: t
            .final_observations
            .iter()
            .map(|f| v1::FinalObservation { step: f.step as u32, observations: f.observations.clone() })
            .collect(),
        next_observations: proto::f32s_to_le(&t.next_observations),
    }
}

/// Calls `f` with the shared-memory view of `chunk` (its arrays borrowed, no copy).
pub fn with_frame_view<R>(chunk: &Chunk, f: impl FnOnce(&proto::shm::ChunkView<'_>) -> R) -> R {
    let (h, t) = (&chunk.header, &chunk.trajectory);
    let finals: Vec<(u32, &[f32])> =
        t.final_observations.iter().map(|f| (f.step as u32, f.observations.as_slice())).collect();
    f(&proto::shm::ChunkView {
        actor_id: &h.actor_id,
        run_id: h.run_id,
        episode_id: h.episode_id,
        window_index: h.window_index,
        start_time_s: h.start_time_s,
        last_in_episode: h.last_in_episode,
        num_agents: t.num_agents as u32,
        obs_dim: t.obs_dim as u32,
        observations: &t.observations,
        actions: &t.actions,
        expert_actions: &t.expert_actions,
        demonstration: t.demonstration,
        behaviour_log_probs: &t.behaviour_log_probs,
        values: &t.values,
        team_rewards: &t.team_rewards,
        agent_rewards: &t.agent_rewards,
        terminated: &t.terminated,
        truncated: &t.truncated,
        can_act: &t.can_act,
        policy_versions: &t.policy_versions,
        final_observations: &finals,
        next_observations: &t.next_observations,
    })
}

/// Converts and validates a chunk from the wire against the model's sizes.
pub fn chunk_from_wire(wire: v1::TrajectoryChunk, model: &ModelConfig) -> Result<Chunk, ChunkError> {
    let header = ChunkHeader {
        actor_id: wire.actor_id,
        run_id: wire.run_id,
        episode_id: wire.episode_id,
        window_index: wire.window_index,
        start_time_s: wire.start_time_s,
        last_in_episode: wire.last_in_episode,
    };
    let floats = |field: &'static str, bytes: &[u8]| {
        proto::f32s_from_le(bytes).ok_or(ChunkError::NotF32 { field, bytes: bytes.len() })
    };
    let trajectory = Trajectory {
        num_agents: wire.num_agents as usize,
        obs_dim: wire.obs_dim as usize,
        observations: floats("observations", &wire.observations)?,
        actions: wire.actions,
        expert_actions: wire.expert_actions,
        demonstration: wire.demonstration,
        behaviour_log_probs: wire.behaviour_log_probs,
        values: wire.values,
        team_rewards: wire.team_rewards,
        agent_rewards: wire.agent_rewards,
        terminated: wire.terminated,
        truncated: wire.truncated,
        can_act: wire.can_act,
        policy_versions: wire.policy_versions,
        final_observations: wire
            .final_observations
            .into_iter()
            .map(|f| FinalObservation { step: f.step as usize, observations: f.observations })
            .collect(),
        next_observations: floats("next_observations", &wire.next_observations)?,
    };
    validated(header, trajectory, model)
}

/// Converts and validates a shared-memory frame read in place, copying each array once: the
/// same checks as [`chunk_from_wire`].
pub fn chunk_from_frame(raw: &proto::shm::RawChunk<'_>, model: &ModelConfig) -> Result<Chunk, ChunkError> {
    use proto::shm::{flags, le_f32s, le_u32s, le_u64s};
    let header = ChunkHeader {
        actor_id: raw.actor_id.to_owned(),
        run_id: raw.run_id,
        episode_id: raw.episode_id,
        window_index: raw.window_index,
        start_time_s: raw.start_time_s,
        last_in_episode: raw.last_in_episode,
    };
    let trajectory = Trajectory {
        num_agents: raw.num_agents as usize,
        obs_dim: raw.obs_dim as usize,
        observations: le_f32s(raw.observations),
        actions: le_u32s(raw.actions),
        expert_actions: le_u32s(raw.expert_actions),
        demonstration: raw.demonstration,
        behaviour_log_probs: le_f32s(raw.behaviour_log_probs),
        values: le_f32s(raw.values),
        team_rewards: le_f32s(raw.team_rewards),
        agent_rewards: le_f32s(raw.agent_rewards),
        terminated: flags(raw.terminated),
        truncated: flags(raw.truncated),
        can_act: flags(raw.can_act),
        policy_versions: le_u64s(raw.policy_versions),
        final_observations: raw
            .final_observations
            .iter()
            .map(|&(step, obs)| FinalObservation { step: step as usize, observations: le_f32s(obs) })
            .collect(),
        next_observations: le_f32s(raw.next_observations),
    };
    validated(header, trajectory, model)
}

/// The chunk of `header` and `trajectory` if its steps have the learner's shapes and one
/// episode's flags.
fn validated(header: ChunkHeader, trajectory: Trajectory, model: &ModelConfig) -> Result<Chunk, ChunkError> {
    if trajectory.is_empty() {
        return Err(ChunkError::Empty);
    }
    trajectory.validate(0, model)?;
    let last = trajectory.len() - 1;
    if let Some(step) = (0..last).find(|&t| trajectory.terminated[t] || trajectory.truncated[t]) {
        return Err(ChunkError::EpisodeEndInside { step });
    }
    if header.last_in_episode != trajectory.ends_episode() {
        return Err(ChunkError::LastFlag { flag: header.last_in_episode });
    }
    Ok(Chunk { header, trajectory })
}

/// Appends `next`'s steps to `episode` (chunks of one episode, in order).
pub fn append(episode: &mut Trajectory, next: Trajectory) {
    let offset = episode.len();
    episode.num_agents = next.num_agents;
    episode.obs_dim = next.obs_dim;
    episode.observations.extend(next.observations);
    episode.actions.extend(next.actions);
    episode.expert_actions.extend(next.expert_actions);
    episode.demonstration = next.demonstration;
    episode.behaviour_log_probs.extend(next.behaviour_log_probs);
    episode.values.extend(next.values);
    episode.team_rewards.extend(next.team_rewards);
    episode.agent_rewards.extend(next.agent_rewards);
    episode.terminated.extend(next.terminated);
    episode.truncated.extend(next.truncated);
    episode.can_act.extend(next.can_act);
    episode.policy_versions.extend(next.policy_versions);
    episode
        .final_observations
        .extend(next.final_observations.into_iter().map(|f| FinalObservation { step: f.step + offset, ..f }));
    episode.next_observations = next.next_observations;
}

/// Converts a domain snapshot to its wire form.
pub fn snapshot_to_wire(snapshot: &PolicySnapshot) -> v1::PolicySnapshot {
    v1::PolicySnapshot { version: snapshot.version, weights: snapshot.bytes.clone().into() }
}

/// Converts a wire snapshot to the domain form (the bytes are checked when a `Policy` is built).
pub fn snapshot_from_wire(wire: v1::PolicySnapshot) -> PolicySnapshot {
    PolicySnapshot { version: wire.version, bytes: wire.weights.to_vec() }
}

/// Why an `Act` request was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ActInputError {
    /// No observation was given.
    #[error("observations is empty: send one or more observations of {obs_dim} floats each")]
    Empty {
        /// Features per observation.
        obs_dim: usize,
    },
    /// The length is not a multiple of the observation size.
    #[error("observations has {len} floats, which is not a multiple of the observation length {obs_dim}")]
    Length {
        /// Floats received.
        len: usize,
        /// Features per observation.
        obs_dim: usize,
    },
    /// A feature is NaN or infinite.
    #[error("observation {observation}, feature {feature} is {value} (every feature must be finite)")]
    NonFinite {
        /// Index of the observation in the request.
        observation: usize,
        /// Index of the feature within it.
        feature: usize,
        /// The value, printed.
        value: f32,
    },
}

/// Checks the observations of an `Act` request; returns how many there are.
pub fn validate_act_input(observations: &[f32], obs_dim: usize) -> Result<usize, ActInputError> {
    if observations.is_empty() {
        return Err(ActInputError::Empty { obs_dim });
    }
    if !observations.len().is_multiple_of(obs_dim) {
        return Err(ActInputError::Length { len: observations.len(), obs_dim });
    }
    if let Some(i) = observations.iter().position(|x| !x.is_finite()) {
        return Err(ActInputError::NonFinite {
            observation: i / obs_dim,
            feature: i % obs_dim,
            value: observations[i],
        });
    }
    Ok(observations.len() / obs_dim)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A valid chunk of `steps` steps, 2 agents, ending the episode when `last`.
    pub(crate) fn sample(steps: usize, last: bool) -> Chunk {
        let (n, d) = (2, 79);
        let mut t = Trajectory::new(n, d);
        t.observations = vec![0.5; steps * n * d];
        t.actions = vec![1; steps * n];
        t.behaviour_log_probs = vec![-2.0; steps * n];
        t.values = vec![0.1; steps * n];
        t.team_rewards = vec![-1.0; steps];
        t.terminated = vec![false; steps];
        t.truncated = vec![false; steps];
        t.can_act = vec![true; steps * n];
        t.policy_versions = vec![3; steps];
        if last {
            t.truncated[steps - 1] = true;
            t.final_observations = vec![FinalObservation { step: steps - 1, observations: vec![0.25; n * d] }];
        } else {
            t.next_observations = vec![0.75; n * d];
        }
        Chunk { header: ChunkHeader { run_id: 7, last_in_episode: last, ..ChunkHeader::default() }, trajectory: t }
    }

    #[test]
    fn chunks_round_trip_through_the_wire() {
        for last in [false, true] {
            let chunk = sample(5, last);
            let back = chunk_from_wire(chunk_to_wire(&chunk), &ModelConfig::default()).expect("valid chunk");
            assert_eq!(back, chunk);
        }
    }

    #[test]
    fn observations_as_bytes_are_what_a_packed_repeated_float_sends() {
        // Field 9 as `repeated float` (packed): tag (9 << 3 | 2), length, the floats' LE bytes.
        #[derive(Clone, PartialEq, prost::Message)]
        struct Packed {
            #[prost(float, repeated, tag = "9")]
            observations: Vec<f32>,
        }
        let values = vec![0.25f32, -1.5, 3.0e-7];
        let encoded = prost::Message::encode_to_vec(&Packed { observations: values.clone() });
        let wire = <v1::TrajectoryChunk as prost::Message>::decode(encoded.as_slice()).expect("decodes");
        assert_eq!(proto::f32s_from_le(&wire.observations), Some(values));
    }

    #[test]
    fn malformed_chunks_are_refused_with_the_field_named() {
        let mut wire = chunk_to_wire(&sample(5, true));
        wire.observations.truncate(wire.observations.len() - 4);
        let err = chunk_from_wire(wire, &ModelConfig::default()).expect_err("short observations");
        assert!(err.to_string().contains("observations"), "{err}");
        let mut wire = chunk_to_wire(&sample(5, false));
        wire.next_observations.truncate(wire.next_observations.len() - 1);
        let err = chunk_from_wire(wire, &ModelConfig::default()).expect_err("a torn float");
        assert_eq!(err.to_string(), "next_observations has 631 bytes, which is not a whole number of 4-byte floats");
        let mut wire = chunk_to_wire(&sample(5, true));
        wire.last_in_episode = false;
        assert!(matches!(chunk_from_wire(wire, &ModelConfig::default()), Err(ChunkError::LastFlag { .. })));
    }

    #[test]
    fn chunks_round_trip_through_shared_memory_frames_with_the_same_validation() {
        for last in [false, true] {
            let chunk = sample(5, last);
            let frame = with_frame_view(&chunk, |view| {
                let mut out = vec![0u8; proto::shm::encoded_len(view)];
                proto::shm::encode(view, &mut out);
                out
            });
            let proto::shm::Frame::Chunk(raw) = proto::shm::decode(&frame).expect("a frame") else {
                panic!("a chunk frame")
            };
            assert_eq!(chunk_from_frame(&raw, &ModelConfig::default()).expect("valid"), chunk);
            // The same validation as over gRPC: a torn episode is refused either way.
            let mut torn = chunk.clone();
            torn.trajectory.truncated[0] = true;
            let frame = with_frame_view(&torn, |view| {
                let mut out = vec![0u8; proto::shm::encoded_len(view)];
                proto::shm::encode(view, &mut out);
                out
            });
            let proto::shm::Frame::Chunk(raw) = proto::shm::decode(&frame).expect("a frame") else {
                panic!("a chunk frame")
            };
            let from_frame = chunk_from_frame(&raw, &ModelConfig::default()).expect_err("torn");
            let from_wire = chunk_from_wire(chunk_to_wire(&torn), &ModelConfig::default()).expect_err("torn");
            assert_eq!(from_frame.to_string(), from_wire.to_string());
        }
    }

    #[test]
    fn appended_chunks_shift_final_observation_steps() {
        let mut episode = sample(4, false).trajectory;
        append(&mut episode, sample(3, true).trajectory);
        assert_eq!(episode.len(), 7);
        assert_eq!(episode.final_observations[0].step, 6);
        episode.validate(0, &ModelConfig::default()).expect("a valid episode");
    }

    #[test]
    fn act_input_errors_name_the_problem() {
        assert_eq!(validate_act_input(&[0.0; 158], 79), Ok(2));
        assert!(matches!(validate_act_input(&[0.0; 80], 79), Err(ActInputError::Length { len: 80, .. })));
        let mut obs = vec![0.0; 158];
        obs[79 + 3] = f32::NAN;
        assert!(matches!(
            validate_act_input(&obs, 79),
            Err(ActInputError::NonFinite { observation: 1, feature: 3, .. })
        ));
    }
}
