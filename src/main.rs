#![allow(clippy::neg_cmp_op_on_partial_ord)]
//! The `msder` command line: a thin layer over the library, one subcommand per pipeline stage.

mod cli;

/// mimalloc instead of glibc's malloc: glibc returns every freed block above its mmap threshold (at most 32 MB) to
/// the kernel, and the next tensor of that size faults all its pages in again; the network's many short-lived
/// multi-MB tensors spent about a third of a convolution's backward pass in the kernel. mimalloc keeps and reuses
/// them (conv forward+backward 1.7-2x faster on the large shapes, `msder bench conv`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
