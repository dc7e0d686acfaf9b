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
    // First of all, before any code that may use the instructions the build assumed (both calls are kept out of
    // line, so that the compiler cannot move `run`'s set-up before the check).
    #[cfg(target_arch = "x86_64")]
    require_build_cpu_features();
    run();
}

#[inline(never)]
fn run() {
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

/// Ends the process with a clear error, not an illegal instruction somewhere later, on a CPU that lacks a feature
/// this build was compiled to assume (`.cargo/config.toml`'s target-cpu, x86-64-v3 by default), saying how to build
/// for it. The CPU is asked with CPUID itself: `is_x86_feature_detected!` answers true without asking for a feature
/// the build enabled. Written to run on such a CPU: bit tests and calls into the standard library (built for the
/// baseline) only, nothing the compiler could vectorise (checked under `qemu-x86_64 -cpu Nehalem`, tests/cli.rs).
/// It knows the features of x86-64-v2 and v3, not those a `target-cpu=native` build may add (AVX-512).
#[cfg(target_arch = "x86_64")]
#[inline(never)]
fn require_build_cpu_features() {
    use std::arch::x86_64::__cpuid;
    let bit = |reg: u32, b: u32| reg >> b & 1 == 1;
    // Leaves above the highest one the CPU reports are not read.
    let (basic, extended) = (__cpuid(0).eax, __cpuid(0x8000_0000).eax);
    let l1 = __cpuid(1);
    let l7 = if basic >= 7 { __cpuid(7).ebx } else { 0 };
    let e1 = if extended >= 0x8000_0001 {
        __cpuid(0x8000_0001).ecx
    } else {
        0
    };
    // (compiled in, present) per feature of x86-64-v3 and v2.
    let features = [
        (cfg!(target_feature = "sse4.2"), bit(l1.ecx, 20)),
        (cfg!(target_feature = "popcnt"), bit(l1.ecx, 23)),
        (cfg!(target_feature = "fma"), bit(l1.ecx, 12)),
        (cfg!(target_feature = "movbe"), bit(l1.ecx, 22)),
        (
            cfg!(target_feature = "avx"),
            bit(l1.ecx, 28) && bit(l1.ecx, 27),
        ),
        (cfg!(target_feature = "f16c"), bit(l1.ecx, 29)),
        (cfg!(target_feature = "bmi1"), bit(l7, 3)),
        (cfg!(target_feature = "avx2"), bit(l7, 5)),
        (cfg!(target_feature = "bmi2"), bit(l7, 8)),
        (cfg!(target_feature = "lzcnt"), bit(e1, 5)),
    ];
    let mut ok = true;
    for (compiled, present) in features {
        ok &= !compiled || present;
    }
    if ok && cfg!(target_feature = "avx") {
        // The operating system must save the 256-bit registers too (XCR0 bits 1 and 2; OSXSAVE is set).
        // SAFETY: XGETBV exists where CPUID reports OSXSAVE, checked above.
        ok = unsafe { std::arch::x86_64::_xgetbv(0) } & 6 == 6;
    }
    if !ok {
        cpu_features_missing();
    }
}

#[cfg(target_arch = "x86_64")]
#[cold]
#[inline(never)]
fn cpu_features_missing() -> ! {
    use std::io::Write;
    let _ = std::io::stderr().write_all(
        b"error: this msder was built for a newer x86-64 CPU than this one (by default for x86-64-v3: AVX2, FMA and \
BMI2, .cargo/config.toml); build it for this CPU with: RUSTFLAGS=\"-C target-cpu=x86-64-v2\" cargo build --release\n",
    );
    std::process::exit(1)
}
