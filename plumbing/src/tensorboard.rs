//! TensorBoard scalars: the event files `tensorboard --logdir` reads, written as a run trains.
//!
//! An events file (`events.out.tfevents.<seconds>.<host>.<pid>`) is a sequence of records, each
//! `u64` length (little-endian) · masked CRC-32C of those 8 bytes · the data · masked CRC-32C
//! of the data, where masking is `((crc >> 15) | (crc << 17)) + 0xa282ead8` (TFRecord's
//! framing). Each record's data is an `Event` protocol buffer ([`proto::tensorboard`]): the
//! first names the format (`brain.Event:2`), every other holds a `Summary` of scalar values at
//! one step.
//!
//! [`EventWriter`] writes one record per [`EventWriter::scalars`] call and flushes it at once,
//! so a TensorBoard that watches the folder shows a run while it trains. A run folder is one
//! run to TensorBoard whatever the files in it: a writer opened on a folder that already holds
//! events (a resumed run) starts a new file and drops, tag by tag, every step at or below the
//! last one written there, so no step appears twice (and two processes may share a folder, the
//! learner's and the scheduler's tags apart). [`read_records`] reads a file back up to its last
//! whole record (a crash may cut the last one) and checks every checksum.

use prost::Message;
use proto::tensorboard::{Event, Summary, event, summary};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What went wrong with an events file or folder.
#[derive(Debug, thiserror::Error)]
pub enum TensorboardError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: record {record} at byte {offset}: {what}")]
    Corrupt { path: PathBuf, record: usize, offset: u64, what: String },
}

/// The format name of the first record.
pub const FILE_VERSION: &str = "brain.Event:2";

/// CRC-32C (Castagnoli, reflected polynomial 0x82f63b78), as TFRecord checksums its records.
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut crc = i as u32;
            let mut k = 0;
            while k < 8 {
                crc = if crc & 1 == 1 { (crc >> 1) ^ 0x82f6_3b78 } else { crc >> 1 };
                k += 1;
            }
            table[i] = crc;
            i += 1;
        }
        table
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ u32::from(b)) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TFRecord's masked CRC-32C.
pub fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// One record framed: length, its checksum, the data, its checksum.
pub fn frame(data: &[u8]) -> Vec<u8> {
    let length = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&length);
    out.extend_from_slice(&masked_crc(&length).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// The data of every whole record of `path`, in order. A last record cut short (the writer
/// died mid-write) is left out; a checksum that does not match is an error.
pub fn read_records(path: &Path) -> Result<Vec<Vec<u8>>, TensorboardError> {
    let bytes = std::fs::read(path).map_err(|source| TensorboardError::Io { path: path.to_owned(), source })?;
    let mut records = Vec::new();
    let mut at = 0usize;
    while bytes.len() - at >= 12 {
        let corrupt = |what: &str| TensorboardError::Corrupt {
            path: path.to_owned(),
            record: records.len(),
            offset: at as u64,
            what: what.into(),
        };
        let length: [u8; 8] = bytes[at..at + 8].try_into().expect("8 bytes");
        let length_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        if masked_crc(&length) != length_crc {
            return Err(corrupt("the length's checksum does not match"));
        }
        let n = u64::from_le_bytes(length);
        let Some(end) = usize::try_from(n).ok().and_then(|n| (at + 12).checked_add(n)).and_then(|e| e.checked_add(4))
        else {
            return Err(corrupt("a length beyond any file"));
        };
        if end > bytes.len() {
            break; // cut short: the rest was never written
        }
        let data = &bytes[at + 12..end - 4];
        let data_crc = u32::from_le_bytes(bytes[end - 4..end].try_into().expect("4 bytes"));
        if masked_crc(data) != data_crc {
            return Err(corrupt("the data's checksum does not match"));
        }
        records.push(data.to_vec());
        at = end;
    }
    Ok(records)
}

/// One scalar read back: tag, step, value, wall time.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    pub tag: String,
    pub step: i64,
    pub value: f32,
    pub wall_time: f64,
}

/// The events files of a run folder, oldest first (their names start with the creation time).
pub fn event_files(dir: &Path) -> Result<Vec<PathBuf>, TensorboardError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(TensorboardError::Io { path: dir.to_owned(), source }),
    };
    let mut files: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("events.out.tfevents.")))
        .collect();
    files.sort();
    Ok(files)
}

