//! glibc malloc settings for the processes that move trajectory chunks of megabytes.
//!
//! By default glibc serves an allocation above its mmap threshold (128 KiB, raised dynamically)
//! with a fresh `mmap` and gives freed memory at the top of the heap back to the kernel above
//! its trim threshold. A 600 s chunk is ~1.7 MB in several arrays, allocated and freed for every
//! message, so each one paid page faults and the kernel's zeroing of fresh pages: about a third
//! of `learner bench-transport`'s gRPC time went to `clear_page` and page faults. Raising both
//! thresholds keeps such buffers in the heap for reuse.

/// Largest allocation that still comes from the heap (glibc's maximum for the threshold).
const MMAP_THRESHOLD: libc::c_int = 32 << 20;
/// Free memory at the top of the heap kept before trimming.
const TRIM_THRESHOLD: libc::c_int = 256 << 20;

/// Applies the settings; call first thing in `main`. Returns whether glibc took both.
pub fn keep_large_buffers() -> bool {
    // SAFETY: mallopt only changes malloc's parameters; called before other threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    }
}
