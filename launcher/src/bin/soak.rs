//! `soak`: the chaos soak (see `launcher::soak`). Exit status 0 when every check passed.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() -> ExitCode {
    let args = launcher::soak::SoakArgs::parse();
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .init();
    let stop = match plumbing::process::stop_on_signals() {
        Ok(stop) => stop,
        Err(error) => {
            eprintln!("soak: installing the signal handler: {error}");
            return ExitCode::FAILURE;
        }
    };
    match launcher::soak::run(args, &stop) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => {
            eprintln!("soak: a check failed (see the check lines above)");
            ExitCode::FAILURE
        }
        Err(error) => {
            eprintln!("soak: {error:#}");
            ExitCode::FAILURE
        }
    }
}
