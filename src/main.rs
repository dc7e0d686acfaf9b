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
    // Ctrl-C and SIGTERM end a run cleanly: the temporary files being written are removed (finished outputs are
    // whole, being renamed into place), and the same command resumes as after a kill -9.
    let _ = ctrlc::set_handler(|| {
        // Not in the middle of renaming a staged output into place (held until the process ends).
        let _whole = msder::error::COMMITTING
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let n = msder::error::remove_temporaries_for_exit();
        eprintln!(
            "interrupted: stopped{}; finished outputs are kept, run the same command again to resume",
            if n > 0 {
                format!(" and removed {n} unfinished file(s)")
            } else {
                String::new()
            }
        );
        std::process::exit(130);
    });
    if let Err(e) = cli::run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
