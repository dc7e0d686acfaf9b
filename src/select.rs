//! View selection and depth range (`msder select-views`): ranked source views per reference view, written as a
//! standard `pair.txt`.
//!
//! With sparse points (COLMAP) each pair is scored by the points both views see, weighted by their triangulation
//! angle with the MVSNet tools' prior `exp(-(theta - theta0)^2 / (2 sigma^2))` (sigma below / above theta0).
//! Without them the score is geometric: points sampled in the reference frustum over its depth range, counted where
//! they project inside the source image in front of it, weighted by the same prior.

use crate::camera::{triangulation_angle_deg, Camera};
use crate::error::{Error, Result};
use crate::scene::{range_from_points, DepthRange, RangeSource, Scene, SparsePoint, ViewPairs};
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// `[select]` in pipeline.toml.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SelectConfig {
    /// Source views kept per reference view.
    pub num_sources: usize,
    /// Preferred triangulation angle (degrees).
    pub theta0: f64,
    /// Width of the angle prior below theta0 (degrees).
    pub sigma_below: f64,
    /// Width of the angle prior above theta0 (degrees).
    pub sigma_above: f64,
    /// Geometric score: pixel grid (columns; rows follow the aspect ratio) and depths per pixel.
    pub grid_columns: usize,
    pub grid_depths: usize,
    /// A pair whose largest disparity (at the near end of the reference's depth range) is under this many pixels
    /// has no baseline (duplicate poses, nearly coincident cameras). In pixels rather than a share of the depth,
    /// so that narrow-baseline stereo pairs with a deep range (Middlebury 2003: 0.8% of the mean depth, up to
    /// 45 px of disparity) still pair.
    pub min_disparity_px: f64,
    /// Estimate every view's depth range from sparse points even when the cam files give one.
    pub estimate_range: bool,
    /// Margin added on both sides of an estimated range (fraction of its span).
    pub range_margin: f64,
    /// Sampling step of the suggested plane count, in pixels of disparity to the median source.
    pub plane_step_px: f64,
}

impl Default for SelectConfig {
    fn default() -> Self {
        SelectConfig {
            num_sources: 10,
            theta0: 5.0,
            sigma_below: 1.0,
            sigma_above: 10.0,
            grid_columns: 32,
            grid_depths: 6,
            min_disparity_px: 2.0,
            estimate_range: false,
            range_margin: 0.1,
            plane_step_px: 1.0,
        }
    }
}

impl SelectConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.num_sources == 0 {
            return Err("select.num_sources must be at least 1".into());
        }
        if !(self.sigma_below > 0.0 && self.sigma_above > 0.0) {
            return Err("select.sigma_below and select.sigma_above must be positive".into());
        }
        if self.grid_columns < 2 || self.grid_depths < 1 {
            return Err("select.grid_columns must be >= 2 and select.grid_depths >= 1".into());
        }
        if !(self.min_disparity_px >= 0.0) {
            return Err("select.min_disparity_px must be >= 0".into());
        }
        Ok(())
    }

    /// The triangulation-angle prior.
    pub fn angle_weight(&self, theta_deg: f64) -> f64 {
        let sigma = if theta_deg <= self.theta0 {
            self.sigma_below
        } else {
            self.sigma_above
        };
        (-(theta_deg - self.theta0).powi(2) / (2.0 * sigma * sigma)).exp()
    }
}

/// How the pairs were scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SelectMethod {
    SparsePoints,
    Geometric,
}

/// The result of view selection for a scene.
#[derive(Clone, Debug)]
pub struct Selection {
    pub pairs: Vec<ViewPairs>,
    pub method: SelectMethod,
    /// Per view: the depth range used and how it was obtained.
    pub ranges: Vec<Option<DepthRange>>,
    /// Per view: suggested number of planes for inverse-depth sampling over its range.
    pub suggested_planes: Vec<Option<usize>>,
    pub warnings: Vec<String>,
}

