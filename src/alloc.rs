//! Hints to the global allocator. The `msder` binary runs on mimalloc (see src/main.rs); this library links it too,
//! so the hints are harmless no-ops for programs that use another allocator.

use mimalloc as _;

extern "C" {
    /// From the mimalloc library the `mimalloc` crate links (its Rust binding sits behind a feature).
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
    /// Frees what the calling thread's heap holds empty and, with `force`, decommits every arena range whose
    /// purge was scheduled, deadline or not.
    fn mi_collect(force: bool);
}

/// `mi_option_purge_delay` in mimalloc's v2 and v3 headers (libmimalloc-sys 0.1.49).
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;

/// Fusion holds many same-size depth maps across rayon threads: with mimalloc's default 10 ms purge delay each
/// thread keeps its freed maps, and a 49-view 1600x1200 fusion peaked at 5.6 GB in 41 s; returning freed memory
/// at once gave 3.4 GB in 30-35 s (glibc: 3.8 GB, 36 s). Inference is the other way round (1.3 s/view with the
/// delay, 1.9 without), so only the fusion stage asks for it.
pub fn purge_freed_memory_at_once() {
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, 0) }
}

/// Inference allocates and frees the same multi-MB tensors plane chunk after plane chunk; freed memory must stay
/// with the process for the next chunk, or every reuse faults in fresh zeroed (huge) pages. mimalloc v3 (which
/// libmimalloc-sys 0.1.49 builds) keeps one purge deadline per arena, set by the first free after a purge and not
/// moved by later ones, so with any short delay it purges everything free at each deadline, memory freed a
/// millisecond before included: with 1000 ms, `bench infer` at 640x512 x 3 views faulted in about 1 GB of huge pages
/// in two views and `perf` put 45% of its samples in the kernel's `clear_page_erms` (this VM's page faults are
/// slow). Never purging gave 540 page faults instead of ~23,000, 2.1-2.2 s per view instead of 2.4-3.1 (alternating
/// runs), peak 386 MB instead of 328-345. The delay is an hour rather than "never" (-1): mimalloc then still marks
/// freed ranges as purgeable, so that `return_freed_memory` can give them back at the few points chosen for it.
/// Fusion turns purging back on (`purge_freed_memory_at_once`).
pub fn keep_freed_memory() {
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, 3_600_000) }
}

/// Gives the memory freed so far back to the system (after `keep_freed_memory`). What a large view's inference
/// frees in one phase is mostly not reused by the next: at 1600x1200 (dtu_scan65, 8 views, view cache on) the peak
/// RSS was 280 MB above the peak of live allocations. Called before a view and before its stage 2, it brought the
/// maximum resident size from 1,757,448-1,759,892 KiB to 1,427,848-1,451,880 (with the smaller stage-2 cost chunks)
/// for 5-7% more time. Inference now calls it before a view's stage 2 and before its sub-pixel refinement
/// (`MsderNet::forward_inference`); the call before each view went once the other two held the peak without it.
/// At 640x480 the same calls cost 3-10% for 25 MB, so inference calls it for large views only
/// (`LARGE_VIEW_PIXELS`).
pub fn return_freed_memory() {
    unsafe { mi_collect(true) }
}

/// Views of at least this many pixels return freed memory between phases (`return_freed_memory`).
pub const LARGE_VIEW_PIXELS: usize = 1 << 20;

/// `return_freed_memory` when inference works on a view of `pixels` pixels of at least `LARGE_VIEW_PIXELS`.
pub fn return_freed_memory_for_view(pixels: usize) {
    if pixels >= LARGE_VIEW_PIXELS {
        return_freed_memory()
    }
}

/// Turns transparent huge pages off for this process. mimalloc asks the kernel for huge pages
/// (`madvise(MADV_HUGEPAGE)`), and on a machine whose memory another program has just fragmented (the scorer
/// benchmark alternates with open3d) each huge-page fault compacts memory first: one `msder score tnt` at 1e6
/// points spent 0.69 s in the kernel instead of 0.06 s, and the alternating benchmark ran 0.91 s instead of 0.66 s.
/// Returns whether the kernel accepted it (Linux only).
pub fn disable_transparent_huge_pages() -> bool {
    #[cfg(target_os = "linux")]
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0) == 0
    }
    #[cfg(not(target_os = "linux"))]
    false
}
