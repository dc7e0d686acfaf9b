//! One AFL++ driver for every target: `MSDER_FUZZ_TARGET` names it (see `msder::fuzzing::TARGETS`).
fn main() {
    let target = std::env::var("MSDER_FUZZ_TARGET").unwrap_or_default();
    if !msder::fuzzing::TARGETS.iter().any(|t| t.0 == target) {
        eprintln!(
            "MSDER_FUZZ_TARGET must be one of: {:?}",
            msder::fuzzing::TARGETS
                .iter()
                .map(|t| t.0)
                .collect::<Vec<_>>()
        );
        std::process::exit(2);
    }
    afl::fuzz!(|data: &[u8]| {
        msder::fuzzing::run_target(&target, data);
    });
}