fn check_cameras(scene: &Scene) -> Result<()> {
    if scene.len() < 2 {
        return Err(Error::format(
            &scene.root,
            format!("{} view(s): view selection needs at least 2", scene.len()),
        ));
    }
    for v in &scene.views {
        let c = &v.camera;
        if c.k
            .iter()
            .chain(c.r.iter())
            .chain(c.t.iter())
            .any(|x| !x.is_finite())
        {
            return Err(Error::format(&v.image_path, "camera has non-finite values"));
        }
    }
    Ok(())
}

fn has_baseline(a: &Camera, b: &Camera, near_depth: f64, cfg: &SelectConfig) -> bool {
    let focal = 0.5 * (a.k[(0, 0)] + a.k[(1, 1)]);
    focal * (a.center() - b.center()).norm() >= cfg.min_disparity_px * near_depth
}

/// Keeps the best `n` positive scores, highest first (ties by view index).
fn top_sources(mut scores: Vec<(usize, f64)>, n: usize) -> Vec<(usize, f64)> {
    scores.retain(|(_, s)| *s > 0.0 && s.is_finite());
    scores.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scores.truncate(n);
    scores
}

/// Pair scores from sparse points: every point both views see adds its angle weight.
pub fn select_from_sparse(
    scene: &Scene,
    points: &[SparsePoint],
    cfg: &SelectConfig,
) -> Vec<ViewPairs> {
    let n = scene.len();
    let centers: Vec<Vector3<f64>> = scene.views.iter().map(|v| v.camera.center()).collect();
    let mut score = vec![0.0f64; n * n];
    for p in points {
        for (a, &i) in p.track.iter().enumerate() {
            for &j in &p.track[a + 1..] {
                if i == j {
                    continue;
                }
                let w = cfg.angle_weight(triangulation_angle_deg(&centers[i], &centers[j], &p.xyz));
                score[i * n + j] += w;
                score[j * n + i] += w;
            }
        }
    }
    (0..n)
        .map(|i| {
            let depth = near_depth(&scene.views[i].camera, scene.views[i].depth_range.as_ref());
            let cand = (0..n)
                .filter(|&j| {
                    j != i
                        && has_baseline(&scene.views[i].camera, &scene.views[j].camera, depth, cfg)
                })
                .map(|j| (j, score[i * n + j]))
                .collect();
            ViewPairs {
                reference: i,
                sources: top_sources(cand, cfg.num_sources),
            }
        })
        .collect()
}

fn near_depth(cam: &Camera, range: Option<&DepthRange>) -> f64 {
    match range {
        Some(r) => r.min,
        // Without a range, the camera's distance to the world origin is the best scale we have.
        None => cam.center().norm().max(1e-9),
    }
}

/// Geometric pair scores from frustum samples of each reference view over its depth range.
pub fn select_geometric(
    scene: &Scene,
    ranges: &[Option<DepthRange>],
    cfg: &SelectConfig,
) -> Result<Vec<ViewPairs>> {
    let n = scene.len();
    (0..n)
        .into_par_iter()
        .map(|i| {
            let rv = &scene.views[i];
            let range = ranges[i].as_ref().ok_or_else(|| {
                Error::format(
                    &rv.image_path,
                    "no depth range (cam file has no depth line and there are no sparse points)",
                )
            })?;
            let samples = frustum_samples(&rv.camera, range, cfg);
            let ci = rv.camera.center();
            let depth = range.min;
            let cand = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    let cj = &scene.views[j].camera;
                    if !has_baseline(&rv.camera, cj, depth, cfg) {
                        return (j, 0.0);
                    }
                    let cjc = cj.center();
                    let s: f64 = samples
                        .iter()
                        .filter(|x| cj.project(x).is_some_and(|(u, v, _)| cj.contains(u, v)))
                        .map(|x| cfg.angle_weight(triangulation_angle_deg(&ci, &cjc, x)))
                        .sum();
                    (j, s)
                })
                .collect();
            Ok(ViewPairs {
                reference: i,
                sources: top_sources(cand, cfg.num_sources),
            })
        })
        .collect()
}

