//! Replays the fuzz corpora (`fuzz/corpus/TARGET/`: seeds made from generated files, and what fuzzing kept) and the
//! inputs that once found a bug (`fuzz/regressions/TARGET/`) through every reader: none may panic. Every seed is a
//! valid file, so each must also be accepted. Fuzzing itself is `bash scripts/fuzz.sh`.

use msder::fuzzing::{run_target, TARGETS};
use std::path::Path;

fn files(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn every_corpus_and_regression_input_is_read_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut seen = 0;
    for (target, _) in TARGETS {
        let corpus = files(&root.join("corpus").join(target));
        assert!(
            !corpus.is_empty(),
            "no seeds for {target}: bash scripts/fuzz.sh seeds"
        );
        for f in &corpus {
            let data = std::fs::read(f).unwrap();
            let accepted = run_target(target, &data).expect("a known target");
            // The corpus may hold inputs fuzzing kept (refused ones too); the seeds all start with a letter or digit
            // and are valid files.
            let seed = !f.file_name().unwrap().to_string_lossy().starts_with("id:");
            assert!(
                !seed || accepted,
                "{target}: the seed {} is refused",
                f.display()
            );
            seen += 1;
        }
        for f in files(&root.join("regressions").join(target)) {
            run_target(target, &std::fs::read(&f).unwrap()).expect("a known target");
            seen += 1;
        }
    }
    println!("{seen} inputs replayed");
}
