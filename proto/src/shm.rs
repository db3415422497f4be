//! The shared-memory wire format of a trajectory chunk: one flat little-endian frame per
//! iceoryx2 sample, carrying exactly the fields of [`v1::TrajectoryChunk`] (same names, units
//! and lengths), so that both transports feed the learner the same message.
//!
//! Layout (offsets in bytes; every count is the length of its array, not checked here: the
//! learner validates a decoded chunk exactly as one that came over gRPC):
//!
//! | offset | field |
//! |---|---|
//! | 0 | magic `b"TRJ3"` |
//! | 4 | kind: u32, 1 = chunk, 2 = end of run (the actor stopped cleanly) |
//! | 8 | run_id u64 |
//! | 16 | episode_id u64 |
//! | 24 | start_time_s f64 |
//! | 32 | window_index u32 |
//! | 36 | last_in_episode u32 (0 or 1) |
//! | 40 | num_agents u32 |
//! | 44 | obs_dim u32 |
//! | 48 | demonstration u32 (0 or 1) |
//! | 52 | 14 u32 counts: actor_id bytes, observations, actions, expert_actions, behaviour_log_probs, values, team_rewards, agent_rewards, terminated, truncated, can_act, policy_versions, final_observations, next_observations |
//! | 108 | the arrays in that order: UTF-8 bytes; f32; u32; u32; f32; f32; f32; f32; u8 (0/1) ×3; u64; per final observation (step u32, length u32, f32 × length); f32 |
//!
//! An end-of-run frame is the 108-byte header with kind 2 and every count 0. (Older frames are
//! refused by their magic: `TRJ1`, without the demonstration flag and the expert actions, and
//! `TRJ2`, without the agent rewards.)

#[cfg(doc)]
use crate::v1;

/// First four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"TRJ3";
/// Bytes before the arrays.
pub const HEADER_BYTES: usize = 108;
const KIND_CHUNK: u32 = 1;
const KIND_END_OF_RUN: u32 = 2;

/// A chunk to encode, borrowing its arrays (no copy before the frame is written).
#[derive(Debug, Clone, Copy)]
pub struct ChunkView<'a> {
    /// As in [`v1::TrajectoryChunk`].
    pub actor_id: &'a str,
    /// As in [`v1::TrajectoryChunk`].
    pub run_id: u64,
    /// As in [`v1::TrajectoryChunk`].
    pub episode_id: u64,
    /// As in [`v1::TrajectoryChunk`].
    pub window_index: u32,
    /// As in [`v1::TrajectoryChunk`], sim-seconds.
    pub start_time_s: f64,
    /// As in [`v1::TrajectoryChunk`].
    pub last_in_episode: bool,
    /// As in [`v1::TrajectoryChunk`].
    pub num_agents: u32,
    /// As in [`v1::TrajectoryChunk`].
    pub obs_dim: u32,
    /// `[T, N, obs_dim]`.
    pub observations: &'a [f32],
    /// `[T, N]`.
    pub actions: &'a [u32],
    /// `[T, N]` or empty.
    pub expert_actions: &'a [u32],
    /// As in [`v1::TrajectoryChunk`].
    pub demonstration: bool,
    /// `[T, N]`, nats.
    pub behaviour_log_probs: &'a [f32],
    /// `[T, N]`.
    pub values: &'a [f32],
    /// `[T]`.
    pub team_rewards: &'a [f32],
    /// `[T, N]` or empty.
    pub agent_rewards: &'a [f32],
    /// `[T]`.
    pub terminated: &'a [bool],
    /// `[T]`.
    pub truncated: &'a [bool],
    /// `[T, N]`.
    pub can_act: &'a [bool],
    /// `[T]`.
    pub policy_versions: &'a [u64],
    /// (step, observations `[N, obs_dim]`) per truncated step.
    pub final_observations: &'a [(u32, &'a [f32])],
    /// `[N, obs_dim]` or empty.
    pub next_observations: &'a [f32],
}

