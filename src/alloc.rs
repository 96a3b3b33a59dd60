//! Settings of mimalloc, the global allocator of the `offsafe` binary and of the benches.

// mimalloc v3's `mi_option_purge_delay` (mimalloc.h's option enum; libmimalloc-sys names the
// option after it, `mi_option_use_numa_nodes`, but not this one). The check below fails the
// build if a newer libmimalloc-sys moves the enum.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
const _: () = assert!(libmimalloc_sys::mi_option_use_numa_nodes == MI_OPTION_PURGE_DELAY + 1);

/// Keeps the pages mimalloc frees instead of returning them to the OS after its 10 ms default.
/// A training update frees and re-allocates the same large buffers every few milliseconds;
/// with purging, the kernel faulted in and zeroed ≈ 50,000 fresh pages per 100 VOCE updates
/// (≈ 11 % of the update's CPU time in `perf`), which this removes. The cost: the process's
/// resident memory stays at its peak. Call once, early in `main`.
pub fn keep_freed_pages() {
    // SAFETY: sets one of mimalloc's options (a process-wide integer it reads when it purges).
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}
