//! `learner`: parse arguments, set up tracing (to stderr, so stdout carries only JSON lines),
//! install the SIGINT/SIGTERM handler that asks for a graceful stop, and call the library.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() -> ExitCode {
    let tuned = plumbing::alloc::keep_large_buffers();
    let cli = learner::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .init();
    let stop = match plumbing::process::stop_on_signals() {
        Ok(stop) => stop,
        Err(error) => {
            eprintln!("learner: cannot install the SIGINT/SIGTERM handler: {error}");
            return ExitCode::FAILURE;
        }
    };
    if !tuned {
        tracing::warn!("malloc settings refused; large buffers are mmap'd per allocation");
    }
    match learner::run(cli, &stop).map_err(anyhow::Error::from) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("learner: {error:#}");
            ExitCode::FAILURE
        }
    }
}
