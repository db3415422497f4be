//! Who this worker is when many identical copies run: replicas of one container spec (compose
//! `--scale`, a Swarm service, a Kubernetes Deployment) get the same command line, so their
//! names and seeds come from the host name, which the orchestrator makes unique per container.

use std::path::Path;

/// Where Linux reports the host name (the container's, inside a container).
const HOSTNAME_FILE: &str = "/proc/sys/kernel/hostname";

/// The seed given on the command line: a number, or `host` for one drawn from the host name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeedChoice {
    /// This seed.
    Fixed(u64),
    /// A seed derived from the host name (same host name, same seed).
    Host,
}

impl std::str::FromStr for SeedChoice {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        if text == "host" {
            return Ok(Self::Host);
        }
        text.parse()
            .map(Self::Fixed)
            .map_err(|_| format!("`{text}` is neither a seed (an unsigned integer) nor `host`"))
    }
}

/// Errors of reading the host name.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// The host name could not be read.
    #[error("reading the host name from {path}: {source}")]
    Read {
        /// The file read.
        path: String,
        /// What failed.
        source: std::io::Error,
    },
    /// The host name is empty.
    #[error("the host name in {path} is empty")]
    Empty {
        /// The file read.
        path: String,
    },
}

/// This host's name.
pub fn host_name() -> Result<String, HostError> {
    read_host_name(Path::new(HOSTNAME_FILE))
}

fn read_host_name(path: &Path) -> Result<String, HostError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| HostError::Read { path: path.display().to_string(), source })?;
    let name = text.trim();
    if name.is_empty() {
        return Err(HostError::Empty { path: path.display().to_string() });
    }
    Ok(name.to_owned())
}

impl SeedChoice {
    /// The seed: the fixed one, or the 64-bit FNV-1a hash of the host name.
    pub fn resolve(self) -> Result<u64, HostError> {
        match self {
            Self::Fixed(seed) => Ok(seed),
            Self::Host => Ok(seed_of_name(&host_name()?)),
        }
    }
}

/// The 64-bit FNV-1a hash of `name` (stable across builds and platforms, unlike `DefaultHasher`).
pub fn seed_of_name(name: &str) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    name.bytes().fold(OFFSET, |hash, byte| (hash ^ u64::from(byte)).wrapping_mul(PRIME))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_numbers_or_host_and_other_text_is_refused() {
        assert_eq!("7".parse::<SeedChoice>(), Ok(SeedChoice::Fixed(7)));
        assert_eq!("host".parse::<SeedChoice>(), Ok(SeedChoice::Host));
        let err = "-1".parse::<SeedChoice>().expect_err("negative");
        assert!(err.contains("`-1` is neither a seed"), "{err}");
    }

    #[test]
    fn host_seeds_are_stable_and_differ_between_names() {
        // FNV-1a reference values: the empty string hashes to the offset basis, "a" to 0xaf63dc4c8601ec8c.
        assert_eq!(seed_of_name(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(seed_of_name("a"), 0xaf63_dc4c_8601_ec8c);
        assert_ne!(seed_of_name("3f2a9c1b7d10"), seed_of_name("8e41d07a55c2"));
    }

    #[test]
    fn a_missing_or_empty_host_name_file_is_an_error_naming_it() {
        let dir = std::env::temp_dir().join(format!("host-name-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let missing = dir.join("missing");
        let err = read_host_name(&missing).expect_err("missing");
        assert!(err.to_string().contains("missing"), "{err}");
        let empty = dir.join("empty");
        std::fs::write(&empty, "\n").expect("write");
        assert!(matches!(read_host_name(&empty), Err(HostError::Empty { .. })));
        std::fs::write(&empty, "box-1\n").expect("write");
        assert_eq!(read_host_name(&empty).expect("a name"), "box-1");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
