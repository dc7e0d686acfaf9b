//! The per-view filters: photometric (confidence) and geometric (reprojection) consistency, as the MVSNet-family
//! evaluation scripts do it, and the fused points of one reference view.

use super::normals::normal_at;
use super::{FusionConfig, ViewStats};
use crate::camera::Camera;
use crate::io::{FloatImage, PointCloud};
use crate::mvs::warp::ViewWarp;

/// A view's depth map, its image resized to the map, and the camera at the map's resolution.
pub struct ViewMaps {
    pub depth: FloatImage,
    pub image: image::RgbImage,
    pub camera: Camera,
}

/// Bilinear sample of a map like cv2.remap(INTER_LINEAR, BORDER_CONSTANT = 0): taps outside count as 0.
pub fn remap_linear(map: &FloatImage, u: f64, v: f64) -> f64 {
    let taps = crate::mvs::warp::bilinear_taps(u, v, map.height, map.width);
    taps.iter()
        .map(|&(i, w)| map.data[i] as f64 * w as f64)
        .sum()
}

fn sample_rgb(img: &image::RgbImage, u: f64, v: f64) -> [f64; 3] {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let taps = crate::mvs::warp::bilinear_taps(u, v, h, w);
    let mut c = [0.0; 3];
    let mut total = 0.0;
    for (i, wt) in taps {
        if wt > 0.0 {
            let p = img.get_pixel((i % w) as u32, (i / w) as u32).0;
            for k in 0..3 {
                c[k] += p[k] as f64 * wt as f64;
            }
            total += wt as f64;
        }
    }
    if total > 0.0 {
        c.map(|v| v / total)
    } else {
        c
    }
}

/// What one source says about one reference pixel.
pub struct Reprojection {
    /// Pixel distance between the reference pixel and its round trip.
    pub pix_error: f64,
    /// |reprojected depth - reference depth| / reference depth.
    pub rel_error: f64,
    /// Depth of the round-trip point in the reference camera.
    pub depth: f64,
    /// Where the pixel lands in the source.
    pub source_uv: (f64, f64),
}

/// Reference pixel (x, y) at depth d -> source -> its depth there (bilinear) -> back into the reference, with the
/// reference-to-source and source-to-reference pixel maps (`ViewWarp`s) precomputed per pair.
pub fn reproject_warped(
    w: &(ViewWarp, ViewWarp),
    x: usize,
    y: usize,
    d: f64,
    src: &ViewMaps,
) -> Option<Reprojection> {
    let (u, v) = w.0.project(&w.0.ray(x as f64, y as f64), d)?;
    let ds = remap_linear(&src.depth, u, v);
    if !(ds > 0.0) {
        return None;
    }
    let a = w.1.ray(u, v);
    // The third homogeneous coordinate of K x is the camera-space depth.
    let z2 = a[2] * ds + w.1.b[2];
    let (u2, v2) = w.1.project(&a, ds)?;
    Some(Reprojection {
        pix_error: ((u2 - x as f64).powi(2) + (v2 - y as f64).powi(2)).sqrt(),
        rel_error: (z2 - d).abs() / d,
        depth: z2,
        source_uv: (u, v),
    })
}

/// Filters reference view `r` against its sources and returns its fused points, statistics and kept-pixel mask.
pub fn check_view(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
) -> (PointCloud, ViewStats, Vec<bool>) {
    let (w, h) = (reference.depth.width, reference.depth.height);
    let rc = &reference.camera;
    let mut stats = ViewStats {
        view: r,
        ..Default::default()
    };
    let mut cloud = PointCloud {
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
        extras: vec![("views".into(), Vec::new())],
        ..Default::default()
    };
    // The fused depth map, then points from it (normals need the neighbours' fused depths).
    let mut fused = FloatImage::new(w, h, 1);
    let mut colour = vec![[0f64; 3]; w * h];
    let mut support = vec![0u32; w * h];
    let warps: Vec<(ViewWarp, ViewWarp)> = sources
        .iter()
        .map(|s| (ViewWarp::new(rc, &s.camera), ViewWarp::new(&s.camera, rc)))
        .collect();
    let mut reps: Vec<(Reprojection, usize)> = Vec::with_capacity(sources.len());
    for y in 0..h {
        for x in 0..w {
            let d = reference.depth.get(x, y) as f64;
            if !(d > 0.0) || !d.is_finite() {
                continue;
            }
            stats.valid += 1;
            if let Some(c) = conf {
                if !(c.get(x, y) > cfg.conf_threshold) {
                    continue;
                }
            }
            stats.photometric += 1;
            reps.clear();
            for (k, s) in sources.iter().enumerate() {
                if let Some(rp) = reproject_warped(&warps[k], x, y, d, s) {
                    reps.push((rp, k));
                }
            }
            let count = |pix: f64, rel: f64| {
                reps.iter()
                    .filter(|(rp, _)| rp.pix_error < pix && rp.rel_error < rel)
                    .count()
            };
            // The thresholds a pixel passes at: fixed, or the tightest dynamic level i = 2..10 that has i views.
            let level = if cfg.dynamic {
                (2..=10)
                    .map(|i| (i as f64 / 4.0, i as f64 / 1300.0, i))
                    .find(|&(p, r, i)| count(p, r) >= i)
            } else {
                Some((cfg.pix_threshold, cfg.depth_threshold, cfg.min_views))
                    .filter(|&(p, r, n)| count(p, r) >= n)
            };
            let Some((pix_thr, rel_thr, _)) = level else {
                continue;
            };
            let consistent = reps
                .iter()
                .filter(|(rp, _)| rp.pix_error < pix_thr && rp.rel_error < rel_thr);
            stats.geometric += 1;
            let n = consistent.clone().count() as f64 + 1.0;
            let fd = (d + consistent.clone().map(|(rp, _)| rp.depth).sum::<f64>()) / n;
            fused.set(x, y, fd as f32);
            let mut c = reference
                .image
                .get_pixel(x as u32, y as u32)
                .0
                .map(|v| v as f64);
            for (rp, k) in consistent {
                let s = sample_rgb(&sources[*k].image, rp.source_uv.0, rp.source_uv.1);
                for a in 0..3 {
                    c[a] += s[a];
                }
            }
            colour[y * w + x] = c.map(|v| v / n);
            support[y * w + x] = n as u32;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let fd = fused.get(x, y) as f64;
            if fd <= 0.0 {
                continue;
            }
            let p = rc.back_project(x as f64, y as f64, fd);
            let nrm = normal_at(&fused, rc, x, y).unwrap_or_else(|| -rc.axis());
            cloud.positions.push([p.x, p.y, p.z]);
            cloud.normals.as_mut().expect("normals").push([
                nrm.x as f32,
                nrm.y as f32,
                nrm.z as f32,
            ]);
            cloud
                .colors
                .as_mut()
                .expect("colours")
                .push(colour[y * w + x].map(|v| v.round().clamp(0.0, 255.0) as u8));
            cloud.extras[0].1.push(support[y * w + x] as f32);
            stats.kept += 1;
        }
    }
    let kept = fused.data.iter().map(|&d| d > 0.0).collect();
    (cloud, stats, kept)
}
