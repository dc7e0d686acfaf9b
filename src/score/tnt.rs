//! The Tanks-and-Temples protocol: optional alignment (matrix, then point-to-point ICP with scale in three passes
//! as the official script), crop to the official volume (axis range + polygon, even-odd), voxel downsample both
//! clouds at tau/2 (cell mean, grid origin at each cloud's min corner - v/2), precision / recall = share of
//! nearest-neighbour distances below tau, F = 2PR / (P + R), cumulative curves up to 5 tau.

use crate::error::{Error, Result};
use crate::nn::PointIndex;
use nalgebra::{Matrix3, Matrix4, Vector3};
use serde::Serialize;
use std::path::Path;

/// The official crop volume (open3d's SelectionPolygonVolume json).
#[derive(Clone, Debug, serde::Deserialize)]
pub struct CropVolume {
    pub axis_max: f64,
    pub axis_min: f64,
    pub bounding_polygon: Vec<[f64; 3]>,
    pub orthogonal_axis: String,
}

impl CropVolume {
    pub fn load(path: &Path) -> Result<CropVolume> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let v: CropVolume = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("not a crop volume: {e}")))?;
        if v.bounding_polygon.len() < 3 {
            return Err(Error::format(
                path,
                "bounding_polygon needs at least 3 points",
            ));
        }
        v.axis().ok_or_else(|| {
            Error::format(
                path,
                format!("orthogonal_axis '{}' is not X, Y or Z", v.orthogonal_axis),
            )
        })?;
        Ok(v)
    }

    fn axis(&self) -> Option<usize> {
        match self.orthogonal_axis.to_ascii_uppercase().as_str() {
            "X" => Some(0),
            "Y" => Some(1),
            "Z" => Some(2),
            _ => None,
        }
    }

    /// Inside the axis range and the polygon (even-odd crossings in the two other axes).
    pub fn contains(&self, p: &[f64; 3]) -> bool {
        let ax = self.axis().unwrap_or(2);
        if p[ax] < self.axis_min || p[ax] > self.axis_max {
            return false;
        }
        let (a, b) = match ax {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let poly = &self.bounding_polygon;
        let mut inside = false;
        let mut j = poly.len() - 1;
        for i in 0..poly.len() {
            let (xi, yi, xj, yj) = (poly[i][a], poly[i][b], poly[j][a], poly[j][b]);
            if (yi > p[b]) != (yj > p[b]) && p[a] < (xj - xi) * (p[b] - yi) / (yj - yi) + xi {
                inside = !inside;
            }
            j = i;
        }
        inside
    }
}

/// Reads a 4x4 matrix written as 16 numbers (row by row).
pub fn read_matrix(path: &Path) -> Result<Matrix4<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| Error::format(path, format!("'{t}' is not a number")))
        })
        .collect::<Result<_>>()?;
    if v.len() != 16 || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::format(
            path,
            format!(
                "expected 16 finite numbers (a 4x4 matrix), found {}",
                v.len()
            ),
        ));
    }
    Ok(Matrix4::from_row_slice(&v))
}

pub fn transform(points: &[[f64; 3]], m: &Matrix4<f64>) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    if *m == Matrix4::identity() {
        return points.to_vec();
    }
    points
        .par_iter()
        .map(|p| {
            let q = m * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
            [q.x / q.w, q.y / q.w, q.z / q.w]
        })
        .collect()
}

/// open3d's VoxelDownSample: cells of size `v` from (min corner - v/2), each replaced by the mean of its points.
pub fn voxel_downsample(points: &[[f64; 3]], v: f64) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    if points.is_empty() || v <= 0.0 {
        return points.to_vec();
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let origin = lo.map(|x| x - 0.5 * v);
    let cell = |p: &[f64; 3]| [0, 1, 2].map(|a| ((p[a] - origin[a]) / v).floor() as i64);
    // Cell keys in parallel, sorted by (cell, input index): a cell's points stay in input order, so the sums are
    // accumulated in open3d's order; then one mean per run of equal keys; cells come out in (x, y, z) order.
    // The largest cell index is the bounding box corner's (floor and the division are monotonic).
    let max_cell = cell(&hi).into_iter().max().unwrap_or(0);
    if max_cell < 1 << 21 && points.len() <= u32::MAX as usize {
        // Usual case: the three cell indices packed into one u64 (the same order), 12-byte sort items.
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                let c = cell(p).map(|x| x as u64);
                ((c[0] << 42) | (c[1] << 21) | c[2], i as u32)
            })
            .collect();
        keyed.par_sort_unstable();
        keyed
            .chunk_by(|a, b| a.0 == b.0)
            .map(|run| mean_of(points, run.iter().map(|&(_, i)| i as usize)))
            .collect()
    } else {
        let mut keyed: Vec<([i64; 3], usize)> = points
            .par_iter()
            .enumerate()
            .map(|(i, p)| (cell(p), i))
            .collect();
        keyed.par_sort_unstable();
        keyed
            .chunk_by(|a, b| a.0 == b.0)
            .map(|run| mean_of(points, run.iter().map(|&(_, i)| i)))
            .collect()
    }
}

