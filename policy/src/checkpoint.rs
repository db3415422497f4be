//! Checkpoint folders on disk: atomic publication under a root with `LATEST`, and loading a
//! policy (model config and weights only) from a checkpoint the learner wrote.
//!
//! A checkpoint is written into `ROOT/.NAME.tmp/`, every file synced, then renamed into place,
//! and only then is `ROOT/LATEST` replaced (written to `LATEST.tmp` and renamed). A crash at any
//! point leaves the previous checkpoint and `LATEST` intact. The two newest checkpoints are kept.
//! The learner and the scheduler's estimator both save through [`publish`].

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;

use crate::config::ModelConfig;
use crate::error::{CheckpointError, ConfigError, PolicyError};
use crate::inference::Policy;
use crate::rng::Rng;

/// Checkpoints kept under a root (older ones are deleted after a successful save).
const KEEP: usize = 2;
/// The file under a checkpoint root that names the newest complete checkpoint.
pub const LATEST: &str = "LATEST";
/// The run config the learner resolved, TOML (its `[model]` table is the model's config).
pub const CONFIG_FILE: &str = "config.toml";
/// The network's parameters (burnpack, with parameter ids).
pub const MODEL_FILE: &str = "model.bpk";
/// The learner's counters and RNG; its presence marks a learner checkpoint directory.
pub const LEARNER_FILE: &str = "learner.json";

/// Resolves `path` to a checkpoint directory: either a root with `LATEST`, or a checkpoint
/// directory itself.
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    let latest = path.join(LATEST);
    if latest.exists() {
        let name =
            fs::read_to_string(&latest).map_err(|source| CheckpointError::Io { path: latest.clone(), source })?;
        return Ok(path.join(name.trim()));
    }
    if path.join(LEARNER_FILE).exists() {
        return Ok(path.to_path_buf());
    }
    Err(CheckpointError::Format {
        path: path.to_path_buf(),
        message: format!("neither {LATEST} nor {LEARNER_FILE} found"),
    })
}

pub fn read_string(path: &Path) -> Result<String, CheckpointError> {
    fs::read_to_string(path).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

pub fn read_bytes(path: &Path) -> Result<Bytes, CheckpointError> {
    let data = fs::read(path).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })?;
    Ok(Bytes::from_bytes_vec(data))
}

/// Writes `data` to `path` and syncs it to disk.
pub fn write_synced(path: &Path, data: &[u8]) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io { path: path.to_path_buf(), source };
    let mut file = fs::File::create(path).map_err(io)?;
    file.write_all(data).map_err(io)?;
    file.sync_all().map_err(io)
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path)
        .and_then(|dir| dir.sync_all())
        .map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

/// Makes the fully written checkpoint folder `tmp` the checkpoint `root/name` atomically: syncs
/// it, renames it into place (replacing a checkpoint of the same name), points `root/LATEST` at it
/// through a synced temporary file and a rename, and keeps only the `KEEP` newest `prefix*`
/// folders.
pub fn publish(root: &Path, tmp: &Path, name: &str, prefix: &str) -> Result<PathBuf, CheckpointError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CheckpointError::Io { path, source }
    };
    sync_dir(tmp)?;
    let dir = root.join(name);
    if dir.exists() {
        // The same version saved twice (a periodic checkpoint, then the shutdown one).
        fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    fs::rename(tmp, &dir).map_err(io(&dir))?;
    let latest_tmp = root.join(format!("{LATEST}.tmp"));
    write_synced(&latest_tmp, format!("{name}\n").as_bytes())?;
    let latest = root.join(LATEST);
    fs::rename(&latest_tmp, &latest).map_err(io(&latest))?;
    sync_dir(root)?;
    prune(root, prefix)?;
    Ok(dir)
}

/// An empty `root/.NAME.tmp/` to write the checkpoint `name` into before [`publish`]: the root
/// is created, and a temporary folder a crash left behind is removed.
pub fn fresh_tmp(root: &Path, name: &str) -> Result<PathBuf, CheckpointError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| CheckpointError::Io { path, source }
    };
    fs::create_dir_all(root).map_err(io(root))?;
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    Ok(tmp)
}