fn frustum_samples(cam: &Camera, range: &DepthRange, cfg: &SelectConfig) -> Vec<Vector3<f64>> {
    let cols = cfg.grid_columns;
    let rows = ((cols as f64 * cam.height as f64 / cam.width as f64).round() as usize).max(2);
    let mut out = Vec::with_capacity(cols * rows * cfg.grid_depths);
    for r in 0..rows {
        for c in 0..cols {
            let u = (c as f64 + 0.5) / cols as f64 * cam.width as f64 - 0.5;
            let v = (r as f64 + 0.5) / rows as f64 * cam.height as f64 - 0.5;
            for k in 0..cfg.grid_depths {
                let t = (k as f64 + 0.5) / cfg.grid_depths as f64;
                out.push(cam.back_project(u, v, range.min + t * (range.max - range.min)));
            }
        }
    }
    out
}

/// Planes for inverse-depth sampling so that neighbouring planes differ by `plane_step_px` of disparity for the
/// median baseline to the given sources (the few best, which inference uses).
pub fn suggested_planes(
    cam: &Camera,
    range: &DepthRange,
    sources: &[&Camera],
    cfg: &SelectConfig,
) -> Option<usize> {
    if sources.is_empty() {
        return None;
    }
    let mut b: Vec<f64> = sources
        .iter()
        .map(|s| (s.center() - cam.center()).norm())
        .collect();
    b.sort_by(f64::total_cmp);
    let baseline = b[b.len() / 2];
    let f = cam.k[(0, 0)];
    let disparity_span = f * baseline * (1.0 / range.min - 1.0 / range.max);
    Some(((disparity_span / cfg.plane_step_px).ceil() as usize).clamp(8, 1024))
}

/// Selects source views for every view of the scene and settles each view's depth range.
pub fn select_views(scene: &Scene, cfg: &SelectConfig) -> Result<Selection> {
    cfg.validate().map_err(Error::Config)?;
    check_cameras(scene)?;
    let mut warnings = Vec::new();
    let sparse = scene.sparse.as_ref().filter(|p| !p.is_empty());
    if scene.sparse.as_ref().is_some_and(|p| p.is_empty()) {
        warnings.push("the sparse model has no points: using the geometric score".to_string());
    }
    // Depth ranges: the cams' by default; from the sparse points where asked or where the cams have none.
    let mut ranges: Vec<Option<DepthRange>> =
        scene.views.iter().map(|v| v.depth_range.clone()).collect();
    if let Some(points) = sparse {
        let mut seen: Vec<Vec<&SparsePoint>> = vec![Vec::new(); scene.len()];
        for p in points {
            for &v in &p.track {
                if v < seen.len() {
                    seen[v].push(p);
                }
            }
        }
        for (i, r) in ranges.iter_mut().enumerate() {
            if cfg.estimate_range
                || r.is_none()
                || r.as_ref()
                    .is_some_and(|r| r.source == RangeSource::SparsePoints)
            {
                let est = range_from_points(&scene.views[i].camera, &seen[i], cfg.range_margin);
                if est.is_none() {
                    warnings.push(format!(
                        "view {i} ({}): fewer than 8 sparse points in front: depth range unknown",
                        scene.views[i].name
                    ));
                }
                *r = est.or(r.clone());
            }
        }
    } else if cfg.estimate_range {
        warnings.push(
            "--estimate-range needs sparse points; keeping the cam files' ranges".to_string(),
        );
    }
    let (pairs, method) = match sparse {
        Some(points) => (
            select_from_sparse(scene, points, cfg),
            SelectMethod::SparsePoints,
        ),
        None => (
            select_geometric(scene, &ranges, cfg)?,
            SelectMethod::Geometric,
        ),
    };
    for p in &pairs {
        if p.sources.is_empty() {
            warnings.push(format!(
                "view {} ({}) has no usable source view",
                p.reference, scene.views[p.reference].name
            ));
        }
    }
    let suggested_planes = pairs
        .iter()
        .map(|p| {
            let cams: Vec<&Camera> = p
                .sources
                .iter()
                .take(4)
                .map(|(j, _)| &scene.views[*j].camera)
                .collect();
            ranges[p.reference]
                .as_ref()
                .and_then(|r| suggested_planes(&scene.views[p.reference].camera, r, &cams, cfg))
        })
        .collect();
    Ok(Selection {
        pairs,
        method,
        ranges,
        suggested_planes,
        warnings,
    })
}

