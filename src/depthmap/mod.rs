//! A run's per-view depth and confidence maps on disk (`RUN/depth/%08d.pfm`, `RUN/confidence/%08d.pfm`), read
//! with their checks, and what is done to them after inference for users of depth maps (`complete`). Fusion
//! and the completion both read maps through here; neither depends on the other.
//!
//! A run folder may also be COLMAP's `stereo/` folder (`depth_maps/NAME.geometric.bin` or `.photometric.bin`,
//! see `colmap_dense`): its maps are read the way COLMAP's own fusion reads them, and it has no confidence maps.

pub mod complete;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::colmap_array::decode_colmap_array;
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

/// Whether `run` is COLMAP's `stereo/` folder rather than an msder run.
pub fn is_colmap_stereo(run: &Path) -> bool {
    run.join("depth_maps").is_dir() && !run.join("depth").is_dir()
}

/// View `v`'s depth map in COLMAP's `stereo/` folder: `.geometric.bin` (COLMAP's filtered maps) where there is one,
/// else `.photometric.bin`.
pub fn colmap_depth_path(scene: &Scene, stereo: &Path, v: usize) -> PathBuf {
    let dir = stereo.join("depth_maps");
    let name = &scene.views[v].name;
    let geometric = dir.join(format!("{name}.geometric.bin"));
    if geometric.is_file() {
        geometric
    } else {
        dir.join(format!("{name}.photometric.bin"))
    }
}

/// Whether view `v` has a depth map in the run (either layout).
pub fn has_depth_map(scene: &Scene, run: &Path, v: usize) -> bool {
    if is_colmap_stereo(run) {
        colmap_depth_path(scene, run, v).is_file()
    } else {
        depth_path(run, v).is_file()
    }
}

/// View `v`'s depth map in a run folder (one channel, the aspect ratio of its image) and the camera at the map's
/// resolution; a missing map is an error that says to infer it.
///
/// COLMAP's MVS takes a map's integer pixel index as its image coordinate (no half-pixel centre) with the sparse
/// model's principal point scaled to the map: so for a COLMAP map the camera's principal point is half a pixel
/// further than our pixel-centre scaling puts it, and fusing COLMAP's maps here gives COLMAP's own geometry. The
/// photometric maps msder exported (listed in `stereo/msder-maps.json`, see `colmap_dense`) are on our grid.
pub fn read_depth_map(scene: &Scene, run: &Path, v: usize) -> Result<(FloatImage, Camera)> {
    let colmap = is_colmap_stereo(run);
    let path = if colmap {
        colmap_depth_path(scene, run, v)
    } else {
        depth_path(run, v)
    };
    if !path.is_file() {
        return Err(Error::format(
            &path,
            if colmap {
                format!(
                    "depth map of view {v} ('{}') is missing from COLMAP's stereo folder (no .geometric.bin or \
                     .photometric.bin)",
                    scene.views[v].name
                )
            } else {
                format!("depth map of view {v} is missing (run `msder infer` for it first)")
            },
        ));
    }
    let mut colmap_grid = colmap;
    let depth = if colmap {
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        colmap_grid = !crate::colmap_dense::is_msder_grid(run, &path, &bytes);
        decode_colmap_array(&bytes).map_err(|m| Error::format(&path, m))?
    } else {
        read_pfm(&path)?
    };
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
    let mut camera = cam.scaled(depth.width as u32, depth.height as u32);
    if colmap_grid {
        camera.k[(0, 2)] += 0.5;
        camera.k[(1, 2)] += 0.5;
    }
    Ok((depth, camera))
}
