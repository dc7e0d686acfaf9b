//! Scenes: calibrated views with images, optional source-view pairs and optional sparse points,
//! loaded from the MVSNet layout or a COLMAP workspace.

pub mod colmap;
pub mod mvsnet;

use crate::camera::Camera;
use crate::error::{Error, Result};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// Where a view's depth range came from, so users can see which reading was used.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub enum RangeSource {
    /// `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]` in the cam file.
    CamMinInterval,
    /// `DEPTH_MIN DEPTH_MAX` in the cam file.
    CamMinMax,
    /// Estimated from the sparse points the view sees.
    SparsePoints,
    /// Estimated from the scene geometry (e.g. frustum overlap) or given by the user.
    Estimated,
}

/// The depth interval in which a view's scene content lies.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DepthRange {
    pub min: f64,
    pub max: f64,
    /// The number of planes the cam file asked for, if it said.
    pub num: Option<usize>,
    pub source: RangeSource,
}

impl DepthRange {
    /// Interval between `num` planes (or 192, the MVSNet default) spanning the range.
    pub fn interval(&self) -> f64 {
        let n = self.num.unwrap_or(192).max(2);
        (self.max - self.min) / (n - 1) as f64
    }
}

/// One calibrated image.
#[derive(Clone, Debug)]
pub struct View {
    /// Name as the input called it (COLMAP image name or MVSNet file name).
    pub name: String,
    pub image_path: PathBuf,
    pub camera: Camera,
    pub depth_range: Option<DepthRange>,
}

/// Ranked source views of one reference view (a pair.txt entry).
#[derive(Clone, Debug, PartialEq)]
pub struct ViewPairs {
    pub reference: usize,
    pub sources: Vec<(usize, f64)>,
}

/// Every source view of `r` in `pairs`, best first (none when `r` has no entry).
pub fn source_views(pairs: &[ViewPairs], r: usize) -> Vec<usize> {
    pairs
        .iter()
        .find(|p| p.reference == r)
        .map(|p| p.sources.iter().map(|s| s.0).collect())
        .unwrap_or_default()
}

/// The best `count` sources of view `r` in `pairs` that are other views of a scene of `n` views (none when `r` has no
/// entry).
pub fn best_sources(pairs: &[ViewPairs], r: usize, n: usize, count: usize) -> Vec<usize> {
    pairs
        .iter()
        .find(|p| p.reference == r)
        .map(|p| {
            p.sources
                .iter()
                .map(|s| s.0)
                .filter(|&s| s != r && s < n)
                .take(count)
                .collect()
        })
        .unwrap_or_default()
}

/// A triangulated sparse point with the views that observe it.
#[derive(Clone, Debug, PartialEq)]
pub struct SparsePoint {
    pub xyz: Vector3<f64>,
    pub rgb: [u8; 3],
    pub error: f64,
    /// View indices (not COLMAP image ids) that observe the point.
    pub track: Vec<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum SceneFormat {
    MvsNet,
    Colmap,
}

/// A loaded scene. Images are read lazily (`View::image_path`).
#[derive(Clone, Debug)]
pub struct Scene {
    pub root: PathBuf,
    pub format: SceneFormat,
    pub views: Vec<View>,
    pub pairs: Option<Vec<ViewPairs>>,
    pub sparse: Option<Vec<SparsePoint>>,
}

impl Scene {
    /// Loads a scene folder, detecting its layout: `cams/` means MVSNet; `sparse/` (or `sparse/0/`) or
    /// `cameras.{txt,bin}` means COLMAP.
    pub fn load(root: &Path) -> Result<Scene> {
        if !root.is_dir() {
            return Err(Error::format(
                root,
                "scene folder does not exist or is not a folder",
            ));
        }
        if root.join("cams").is_dir() {
            return mvsnet::load(root);
        }
        if colmap::find_model_dir(root).is_some() {
            return colmap::load_workspace(root);
        }
        if crate::sfm::plain_photos_dir(root).is_some() {
            return Err(Error::format(
                root,
                "photos without cameras: `msder reconstruct` calibrates them with COLMAP (its SfM) and keeps the \
                 calibrated workspace in OUT/sfm/dense, which the other commands then take",
            ));
        }
        Err(Error::format(
            root,
            "neither an MVSNet scene (images/ + cams/) nor a COLMAP workspace (images/ + sparse/) nor a folder \
             of photos: nothing to load",
        ))
    }

    pub fn len(&self) -> usize {
        self.views.len()
    }

    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Source views for `reference` from pair.txt, if the scene has one.
    pub fn sources_of(&self, reference: usize) -> Option<&[(usize, f64)]> {
        self.pairs
            .as_ref()?
            .iter()
            .find(|p| p.reference == reference)
            .map(|p| p.sources.as_slice())
    }

    /// Loads view `i`'s image as 8-bit RGB.
    pub fn load_image(&self, i: usize) -> Result<image::RgbImage> {
        load_rgb(&self.views[i].image_path)
    }
}

/// Reads an image file as 8-bit RGB, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<image::RgbImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| Error::format(path, format!("cannot decode image: {e}")))?;
    // into_, not to_: an RGB image is handed over as it is (to_rgb8 copies it, 5.8 MB at 1600x1200).
    Ok(img.into_rgb8())
}

/// Checks that the image size agrees with the intrinsics: the principal point must lie inside the image
/// (a wrong size usually means the cams are for another resolution).
pub fn check_size_against_intrinsics(path: &Path, cam: &Camera) -> Result<()> {
    let (cx, cy) = (cam.k[(0, 2)], cam.k[(1, 2)]);
    let (w, h) = (cam.width as f64, cam.height as f64);
    let inside = |c: f64, s: f64| c > 0.05 * s && c < 0.95 * s;
    if !inside(cx, w) || !inside(cy, h) {
        return Err(Error::format(
            path,
            format!(
                "image size {}x{} disagrees with the intrinsics (principal point {cx:.1}, {cy:.1} is not inside \
                 the image): are the cams for another resolution?",
                cam.width, cam.height
            ),
        ));
    }
    Ok(())
}

/// Per-view depth range from the sparse points it sees: 1st..99th percentile of their depths, widened by
/// `margin` (fraction of the span) on both sides. `None` when the view sees fewer than 8 points in front.
pub fn range_from_points(cam: &Camera, points: &[&SparsePoint], margin: f64) -> Option<DepthRange> {
    let mut depths: Vec<f64> = points
        .iter()
        .map(|p| cam.to_camera(&p.xyz).z)
        .filter(|&z| z > 0.0 && z.is_finite())
        .collect();
    if depths.len() < 8 {
        return None;
    }
    depths.sort_by(f64::total_cmp);
    let q = |f: f64| depths[((depths.len() - 1) as f64 * f).round() as usize];
    let (lo, hi) = (q(0.01), q(0.99));
    let span = (hi - lo).max(hi * 1e-3);
    Some(DepthRange {
        min: (lo - margin * span).max(lo * 0.5),
        max: hi + margin * span,
        num: None,
        source: RangeSource::SparsePoints,
    })
}
