//! The allocator tuning keeps freed tensor-sized buffers for reuse: a loop that allocates, touches and
//! frees buffers of a training step's sizes faults its pages in once instead of every round. A test
//! file of its own, so that nothing else allocates in this process while it counts page faults.

#![cfg(all(target_os = "linux", target_env = "gnu"))]

use detr_pose_model::allocator::{Tuning, tune_for_tensors};

/// Minor page faults of the calling thread so far.
fn thread_faults() -> i64 {
    // SAFETY: getrusage writes one rusage struct, which we own.
    unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        assert_eq!(libc::getrusage(libc::RUSAGE_THREAD, &mut usage), 0);
        usage.ru_minflt
    }
}

/// Faults of `rounds` rounds of: allocate two buffers of each size, write every page, free them.
fn faults_of_rounds(rounds: usize) -> i64 {
    let sizes = [3 << 20, 12 << 20, 20 << 20, 7 << 20];
    let before = thread_faults();
    for round in 0..rounds {
        let mut held: Vec<Vec<u8>> = Vec::new();
        for &size in &sizes {
            for _ in 0..2 {
                let mut buffer = Vec::<u8>::with_capacity(size);
                // Touch every page (as an op writing its output does).
                buffer.resize(size, round as u8 + 1);
                held.push(buffer);
            }
        }
        std::hint::black_box(&held);
    }
    thread_faults() - before
}

#[test]
fn freed_buffers_are_reused_instead_of_faulted_in_again() {
    let pages_per_round = 2 * (3 + 12 + 20 + 7) * (1 << 20) / 4096;
    let untuned = faults_of_rounds(8);
    assert_eq!(tune_for_tensors(), Tuning::Applied);
    faults_of_rounds(1); // the heap grows to the working set once
    let tuned = faults_of_rounds(8);
    eprintln!("8 rounds of {pages_per_round} pages: {untuned} faults untuned, {tuned} tuned");
    // glibc's defaults hand large blocks back to the system, so rounds fault their pages in again
    // (measured: 95 248 faults, 4.4 rounds' worth); tuned, the working set stays mapped and later
    // rounds fault next to nothing (measured: 0).
    assert!(
        untuned > 2 * pages_per_round as i64,
        "untuned: {untuned} faults for 8 rounds of {pages_per_round} pages"
    );
    assert!(
        tuned < pages_per_round as i64 / 4,
        "tuned: {tuned} faults for 8 rounds of {pages_per_round} pages (untuned {untuned})"
    );
}
