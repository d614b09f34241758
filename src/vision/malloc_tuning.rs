//! Keeps tract's per-frame intermediate tensors out of fresh `mmap`s.
//!
//! tract allocates every intermediate tensor of a run anew (the largest, 64×120×212 f32, is 6.5 MB).
//! glibc serves blocks above its mmap threshold with a fresh `mmap` and returns them with `munmap`
//! on free, so every frame page-faults ~20 MB of zeroed pages back in: measured with perf, 10–12 %
//! of single-thread inference time was the kernel's page-fault and page-clearing paths, and the
//! median went 37 ms → 27.5 ms once the blocks stayed in the heap. Raising the mmap threshold and
//! the trim threshold keeps the freed blocks in the heap for the next frame. The cost is a process
//! that holds its peak heap (tens of MB) instead of returning it — the daemon's steady state anyway.
//!
//! Process-wide and idempotent; a no-op off glibc (musl and others have their own policies).

/// Largest block glibc will serve from the heap rather than `mmap` after this call: glibc's
/// ceiling on 64-bit (`DEFAULT_MMAP_THRESHOLD_MAX`, 32 MiB); it refuses anything above.
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;
/// Free heap top glibc keeps instead of trimming it back to the kernel.
pub const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;

/// Applies the thresholds once; returns whether glibc accepted them.
pub fn keep_large_blocks_in_heap() -> bool {
    use std::sync::OnceLock;
    static APPLIED: OnceLock<bool> = OnceLock::new();
    *APPLIED.get_or_init(apply)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes allocator parameters; it is safe to call at any time.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_accepts_the_thresholds_and_a_second_call_is_harmless() {
        assert!(keep_large_blocks_in_heap());
        assert!(keep_large_blocks_in_heap());
    }
}
