//! A run's per-view depth and confidence maps on disk (`RUN/depth/%08d.pfm`, `RUN/confidence/%08d.pfm`), read
//! with their checks, and what is done to them after inference for users of depth maps (`complete`). Fusion
//! and the completion both read maps through here; neither depends on the other.

pub mod complete;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::{read_pfm, FloatImage};
use crate::scene::Scene;
use std::path::{Path, PathBuf};

/// Where a run keeps its per-view maps.
pub fn depth_path(run: &Path, v: usize) -> PathBuf {
    run.join("depth").join(format!("{v:08}.pfm"))
}

pub fn confidence_path(run: &Path, v: usize) -> PathBuf {
    run.join("confidence").join(format!("{v:08}.pfm"))
}

/// View `v`'s depth map in a run folder (one channel, the aspect ratio of its image) and the camera at the map's
/// resolution; a missing map is an error that says to infer it.
pub fn read_depth_map(scene: &Scene, run: &Path, v: usize) -> Result<(FloatImage, Camera)> {
    let path = depth_path(run, v);
    if !path.is_file() {
        return Err(Error::format(
            &path,
            format!("depth map of view {v} is missing (run `msder infer` for it first)"),
        ));
    }
    let depth = read_pfm(&path)?;
    if depth.channels != 1 {
        return Err(Error::format(&path, "depth map must have one channel"));
    }
    let view = &scene.views[v];
    let cam = &view.camera;
    // A map at another resolution than the image must keep its aspect ratio (max-dim downsizing does).
    let sx = depth.width as f64 / cam.width as f64;
    let sy = depth.height as f64 / cam.height as f64;
    if (sx - sy).abs() > 0.02 * sx.max(sy) {
        return Err(Error::format(
            &path,
            format!(
                "depth map is {}x{} but image {} is {}x{}: aspect ratios differ",
                depth.width,
                depth.height,
                view.image_path.display(),
                cam.width,
                cam.height
            ),
        ));
    }
    let camera = cam.scaled(depth.width as u32, depth.height as u32);
    Ok((depth, camera))
}