/// The mean of `points[i]` over `members`, summed in the members' order.
fn mean_of(points: &[[f64; 3]], members: impl Iterator<Item = usize>) -> [f64; 3] {
    let (mut sum, mut n) = ([0.0; 3], 0usize);
    for i in members {
        for a in 0..3 {
            sum[a] += points[i][a];
        }
        n += 1;
    }
    sum.map(|x| x / n as f64)
}

/// Point-to-point ICP with scale (Umeyama): returns the transform that maps `src` onto `dst`.
pub fn icp_with_scale(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    max_dist: f64,
    iterations: usize,
) -> Matrix4<f64> {
    let index = PointIndex::new(dst);
    let mut total = Matrix4::identity();
    let mut cur = src.to_vec();
    let mut last_rmse = f64::INFINITY;
    for _ in 0..iterations {
        let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = cur
            .iter()
            .filter_map(|p| {
                let (d, i) = index.nearest(p);
                (d < max_dist).then(|| (Vector3::from(*p), Vector3::from(dst[i])))
            })
            .collect();
        if pairs.len() < 3 {
            break;
        }
        let n = pairs.len() as f64;
        let ms = pairs.iter().map(|p| p.0).sum::<Vector3<f64>>() / n;
        let md = pairs.iter().map(|p| p.1).sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        let mut var_s = 0.0;
        for (s, d) in &pairs {
            cov += (d - md) * (s - ms).transpose();
            var_s += (s - ms).norm_squared();
        }
        cov /= n;
        var_s /= n;
        let svd = cov.svd(true, true);
        let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
        let mut sgn = Matrix3::identity();
        if (u * vt).determinant() < 0.0 {
            sgn[(2, 2)] = -1.0;
        }
        let r = u * sgn * vt;
        let scale = (svd.singular_values.component_mul(&sgn.diagonal())).sum() / var_s.max(1e-300);
        let t = md - r * ms * scale;
        let mut step = Matrix4::identity();
        step.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * scale));
        step.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        total = step * total;
        cur = transform(src, &total);
        let rmse = (pairs
            .iter()
            .map(|(s, d)| (scale * r * s + t - d).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        if (last_rmse - rmse).abs() < 1e-6 * rmse.max(1e-12) {
            break;
        }
        last_rmse = rmse;
    }
    total
}

/// The official script's refinement: ICP at 80 tau, then 20 tau (both on tau voxels), then 2 tau (on 2 tau voxels).
pub fn refine_alignment(
    pred: &[[f64; 3]],
    gt: &[[f64; 3]],
    init: &Matrix4<f64>,
    tau: f64,
) -> Matrix4<f64> {
    let mut m = *init;
    for (voxel, thr) in [(tau, 80.0 * tau), (tau, 20.0 * tau), (2.0 * tau, 2.0 * tau)] {
        let s = voxel_downsample(&transform(pred, &m), voxel);
        let t = voxel_downsample(gt, voxel);
        m = icp_with_scale(&s, &t, thr, 20) * m;
    }
    m
}

#[derive(Clone, Debug, Serialize)]
pub struct TntScores {
    pub tau: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    pub pred_points: usize,
    pub gt_points: usize,
    pub pred_evaluated: usize,
    pub gt_evaluated: usize,
    /// Thresholds 0..5 tau and the cumulative precision / recall at each.
    pub curve_thresholds: Vec<f64>,
    pub precision_curve: Vec<f64>,
    pub recall_curve: Vec<f64>,
}

pub struct TntDetail {
    pub scores: TntScores,
    pub pred: Vec<[f64; 3]>,
    pub pred_dist: Vec<f64>,
    pub gt: Vec<[f64; 3]>,
    pub gt_dist: Vec<f64>,
}

