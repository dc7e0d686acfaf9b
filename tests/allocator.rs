//! The allocator settings inference relies on (`msder::alloc`), on the allocator the msder binary runs on: freed
//! memory stays with the process while inference runs (re-faulting it is slow), and goes back to the system when
//! inference asks (the 1.5 GB peak at 1600x1200 depends on it). Its own test binary: it reads the process's RSS,
//! which other tests running beside it would move.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Resident bytes of this process (Linux: /proc/self/statm's second field, in pages).
#[cfg(target_os = "linux")]
fn resident_bytes() -> usize {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
    let pages: usize = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize
}

#[cfg(target_os = "linux")]
#[test]
fn freed_memory_is_kept_until_inference_returns_it() {
    const MIB: usize = 1 << 20;
    msder::alloc::keep_freed_memory();
    let before = resident_bytes();
    {
        // Written through, so that every page is resident.
        let block = vec![1u8; 256 * MIB];
        assert_eq!(block[block.len() - 1], 1);
    }
    let kept = resident_bytes();
    assert!(
        kept > before + 200 * MIB,
        "a freed 256 MiB block should stay resident: {} -> {} MiB",
        before / MIB,
        kept / MIB
    );
    msder::alloc::return_freed_memory();
    let returned = resident_bytes();
    assert!(
        returned + 200 * MIB < kept,
        "return_freed_memory should give the block back: {} -> {} MiB",
        kept / MIB,
        returned / MIB
    );
}
