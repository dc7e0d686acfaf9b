//! Nearest-neighbour queries over 3D points (kiddo's immutable k-d tree), parallel over queries with rayon.

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;

/// A static index over a point set.
pub struct PointIndex {
    tree: ImmutableKdTree<f64, u64, 3, 32>,
    len: usize,
}

impl PointIndex {
    pub fn new(points: &[[f64; 3]]) -> Self {
        PointIndex {
            tree: ImmutableKdTree::new_from_slice(points),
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
        let n = self.tree.nearest_one::<SquaredEuclidean>(q);
        (n.distance.sqrt(), n.item as usize)
    }

    /// Indices of the points within `radius` of `q` (unsorted).
    pub fn within(&self, q: &[f64; 3], radius: f64) -> Vec<usize> {
        if self.len == 0 {
            return Vec::new();
        }
        self.tree
            .within_unsorted::<SquaredEuclidean>(q, radius * radius)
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
