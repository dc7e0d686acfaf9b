//! Dense completion of a depth map for stereo and depth-map users (`[depth.complete]`, `msder infer --complete`,
//! `msder eval-depth`): what fusion does with its geometric filter, for one map that must stay dense.
//!
//! A pixel is kept when its depth is confirmed by the depth map of at least `min_sources` source views (the
//! round trip reference -> source -> reference lands within `pix_threshold` pixels, the left-right check of
//! two-view stereo) and its confidence is at least `conf_threshold`. Pixels that fail (occlusions, pixels
//! whose match lies outside the other image, mismatches) take the farther of the nearest kept depths on their
//! row (the background, as occluded pixels are), and a median over (2r+1)^2 pixels then removes what is left
//! of isolated mismatches. Fusion never sees completed maps: it filters the raw ones.

use super::{confidence_path, depth_path, read_depth_map};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::{read_pfm, write_pfm, FloatImage};
use crate::scene::{Scene, ViewPairs};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `[depth.complete]` in pipeline.toml.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CompleteConfig {
    /// Round-trip distance, in pixels, under which a source confirms a depth.
    pub pix_threshold: f64,
    /// Confirming sources a pixel needs.
    pub min_sources: usize,
    /// Pixels under this confidence are completed whatever the sources say.
    pub conf_threshold: f64,
    /// Median filter radius in pixels after the filling (0 = none).
    pub median_radius: usize,
}

impl Default for CompleteConfig {
    fn default() -> Self {
        CompleteConfig {
            pix_threshold: 0.5,
            min_sources: 1,
            conf_threshold: 0.7,
            median_radius: 2,
        }
    }
}

impl CompleteConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.pix_threshold > 0.0) || self.min_sources == 0 {
            return Err(
                "depth.complete: pix_threshold must be positive and min_sources >= 1".into(),
            );
        }
        if !(0.0..=1.0).contains(&self.conf_threshold) {
            return Err("depth.complete: conf_threshold must be in [0, 1]".into());
        }
        Ok(())
    }
}

/// A depth map with the camera it was inferred with (the camera's size is the map's size).
pub struct DepthView<'a> {
    pub camera: &'a Camera,
    pub depth: &'a [f32],
}

/// Pixels of `reference` confirmed by at least `min_sources` of `sources` (and confident enough).
pub fn consistent_pixels(
    reference: &DepthView,
    confidence: &[f32],
    sources: &[DepthView],
    cfg: &CompleteConfig,
) -> Vec<bool> {
    let rc = reference.camera;
    let (w, h) = (rc.width as usize, rc.height as usize);
    assert_eq!(reference.depth.len(), w * h, "reference depth map size");
    assert_eq!(confidence.len(), w * h, "confidence map size");
    let thr2 = cfg.pix_threshold * cfg.pix_threshold;
    let mut kept = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = reference.depth[i] as f64;
            if !(d > 0.0) || (confidence[i] as f64) < cfg.conf_threshold {
                continue;
            }
            let world = rc.back_project(x as f64, y as f64, d);
            let confirmed = sources
                .iter()
                .filter(|s| round_trip_within(rc, &world, (x, y), s, thr2))
                .count();
            kept[i] = confirmed >= cfg.min_sources;
        }
    }
    kept
}

/// Whether the reference pixel's point, seen by `source` at its own depth, projects back within the threshold.
fn round_trip_within(
    rc: &Camera,
    world: &nalgebra::Vector3<f64>,
    (x, y): (usize, usize),
    source: &DepthView,
    thr2: f64,
) -> bool {
    let sc = source.camera;
    let Some((u, v, _)) = sc.project(world) else {
        return false;
    };
    if !sc.contains(u, v) {
        return false;
    }
    let (su, sv) = (u.round() as usize, v.round() as usize);
    let ds = source.depth[sv * sc.width as usize + su] as f64;
    if !(ds > 0.0) {
        return false;
    }
    let back = sc.back_project(su as f64, sv as f64, ds);
    match rc.project(&back) {
        Some((bx, by, _)) => (bx - x as f64).powi(2) + (by - y as f64).powi(2) < thr2,
        None => false,
    }
}