/// Why a frame could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The frame does not start with [`MAGIC`].
    #[error("not a trajectory frame (magic {0:?})")]
    Magic([u8; 4]),
    /// Unknown kind.
    #[error("unknown frame kind {0}")]
    Kind(u32),
    /// The frame ends before `field` does.
    #[error("frame of {len} bytes ends inside {field} (needs {needed} bytes from offset {offset})")]
    Truncated {
        /// The field being read.
        field: &'static str,
        /// Where it starts.
        offset: usize,
        /// Its size.
        needed: usize,
        /// The frame's size.
        len: usize,
    },
    /// Bytes follow the last array.
    #[error("{0} bytes follow the frame's last array")]
    Trailing(usize),
    /// A flag byte is neither 0 nor 1.
    #[error("{field}[{index}] is {value}, not a boolean 0 or 1")]
    Bool {
        /// The array.
        field: &'static str,
        /// The element.
        index: usize,
        /// Its value.
        value: u8,
    },
    /// actor_id is not UTF-8.
    #[error("actor_id is not UTF-8")]
    Utf8,
}

/// Bytes of the frame of `chunk`.
pub fn encoded_len(chunk: &ChunkView<'_>) -> usize {
    HEADER_BYTES
        + chunk.actor_id.len()
        + 4 * (chunk.observations.len()
            + chunk.actions.len()
            + chunk.expert_actions.len()
            + chunk.behaviour_log_probs.len()
            + chunk.values.len()
            + chunk.team_rewards.len()
            + chunk.agent_rewards.len()
            + chunk.next_observations.len())
        + chunk.terminated.len()
        + chunk.truncated.len()
        + chunk.can_act.len()
        + 8 * chunk.policy_versions.len()
        + chunk.final_observations.iter().map(|(_, o)| 8 + 4 * o.len()).sum::<usize>()
}

/// Writes `chunk`'s frame into `out`, which must be exactly [`encoded_len`] bytes long.
///
/// # Panics
/// When `out` has another length (a caller bug: the length is computed from the same view).
pub fn encode(chunk: &ChunkView<'_>, out: &mut [u8]) {
    assert_eq!(out.len(), encoded_len(chunk), "frame buffer of the wrong size");
    let mut w = Writer { out, at: 0 };
    w.bytes(&MAGIC);
    w.u32(KIND_CHUNK);
    w.u64(chunk.run_id);
    w.u64(chunk.episode_id);
    w.bytes(&chunk.start_time_s.to_le_bytes());
    w.u32(chunk.window_index);
    w.u32(u32::from(chunk.last_in_episode));
    w.u32(chunk.num_agents);
    w.u32(chunk.obs_dim);
    w.u32(u32::from(chunk.demonstration));
    for count in [
        chunk.actor_id.len(),
        chunk.observations.len(),
        chunk.actions.len(),
        chunk.expert_actions.len(),
        chunk.behaviour_log_probs.len(),
        chunk.values.len(),
        chunk.team_rewards.len(),
        chunk.agent_rewards.len(),
        chunk.terminated.len(),
        chunk.truncated.len(),
        chunk.can_act.len(),
        chunk.policy_versions.len(),
        chunk.final_observations.len(),
        chunk.next_observations.len(),
    ] {
        w.u32(count as u32);
    }
    w.bytes(chunk.actor_id.as_bytes());
    w.f32s(chunk.observations);
    w.words(chunk.actions.iter().map(|x| x.to_le_bytes()), chunk.actions.len());
    w.words(chunk.expert_actions.iter().map(|x| x.to_le_bytes()), chunk.expert_actions.len());
    w.f32s(chunk.behaviour_log_probs);
    w.f32s(chunk.values);
    w.f32s(chunk.team_rewards);
    w.f32s(chunk.agent_rewards);
    for flags in [chunk.terminated, chunk.truncated, chunk.can_act] {
        w.words(flags.iter().map(|&b| [u8::from(b)]), flags.len());
    }
    w.words(chunk.policy_versions.iter().map(|x| x.to_le_bytes()), chunk.policy_versions.len());
    for (step, observations) in chunk.final_observations {
        w.u32(*step);
        w.u32(observations.len() as u32);
        w.f32s(observations);
    }
    w.f32s(chunk.next_observations);
    debug_assert_eq!(w.at, w.out.len());
}

/// The frame that says run `run_id` ended cleanly.
pub fn end_of_run(run_id: u64) -> [u8; HEADER_BYTES] {
    let mut out = [0u8; HEADER_BYTES];
    let mut w = Writer { out: &mut out, at: 0 };
    w.bytes(&MAGIC);
    w.u32(KIND_END_OF_RUN);
    w.u64(run_id);
    out
}

