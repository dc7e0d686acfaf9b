#![allow(clippy::neg_cmp_op_on_partial_ord)]
//! The `msder` command line: a thin layer over the library, one subcommand per pipeline stage.

mod cli;

/// mimalloc instead of glibc's malloc: glibc returns every freed block above its mmap threshold (at most 32 MB) to
/// the kernel, and the next tensor of that size faults all its pages in again; the network's many short-lived
/// multi-MB tensors spent about a third of a convolution's backward pass in the kernel. mimalloc keeps and reuses
/// them (conv forward+backward 1.7-2x faster on the large shapes, `msder bench conv`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

extern "C" {
    /// From the mimalloc library the `mimalloc` crate links (its Rust binding sits behind a feature).
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}

/// Fusion holds many same-size depth maps across rayon threads: with mimalloc's default 10 ms purge delay each
/// thread keeps its freed maps, and a 49-view 1600x1200 fusion peaked at 5.6 GB in 41 s; returning freed memory
/// at once gave 3.4 GB in 30 s (glibc: 3.8 GB, 36 s). Inference is the other way round (1.3 s/view with the delay,
/// 1.9 without), so only `fuse` asks for it.
pub(crate) fn purge_freed_memory_at_once() {
    /// `mi_option_purge_delay` in mimalloc's v2 and v3 headers (libmimalloc-sys 0.1.49).
    const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, 0) }
}

fn main() {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info"))
        .format_timestamp(None)
        .format_target(false)
        .init();
    if let Err(e) = cli::run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
