//! Nearest-neighbour queries over 3D points (kiddo's immutable k-d tree), parallel over queries with rayon.

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;

/// A static index over a point set. Points are stored in a fixed rotated frame: scanned and fused clouds are full
/// of axis-aligned planes (a floor at z = 0, walls), on which the tree's axis-cycling median splits degenerate into
/// huge leaves; a generic rotation removes that, and distances do not change (beyond ~1e-16 relative).
pub struct PointIndex {
    tree: ImmutableKdTree<f64, u64, 3, 32>,
    len: usize,
}

/// Rz(1.1) * Ry(0.7) * Rx(0.5): generic enough that no common plane stays axis-aligned.
const ROT: [[f64; 3]; 3] = [
    [0.34692944965489897, -0.6420128749940078, 0.6837100447587979],
    [0.681632986593423, 0.6733213711828908, 0.2863822667277469],
    [-0.644217687237691, 0.3666848775860826, 0.6712121661589577],
];

#[inline]
fn rotate(p: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|r| ROT[r][0] * p[0] + ROT[r][1] * p[1] + ROT[r][2] * p[2])
}

impl PointIndex {
    pub fn new(points: &[[f64; 3]]) -> Self {
        let rotated: Vec<[f64; 3]> = points.par_iter().map(rotate).collect();
        PointIndex {
            tree: ImmutableKdTree::new_from_slice(&rotated),
            len: points.len(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Distance to and index of the nearest point; `(inf, usize::MAX)` on an empty index.
    pub fn nearest(&self, q: &[f64; 3]) -> (f64, usize) {
        if self.len == 0 {
            return (f64::INFINITY, usize::MAX);
        }
        let n = self.tree.nearest_one::<SquaredEuclidean>(&rotate(q));
        (n.distance.sqrt(), n.item as usize)
    }

    /// Indices of the points within `radius` of `q` (unsorted).
    pub fn within(&self, q: &[f64; 3], radius: f64) -> Vec<usize> {
        if self.len == 0 {
            return Vec::new();
        }
        self.tree
            .within_unsorted::<SquaredEuclidean>(&rotate(q), radius * radius)
            .into_iter()
            .map(|n| n.item as usize)
            .collect()
    }

    /// Nearest-neighbour distance for every query, in parallel.
    pub fn distances(&self, queries: &[[f64; 3]]) -> Vec<f64> {
        queries.par_iter().map(|q| self.nearest(q).0).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal() {
        for a in 0..3 {
            for b in 0..3 {
                let d: f64 = (0..3).map(|k| ROT[a][k] * ROT[b][k]).sum();
                assert!(
                    (d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-12,
                    "{a} {b} {d}"
                );
            }
        }
    }

    #[test]
    fn nearest_matches_brute_force_with_duplicates() {
        let mut pts: Vec<[f64; 3]> = (0..500)
            .map(|i| {
                let f = i as f64;
                [
                    (f * 0.37).sin() * 10.0,
                    (f * 0.11).cos() * 10.0,
                    (f * 0.07).sin(),
                ]
            })
            .collect();
        pts.extend(std::iter::repeat_n([1.0, 1.0, 1.0], 100));
        let idx = PointIndex::new(&pts);
        for q in [[0.0, 0.0, 0.0], [5.0, -3.0, 1.0], [1.0, 1.0, 1.0]] {
            let brute = pts
                .iter()
                .map(|p| {
                    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            assert!((idx.nearest(&q).0 - brute).abs() < 1e-12);
        }
        assert_eq!(idx.within(&[1.0, 1.0, 1.0], 1e-9).len(), 100);
    }
}