/// Every scalar of every events file of `dir`, file by file in order.
pub fn read_scalars(dir: &Path) -> Result<Vec<Scalar>, TensorboardError> {
    let mut out = Vec::new();
    for path in event_files(dir)? {
        for (record, data) in read_records(&path)?.into_iter().enumerate() {
            let event = Event::decode(data.as_slice()).map_err(|e| TensorboardError::Corrupt {
                path: path.clone(),
                record,
                offset: 0,
                what: format!("not an Event: {e}"),
            })?;
            if let Some(event::What::Summary(summary)) = event.what {
                for value in summary.value {
                    if let Some(summary::value::Value::SimpleValue(v)) = value.value {
                        out.push(Scalar { tag: value.tag, step: event.step, value: v, wall_time: event.wall_time });
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Writes the scalars of one run folder (see the module documentation).
pub struct EventWriter {
    dir: PathBuf,
    /// The file and its path, created with the first record (a writer that writes nothing
    /// leaves no file).
    file: Option<(PathBuf, std::fs::File)>,
    /// Per tag, the last step earlier writers left in the folder: steps up to it are dropped.
    resumed_after: HashMap<String, i64>,
}

impl EventWriter {
    /// Opens a writer on `dir` (created if needed), after reading what the folder holds
    /// already; its file is made with the first record.
    pub fn open(dir: &Path) -> Result<Self, TensorboardError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| TensorboardError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut resumed_after: HashMap<String, i64> = HashMap::new();
        for s in read_scalars(dir)? {
            let last = resumed_after.entry(s.tag).or_insert(s.step);
            *last = (*last).max(s.step);
        }
        Ok(Self { dir: dir.to_owned(), file: None, resumed_after })
    }

    /// The file being written: none until the first record.
    pub fn path(&self) -> Option<&Path> {
        self.file.as_ref().map(|(path, _)| path.as_path())
    }

    /// The last step earlier writers left in the folder, over all tags, if any.
    pub fn resumed_after(&self) -> Option<i64> {
        self.resumed_after.values().copied().max()
    }

    /// Writes `values` at `step` as one record (nothing is written without a value to write);
    /// returns whether it wrote. A value is left out when its tag has a step at or above
    /// `step` from an earlier writer in the folder, or when it is not finite (TensorBoard
    /// draws no point for it anyway). The file's bytes go to the system at once.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> Result<bool, TensorboardError> {
        let value: Vec<summary::Value> = values
            .iter()
            .filter(|(tag, v)| v.is_finite() && self.resumed_after.get(*tag).is_none_or(|&last| step > last))
            .map(|&(tag, v)| summary::Value {
                tag: tag.into(),
                value: Some(summary::value::Value::SimpleValue(v as f32)),
            })
            .collect();
        if value.is_empty() {
            return Ok(false);
        }
        let event = Event { wall_time: wall_time(), step, what: Some(event::What::Summary(Summary { value })) };
        self.write(&event)?;
        Ok(true)
    }

    fn write(&mut self, event: &Event) -> Result<(), TensorboardError> {
        if self.file.is_none() {
            let now = wall_time();
            let host = hostname();
            let mut n = 0;
            let (path, mut file) = loop {
                // Unique even for two writers opened in the same second by one process.
                let name = format!("events.out.tfevents.{:010}.{host}.{}.{n}", now as u64, std::process::id());
                let path = self.dir.join(name);
                match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                    Ok(file) => break (path, file),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                    Err(source) => return Err(TensorboardError::Io { path, source }),
                }
            };
            let first = Event { wall_time: now, step: 0, what: Some(event::What::FileVersion(FILE_VERSION.into())) };
            file.write_all(&frame(&first.encode_to_vec()))
                .map_err(|source| TensorboardError::Io { path: path.clone(), source })?;
            self.file = Some((path, file));
        }
        let (path, file) = self.file.as_mut().expect("made above");
        // One write per record: a crash leaves at most one record cut short.
        file.write_all(&frame(&event.encode_to_vec()))
            .map_err(|source| TensorboardError::Io { path: path.clone(), source })
    }
}

fn wall_time() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_published_check_values() {
        // RFC 3720 (iSCSI), appendix B.4, and the CRC catalogue's check value.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62a8_ab43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46dd_794e);
        let descending: Vec<u8> = (0..32).rev().collect();
        assert_eq!(crc32c(&descending), 0x113f_db5c);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn a_record_is_framed_as_tfrecord_frames_it() {
        let framed = frame(b"abc");
        assert_eq!(framed.len(), 8 + 4 + 3 + 4);
        assert_eq!(&framed[..8], &3u64.to_le_bytes());
        let length_crc = u32::from_le_bytes(framed[8..12].try_into().unwrap());
        let crc = crc32c(&3u64.to_le_bytes());
        // TFRecord's formula as its documentation writes it, not as `masked_crc` does.
        #[allow(clippy::manual_rotate)]
        let expected = ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8);
        assert_eq!(length_crc, expected);
        assert_eq!(&framed[12..15], b"abc");
        assert_eq!(u32::from_le_bytes(framed[15..].try_into().unwrap()), masked_crc(b"abc"));
    }

    #[test]
    fn scalars_read_back_with_their_steps_and_a_cut_file_up_to_its_last_whole_record() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::open(dir.path()).unwrap();
        assert_eq!(writer.resumed_after(), None);
        assert!(!writer.scalars(5, &[("train/kl", f64::INFINITY)]).unwrap(), "nothing to write");
        assert!(writer.path().is_none() && event_files(dir.path()).unwrap().is_empty(), "no file for nothing");
        for step in [10, 20, 30] {
            assert!(writer.scalars(step, &[("train/reward", step as f64 / 10.0), ("train/kl", f64::NAN)]).unwrap());
        }
        let path = writer.path().expect("written").to_owned();
        drop(writer);
        let scalars = read_scalars(dir.path()).unwrap();
        let rewards: Vec<(i64, f32)> = scalars.iter().map(|s| (s.step, s.value)).collect();
        assert_eq!(rewards, vec![(10, 1.0), (20, 2.0), (30, 3.0)], "NaN left out, the rest in order");
        assert!(scalars.iter().all(|s| s.tag == "train/reward" && s.wall_time > 1.0e9));
        let first = Event::decode(read_records(&path).unwrap()[0].as_slice()).unwrap();
        assert_eq!(first.what, Some(event::What::FileVersion(FILE_VERSION.into())));

        // A crash mid-record: every byte count short of the whole last record reads the others.
        let bytes = std::fs::read(&path).unwrap();
        let last = read_records(&path).unwrap().last().unwrap().len() + 16;
        for cut in 1..last {
            std::fs::write(&path, &bytes[..bytes.len() - cut]).unwrap();
            let steps: Vec<i64> = read_scalars(dir.path()).unwrap().iter().map(|s| s.step).collect();
            assert_eq!(steps, vec![10, 20], "cut {cut} bytes from the end");
        }
        // A flipped bit is an error that names the file and the record, not a wrong value.
        let mut flipped = bytes.clone();
        let k = flipped.len() - 6;
        flipped[k] ^= 0x04;
        std::fs::write(&path, &flipped).unwrap();
        let e = read_scalars(dir.path()).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()) && e.contains("record 3") && e.contains("checksum"), "{e}");
    }

    #[test]
    fn a_resumed_run_appends_a_file_without_repeating_steps() {
        let dir = tempfile::tempdir().unwrap();
        let mut first = EventWriter::open(dir.path()).unwrap();
        for step in [100, 200, 300] {
            first.scalars(step, &[("x", 1.0)]).unwrap();
        }
        drop(first);
        // The resumed run restarts from its checkpoint at step 200 and redoes step 300; a tag
        // the folder has not seen (another process's) starts wherever it starts.
        let mut second = EventWriter::open(dir.path()).unwrap();
        assert_eq!(second.resumed_after(), Some(300));
        assert!(!second.scalars(300, &[("x", 2.0)]).unwrap(), "step 300 of x is in the folder already");
        assert!(second.scalars(400, &[("x", 2.0)]).unwrap());
        assert!(second.scalars(1, &[("y", 5.0), ("x", 9.0)]).unwrap());
        drop(second);
        assert_eq!(event_files(dir.path()).unwrap().len(), 2);
        let steps: Vec<(String, i64, f32)> =
            read_scalars(dir.path()).unwrap().into_iter().map(|s| (s.tag, s.step, s.value)).collect();
        let x = |step, value| ("x".to_owned(), step, value);
        assert_eq!(steps, vec![x(100, 1.0), x(200, 1.0), x(300, 1.0), x(400, 2.0), ("y".to_owned(), 1, 5.0)]);
    }
}
