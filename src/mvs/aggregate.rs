//! Semi-global aggregation (Hirschmüller's SGM) of the stage-1 plane costs at inference.
//!
//! The 2D regulariser sees a window of about 30 pixels at 1/4 resolution, too little context for large weakly
//! textured surfaces (a white wall, a lampshade): its per-pixel distributions there are flat or wrong. Aggregating
//! the costs (negative log-probabilities) along 8 straight paths with SGM's two smoothness penalties carries the
//! depth of the textured edges into such regions; where the network is already sure, the aggregation leaves its
//! minimum where it is.

/// SGM penalties in nats of the per-pixel cost: `p1` for a step of one plane between neighbours, `p2` for larger
/// steps. Both zero turn the aggregation off.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SgmPenalties {
    pub p1: f32,
    pub p2: f32,
}

/// The 8 path directions (dx, dy).
const PATHS: [(isize, isize); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (-1, -1),
    (1, -1),
    (-1, 1),
];

/// Aggregates logits (D, h, w), plane-major, and returns new logits of the same layout: minus the mean over
/// the 8 paths of the SGM path costs L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d±1) + p1,
/// min_k L_r(p-r, k) + p2) - min_k L_r(p-r, k), with C = -log softmax(logits) per pixel.
pub fn semi_global_logits(
    logits: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    pen: SgmPenalties,
) -> Vec<f32> {
    let n = h * w;
    assert_eq!(logits.len(), planes * n, "logits must be (D, h, w)");
    // Pixel-major costs: C[p * D + d].
    let mut cost = vec![0f32; n * planes];
    for p in 0..n {
        let row = &mut cost[p * planes..(p + 1) * planes];
        let mut max = f32::NEG_INFINITY;
        for (d, c) in row.iter_mut().enumerate() {
            *c = logits[d * n + p];
            max = max.max(*c);
        }
        let lse = max + row.iter().map(|&c| (c - max).exp()).sum::<f32>().ln();
        row.iter_mut().for_each(|c| *c = lse - *c);
    }
    let mut total = vec![0f32; n * planes];
    let mut path = vec![0f32; n * planes];
    for &(dx, dy) in &PATHS {
        aggregate_path(&cost, &mut path, planes, h, w, dx, dy, pen);
        total.iter_mut().zip(&path).for_each(|(t, l)| *t += l);
    }
    let scale = 1.0 / PATHS.len() as f32;
    let mut out = vec![0f32; planes * n];
    for p in 0..n {
        for d in 0..planes {
            out[d * n + p] = -total[p * planes + d] * scale;
        }
    }
    out
}

/// One path's costs, pixels visited so that p - r comes before p.
#[allow(clippy::too_many_arguments)]
fn aggregate_path(
    cost: &[f32],
    out: &mut [f32],
    planes: usize,
    h: usize,
    w: usize,
    dx: isize,
    dy: isize,
    pen: SgmPenalties,
) {
    let ys: Vec<usize> = if dy < 0 {
        (0..h).rev().collect()
    } else {
        (0..h).collect()
    };
    let xs: Vec<usize> = if dx < 0 {
        (0..w).rev().collect()
    } else {
        (0..w).collect()
    };
    let mut prev = vec![0f32; planes];
    for &y in &ys {
        for &x in &xs {
            let p = y * w + x;
            let (px, py) = (x as isize - dx, y as isize - dy);
            let c = &cost[p * planes..(p + 1) * planes];
            if px < 0 || py < 0 || px >= w as isize || py >= h as isize {
                out[p * planes..(p + 1) * planes].copy_from_slice(c);
                continue;
            }
            let q = py as usize * w + px as usize;
            prev.copy_from_slice(&out[q * planes..(q + 1) * planes]);
            let min_prev = prev.iter().copied().fold(f32::INFINITY, f32::min);
            let o = &mut out[p * planes..(p + 1) * planes];
            for d in 0..planes {
                let mut best = prev[d].min(min_prev + pen.p2);
                if d > 0 {
                    best = best.min(prev[d - 1] + pen.p1);
                }
                if d + 1 < planes {
                    best = best.min(prev[d + 1] + pen.p1);
                }
                o[d] = c[d] + best - min_prev;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Logits of a peaked distribution at `plane` (or flat when None).
    fn pixel_logits(planes: usize, plane: Option<usize>) -> Vec<f32> {
        (0..planes)
            .map(|d| match plane {
                Some(k) if k == d => 4.0,
                _ => 0.0,
            })
            .collect()
    }

    fn argmax_at(logits: &[f32], planes: usize, n: usize, p: usize) -> usize {
        (0..planes)
            .max_by(|&a, &b| logits[a * n + p].total_cmp(&logits[b * n + p]))
            .unwrap()
    }

    #[test]
    fn flat_pixels_take_the_depth_of_their_textured_surroundings() {
        // 12 x 10 pixels, 16 planes: a border of pixels sure of plane 5, a flat (textureless) inside.
        let (planes, h, w) = (16, 10, 12);
        let n = h * w;
        let mut logits = vec![0f32; planes * n];
        for y in 0..h {
            for x in 0..w {
                let edge = y == 0 || x == 0 || y == h - 1 || x == w - 1;
                let px = pixel_logits(planes, edge.then_some(5));
                for d in 0..planes {
                    logits[d * n + y * w + x] = px[d];
                }
            }
        }
        let out = semi_global_logits(&logits, planes, h, w, SgmPenalties { p1: 0.2, p2: 1.0 });
        for p in 0..n {
            assert_eq!(argmax_at(&out, planes, n, p), 5, "pixel {p}");
        }
    }

    #[test]
    fn a_confident_pixel_keeps_its_own_plane() {
        // A single row: the left half sure of plane 2, the right half sure of plane 9 (a depth edge).
        let (planes, h, w) = (12, 1, 20);
        let n = h * w;
        let mut logits = vec![0f32; planes * n];
        for x in 0..w {
            let px = pixel_logits(planes, Some(if x < 10 { 2 } else { 9 }));
            for d in 0..planes {
                logits[d * n + x] = px[d];
            }
        }
        let out = semi_global_logits(&logits, planes, h, w, SgmPenalties { p1: 0.2, p2: 1.0 });
        for x in 0..w {
            assert_eq!(argmax_at(&out, planes, n, x), if x < 10 { 2 } else { 9 });
        }
    }
}
