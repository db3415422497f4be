//! The Docker engine as the compose and Swarm tests drive it: commands that must succeed, their
//! output, `docker inspect`, the engine's version (or why it cannot be used), and the image built
//! from this test run's release binaries.

use std::process::{Command, Output};

use crate::{binary, root};

/// Runs `command`, panicking with its output unless it succeeds.
pub fn run(command: &mut Command) -> Output {
    let output = command.output().unwrap_or_else(|e| panic!("{command:?} did not start: {e}"));
    assert!(
        output.status.success(),
        "{command:?} failed ({}):\n{}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Standard output, trimmed.
pub fn text(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).trim().to_owned()
}

/// `docker <args>`, which must succeed; its trimmed output.
pub fn docker(args: &[&str]) -> String {
    text(&run(Command::new("docker").args(args)))
}

/// `docker inspect --format FORMAT ID`.
pub fn inspect(id: &str, format: &str) -> String {
    docker(&["inspect", "--format", format, id])
}

/// The engine's server version, or why no engine answers.
pub fn engine() -> Result<String, String> {
    match Command::new("docker").args(["info", "--format", "{{.ServerVersion}}"]).output() {
        Ok(o) if o.status.success() => Ok(text(&o)),
        Ok(o) => Err(format!("no Docker engine answers `docker info`: {}", String::from_utf8_lossy(&o.stderr).trim())),
        Err(e) => Err(format!("`docker` cannot be started: {e}")),
    }
}

/// Builds the service's image as `tag` from the release binaries this test run was built with
/// (`deploy/build-image.sh`); returns the script's JSON line.
pub fn build_image(tag: &str) -> String {
    let bin_dir = binary("actor").parent().expect("target/release").to_path_buf();
    text(&run(Command::new(root().join("deploy/build-image.sh"))
        .args(["--tag", tag, "--bin-dir"])
        .arg(&bin_dir)
        .current_dir(root())))
}
