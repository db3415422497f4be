//! Atomic estimator checkpoints, exact resume, and the training log.
//!
//! Layout under a checkpoint root (the `--checkpoint-dir`):
//!
//! ```text
//! ROOT/LATEST                     name of the newest complete checkpoint, e.g. "iteration-00000012"
//! ROOT/iteration-00000012/
//!     config.toml                 the EstimatorConfig (an `[estimator]` table)
//!     model.bpk                   π_ψ's parameters (burnpack, with parameter ids)
//!     optimizer.bpk               Adam's state, keyed by parameter id
//!     estimator.json              format version, counters, both RNG states, the reward
//!                                 statistics, the replay buffer and how many of it are fresh
//! ROOT/training.csv               one row per iteration (below)
//! ```
//!
//! As the learner's: written into `ROOT/.iteration-….tmp/`, every file synced, renamed into
//! place, then `LATEST` replaced through `LATEST.tmp` and a rename; the two newest are kept. A
//! checkpoint holds everything the next iteration depends on, so a resumed estimator continues
//! bit-exactly (a test checks the parameters after further iterations).
//!
//! `training.csv` has the header
//! `iteration,tuples,trained_on,mean_reward_s,w0,w1,w2,w3,w4,w5,w6,w7,entropy,loss,reward_mean_s,reward_std_s,grad_norm`:
//! the iteration (= estimator version after it), the new tuples it took in, the tuples it trained
//! on, their mean window reward (total waiting time, vehicle-seconds), the mean mixture weights
//! of the new tuples (the decisions since the previous iteration, groups 0–7), the mean
//! Dirichlet entropy (nats) and loss over its minibatches, the running reward mean and standard
//! deviation (the normalisation, vehicle-seconds) and the mean gradient norm before clipping.
//! (`w0`…`w{K-1}` for an estimator over K groups: a scenario's derived ones.) Plot `w0`…`w7` against `iteration` for the estimator's mean weights over training. On resume
//! the rows after the resumed iteration are removed.

use std::collections::VecDeque;
use std::fs;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::OptimizerRecord;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use policy::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::config::EstimatorConfig;
use crate::error::EstimatorError;
use crate::estimator::{Counters, Estimator, RunningStats, Tuple, adam};
use crate::model::EstimatorNet;
use plumbing::events::{IterationStats, TrainingRow, read_training_log};

const FORMAT_VERSION: u32 = 1;
const LATEST: &str = "LATEST";
const CONFIG_FILE: &str = "config.toml";
const MODEL_FILE: &str = "model.bpk";
const OPTIMIZER_FILE: &str = "optimizer.bpk";
const STATE_FILE: &str = "estimator.json";
/// The training log's file name under the root.
pub const TRAINING_LOG: &str = "training.csv";
const PREFIX: &str = "iteration-";

/// The small state, as stored in `estimator.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct State {
    format_version: u32,
    counters: Counters,
    train_rng: [u64; 4],
    sample_rng: [u64; 4],
    rewards: RunningStats,
    buffer: Vec<Tuple>,
    fresh: usize,
    last: Option<IterationStats>,
}

/// `[estimator]` as a table of its own.
#[derive(Serialize, Deserialize)]
struct ConfigFile {
    estimator: EstimatorConfig,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> EstimatorError + '_ {
    move |source| EstimatorError::Io { path: path.to_path_buf(), source }
}

/// Writes a checkpoint of `estimator` under `root`, atomically; returns its directory.
pub fn save(root: &Path, estimator: &Estimator) -> Result<PathBuf, EstimatorError> {
    fs::create_dir_all(root).map_err(io(root))?;
    let name = format!("{PREFIX}{:08}", estimator.version());
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let record = |path: &Path| {
        let path = path.to_path_buf();
        move |source| EstimatorError::Record { path, source }
    };
    let model_path = tmp.join(MODEL_FILE);
    let model = estimator.net.clone().into_record().into_bytes().map_err(record(&model_path))?;
    write_synced(&model_path, &model)?;
    let optim_path = tmp.join(OPTIMIZER_FILE);
    let optim = estimator.optim.into_bytes().map_err(record(&optim_path))?;
    write_synced(&optim_path, &optim)?;
    let state = State {
        format_version: FORMAT_VERSION,
        counters: estimator.counters,
        train_rng: estimator.train_rng.state(),
        sample_rng: estimator.sample_rng.state(),
        rewards: estimator.rewards,
        buffer: estimator.buffer.iter().cloned().collect(),
        fresh: estimator.fresh,
        last: estimator.last.clone(),
    };
    let state_path = tmp.join(STATE_FILE);
    let json = serde_json::to_string(&state)
        .map_err(|e| EstimatorError::Format { path: state_path.clone(), message: e.to_string() })?;
    write_synced(&state_path, json.as_bytes())?;
    let config = toml::to_string(&ConfigFile { estimator: estimator.config.clone() })
        .map_err(crate::error::ConfigError::from)?;
    write_synced(&tmp.join(CONFIG_FILE), config.as_bytes())?;
    let dir = policy::checkpoint::publish(root, &tmp, &name, PREFIX).map_err(policy::PolicyError::from)?;
    Ok(dir)
}