/// The completed map of `reference`: `consistent_pixels`, then `fill_and_smooth`.
pub fn complete_map(
    reference: &DepthView,
    confidence: &[f32],
    sources: &[DepthView],
    cfg: &CompleteConfig,
) -> Vec<f32> {
    let kept = consistent_pixels(reference, confidence, sources, cfg);
    let (w, h) = (
        reference.camera.width as usize,
        reference.camera.height as usize,
    );
    let mut dense = reference.depth.to_vec();
    fill_and_smooth(&mut dense, &kept, w, h, cfg.median_radius);
    dense
}

/// Fills the pixels not `kept` with the farther of the nearest kept depths left and right on their row (one
/// side when the other has none; rows without a kept pixel stay as they are), then median-filters the map.
pub fn fill_and_smooth(depth: &mut [f32], kept: &[bool], w: usize, h: usize, median_radius: usize) {
    assert_eq!(depth.len(), w * h);
    assert_eq!(kept.len(), w * h);
    let mut left = vec![None::<f32>; w];
    for y in 0..h {
        let row = &mut depth[y * w..(y + 1) * w];
        let keep = &kept[y * w..(y + 1) * w];
        let mut last = None;
        for x in 0..w {
            if keep[x] {
                last = Some(row[x]);
            }
            left[x] = last;
        }
        let mut right = None;
        for x in (0..w).rev() {
            if keep[x] {
                right = Some(row[x]);
                continue;
            }
            let fill = match (left[x], right) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            if let Some(f) = fill {
                row[x] = f;
            }
        }
    }
    if median_radius > 0 {
        median_filter(depth, w, h, median_radius);
    }
}

/// Median over the (2r+1)^2 window clipped to the image (the lower middle of an even count).
fn median_filter(depth: &mut [f32], w: usize, h: usize, r: usize) {
    let src = depth.to_vec();
    let mut window = Vec::with_capacity((2 * r + 1) * (2 * r + 1));
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
            window.clear();
            for yy in y0..=y1 {
                window.extend_from_slice(&src[yy * w + x0..=yy * w + x1]);
            }
            let mid = (window.len() - 1) / 2;
            let (_, m, _) = window.select_nth_unstable_by(mid, f32::total_cmp);
            depth[y * w + x] = *m;
        }
    }
}

/// Where `infer --complete` writes view `v`'s completed map (the raw one stays in `depth/` for fusion).
pub fn dense_path(run: &Path, v: usize) -> PathBuf {
    run.join("depth_dense").join(format!("{v:08}.pfm"))
}

