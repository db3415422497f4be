//! `learner`: parse arguments, set up tracing (to stderr, so stdout carries only JSON lines),
//! install the SIGINT/SIGTERM handler that asks for a graceful stop, and call the library.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Parser;
use tracing_subscriber::EnvFilter;

/// Set by SIGINT or SIGTERM; training stops after the current update and writes a checkpoint.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn request_stop(_signal: libc::c_int) {
    // An atomic store is async-signal-safe.
    STOP.store(true, Ordering::Relaxed);
}

fn install_stop_handler() {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only performs an atomic store, which is async-signal-safe, and
        // `signal` is given a valid signal number and a function of the right C signature.
        unsafe {
            libc::signal(signal, request_stop as *const () as libc::sighandler_t);
        }
    }
}

fn main() -> ExitCode {
    let tuned = plumbing::alloc::keep_large_buffers();
    let cli = learner::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .init();
    install_stop_handler();
    if !tuned {
        tracing::warn!("malloc settings refused; large buffers are mmap'd per allocation");
    }
    match learner::run(cli, &STOP).map_err(anyhow::Error::from) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("learner: {error:#}");
            ExitCode::FAILURE
        }
    }
}
