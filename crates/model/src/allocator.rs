//! The C allocator tuned for tensor work: freed buffers stay mapped and are handed out again.
//!
//! Every op of a training step writes a fresh output buffer, and one step of `lite` frees and refills
//! hundreds of megabytes. glibc's defaults return large freed blocks to the system (`munmap` above the
//! mmap threshold, heap trimming above the trim threshold), so the next step's buffers arrive as fresh
//! pages, each faulted in and zeroed by the kernel on first touch (in a virtual machine a first
//! touch can fault on the host too). [`tune_for_tensors`] raises both thresholds with `mallopt` so
//! that blocks up to [`MMAP_THRESHOLD_BYTES`] come from the heap and freed memory is kept for
//! reuse: measured in docs/benchmarks.md ("The allocator keeps freed buffers", issue 21), it removes
//! three quarters of the page faults of a training step and shortens a one-replica step by a
//! quarter.
//!
//! Transparent huge pages for the heap cannot be asked for at run time: they are a glibc tunable read
//! at process start (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`). Measured on top of this tuning they
//! remove nearly every remaining fault but no more time, so nothing here sets them.
//!
//! A no-op off glibc (musl, macOS, Windows), and when the environment variable
//! [`OPT_OUT_ENV`] is `system` (glibc's defaults, for measuring the difference).

/// Blocks up to this size come from the heap, not from their own mapping: 32 MiB, the largest value
/// glibc accepts on 64-bit systems (half its 64 MiB arena heap).
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;

/// Free memory at the top of the heap is returned to the system only above this (2 GiB - 1, the
/// largest `int`): in practice never during a run.
pub const TRIM_THRESHOLD_BYTES: i32 = i32::MAX;

/// Each heap extension asks for this much more than needed (256 MiB of address space, faulted in
/// only when used), so a growing step extends the heap a few times rather than at every op.
pub const TOP_PAD_BYTES: i32 = 256 << 20;

/// Set to `system` to keep glibc's allocator defaults.
pub const OPT_OUT_ENV: &str = "DETR_POSE_MALLOC";

/// What [`tune_for_tensors`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tuning {
    /// glibc's thresholds are set as this module describes.
    Applied,
    /// [`OPT_OUT_ENV`] asked for glibc's defaults.
    OptedOut,
    /// Not glibc: nothing to tune.
    Unsupported,
    /// glibc refused a setting (its `mallopt` returned 0).
    Refused(&'static str),
}

/// Tunes the process's C allocator for tensor work (see the module doc). Call it first thing in
/// `main`, before threads start; calling it again is harmless.
pub fn tune_for_tensors() -> Tuning {
    if std::env::var(OPT_OUT_ENV).is_ok_and(|v| v == "system") {
        return Tuning::OptedOut;
    }
    apply()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> Tuning {
    let settings = [
        (
            libc::M_MMAP_THRESHOLD,
            MMAP_THRESHOLD_BYTES,
            "M_MMAP_THRESHOLD",
        ),
        (
            libc::M_TRIM_THRESHOLD,
            TRIM_THRESHOLD_BYTES,
            "M_TRIM_THRESHOLD",
        ),
        (libc::M_TOP_PAD, TOP_PAD_BYTES, "M_TOP_PAD"),
    ];
    for (param, value, name) in settings {
        // SAFETY: mallopt takes a parameter number and a value and only changes the allocator's
        // global settings (under its own lock); it reads no memory of ours.
        if unsafe { libc::mallopt(param, value) } == 0 {
            return Tuning::Refused(name);
        }
    }
    Tuning::Applied
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> Tuning {
    Tuning::Unsupported
}