/// FNV-1a: a stable content fingerprint (std's hasher may change between Rust versions).
pub fn fingerprint(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The sidecar that marks a pair.txt as written by msder (so it may be replaced without `--force`).
fn marker_path(pair_path: &std::path::Path) -> std::path::PathBuf {
    pair_path.with_file_name(format!(
        ".{}.msder",
        pair_path
            .file_name()
            .map(|s| s.to_string_lossy())
            .unwrap_or_default()
    ))
}

/// Writes pair.txt, refusing to replace one that msder did not write unless `force`.
pub fn write_pair_file(path: &std::path::Path, pairs: &[ViewPairs], force: bool) -> Result<()> {
    if path.exists() && !force {
        let current = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let ours = std::fs::read_to_string(marker_path(path))
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
            == Some(fingerprint(&current));
        if !ours {
            return Err(Error::format(
                path,
                "exists and was not written by msder: pass --force to replace it",
            ));
        }
    }
    let text = crate::scene::mvsnet::format_pairs(pairs);
    crate::scene::mvsnet::write_pairs(path, pairs)?;
    let marker = marker_path(path);
    let fp = fingerprint(text.as_bytes()).to_string();
    crate::error::write_atomic(&marker, |w| std::io::Write::write_all(w, fp.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_prior_peaks_at_theta0_and_is_asymmetric() {
        let c = SelectConfig::default();
        assert!((c.angle_weight(5.0) - 1.0).abs() < 1e-12);
        assert!(c.angle_weight(3.0) < c.angle_weight(15.0));
        assert!((c.angle_weight(15.0) - (-0.5f64).exp()).abs() < 1e-12);
        assert!(c.angle_weight(0.0) < 1e-5);
    }

    #[test]
    fn top_sources_drops_zero_scores_and_sorts() {
        let t = top_sources(vec![(0, 1.0), (1, 0.0), (2, 3.0), (3, 3.0)], 2);
        assert_eq!(t, vec![(2, 3.0), (3, 3.0)]);
    }

    #[test]
    fn baseline_is_judged_in_pixels_of_disparity() {
        use nalgebra::{Matrix3, Vector3};
        // Middlebury Venus: f = 651 px, baseline 100 mm, depth range 1,456 .. 23,540 mm (baseline 0.8% of the mean
        // depth, yet 45 px of disparity at the near end): a pair.
        let cam = |tx: f64| {
            Camera::new(
                Matrix3::new(651.0, 0.0, 217.0, 0.0, 651.0, 191.5, 0.0, 0.0, 1.0),
                Matrix3::identity(),
                Vector3::new(tx, 0.0, 0.0),
                434,
                383,
            )
        };
        let cfg = SelectConfig::default();
        assert!(has_baseline(&cam(0.0), &cam(-100.0), 1455.8, &cfg));
        // The same pose twice (templeSparseRing's views 0 and 10), or 1 mm apart: not a pair.
        assert!(!has_baseline(&cam(0.0), &cam(0.0), 1455.8, &cfg));
        assert!(!has_baseline(&cam(0.0), &cam(-1.0), 1455.8, &cfg));
    }
}