/// A chunk frame read in place: every array is a slice of the frame's bytes, already checked
/// for length (and, for flags, for 0/1), so a reader copies each exactly once into its own types.
#[derive(Debug, Clone, PartialEq)]
pub struct RawChunk<'a> {
    /// As in [`v1::TrajectoryChunk`].
    pub actor_id: &'a str,
    /// As in [`v1::TrajectoryChunk`].
    pub run_id: u64,
    /// As in [`v1::TrajectoryChunk`].
    pub episode_id: u64,
    /// As in [`v1::TrajectoryChunk`].
    pub window_index: u32,
    /// As in [`v1::TrajectoryChunk`], sim-seconds.
    pub start_time_s: f64,
    /// As in [`v1::TrajectoryChunk`].
    pub last_in_episode: bool,
    /// As in [`v1::TrajectoryChunk`].
    pub num_agents: u32,
    /// As in [`v1::TrajectoryChunk`].
    pub obs_dim: u32,
    /// Little-endian f32, `[T, N, obs_dim]`.
    pub observations: &'a [u8],
    /// Little-endian u32, `[T, N]`.
    pub actions: &'a [u8],
    /// Little-endian u32, `[T, N]` or empty.
    pub expert_actions: &'a [u8],
    /// As in [`v1::TrajectoryChunk`].
    pub demonstration: bool,
    /// Little-endian f32, `[T, N]`.
    pub behaviour_log_probs: &'a [u8],
    /// Little-endian f32, `[T, N]`.
    pub values: &'a [u8],
    /// Little-endian f32, `[T]`.
    pub team_rewards: &'a [u8],
    /// Little-endian f32, `[T, N]` or empty.
    pub agent_rewards: &'a [u8],
    /// 0/1 bytes, `[T]`.
    pub terminated: &'a [u8],
    /// 0/1 bytes, `[T]`.
    pub truncated: &'a [u8],
    /// 0/1 bytes, `[T, N]`.
    pub can_act: &'a [u8],
    /// Little-endian u64, `[T]`.
    pub policy_versions: &'a [u8],
    /// (step, little-endian f32 observations `[N, obs_dim]`) per truncated step.
    pub final_observations: Vec<(u32, &'a [u8])>,
    /// Little-endian f32, `[N, obs_dim]` or empty.
    pub next_observations: &'a [u8],
}

/// What a frame holds, read in place.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant, reason = "read and consumed at once, never stored")]
pub enum Frame<'a> {
    /// A trajectory chunk.
    Chunk(RawChunk<'a>),
    /// The run's actor stopped cleanly.
    EndOfRun {
        /// The run.
        run_id: u64,
    },
}

