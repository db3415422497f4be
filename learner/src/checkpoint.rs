//! Atomic checkpoints and exact resume.
//!
//! Layout under a checkpoint root:
//!
//! ```text
//! ROOT/LATEST                 name of the newest complete checkpoint, e.g. "update-00000010"
//! ROOT/update-00000010/
//!     config.toml             the resolved run config (model, PPO and driver settings)
//!     model.bpk               the network's parameters (burnpack, with parameter ids)
//!     optimizer.bpk           Adam's state, keyed by parameter id
//!     learner.json            policy version, update and sample counters, learner RNG state
//!     driver.json             the driver's own state (environments, driver RNG, step counter)
//!     anchor.bpk              the frozen anchor policy's parameters, when the run has one
//!                             (`ppo.anchor_coef`)
//! ```
//!
//! A checkpoint is written into `ROOT/.update-…​.tmp/` and published atomically by
//! [`policy::checkpoint::publish`], which keeps the two newest.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::OptimizerRecord;
use burn::store::ModuleRecord;
use policy::checkpoint::{
    CONFIG_FILE, LEARNER_FILE, MODEL_FILE, fresh_tmp, publish, read_bytes, read_string, resolve, write_synced,
};
use policy::config::ModelConfig;
use policy::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::config::PpoConfig;
use crate::error::{CheckpointError, LearnerError};
use crate::ppo::{Counters, PpoLearner};

/// Format version written to `learner.json`.
const FORMAT_VERSION: u32 = 1;
const OPTIMIZER_FILE: &str = "optimizer.bpk";
const DRIVER_FILE: &str = "driver.json";
const ANCHOR_FILE: &str = "anchor.bpk";

/// The learner's small state, as stored in `learner.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct LearnerState {
    format_version: u32,
    counters: Counters,
    rng: [u64; 4],
}

/// What a checkpoint holds besides the learner, as read back.
#[derive(Debug, Clone)]
pub struct CheckpointFiles {
    /// The checkpoint directory that was read.
    pub path: PathBuf,
    /// Contents of `config.toml`.
    pub config_toml: String,
    /// Contents of `driver.json`.
    pub driver_json: String,
}

/// Writes a checkpoint of `learner` with the driver's `config_toml` and `driver_json` under
/// `root`, atomically. Returns the checkpoint's directory.
pub fn save(root: &Path, learner: &PpoLearner, config_toml: &str, driver_json: &str) -> Result<PathBuf, LearnerError> {
    let name = format!("update-{:08}", learner.counters().updates);
    let tmp = fresh_tmp(root, &name)?;

    let record_err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CheckpointError::Record { path, source }
    };
    let model_path = tmp.join(MODEL_FILE);
    let model_bytes = learner.model().clone().into_record().into_bytes().map_err(record_err(&model_path))?;
    write_synced(&model_path, &model_bytes)?;
    let optim_path = tmp.join(OPTIMIZER_FILE);
    let optim_bytes = learner.optimizer().into_bytes().map_err(record_err(&optim_path))?;
    write_synced(&optim_path, &optim_bytes)?;
    if let Some(anchor) = learner.anchor() {
        let anchor_path = tmp.join(ANCHOR_FILE);
        let anchor_bytes = anchor.clone().into_record().into_bytes().map_err(record_err(&anchor_path))?;
        write_synced(&anchor_path, &anchor_bytes)?;
    }
    let state =
        LearnerState { format_version: FORMAT_VERSION, counters: learner.counters(), rng: learner.rng().state() };
    let state_path = tmp.join(LEARNER_FILE);
    let state_json = serde_json::to_string_pretty(&state)
        .map_err(|e| CheckpointError::Format { path: state_path.clone(), message: e.to_string() })?;
    write_synced(&state_path, state_json.as_bytes())?;
    write_synced(&tmp.join(CONFIG_FILE), config_toml.as_bytes())?;
    write_synced(&tmp.join(DRIVER_FILE), driver_json.as_bytes())?;
    publish(root, &tmp, &name, "update-").map_err(LearnerError::from)
}

/// Reads the driver's files of the checkpoint at `path` (a root or a checkpoint directory).
pub fn read_files(path: &Path) -> Result<CheckpointFiles, LearnerError> {
    let dir = resolve(path)?;
    Ok(CheckpointFiles {
        config_toml: read_string(&dir.join(CONFIG_FILE))?,
        driver_json: read_string(&dir.join(DRIVER_FILE))?,
        path: dir,
    })
}

/// Rebuilds the learner of the checkpoint directory `dir` with the configs its driver resolved
/// from `config.toml`.
pub fn load_learner(dir: &Path, model_config: ModelConfig, ppo: PpoConfig) -> Result<PpoLearner, LearnerError> {
    let state_path = dir.join(LEARNER_FILE);
    let state: LearnerState = serde_json::from_str(&read_string(&state_path)?)
        .map_err(|e| CheckpointError::Format { path: state_path.clone(), message: e.to_string() })?;
    if state.format_version != FORMAT_VERSION {
        return Err(CheckpointError::Format {
            path: state_path,
            message: format!("format version {} is not {FORMAT_VERSION}", state.format_version),
        }
        .into());
    }
    let read_record = |path: &Path| -> Result<ModuleRecord, LearnerError> {
        let record = ModuleRecord::from_bytes(read_bytes(path)?);
        Ok(record.map_err(|source| CheckpointError::Record { path: path.to_path_buf(), source })?)
    };
    let model_record = read_record(&dir.join(MODEL_FILE))?;
    let optim_path = dir.join(OPTIMIZER_FILE);
    let optim_record = OptimizerRecord::from_bytes(read_bytes(&optim_path)?)
        .map_err(|source| CheckpointError::Record { path: optim_path.clone(), source })?;
    let anchor_path = dir.join(ANCHOR_FILE);
    let anchor_record = anchor_path.is_file().then(|| read_record(&anchor_path)).transpose()?;
    PpoLearner::from_parts(
        model_config,
        ppo,
        model_record,
        optim_record,
        anchor_record,
        Rng::from_state(state.rng),
        state.counters,
    )
}
