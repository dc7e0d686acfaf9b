//! The per-view filters: photometric (confidence) and geometric (reprojection) consistency, as the MVSNet-family
//! evaluation scripts do it, and the fused points of one reference view.

use super::normals::normal_at;
use super::{FusionConfig, ViewStats};
use crate::camera::Camera;
use crate::io::{FloatImage, PointCloud};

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

/// Reference pixel (x, y) at depth d -> source -> its depth there -> back into the reference.
pub fn reproject(rc: &Camera, x: usize, y: usize, d: f64, src: &ViewMaps) -> Option<Reprojection> {
    let p = rc.back_project(x as f64, y as f64, d);
    let (u, v, _) = src.camera.project(&p)?;
    let ds = remap_linear(&src.depth, u, v);
    if !(ds > 0.0) {
        return None;
    }
    let q = src.camera.back_project(u, v, ds);
    let (u2, v2, z2) = rc.project(&q)?;
    Some(Reprojection {
        pix_error: ((u2 - x as f64).powi(2) + (v2 - y as f64).powi(2)).sqrt(),
        rel_error: (z2 - d).abs() / d,
        depth: z2,
        source_uv: (u, v),
    })
}

/// Filters reference view `r` against its sources and returns its fused points.
pub fn check_view(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
) -> (PointCloud, ViewStats) {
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
            let reps: Vec<(Reprojection, usize)> = sources
                .iter()
                .enumerate()
                .filter_map(|(k, s)| reproject(rc, x, y, d, s).map(|rp| (rp, k)))
                .collect();
            let consistent: Vec<&(Reprojection, usize)> = if cfg.dynamic {
                // Levels i = 2..10: a looser level needs more agreeing views.
                let mut best: Option<Vec<&(Reprojection, usize)>> = None;
                for i in 2..=10 {
                    let ok: Vec<_> = reps
                        .iter()
                        .filter(|(rp, _)| {
                            rp.pix_error < i as f64 / 4.0 && rp.rel_error < i as f64 / 1300.0
                        })
                        .collect();
                    if ok.len() >= i {
                        best = Some(ok);
                        break;
                    }
                }
                match best {
                    Some(b) => b,
                    None => continue,
                }
            } else {
                let ok: Vec<_> = reps
                    .iter()
                    .filter(|(rp, _)| {
                        rp.pix_error < cfg.pix_threshold && rp.rel_error < cfg.depth_threshold
                    })
                    .collect();
                if ok.len() < cfg.min_views {
                    continue;
                }
                ok
            };
            stats.geometric += 1;
            let n = consistent.len() as f64 + 1.0;
            let fd = (d + consistent.iter().map(|(rp, _)| rp.depth).sum::<f64>()) / n;
            fused.set(x, y, fd as f32);
            let mut c = reference
                .image
                .get_pixel(x as u32, y as u32)
                .0
                .map(|v| v as f64);
            for (rp, k) in &consistent {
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
    (cloud, stats)
}
