//! Child processes and signals, the one way every binary of the system handles them.
//!
//! - [`die_with_parent`]: a child gets `PR_SET_PDEATHSIG = SIGKILL`, so it dies with its parent
//!   even after a `kill -9` of the parent. The kernel sends that signal when the *thread* that
//!   started the child exits, so start long-lived children from the thread that keeps them.
//! - [`terminate`] asks a child to stop (SIGTERM); [`reap`] waits for it up to a deadline and
//!   kills it after; [`wait_timeout`] only waits.
//! - [`stop_on_signals`]: SIGINT and SIGTERM set a flag that the process's stop path polls.
//! - [`random_token`]: a bearer token from the kernel's random source.

use std::io::Read;
use std::process::{Child, Command, ExitStatus};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// Makes the child that `command` starts die (SIGKILL) when the starting thread of this process
/// exits. No-op off Linux.
pub fn die_with_parent(command: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: the closure runs in the forked child before exec and only calls prctl, which
        // is async-signal-safe; it allocates nothing and touches no lock.
        unsafe {
            command.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = command;
}

/// Sends `signal` to `child` (which has not been reaped). Returns whether it was delivered.
pub fn signal(child: &Child, signal: libc::c_int) -> bool {
    let Ok(pid) = libc::pid_t::try_from(child.id()) else { return false };
    // SAFETY: kill(2) on the pid of a child of this process that has not been reaped, so the pid
    // cannot have been reused.
    unsafe { libc::kill(pid, signal) == 0 }
}

/// Asks `child` to stop: SIGTERM, which every binary of the system answers with a clean stop.
pub fn terminate(child: &Child) -> bool {
    signal(child, libc::SIGTERM)
}

/// Waits up to `timeout` for `child` to exit.
pub fn wait_timeout(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(status),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
            _ => return None,
        }
    }
}

/// Waits up to `timeout` for `child`, then kills and reaps it. `None`: it had to be killed.
pub fn reap(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    if let Some(status) = wait_timeout(child, timeout) {
        return Some(status);
    }
    tracing::warn!(pid = child.id(), ?timeout, "child did not stop in time; killing it");
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// A flag that SIGINT and SIGTERM set. Install it once, first thing in `main`.
pub fn stop_on_signals() -> std::io::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, stop.clone())?;
    }
    Ok(stop)
}

/// 32 hex characters from the kernel's random source.
pub fn random_token() -> std::io::Result<String> {
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_terminated_child_is_reaped_and_a_deaf_one_is_killed() {
        let mut polite = Command::new("sleep").arg("30").spawn().expect("sleep starts");
        assert!(terminate(&polite));
        let status = reap(&mut polite, Duration::from_secs(5)).expect("sleep stops on SIGTERM");
        assert!(!status.success());

        // A shell that ignores SIGTERM has to be killed.
        let mut deaf = Command::new("sh").args(["-c", "trap '' TERM; exec sleep 30"]).spawn().expect("sh starts");
        std::thread::sleep(Duration::from_millis(100));
        assert!(terminate(&deaf));
        assert_eq!(reap(&mut deaf, Duration::from_millis(300)), None);
        assert!(deaf.try_wait().expect("waitable").is_some(), "the killed child was reaped");
    }

    #[test]
    fn tokens_are_32_hex_characters_and_differ() {
        let (a, b) = (random_token().expect("a token"), random_token().expect("a token"));
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