/// Writes `policy` as a policy-only checkpoint `root/name` (published with `LATEST`, as the
/// learner's): `config.toml` as given (its `[model]` table must be `policy`'s config),
/// `model.bpk`, a `learner.json` holding only the policy version, and `notes` as
/// `provenance.json`. [`load_policy`], `actor evaluate` and `learner serve` read it; a training
/// resume does not (it has no optimizer state).
pub fn save_policy(
    root: &Path,
    name: &str,
    policy: &Policy,
    config_toml: &str,
    notes: &serde_json::Value,
) -> Result<PathBuf, PolicyError> {
    let tmp = fresh_tmp(root, name)?;
    let model_path = tmp.join(MODEL_FILE);
    let bytes = policy
        .model()
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|source| CheckpointError::Record { path: model_path.clone(), source })?;
    write_synced(&model_path, &bytes)?;
    write_synced(&tmp.join(CONFIG_FILE), config_toml.as_bytes())?;
    let state = serde_json::json!({ "counters": { "policy_version": policy.version() } });
    write_synced(&tmp.join(LEARNER_FILE), state.to_string().as_bytes())?;
    write_synced(&tmp.join("provenance.json"), format!("{notes:#}\n").as_bytes())?;
    Ok(publish(root, &tmp, name, name)?)
}

/// Deletes all but the `KEEP` newest `prefix*` directories.
fn prune(root: &Path, prefix: &str) -> Result<(), CheckpointError> {
    let entries = fs::read_dir(root).map_err(|source| CheckpointError::Io { path: root.to_path_buf(), source })?;
    let mut names: Vec<String> = entries
        .filter_map(Result::ok)
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| n.starts_with(prefix))
        .collect();
    // Zero-padded numbers sort lexicographically.
    names.sort();
    let excess = names.len().saturating_sub(KEEP);
    for name in &names[..excess] {
        let path = root.join(name);
        fs::remove_dir_all(&path).map_err(|source| CheckpointError::Io { path, source })?;
    }
    Ok(())
}

/// The part of `learner.json` a policy needs: the version of the weights. Every other field (the
/// trainer's counters, its RNG, the format version) is ignored.
#[derive(serde::Deserialize)]
struct SavedVersion {
    counters: SavedCounters,
}

#[derive(serde::Deserialize)]
struct SavedCounters {
    policy_version: u64,
}

/// Loads the policy of the checkpoint at `path` (a root with `LATEST`, or a checkpoint
/// directory) for inference: the `[model]` table of `config.toml`, the weights of `model.bpk` and
/// the policy version of `learner.json`. It reads nothing of the optimizer or of the trainer's
/// configuration, so checkpoints stay loadable when PPO or service fields change.
pub fn load_policy(path: &Path) -> Result<Policy, PolicyError> {
    let dir = resolve(path)?;
    let config_path = dir.join(CONFIG_FILE);
    let table: toml::Table = toml::from_str(&read_string(&config_path)?)
        .map_err(|source| ConfigError::Parse { path: config_path.clone(), source })?;
    let config = match table.get("model") {
        Some(model) => model
            .clone()
            .try_into::<ModelConfig>()
            .map_err(|source| ConfigError::Parse { path: config_path.clone(), source })?,
        None => ModelConfig::default(),
    };
    config.validate()?;
    let state_path = dir.join(LEARNER_FILE);
    let saved: SavedVersion = serde_json::from_str(&read_string(&state_path)?)
        .map_err(|e| CheckpointError::Format { path: state_path.clone(), message: e.to_string() })?;
    let model_path = dir.join(MODEL_FILE);
    let record = ModuleRecord::from_bytes(read_bytes(&model_path)?)
        .map_err(|source| CheckpointError::Record { path: model_path.clone(), source })?;
    let device = Device::flex();
    // The initial weights are replaced by the record, so their RNG stream does not matter.
    let model = config
        .init(&device, &mut Rng::seed_from_u64(0))
        .try_load_record(record)
        .map_err(|source| CheckpointError::Record { path: model_path, source })?;
    Ok(Policy::new(model, config, saved.counters.policy_version))
}
