//! The DTU protocol, as the benchmark's Python evaluation does it: greedy radius downsample of the prediction in
//! shuffled order, box cut (BB_min - 60 <= p < BB_max + 120), observation mask (grid rounding half to even),
//! accuracy over masked prediction points, completeness over GT points above the ground plane against the box-cut
//! prediction, distances >= max_dist dropped, overall = mean of the two means.

use super::mat::ObsMask;
use super::{mean_below, median_below};
use crate::io::PointCloud;
use crate::nn::PointIndex;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct DtuParams {
    /// Radius of the greedy downsample (and mesh sampling step), 0 = off.
    pub downsample: f64,
    pub max_dist: f64,
    /// Box margins: BB_min - patch <= p < BB_max + 2 patch.
    pub patch: f64,
    pub seed: u64,
}

impl Default for DtuParams {
    fn default() -> Self {
        DtuParams {
            downsample: 0.2,
            max_dist: 20.0,
            patch: 60.0,
            seed: 0,
        }
    }
}

/// Where the prediction may be cut and masked.
pub struct DtuMasks {
    pub obs: Option<ObsMask>,
    /// Box to cut the prediction to (min, max), when there is no ObsMask.
    pub bbox: Option<[[f64; 3]; 2]>,
    pub plane: Option<[f64; 4]>,
}

#[derive(Clone, Debug, Serialize)]
pub struct DtuScores {
    pub accuracy: f64,
    pub completeness: f64,
    pub overall: f64,
    pub accuracy_median: f64,
    pub completeness_median: f64,
    pub pred_points: usize,
    pub pred_downsampled: usize,
    pub pred_in_box: usize,
    pub pred_in_mask: usize,
    pub accuracy_points: usize,
    pub gt_points: usize,
    pub gt_above_plane: usize,
    pub completeness_points: usize,
}

/// Everything the error clouds need besides the scores.
pub struct DtuDetail {
    pub scores: DtuScores,
    pub pred_down: Vec<[f64; 3]>,
    /// Per downsampled prediction point: its accuracy distance if it was masked in, else None.
    pub pred_dist: Vec<Option<f64>>,
    pub gt_above: Vec<[f64; 3]>,
    pub gt_dist: Vec<f64>,
}

/// Samples a triangle mesh like the DTU Python evaluation (a grid on each triangle at `step`, plus the vertices).
pub fn sample_mesh(cloud: &PointCloud, step: f64) -> Vec<[f64; 3]> {
    let mut out = cloud.positions.clone();
    let samples: Vec<Vec<[f64; 3]>> = cloud
        .faces
        .par_iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| nalgebra::Vector3::from(cloud.positions[i as usize]));
            let (v1, v2) = (b - a, c - a);
            let (l1, l2) = (v1.norm(), v2.norm());
            let area2 = v1.cross(&v2).norm();
            if !(area2 > 0.0) {
                return Vec::new();
            }
            let thr = step * (l1 * l2 / area2).sqrt();
            let (n1, n2) = ((l1 / thr).floor(), (l2 / thr).floor());
            let mut pts = Vec::new();
            for i in 0..=(n1 as usize) {
                for j in 0..=(n2 as usize) {
                    let (ki, kj) = (
                        (i as f64 + 0.5) / n1.max(1e-7),
                        (j as f64 + 0.5) / n2.max(1e-7),
                    );
                    if ki + kj < 1.0 {
                        let q = a + v1 * ki + v2 * kj;
                        pts.push([q.x, q.y, q.z]);
                    }
                }
            }
            pts
        })
        .collect();
    out.extend(samples.into_iter().flatten());
    out
}

/// Greedy radius downsample in a seeded shuffled order: visit points, keep one, drop its neighbours within `r`.
pub fn radius_downsample(points: &[[f64; 3]], r: f64, seed: u64) -> Vec<[f64; 3]> {
    let mut shuffled = points.to_vec();
    shuffled.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    if r <= 0.0 {
        return shuffled;
    }
    let index = PointIndex::new(&shuffled);
    // A kept point only ever drops points after it in the visiting order, so only those neighbours are stored.
    // The radius searches run in Morton order (neighbouring queries share the tree's nodes in cache); the greedy
    // sweep then goes through the shuffled order as the protocol says.
    let order = crate::nn::morton_order(&shuffled);
    let found: Vec<Vec<u32>> = order
        .par_iter()
        .map(|&i| {
            let mut nb: Vec<u32> = index
                .within(&shuffled[i], r)
                .into_iter()
                .filter(|&j| j > i)
                .map(|j| j as u32)
                .collect();
            nb.shrink_to_fit();
            nb
        })
        .collect();
    let mut neighbours: Vec<Vec<u32>> = vec![Vec::new(); shuffled.len()];
    for (&i, nb) in order.iter().zip(found) {
        neighbours[i] = nb;
    }
    let mut keep = vec![true; shuffled.len()];
    for (i, nb) in neighbours.iter().enumerate() {
        if keep[i] {
            for &j in nb {
                keep[j as usize] = false;
            }
        }
    }
    shuffled
        .into_iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(p, _)| p)
        .collect()
}

