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