/// Reads a frame in place.
pub fn decode(frame: &[u8]) -> Result<Frame<'_>, FrameError> {
    let mut r = Reader { frame, at: 0 };
    let magic: [u8; 4] = r.take("magic", 4)?.try_into().expect("4 bytes");
    if magic != MAGIC {
        return Err(FrameError::Magic(magic));
    }
    let kind = r.u32("kind")?;
    let run_id = r.u64("run_id")?;
    match kind {
        KIND_CHUNK => {}
        KIND_END_OF_RUN => return Ok(Frame::EndOfRun { run_id }),
        other => return Err(FrameError::Kind(other)),
    }
    let episode_id = r.u64("episode_id")?;
    let start_time_s = f64::from_le_bytes(r.take("start_time_s", 8)?.try_into().expect("8 bytes"));
    let window_index = r.u32("window_index")?;
    let last_in_episode = r.u32("last_in_episode")?;
    let last_in_episode = match last_in_episode {
        0 => false,
        1 => true,
        value => return Err(FrameError::Bool { field: "last_in_episode", index: 0, value: value.min(255) as u8 }),
    };
    let num_agents = r.u32("num_agents")?;
    let obs_dim = r.u32("obs_dim")?;
    let demonstration = match r.u32("demonstration")? {
        0 => false,
        1 => true,
        value => return Err(FrameError::Bool { field: "demonstration", index: 0, value: value.min(255) as u8 }),
    };
    let mut counts = [0usize; 14];
    for count in &mut counts {
        *count = r.u32("counts")? as usize;
    }
    let [
        actor_len,
        obs,
        actions,
        experts,
        log_probs,
        values,
        rewards,
        agent_rewards,
        terminated,
        truncated,
        can_act,
        versions,
        finals,
        next,
    ] = counts;
    let actor_id = std::str::from_utf8(r.take("actor_id", actor_len)?).map_err(|_| FrameError::Utf8)?;
    let observations = r.words("observations", obs, 4)?;
    let actions = r.words("actions", actions, 4)?;
    let expert_actions = r.words("expert_actions", experts, 4)?;
    let behaviour_log_probs = r.words("behaviour_log_probs", log_probs, 4)?;
    let values = r.words("values", values, 4)?;
    let team_rewards = r.words("team_rewards", rewards, 4)?;
    let agent_rewards = r.words("agent_rewards", agent_rewards, 4)?;
    let terminated = r.bools("terminated", terminated)?;
    let truncated = r.bools("truncated", truncated)?;
    let can_act = r.bools("can_act", can_act)?;
    let policy_versions = r.words("policy_versions", versions, 8)?;
    let mut final_observations = Vec::with_capacity(finals.min(1024));
    for _ in 0..finals {
        let step = r.u32("final_observations[].step")?;
        let len = r.u32("final_observations[].observations")? as usize;
        final_observations.push((step, r.words("final_observations[].observations", len, 4)?));
    }
    let next_observations = r.words("next_observations", next, 4)?;
    if r.at != frame.len() {
        return Err(FrameError::Trailing(frame.len() - r.at));
    }
    Ok(Frame::Chunk(RawChunk {
        actor_id,
        run_id,
        episode_id,
        window_index,
        start_time_s,
        last_in_episode,
        num_agents,
        obs_dim,
        observations,
        actions,
        expert_actions,
        demonstration,
        behaviour_log_probs,
        values,
        team_rewards,
        agent_rewards,
        terminated,
        truncated,
        can_act,
        policy_versions,
        final_observations,
        next_observations,
    }))
}

/// The f32 values of a little-endian slice (a multiple of 4 bytes, as [`decode`] checks).
pub fn le_f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

/// The u32 values of a little-endian slice.
pub fn le_u32s(bytes: &[u8]) -> Vec<u32> {
    bytes.chunks_exact(4).map(le_u32).collect()
}

/// The u64 values of a little-endian slice.
pub fn le_u64s(bytes: &[u8]) -> Vec<u64> {
    bytes.chunks_exact(8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).collect()
}

/// The flags of a checked 0/1 slice.
pub fn flags(bytes: &[u8]) -> Vec<bool> {
    bytes.iter().map(|&b| b == 1).collect()
}

fn le_u32(b: &[u8]) -> u32 {
    u32::from_le_bytes(b.try_into().expect("4 bytes"))
}

struct Writer<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        self.out[self.at..self.at + b.len()].copy_from_slice(b);
        self.at += b.len();
    }

    fn u32(&mut self, x: u32) {
        self.bytes(&x.to_le_bytes());
    }

    fn u64(&mut self, x: u64) {
        self.bytes(&x.to_le_bytes());
    }

    fn f32s(&mut self, xs: &[f32]) {
        self.words(xs.iter().map(|x| x.to_le_bytes()), xs.len());
    }

    /// Writes `n` fixed-size items.
    fn words<const K: usize>(&mut self, items: impl Iterator<Item = [u8; K]>, n: usize) {
        let dst = &mut self.out[self.at..self.at + K * n];
        for (d, item) in dst.chunks_exact_mut(K).zip(items) {
            d.copy_from_slice(&item);
        }
        self.at += K * n;
    }
}