/// Resolves `path` to a checkpoint directory: a root with `LATEST`, or a checkpoint itself.
pub fn resolve(path: &Path) -> Result<PathBuf, EstimatorError> {
    let latest = path.join(LATEST);
    if latest.exists() {
        let name = fs::read_to_string(&latest).map_err(io(&latest))?;
        return Ok(path.join(name.trim()));
    }
    if path.join(STATE_FILE).exists() {
        return Ok(path.to_path_buf());
    }
    Err(EstimatorError::Format {
        path: path.to_path_buf(),
        message: format!("neither {LATEST} nor {STATE_FILE} found"),
    })
}

/// Loads the estimator of the checkpoint at `path` (a root or a checkpoint directory) with its
/// saved configuration. Returns it with the directory read.
pub fn load(path: &Path) -> Result<(Estimator, PathBuf), EstimatorError> {
    let dir = resolve(path)?;
    let config_path = dir.join(CONFIG_FILE);
    let text = fs::read_to_string(&config_path).map_err(io(&config_path))?;
    let config: ConfigFile = toml::from_str(&text)
        .map_err(|source| crate::error::ConfigError::Parse { path: config_path.clone(), source })?;
    let config = config.estimator;
    config.validate()?;
    let state_path = dir.join(STATE_FILE);
    let text = fs::read_to_string(&state_path).map_err(io(&state_path))?;
    let state: State = serde_json::from_str(&text)
        .map_err(|e| EstimatorError::Format { path: state_path.clone(), message: e.to_string() })?;
    if state.format_version != FORMAT_VERSION {
        return Err(EstimatorError::Format {
            path: state_path,
            message: format!("format version {} is not {FORMAT_VERSION}", state.format_version),
        });
    }
    let record = |path: &Path| {
        let path = path.to_path_buf();
        move |source| EstimatorError::Record { path, source }
    };
    let model_path = dir.join(MODEL_FILE);
    let model = ModuleRecord::from_bytes(read_bytes(&model_path)?).map_err(record(&model_path))?;
    let optim_path = dir.join(OPTIMIZER_FILE);
    let optim = OptimizerRecord::from_bytes(read_bytes(&optim_path)?).map_err(record(&optim_path))?;
    let device = burn::prelude::Device::flex().autodiff();
    // The initial weights are replaced by the record, so their RNG stream does not matter.
    let net = EstimatorNet::init(&config, &device, &mut Rng::seed_from_u64(0))
        .try_load_record(model)
        .map_err(record(&model_path))?;
    let optim = adam(&config).load_record(optim);
    let mut estimator = Estimator::from_parts(
        config,
        device,
        net,
        optim,
        Rng::from_state(state.train_rng),
        Rng::from_state(state.sample_rng),
    );
    estimator.counters = state.counters;
    estimator.rewards = state.rewards;
    estimator.buffer = VecDeque::from(state.buffer);
    estimator.fresh = state.fresh.min(estimator.buffer.len());
    estimator.last = state.last;
    Ok((estimator, dir))
}

/// Appends `stats` to `ROOT/training.csv` (writing the header first when the file is new; a
/// log over another number of groups is refused).
pub fn append_training_log(root: &Path, stats: &IterationStats) -> Result<(), EstimatorError> {
    fs::create_dir_all(root).map_err(io(root))?;
    let path = root.join(TRAINING_LOG);
    let row = TrainingRow::of(stats);
    let new = !path.exists();
    if !new {
        let header = fs::read_to_string(&path).map_err(io(&path))?.lines().next().unwrap_or_default().to_owned();
        if header != TrainingRow::header(row.weights.len()).join(",") {
            return Err(EstimatorError::Format {
                path,
                message: format!(
                    "iteration {} has {} mean weights; the log's header is `{header}`",
                    stats.iteration,
                    row.weights.len()
                ),
            });
        }
    }
    let file = fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io(&path))?;
    let mut writer = csv::Writer::from_writer(file);
    if new {
        writer.write_record(TrainingRow::header(row.weights.len())).map_err(|e| csv_error(&path, e))?;
    }
    writer.write_record(row.fields()).map_err(|e| csv_error(&path, e))?;
    let file = writer.into_inner().map_err(|e| io(&path)(e.into_error()))?;
    file.sync_data().map_err(io(&path))
}

