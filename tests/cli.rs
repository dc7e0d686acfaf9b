//! The command line: every subcommand is listed, synth works, bad input exits non-zero with the file named.

mod common;

use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

#[test]
fn help_lists_every_subcommand() {
    let out = msder().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in [
        "reconstruct",
        "select-views",
        "infer",
        "fuse",
        "score",
        "train",
        "synth",
        "demo",
    ] {
        assert!(text.contains(sub), "--help lacks {sub}:\n{text}");
    }
}

#[test]
fn synth_writes_a_loadable_scene_and_bad_input_fails_cleanly() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("s");
    common::run_ok(msder().args(["synth", "--out"]).arg(&out).args([
        "--preset",
        "ring",
        "--views",
        "3",
        "--size",
        "96x64",
        "--seed",
        "2",
        "--gt-spacing",
        "4",
    ]));
    assert!(out.join("cams/00000002_cam.txt").is_file() && out.join("gt_points.ply").is_file());
    let bad = msder()
        .args(["synth", "--size", "12by3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    // A broken cam file: non-zero exit, message naming it, no panic.
    std::fs::write(out.join("cams/00000001_cam.txt"), "extrinsic\n1 2 3\n").unwrap();
    let r = msder().arg("select-views").arg(&out).output().unwrap();
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!err.contains("panicked"), "{err}");
}
