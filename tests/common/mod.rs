#![allow(dead_code)]
//! Helpers shared by the integration tests: small generated scenes and the real-data switch.

use msder::synth::{write_scene, Preset, SynthOptions};
use std::path::PathBuf;

pub fn small_options(preset: Preset, views: usize, seed: u64) -> SynthOptions {
    SynthOptions {
        preset,
        views,
        width: 320,
        height: 256,
        seed,
        gt_spacing: 2.0,
        lighting_jitter: 1.0,
        ..Default::default()
    }
}

/// Writes a generated scene into a fresh temporary folder.
pub fn generated_scene(
    preset: Preset,
    views: usize,
    seed: u64,
) -> (tempfile::TempDir, PathBuf, SynthOptions) {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("scene");
    let opts = small_options(preset, views, seed);
    write_scene(&opts, &root).expect("synth");
    (dir, root, opts)
}

/// The real-data folder from MSDER_DATA, or None (the caller prints that it is skipped).
pub fn real_data() -> Option<PathBuf> {
    let p = PathBuf::from(std::env::var_os("MSDER_DATA")?);
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("MSDER_DATA={} is not a folder", p.display());
        None
    }
}

/// Runs a command and asserts that it succeeded, showing its stderr otherwise.
pub fn run_ok(cmd: &mut std::process::Command) -> std::process::Output {
    let out = cmd.output().expect("the command starts");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A JSON file the tested command wrote.
pub fn read_json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("the file exists")).expect("JSON")
}

/// A DTU-like generated scene of `views` views at `size` in `dir/scene`, its GT samples `gt_spacing` apart.
pub fn dtu_scene(
    dir: &std::path::Path,
    views: usize,
    size: (u32, u32),
    seed: u64,
    gt_spacing: f64,
) -> PathBuf {
    let root = dir.join("scene");
    let o = SynthOptions {
        preset: Preset::Dtu,
        views,
        width: size.0,
        height: size.1,
        seed,
        gt_spacing,
        lighting_jitter: 1.0,
        ..Default::default()
    };
    write_scene(&o, &root).expect("synth");
    root
}

/// The diagonal of the points' bounding box (a scene's size).
pub fn diagonal(points: &[[f64; 3]]) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (0..3).map(|a| (hi[a] - lo[a]).powi(2)).sum::<f64>().sqrt()
}
