//! A TraCI client in pure Rust, layered like a small server:
//! - [`storage`]: big-endian values, strings and the command length prefix, in and out;
//! - [`connection`]: a TCP connection that reads and writes length-prefixed messages;
//! - [`commands`]: typed commands and their replies (status blocks, get and subscription results);
//! - [`process`]: the SUMO child process (free port, seed, handshake, killed on drop).
//!
//! Every malformed, short or unexpected reply is a [`TraciError`], never a panic.

pub mod commands;
pub mod connection;
pub mod process;
pub mod storage;

pub use commands::Client;
pub use storage::DecodeError;

use std::path::PathBuf;

/// Anything that can go wrong talking to SUMO; every variant can be recovered from by restarting.
#[derive(Debug, thiserror::Error)]
pub enum TraciError {
    #[error("malformed reply from SUMO: {0}")]
    Decode(#[from] DecodeError),
    #[error("SUMO rejected command 0x{command:02x}: {message}")]
    Rejected { command: u8, message: String },
    #[error("SUMO did not reply within {seconds} s (hang)")]
    Timeout { seconds: f64 },
    #[error("SUMO closed the connection{status}")]
    Closed { status: String },
    #[error("socket error talking to SUMO: {0}")]
    Io(std::io::Error),
    #[error("cannot start SUMO {program}: {source}")]
    Spawn { program: PathBuf, source: std::io::Error },
    #[error("SUMO did not accept a connection within {seconds} s{detail}")]
    Connect { seconds: f64, detail: String },
    #[error("SUMO speaks TraCI API {got} ({name}); this client needs {expected}")]
    Version { expected: i32, got: i32, name: String },
}
