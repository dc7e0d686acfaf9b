//! Nearest-neighbour queries over 3D points (kiddo's immutable k-d tree), parallel over queries with rayon.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// A static index over a point set. Points are stored in a fixed rotated frame: scanned and fused clouds are full
/// of axis-aligned planes (a floor at z = 0, walls), on which the tree's axis-cycling median splits degenerate into
/// huge leaves; a generic rotation removes that, and distances do not change (beyond ~1e-16 relative).
pub struct PointIndex {
    tree: ImmutableKdTree<f64, 3>,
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
        let clock = std::time::Instant::now();
        let rotated: Vec<[f64; 3]> = points.par_iter().map(rotate).collect();
        let tree =
            ImmutableKdTree::new_from_slice(&rotated).expect("a k-d tree over finite points");
        log::debug!(
            "k-d tree over {} points built in {:.2} s",
            points.len(),
            clock.elapsed().as_secs_f64()
        );
        PointIndex {
            tree,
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
        let n = self
            .tree
            .query(&rotate(q))
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        (n.distance.sqrt(), n.item as usize)
    }

    /// Indices of the points within `radius` of `q` (unsorted).
    pub fn within(&self, q: &[f64; 3], radius: f64) -> Vec<usize> {
        if self.len == 0 {
            return Vec::new();
        }
        self.tree
            .query(&rotate(q))
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .unsorted()
            .execute()
            .into_iter()
            .map(|n| n.item as usize)
            .collect()
    }

    /// Nearest-neighbour distance for every query, in parallel. Queries are visited in Morton (Z-curve) order, so
    /// successive descents share the tree's upper levels and leaves in cache (shuffled or scattered queries would
    /// miss on nearly every node); results come back in the input order.
    pub fn distances(&self, queries: &[[f64; 3]]) -> Vec<f64> {
        in_morton_order(queries, |q| self.nearest(q).0)
    }

    /// Nearest-neighbour distance for every query where it is below `bound`, `f64::INFINITY` elsewhere: the searches
    /// of far queries (outliers, holes) stop at the bound instead of visiting half the tree.
    pub fn distances_within(&self, queries: &[[f64; 3]], bound: f64) -> Vec<f64> {
        if self.len == 0 {
            return vec![f64::INFINITY; queries.len()];
        }
        let one = std::num::NonZero::new(1usize).expect("1 is not 0");
        in_morton_order(queries, |q| {
            self.tree
                .query(&rotate(q))
                .nearest_n::<SquaredEuclidean<f64>>(one)
                .within(bound * bound)
                .exclusive_boundaries()
                .execute()
                .first()
                .map_or(f64::INFINITY, |n| n.distance.sqrt())
        })
    }
}

/// `f` of every query, evaluated in parallel in Morton order, returned in the input order.
fn in_morton_order(queries: &[[f64; 3]], f: impl Fn(&[f64; 3]) -> f64 + Sync) -> Vec<f64> {
    let order = morton_order(queries);
    let found: Vec<f64> = order.par_iter().map(|&i| f(&queries[i])).collect();
    let mut out = vec![0.0; queries.len()];
    for (&i, d) in order.iter().zip(found) {
        out[i] = d;
    }
    out
}

/// Spreads the low 21 bits of `v` to every third bit (the Morton interleave of one axis).
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// Indices of `points` sorted along the Z curve of their bounding box (non-finite points last). Written here: the
/// crates that encode Morton codes would add a dependency for ten lines.
pub fn morton_order(points: &[[f64; 3]]) -> Vec<usize> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points.iter().filter(|p| p.iter().all(|c| c.is_finite())) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let scale: [f64; 3] =
        [0, 1, 2].map(|a| ((1u64 << 21) - 1) as f64 / (hi[a] - lo[a]).max(1e-300));
    let mut keyed: Vec<(u64, usize)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            if !p.iter().all(|c| c.is_finite()) {
                return (u64::MAX, i);
            }
            let q = [0, 1, 2].map(|a| ((p[a] - lo[a]) * scale[a]) as u64);
            (
                spread3(q[0]) | (spread3(q[1]) << 1) | (spread3(q[2]) << 2),
                i,
            )
        })
        .collect();
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_order_is_a_permutation_along_the_z_curve() {
        assert_eq!(spread3(0b111), 0b1001001);
        let pts: Vec<[f64; 3]> = (0..1000)
            .map(|i| [(i * 7 % 10) as f64, (i * 3 % 10) as f64, (i % 10) as f64])
            .chain([[f64::NAN, 0.0, 0.0]])
            .collect();
        let order = morton_order(&pts);
        let mut seen = order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..pts.len()).collect::<Vec<_>>());
        assert_eq!(*order.last().unwrap(), 1000, "non-finite points go last");
        // Neighbours along the order are close: the mean step is far below a random order's.
        let step: f64 = order
            .windows(2)
            .take(999)
            .map(|w| {
                (0..3)
                    .map(|a| (pts[w[0]][a] - pts[w[1]][a]).abs())
                    .sum::<f64>()
            })
            .sum::<f64>()
            / 999.0;
        assert!(step < 3.0, "mean L1 step {step}");
    }

    #[test]
    fn distances_come_back_in_query_order() {
        let pts: Vec<[f64; 3]> = (0..300).map(|i| [i as f64, 0.0, 0.0]).collect();
        let idx = PointIndex::new(&pts);
        let queries: Vec<[f64; 3]> = (0..50).map(|i| [(i * 37 % 300) as f64, 0.5, 0.0]).collect();
        for (q, d) in queries.iter().zip(idx.distances(&queries)) {
            assert!((d - idx.nearest(q).0).abs() < 1e-15 && (d - 0.5).abs() < 1e-12);
        }
    }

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
