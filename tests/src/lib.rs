//! Helpers shared by the integration tests: the project's configuration and a built world.

use actor::config::ActorConfig;
use actor::env::World;
use std::path::PathBuf;
use std::sync::Arc;

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The default configuration, `configs/actor.toml`, on the TraCI backend: tests in one binary
/// run in parallel threads, and libsumo holds one simulation per process (the libsumo backend
/// is checked against this one step by step in `actor/tests/backends.rs`).
pub fn config() -> ActorConfig {
    let mut config = ActorConfig::load(&root().join("configs/actor.toml")).expect("configs/actor.toml loads");
    config.sumo.backend = actor::config::Backend::Traci;
    config
}

/// The default world (the Athens 3 × 3 grid), built with real netconvert.
pub fn world() -> Arc<World> {
    World::build(config()).expect("the default world builds")
}
