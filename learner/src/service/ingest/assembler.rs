//! One stream's chunks into complete episodes: buffered until the chunk that ends the episode,
//! a restart (window 0) discards the partial one, a chunk that does not continue it is an orphan.

use plumbing::convert::{Chunk, append};
use policy::rollout::Trajectory;

/// A complete episode of one run.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The run that produced it.
    pub run_id: u64,
    /// Its number within the run.
    pub episode_id: u64,
    /// The actor's name.
    pub actor_id: String,
    /// All its steps.
    pub trajectory: Trajectory,
}

/// One run and episode, with a step count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeRef {
    /// The run.
    pub run_id: u64,
    /// The episode within the run.
    pub episode_id: u64,
    /// Steps held.
    pub steps: usize,
}

/// What [`StreamAssembler::push`] did with a chunk.
#[derive(Debug)]
pub enum Pushed {
    /// The chunk completed an episode.
    Complete(Box<Episode>),
    /// The chunk was buffered.
    Buffered,
    /// The chunk did not continue the buffered episode and was dropped.
    Orphan,
}

/// The buffered episode of one stream.
#[derive(Debug)]
struct Pending {
    episode_id: u64,
    next_window: u32,
    trajectory: Trajectory,
}

/// Assembles one stream's chunks into episodes.
#[derive(Debug, Default)]
pub struct StreamAssembler {
    pending: Option<Pending>,
    run_id: u64,
    actor_id: String,
}

impl StreamAssembler {
    /// Takes the next chunk of the stream; `discarded` receives a partial episode it replaced.
    /// `max_steps` bounds an episode's length (a longer one is discarded as it grows).
    pub fn push(&mut self, chunk: Chunk, max_steps: usize, discarded: &mut Option<EpisodeRef>) -> Pushed {
        let Chunk { header, trajectory } = chunk;
        self.run_id = header.run_id;
        self.actor_id = header.actor_id;
        let continues = matches!(&self.pending,
            Some(p) if p.episode_id == header.episode_id && p.next_window == header.window_index);
        if header.window_index == 0 || !continues {
            *discarded = self.discard();
            if header.window_index != 0 {
                return Pushed::Orphan;
            }
            self.pending =
                Some(Pending { episode_id: header.episode_id, next_window: 0, trajectory: Trajectory::default() });
        }
        // Just set or checked above.
        let pending = self.pending.as_mut().expect("an episode is buffered");
        append(&mut pending.trajectory, trajectory);
        pending.next_window += 1;
        if pending.trajectory.len() > max_steps {
            *discarded = self.discard();
            return Pushed::Orphan;
        }
        if header.last_in_episode {
            // Buffered just above.
            let p = self.pending.take().expect("an episode is buffered");
            return Pushed::Complete(Box::new(Episode {
                run_id: self.run_id,
                episode_id: p.episode_id,
                actor_id: self.actor_id.clone(),
                trajectory: p.trajectory,
            }));
        }
        Pushed::Buffered
    }

    /// Drops the buffered episode, if any, and says which it was.
    pub fn discard(&mut self) -> Option<EpisodeRef> {
        self.pending.take().map(|p| EpisodeRef {
            run_id: self.run_id,
            episode_id: p.episode_id,
            steps: p.trajectory.len(),
        })
    }

    /// The buffered episode's id and steps.
    pub fn pending(&self) -> Option<(u64, usize)> {
        self.pending.as_ref().map(|p| (p.episode_id, p.trajectory.len()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use plumbing::convert::{Chunk, ChunkHeader};

    fn chunk(episode_id: u64, window_index: u32, last: bool) -> Chunk {
        let mut t = Trajectory::new(1, 2);
        t.observations = vec![0.0; 2];
        t.actions = vec![0];
        t.behaviour_log_probs = vec![0.0];
        t.values = vec![0.0];
        t.team_rewards = vec![0.0];
        t.terminated = vec![false];
        t.truncated = vec![last];
        t.can_act = vec![true];
        t.policy_versions = vec![0];
        Chunk {
            header: ChunkHeader { run_id: 1, episode_id, window_index, last_in_episode: last, ..Default::default() },
            trajectory: t,
        }
    }

    #[test]
    fn only_complete_episodes_leave_and_restarts_discard_partials() {
        let mut a = StreamAssembler::default();
        let mut d = None;
        assert!(matches!(a.push(chunk(0, 0, false), 100, &mut d), Pushed::Buffered));
        assert!(matches!(a.push(chunk(0, 1, false), 100, &mut d), Pushed::Buffered));
        // The actor restarted its episode: episode 0 is discarded.
        assert!(matches!(a.push(chunk(1, 0, false), 100, &mut d), Pushed::Buffered));
        assert_eq!(d.take(), Some(EpisodeRef { run_id: 1, episode_id: 0, steps: 2 }));
        match a.push(chunk(1, 1, true), 100, &mut d) {
            Pushed::Complete(e) => assert_eq!((e.episode_id, e.trajectory.len()), (1, 2)),
            other => panic!("expected a complete episode, got {other:?}"),
        }
        // A chunk from the middle of an episode never seen from its start is an orphan.
        assert!(matches!(a.push(chunk(2, 3, true), 100, &mut d), Pushed::Orphan));
        assert!(d.is_none());
        assert!(a.discard().is_none());
    }
}
