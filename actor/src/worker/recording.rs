//! Recordings of the chunks a train worker sends (`actor train-worker --record FILE`), read back
//! by `actor replay`: a sequence of length-delimited `traffic.v1.TrajectoryChunk` messages, as
//! they went over the wire.

use std::path::{Path, PathBuf};

use prost::Message;
use proto::v1;

/// A recording that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The recording cannot be read.
    #[error("cannot read the recording {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A record of the file is not a chunk.
    #[error("{path}: record {index} (byte {offset}) is not a TrajectoryChunk: {message}")]
    Record {
        /// The file.
        path: PathBuf,
        /// Its index, from 0.
        index: usize,
        /// Where it starts.
        offset: usize,
        /// prost's reason.
        message: String,
    },
    /// The file holds no complete episode.
    #[error("{0}: no complete episode (a window-0 chunk through a last_in_episode chunk)")]
    NoEpisode(PathBuf),
}

/// The chunks of one recorded episode, in order.
pub type RecordedEpisode = Vec<v1::TrajectoryChunk>;

/// Reads a recording and keeps its complete episodes.
pub fn load_recording(path: &Path) -> Result<Vec<RecordedEpisode>, RecordingError> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Read { path: path.to_path_buf(), source })?;
    let mut rest: &[u8] = &bytes;
    let (mut episodes, mut current): (Vec<RecordedEpisode>, RecordedEpisode) = (Vec::new(), Vec::new());
    let mut index = 0;
    while !rest.is_empty() {
        let offset = bytes.len() - rest.len();
        let chunk = v1::TrajectoryChunk::decode_length_delimited(&mut rest).map_err(|e| RecordingError::Record {
            path: path.to_path_buf(),
            index,
            offset,
            message: e.to_string(),
        })?;
        index += 1;
        let continues = current
            .last()
            .is_some_and(|last| last.episode_id == chunk.episode_id && last.window_index + 1 == chunk.window_index);
        if chunk.window_index == 0 {
            current = vec![chunk];
        } else if continues {
            current.push(chunk);
        } else {
            current.clear();
            continue;
        }
        if current.last().is_some_and(|c| c.last_in_episode) {
            episodes.push(std::mem::take(&mut current));
        }
    }
    if episodes.is_empty() {
        return Err(RecordingError::NoEpisode(path.to_path_buf()));
    }
    Ok(episodes)
}

/// Appends `chunk` to a recording, as it goes over the wire.
pub fn record(out: &mut impl std::io::Write, chunk: &v1::TrajectoryChunk) -> std::io::Result<()> {
    out.write_all(&chunk.encode_length_delimited_to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wire(episode_id: u64, window_index: u32, last: bool) -> v1::TrajectoryChunk {
        v1::TrajectoryChunk {
            episode_id,
            window_index,
            last_in_episode: last,
            team_rewards: vec![0.0; 3],
            ..Default::default()
        }
    }

    #[test]
    fn only_whole_episodes_are_kept_and_bad_records_are_named() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let path = dir.path().join("chunks.bin");
        let mut out = Vec::new();
        // The tail of an episode whose start was not recorded, one whole episode, a partial one.
        for chunk in [wire(4, 1, true), wire(5, 0, false), wire(5, 1, true), wire(6, 0, false)] {
            record(&mut out, &chunk).expect("in memory");
        }
        std::fs::write(&path, &out).expect("written");
        let episodes = load_recording(&path).expect("a recording");
        assert_eq!(episodes.len(), 1);
        assert_eq!(episodes[0].iter().map(|c| (c.episode_id, c.window_index)).collect::<Vec<_>>(), [(5, 0), (5, 1)]);

        out.extend_from_slice(&[0x05, 0xFF]);
        std::fs::write(&path, &out).expect("written");
        let error = load_recording(&path).expect_err("a truncated record");
        assert!(error.to_string().contains("record 4 (byte"), "{error}");
        std::fs::write(&path, b"").expect("written");
        assert!(matches!(load_recording(&path), Err(RecordingError::NoEpisode(_))));
    }
}