/// Round half to even, as numpy's around.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 {
        2.0 * (x / 2.0).round()
    } else {
        r
    }
}

pub fn score(pred: &[[f64; 3]], gt: &[[f64; 3]], masks: &DtuMasks, p: &DtuParams) -> DtuDetail {
    let clock = std::time::Instant::now();
    let down = radius_downsample(pred, p.downsample, p.seed);
    let bb = masks.obs.as_ref().map(|o| o.bb).or(masks.bbox);
    let in_box: Vec<bool> = down
        .iter()
        .map(|q| match bb {
            Some(bb) => {
                (0..3).all(|a| q[a] >= bb[0][a] - p.patch && q[a] < bb[1][a] + 2.0 * p.patch)
            }
            None => true,
        })
        .collect();
    let data_in: Vec<[f64; 3]> = down
        .iter()
        .zip(&in_box)
        .filter(|(_, &k)| k)
        .map(|(q, _)| *q)
        .collect();
    let in_obs: Vec<bool> = data_in
        .iter()
        .map(|q| match &masks.obs {
            Some(o) => {
                let g = [0, 1, 2].map(|a| round_half_even((q[a] - o.bb[0][a]) / o.res) as i64);
                o.get(g[0], g[1], g[2]).unwrap_or(false)
            }
            None => true,
        })
        .collect();
    let data_obs: Vec<[f64; 3]> = data_in
        .iter()
        .zip(&in_obs)
        .filter(|(_, &k)| k)
        .map(|(q, _)| *q)
        .collect();
    let gt_above: Vec<[f64; 3]> = match masks.plane {
        Some(pl) => gt
            .iter()
            .filter(|q| pl[0] * q[0] + pl[1] * q[1] + pl[2] * q[2] + pl[3] > 0.0)
            .copied()
            .collect(),
        None => gt.to_vec(),
    };
    log::debug!(
        "dtu: downsampled and masked at {:.2} s",
        clock.elapsed().as_secs_f64()
    );
    // Tree construction is serial: build both at once.
    let (gt_index, pred_index) = rayon::join(|| PointIndex::new(gt), || PointIndex::new(&data_in));
    // Distances at or beyond max_dist are dropped by the protocol (and coloured alike): bounded searches suffice.
    let d2s = gt_index.distances_within(&data_obs, p.max_dist);
    let s2d = pred_index.distances_within(&gt_above, p.max_dist);
    log::debug!("dtu: distances at {:.2} s", clock.elapsed().as_secs_f64());
    let (acc, n_acc) = mean_below(&d2s, p.max_dist);
    let (comp, n_comp) = mean_below(&s2d, p.max_dist);
    let mut pred_dist = vec![None; down.len()];
    let mut k_in = 0;
    let mut k_obs = 0;
    for (i, &b) in in_box.iter().enumerate() {
        if b {
            if in_obs[k_in] {
                pred_dist[i] = Some(d2s[k_obs]);
                k_obs += 1;
            }
            k_in += 1;
        }
    }
    DtuDetail {
        scores: DtuScores {
            accuracy: acc,
            completeness: comp,
            overall: 0.5 * (acc + comp),
            accuracy_median: median_below(&d2s, p.max_dist),
            completeness_median: median_below(&s2d, p.max_dist),
            pred_points: pred.len(),
            pred_downsampled: down.len(),
            pred_in_box: data_in.len(),
            pred_in_mask: data_obs.len(),
            accuracy_points: n_acc,
            gt_points: gt.len(),
            gt_above_plane: gt_above.len(),
            completeness_points: n_comp,
        },
        pred_down: down,
        pred_dist,
        gt_above,
        gt_dist: s2d,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_to_even_like_numpy() {
        assert_eq!(round_half_even(0.5), 0.0);
        assert_eq!(round_half_even(1.5), 2.0);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(-0.5), 0.0);
        assert_eq!(round_half_even(2.6), 3.0);
    }

    #[test]
    fn downsample_keeps_points_at_least_r_apart() {
        let pts: Vec<[f64; 3]> = (0..2000)
            .map(|i| [(i % 50) as f64 * 0.05, (i / 50) as f64 * 0.05, 0.0])
            .collect();
        let d = radius_downsample(&pts, 0.2, 3);
        let idx = PointIndex::new(&d);
        for p in &d {
            assert_eq!(idx.within(p, 0.199).len(), 1);
        }
        assert!(d.len() < 300 && d.len() > 50, "{}", d.len());
    }

    #[test]
    fn a_perfect_prediction_scores_zero() {
        let gt: Vec<[f64; 3]> = (0..400)
            .map(|i| [(i % 20) as f64, (i / 20) as f64, 0.0])
            .collect();
        let m = DtuMasks {
            obs: None,
            bbox: None,
            plane: None,
        };
        let s = score(
            &gt,
            &gt,
            &m,
            &DtuParams {
                downsample: 0.0,
                ..Default::default()
            },
        )
        .scores;
        assert_eq!((s.accuracy, s.completeness, s.overall), (0.0, 0.0, 0.0));
    }
}
