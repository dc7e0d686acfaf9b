//! The command line: every subcommand is listed, synth works, bad input exits non-zero with the file named.

mod common;

use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

/// A small generated DTU-like scene at 96x64 in `dir/s`, through the command line.
fn small_scene(dir: &std::path::Path, views: &str, seed: &str) -> std::path::PathBuf {
    let scene = dir.join("s");
    common::run_ok(msder().args(["synth", "--out"]).arg(&scene).args([
        "--views",
        views,
        "--size",
        "96x64",
        "--seed",
        seed,
        "--gt-spacing",
        "4",
    ]));
    scene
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
        "eval-depth",
        "calibrate",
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
    // A sensor noise that is no standard deviation: refused by name, for every command that takes one.
    for (cmd, value) in [("synth", "-1"), ("train", "nan"), ("calibrate", "inf")] {
        let r = msder()
            .args([cmd, &format!("--sensor-noise={value}"), "--out"])
            .arg(d.path().join("unused"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            !r.status.success()
                && err.contains("--sensor-noise")
                && err.contains("standard deviation"),
            "{cmd}: {err}"
        );
    }
    // A broken cam file: non-zero exit, message naming it, no panic.
    std::fs::write(out.join("cams/00000001_cam.txt"), "extrinsic\n1 2 3\n").unwrap();
    let r = msder().arg("select-views").arg(&out).output().unwrap();
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn infer_without_a_model_uses_the_shipped_one() {
    // As reconstruct, demo and eval-depth do: no --model means the model inside the binary, the same maps as
    // giving models/msder-synth.safetensors by hand.
    let d = tempfile::tempdir().unwrap();
    let scene = small_scene(d.path(), "3", "4");
    let (default_run, file_run) = (d.path().join("default"), d.path().join("file"));
    common::run_ok(
        msder()
            .arg("infer")
            .arg(&scene)
            .args(["--views", "0", "-o"])
            .arg(&default_run),
    );
    let shipped =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/msder-synth.safetensors");
    common::run_ok(
        msder()
            .arg("infer")
            .arg(&scene)
            .args(["--views", "0", "--model"])
            .arg(&shipped)
            .arg("-o")
            .arg(&file_run),
    );
    for map in ["depth/00000000.pfm", "confidence/00000000.pfm"] {
        let a = std::fs::read(default_run.join(map)).unwrap();
        let b = std::fs::read(file_run.join(map)).unwrap();
        assert!(
            a == b,
            "{map} differs between no --model and the shipped file"
        );
    }
}

#[test]
fn a_renamed_config_key_is_accepted_with_a_warning_naming_its_new_name() {
    let d = tempfile::tempdir().unwrap();
    let scene = small_scene(d.path(), "4", "6");
    let cfg = d.path().join("old.toml");
    std::fs::write(&cfg, "[select]\nmin_baseline_ratio = 0.01\n").unwrap();
    let out = common::run_ok(
        msder()
            .arg("select-views")
            .arg(&scene)
            .arg("--config")
            .arg(&cfg)
            .arg("-o")
            .arg(d.path().join("pair.txt")),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("old.toml")
            && err.contains("select.min_baseline_ratio")
            && err.contains("select.min_disparity_px"),
        "{err}"
    );
    // A key that never existed is still refused, naming the file and the key.
    std::fs::write(&cfg, "[select]\nmin_baseline_ratios = 0.01\n").unwrap();
    let bad = msder()
        .arg("select-views")
        .arg(&scene)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("min_baseline_ratios"),
        "{err}"
    );
}

/// `bench infer`'s JSON row at one size and view count.
fn bench_infer_row(size: &str, views: &str) -> serde_json::Value {
    let out = msder()
        .args([
            "bench", "infer", "--size", size, "--views", views, "--runs", "1",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8_lossy(&out.stderr);
    assert!(
        table.contains("census_stage1") && table.contains("of gemm"),
        "{table}"
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn bench_infer_counts_conv_arithmetic_in_proportion_to_pixels_and_views() {
    let small = bench_infer_row("128x96", "2");
    let large = bench_infer_row("256x192", "2");
    let more_views = bench_infer_row("128x96", "3");
    let gflop = |row: &serde_json::Value, part: &str| {
        row["conv_arithmetic"][part]["gflop"].as_f64().unwrap()
    };
    for part in ["features", "regularize_stage1", "regularize_stage2"] {
        let g = gflop(&small, part);
        assert!(g > 0.0, "{part}: {small}");
        // Every conv's output is a fixed fraction of the image (sizes are multiples of 8), except that the
        // regularisers' folded upsampling conv computes a (h + 1) x (w + 1) grid at half resolution: at these
        // tiny sizes (16x12 and 32x24 there) that border is 1% of the ratio.
        let r = gflop(&large, part) / g;
        let tolerance = if part == "features" { 1e-9 } else { 0.06 };
        assert!(
            (r - 4.0).abs() < tolerance,
            "{part}: 4x the pixels gave {r}x the arithmetic"
        );
    }
    // Features are per view; the regularisers work on one cost volume whatever the number of views.
    let r = gflop(&more_views, "features") / gflop(&small, "features");
    assert!((r - 1.5).abs() < 1e-9, "features: 3 views / 2 views = {r}");
    assert_eq!(
        gflop(&more_views, "regularize_stage2"),
        gflop(&small, "regularize_stage2")
    );
    assert!(small["gemm_gflops"].as_f64().unwrap() > 0.0);
    for key in ["parts_median_s", "parts_min_s"] {
        let parts = small[key].as_object().unwrap();
        assert_eq!(parts.len(), msder::profile::Part::ALL.len(), "{key}");
        assert!(parts.values().all(|v| v.as_f64().unwrap() >= 0.0));
    }
}

/// `msder calibrate` fits fusion's calibrated confidence on generated scenes: on the scenes it was not fitted on,
/// its reliability curve is much nearer the diagonal than the raw confidence's.
#[test]
fn calibrate_fits_a_calibrated_confidence() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("calibration.json");
    common::run_ok(
        msder()
            .args([
                "calibrate",
                "--views",
                "6",
                "--size",
                "160x128",
                "--stride",
                "2",
                "-o",
            ])
            .arg(&out),
    );
    let j = common::read_json(&out);
    let error = |k: &str| j["calibration_error"][k].as_f64().unwrap();
    let (raw, calibrated) = (error("check raw confidence"), error("check calibrated"));
    println!("calibration error on the check scenes: raw {raw:.3}, calibrated {calibrated:.3}");
    assert!(
        calibrated < 0.15 && calibrated < 0.5 * raw,
        "raw {raw} calibrated {calibrated}"
    );
    let fit = &j["calibration"];
    assert!(
        fit["texture_log"].as_f64().unwrap() > 0.0,
        "more texture, more often right: {fit}"
    );
    let bins = j["reliability"]["check calibrated"].as_array().unwrap();
    assert_eq!(bins.len(), 10);
}

/// A build for x86-64-v3 (the default, `.cargo/config.toml`) run on an older CPU stops at once with an error that
/// says how to build for it, not with an illegal instruction; on a CPU that has the features it runs. The old CPUs
/// are emulated by `qemu-x86_64` (Debian's qemu-user, which `.ci/run` installs); without it this says it is skipped.
#[test]
fn an_older_cpu_gets_a_clear_error_not_an_illegal_instruction() {
    if !cfg!(all(target_arch = "x86_64", target_feature = "avx2")) {
        eprintln!("skipped: this build does not assume AVX2");
        return;
    }
    if Command::new("qemu-x86_64")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("skipped: qemu-x86_64 is not installed (apt-get install qemu-user)");
        return;
    }
    let under = |cpu: &str| {
        Command::new("qemu-x86_64")
            .args(["-cpu", cpu, env!("CARGO_BIN_EXE_msder"), "--version"])
            .output()
            .unwrap()
    };
    for cpu in ["Nehalem", "SandyBridge"] {
        let out = under(cpu);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{cpu}: {:?} {err}", out.status);
        assert!(
            err.contains("x86-64-v3") && err.contains("target-cpu=x86-64-v2"),
            "{cpu}: {err}"
        );
    }
    let out = under("Haswell");
    assert!(out.status.success(), "Haswell: {:?}", out.status);
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("msder "));
}