/// Scores an aligned prediction; `downsample` turns the tau/2 voxel step on or off.
pub fn score(
    pred: &[[f64; 3]],
    gt: &[[f64; 3]],
    tau: f64,
    crop: Option<&CropVolume>,
    downsample: bool,
) -> TntDetail {
    let clock = std::time::Instant::now();
    let cut = |pts: &[[f64; 3]]| -> Vec<[f64; 3]> {
        use rayon::prelude::*;
        match crop {
            Some(c) => pts.par_iter().filter(|p| c.contains(p)).copied().collect(),
            None => pts.to_vec(),
        }
    };
    // The two clouds go through crop and downsampling side by side (parts of each step are serial).
    let prepare = |pts: &[[f64; 3]]| {
        let kept = cut(pts);
        if downsample {
            voxel_downsample(&kept, tau / 2.0)
        } else {
            kept
        }
    };
    let (p, g) = rayon::join(|| prepare(pred), || prepare(gt));
    log::debug!(
        "tnt: cropped and downsampled at {:.2} s",
        clock.elapsed().as_secs_f64()
    );
    // Every output (P/R, curves to 5 tau, clouds saturating at 3 tau) only needs distances below 5 tau.
    // Tree construction is serial: build both at once.
    let (g_index, p_index) = rayon::join(|| PointIndex::new(&g), || PointIndex::new(&p));
    let d_pred = g_index.distances_within(&p, 5.0 * tau);
    let d_gt = p_index.distances_within(&g, 5.0 * tau);
    log::debug!("tnt: distances at {:.2} s", clock.elapsed().as_secs_f64());
    let share = |d: &[f64], t: f64| {
        if d.is_empty() {
            0.0
        } else {
            d.iter().filter(|&&x| x < t).count() as f64 / d.len() as f64
        }
    };
    let (precision, recall) = (share(&d_pred, tau), share(&d_gt, tau));
    let fscore = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    let thresholds: Vec<f64> = (0..=100).map(|i| 5.0 * tau * i as f64 / 100.0).collect();
    // Cumulative curves from sorted copies: each threshold is one binary search, not a pass over all distances
    // (101 passes over two clouds took longer than the nearest-neighbour searches).
    let curve = |d: &[f64]| -> Vec<f64> {
        use rayon::prelude::*;
        let mut sorted = d.to_vec();
        sorted.par_sort_unstable_by(f64::total_cmp);
        thresholds
            .iter()
            .map(|&t| {
                if sorted.is_empty() {
                    0.0
                } else {
                    sorted.partition_point(|&x| x < t) as f64 / sorted.len() as f64
                }
            })
            .collect()
    };
    let (precision_curve, recall_curve) = rayon::join(|| curve(&d_pred), || curve(&d_gt));
    TntDetail {
        scores: TntScores {
            tau,
            precision,
            recall,
            fscore,
            pred_points: pred.len(),
            gt_points: gt.len(),
            pred_evaluated: p.len(),
            gt_evaluated: g.len(),
            precision_curve,
            recall_curve,
            curve_thresholds: thresholds,
        },
        pred: p,
        pred_dist: d_pred,
        gt: g,
        gt_dist: d_gt,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_crop_is_even_odd() {
        let c = CropVolume {
            axis_max: 1.0,
            axis_min: -1.0,
            bounding_polygon: vec![
                [0.0, 0.0, 0.0],
                [4.0, 0.0, 0.0],
                [4.0, 4.0, 0.0],
                [0.0, 4.0, 0.0],
            ],
            orthogonal_axis: "Z".into(),
        };
        assert!(c.contains(&[1.0, 1.0, 0.5]));
        assert!(!c.contains(&[5.0, 1.0, 0.5]));
        assert!(!c.contains(&[1.0, 1.0, 1.5]));
    }

    #[test]
    fn voxel_downsample_means_cells() {
        let pts = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let d = voxel_downsample(&pts, 0.5);
        assert_eq!(d.len(), 2);
        assert!((d[0][0] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn icp_recovers_a_similarity() {
        let src: Vec<[f64; 3]> = (0..600)
            .map(|i| {
                let f = i as f64;
                [
                    (f * 0.37).sin() * 3.0,
                    (f * 0.11).cos() * 2.0,
                    (f * 0.05).sin() * 1.5 + (f * 0.71).cos(),
                ]
            })
            .collect();
        let r = nalgebra::Rotation3::from_euler_angles(0.05, -0.03, 0.04).into_inner();
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * 1.05));
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(0.05, -0.02, 0.03));
        let dst = transform(&src, &m);
        let est = icp_with_scale(&src, &dst, 1.0, 50);
        assert!((est - m).abs().max() < 1e-3, "{est} vs {m}");
    }
}