/// Keeps only the rows of `ROOT/training.csv` up to `iteration` (on resume).
pub fn truncate_training_log(root: &Path, iteration: u64) -> Result<(), EstimatorError> {
    let path = root.join(TRAINING_LOG);
    if !path.exists() {
        return Ok(());
    }
    let rows = read_training_log(&path).map_err(|(line, message)| EstimatorError::Format {
        path: path.clone(),
        message: format!("line {line}: {message}"),
    })?;
    let kept: Vec<&TrainingRow> = rows.iter().filter(|r| r.iteration <= iteration).collect();
    let Some(first) = kept.first() else {
        // No row: the log starts over.
        return fs::remove_file(&path).map_err(io(&path));
    };
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record(TrainingRow::header(first.weights.len())).map_err(|e| csv_error(&path, e))?;
    for row in &kept {
        writer.write_record(row.fields()).map_err(|e| csv_error(&path, e))?;
    }
    let text = writer.into_inner().map_err(|e| io(&path)(e.into_error()))?;
    let tmp = root.join(format!("{TRAINING_LOG}.tmp"));
    write_synced(&tmp, &text)?;
    fs::rename(&tmp, &path).map_err(io(&path))
}

/// A `training.csv` error, with the line where there is one.
fn csv_error(path: &Path, error: csv::Error) -> EstimatorError {
    let message = match error.position() {
        Some(p) => format!("line {}: {error}", p.line()),
        None => error.to_string(),
    };
    EstimatorError::Format { path: path.to_path_buf(), message }
}

fn read_bytes(path: &Path) -> Result<Bytes, EstimatorError> {
    Ok(Bytes::from_bytes_vec(fs::read(path).map_err(io(path))?))
}

fn write_synced(path: &Path, data: &[u8]) -> Result<(), EstimatorError> {
    policy::checkpoint::write_synced(path, data).map_err(|e| policy::PolicyError::from(e).into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(iteration: u64) -> IterationStats {
        IterationStats {
            iteration,
            tuples: 4,
            trained_on: 8,
            mean_reward_s: 1000.0 + iteration as f64,
            mean_weights: vec![0.125; plumbing::events::MIXED_GROUPS],
            entropy: -3.0,
            loss: 0.5,
            reward_mean_s: 900.0,
            reward_std_s: 50.0,
            grad_norm: 0.25,
        }
    }

    #[test]
    fn the_training_log_appends_rows_and_a_resume_cuts_it_back() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        for i in 1..=3 {
            append_training_log(dir.path(), &stats(i)).unwrap();
        }
        let path = dir.path().join(TRAINING_LOG);
        let text = fs::read_to_string(&path).unwrap();
        assert!(
            text.starts_with("iteration,tuples,trained_on,mean_reward_s,w0,w1,w2,w3,w4,w5,w6,w7,entropy,loss,"),
            "{text}"
        );
        assert_eq!(text.lines().count(), 4, "one header and three rows: {text}");

        truncate_training_log(dir.path(), 2).unwrap();
        let rows = read_training_log(&path).unwrap();
        assert_eq!(rows.iter().map(|r| r.iteration).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(rows[1], TrainingRow::of(&stats(2)));
        assert_eq!(rows[0].weights(), [0.125; plumbing::events::MIXED_GROUPS]);

        // A row that is not a number is named by its line.
        fs::write(
            &path,
            format!(
                "{}
x,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1
",
                text.lines().next().unwrap()
            ),
        )
        .unwrap();
        let error = truncate_training_log(dir.path(), 2).unwrap_err().to_string();
        assert!(error.contains("training.csv") && error.contains("line 2"), "{error}");

        // Weights of another length are refused, not written.
        let mut odd = stats(4);
        odd.mean_weights.pop();
        assert!(append_training_log(dir.path(), &odd).unwrap_err().to_string().contains("7 mean weights"));

        // A scenario's estimator over 3 derived groups logs w0-w2.
        let three = tempfile::tempdir().unwrap();
        let mut row = stats(1);
        row.mean_weights = vec![0.5, 0.25, 0.25];
        append_training_log(three.path(), &row).unwrap();
        let path = three.path().join(TRAINING_LOG);
        let text = fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("iteration,tuples,trained_on,mean_reward_s,w0,w1,w2,entropy,"), "{text}");
        assert_eq!(read_training_log(&path).unwrap(), vec![TrainingRow::of(&row)]);
    }
}