struct Reader<'a> {
    frame: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, field: &'static str, needed: usize) -> Result<&'a [u8], FrameError> {
        let end = self.at.checked_add(needed).filter(|&e| e <= self.frame.len()).ok_or(FrameError::Truncated {
            field,
            offset: self.at,
            needed,
            len: self.frame.len(),
        })?;
        let bytes = &self.frame[self.at..end];
        self.at = end;
        Ok(bytes)
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, FrameError> {
        Ok(le_u32(self.take(field, 4)?))
    }

    fn u64(&mut self, field: &'static str) -> Result<u64, FrameError> {
        Ok(u64::from_le_bytes(self.take(field, 8)?.try_into().expect("8 bytes")))
    }

    /// `n` items of `width` bytes each.
    fn words(&mut self, field: &'static str, n: usize, width: usize) -> Result<&'a [u8], FrameError> {
        self.take(field, n.saturating_mul(width))
    }

    /// `n` flag bytes, each 0 or 1.
    fn bools(&mut self, field: &'static str, n: usize) -> Result<&'a [u8], FrameError> {
        let bytes = self.take(field, n)?;
        match bytes.iter().position(|&b| b > 1) {
            Some(index) => Err(FrameError::Bool { field, index, value: bytes[index] }),
            None => Ok(bytes),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Observations, actions, decision mask, policy versions and final observations.
    type Parts = (Vec<f32>, Vec<u32>, Vec<bool>, Vec<u64>, Vec<f32>);

    fn view_parts() -> Parts {
        let obs: Vec<f32> = (0..3 * 2 * 4).map(|i| i as f32 * 0.5).collect();
        (obs, vec![1, 2, 3, 4, 5, 6], vec![true, false, true, true, false, true], vec![7, 7, 8], vec![0.25; 8])
    }

    #[test]
    fn frames_round_trip_and_refuse_damage() {
        let (obs, actions, can_act, versions, fin) = view_parts();
        let finals = [(2u32, fin.as_slice())];
        let view = ChunkView {
            actor_id: "actor-0",
            run_id: 42,
            episode_id: 3,
            window_index: 1,
            start_time_s: 600.0,
            last_in_episode: true,
            num_agents: 2,
            obs_dim: 4,
            observations: &obs,
            actions: &actions,
            expert_actions: &[0, 2, 3, 3, 5, 7],
            demonstration: true,
            behaviour_log_probs: &[-1.0; 6],
            values: &[0.5; 6],
            team_rewards: &[-3.0, -2.0, -1.0],
            agent_rewards: &[-1.5, -1.5, -1.0, -1.0, -0.5, -0.5],
            terminated: &[false; 3],
            truncated: &[false, false, true],
            can_act: &can_act,
            policy_versions: &versions,
            final_observations: &finals,
            next_observations: &[],
        };
        let mut out = vec![0u8; encoded_len(&view)];
        encode(&view, &mut out);
        let Frame::Chunk(chunk) = decode(&out).expect("a valid frame") else { panic!("a chunk frame") };
        assert_eq!((chunk.run_id, chunk.episode_id, chunk.window_index), (42, 3, 1));
        assert_eq!(chunk.actor_id, "actor-0");
        assert_eq!(le_f32s(chunk.observations), obs);
        assert_eq!(le_u32s(chunk.actions), actions);
        assert_eq!(le_u32s(chunk.expert_actions), vec![0, 2, 3, 3, 5, 7]);
        assert!(chunk.demonstration);
        assert_eq!(le_f32s(chunk.agent_rewards), vec![-1.5, -1.5, -1.0, -1.0, -0.5, -0.5]);
        assert_eq!(flags(chunk.can_act), can_act);
        assert_eq!(le_u64s(chunk.policy_versions), versions);
        let finals: Vec<(u32, Vec<f32>)> = chunk.final_observations.iter().map(|&(s, o)| (s, le_f32s(o))).collect();
        assert_eq!(finals, vec![(2, fin.clone())]);
        assert!(chunk.last_in_episode && chunk.next_observations.is_empty());

        assert!(matches!(decode(&out[..out.len() - 1]), Err(FrameError::Truncated { .. })));
        let mut bad = out.clone();
        bad.push(0);
        assert_eq!(decode(&bad), Err(FrameError::Trailing(1)));
        let mut bad = out.clone();
        let can_act_at = out.len() - 8 * 3 - (8 + 4 * 8) - 6;
        bad[can_act_at] = 7;
        assert_eq!(decode(&bad), Err(FrameError::Bool { field: "can_act", index: 0, value: 7 }));
        let mut bad = out.clone();
        bad[48] = 2;
        assert_eq!(decode(&bad), Err(FrameError::Bool { field: "demonstration", index: 0, value: 2 }));
        assert_eq!(decode(&end_of_run(9)), Ok(Frame::EndOfRun { run_id: 9 }));
        assert!(matches!(decode(b"nope"), Err(FrameError::Magic(_))));
    }
}