/// Completes the maps of `views` in a run folder against their sources' maps (the first `max_sources` of
/// pair.txt that have a map in the run) and writes them to `depth_dense/`. Returns the views written.
pub fn complete_run(
    scene: &Scene,
    run: &Path,
    views: &[usize],
    pairs: &[ViewPairs],
    max_sources: usize,
    cfg: &CompleteConfig,
) -> Result<usize> {
    let mut written = 0;
    for &v in views {
        let (depth, camera) = read_depth_map(scene, run, v)?;
        let cp = confidence_path(run, v);
        let conf = read_pfm(&cp)?;
        if (conf.width, conf.height, conf.channels) != (depth.width, depth.height, 1) {
            return Err(Error::format(
                cp,
                "confidence map must be one channel of the depth map's size",
            ));
        }
        let mut maps = Vec::new();
        for &(s, _) in pairs
            .iter()
            .find(|p| p.reference == v)
            .map(|p| p.sources.as_slice())
            .unwrap_or_default()
        {
            if maps.len() == max_sources {
                break;
            }
            if depth_path(run, s).exists() {
                let (m, c) = read_depth_map(scene, run, s)?;
                maps.push((c, m));
            }
        }
        if maps.is_empty() {
            return Err(Error::format(
                depth_path(run, v),
                "no source view of this view has a depth map in the run to complete it with (infer them first)",
            ));
        }
        let sources: Vec<DepthView> = maps
            .iter()
            .map(|(c, m)| DepthView {
                camera: c,
                depth: &m.data,
            })
            .collect();
        let dense = complete_map(
            &DepthView {
                camera: &camera,
                depth: &depth.data,
            },
            &conf.data,
            &sources,
            cfg,
        );
        write_pfm(
            &dense_path(run, v),
            &FloatImage::from_vec(depth.width, depth.height, dense),
        )?;
        written += 1;
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};

    /// A rectified pair: the right camera 0.1 to the right, f = 100, 40 x 20 pixels.
    fn pair() -> (Camera, Camera) {
        let k = Matrix3::new(100.0, 0.0, 20.0, 0.0, 100.0, 10.0, 0.0, 0.0, 1.0);
        let left = Camera::new(k, Matrix3::identity(), Vector3::zeros(), 40, 20);
        let right = Camera::new(k, Matrix3::identity(), Vector3::new(-0.1, 0.0, 0.0), 40, 20);
        (left, right)
    }

    #[test]
    fn left_right_check_keeps_consistent_pixels_and_drops_the_rest() {
        // A fronto-parallel plane at depth 2 (disparity 5 px) seen by both; one left pixel wrong.
        let (l, r) = pair();
        let mut dl = vec![2.0f32; 800];
        let dr = vec![2.0f32; 800];
        dl[10 * 40 + 20] = 1.0;
        let conf = vec![1.0f32; 800];
        let cfg = CompleteConfig::default();
        let kept = consistent_pixels(
            &DepthView {
                camera: &l,
                depth: &dl,
            },
            &conf,
            &[DepthView {
                camera: &r,
                depth: &dr,
            }],
            &cfg,
        );
        for y in 0..20 {
            for x in 0..40 {
                // Left pixels x < 5 see past the right image's left border.
                let expect = x >= 5 && !(x == 20 && y == 10);
                assert_eq!(kept[y * 40 + x], expect, "pixel ({x}, {y})");
            }
        }
        // Low confidence drops a pixel the sources confirm.
        let mut low = conf.clone();
        low[5 * 40 + 30] = 0.5;
        let kept = consistent_pixels(
            &DepthView {
                camera: &l,
                depth: &dl,
            },
            &low,
            &[DepthView {
                camera: &r,
                depth: &dr,
            }],
            &cfg,
        );
        assert!(!kept[5 * 40 + 30] && kept[5 * 40 + 31]);
    }

    #[test]
    fn holes_take_the_background_of_their_row() {
        // One row: foreground 1.0 | hole | background 3.0; a hole at the row start takes its only neighbour.
        let (w, h) = (8, 1);
        let mut d = vec![0.0, 0.0, 1.0, 1.0, 9.0, 9.0, 3.0, 3.0];
        let kept = [false, false, true, true, false, false, true, true];
        fill_and_smooth(&mut d, &kept, w, h, 0);
        assert_eq!(d, vec![1.0, 1.0, 1.0, 1.0, 3.0, 3.0, 3.0, 3.0]);
    }

    #[test]
    fn median_removes_an_isolated_outlier_and_keeps_an_edge() {
        let (w, h) = (7, 7);
        let mut d: Vec<f32> = (0..49).map(|i| if i % 7 < 3 { 1.0 } else { 2.0 }).collect();
        d[3 * 7 + 5] = 50.0;
        let kept = vec![true; 49];
        fill_and_smooth(&mut d, &kept, w, h, 1);
        for y in 0..7 {
            for x in 0..7 {
                assert_eq!(d[y * 7 + x], if x < 3 { 1.0 } else { 2.0 }, "({x}, {y})");
            }
        }
    }
}
