//! Semi-global aggregation (Hirschmüller's SGM) of the stage-1 plane costs, in inference and training.
//!
//! The 2D regulariser sees a window of about 30 pixels at 1/4 resolution, too little context for large weakly
//! textured surfaces (a white wall, a lampshade): its per-pixel distributions there are flat or wrong. Aggregating
//! the costs (negative log-probabilities) along 8 straight paths with SGM's two smoothness penalties carries the
//! depth of the textured edges into such regions; where the network is already sure, the aggregation leaves its
//! minimum where it is.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

/// SGM penalties in nats of the per-pixel cost: `p1` for a step of one plane between neighbours, `p2` for larger
/// steps. Both zero turn the aggregation off.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SgmPenalties {
    pub p1: f32,
    pub p2: f32,
    /// Image-guided p2 (0 = constant): between neighbours whose reference colours differ by `diff` (mean
    /// absolute difference over the channels of the normalised image), p2 / (1 + diff / edge), at least p1, so
    /// that depth may jump at colour edges and not inside uniform regions (Hirschmüller's adaptive p2).
    pub edge: f32,
}

/// Penalties plus the guide image, (C, h, w) plane-major at the cost volume's resolution.
pub struct Aggregation {
    pub pen: SgmPenalties,
    guide: Vec<f32>,
    channels: usize,
}

impl Aggregation {
    /// Constant penalties (no guide).
    pub fn constant(pen: SgmPenalties) -> Self {
        Aggregation {
            pen,
            guide: Vec::new(),
            channels: 0,
        }
    }

    /// Penalties with p2 guided by `guide` ((C, h, w), plane-major).
    pub fn guided(pen: SgmPenalties, guide: Vec<f32>, channels: usize) -> Self {
        Aggregation {
            pen,
            guide,
            channels,
        }
    }

    #[cfg(test)]
    fn clone_for_test(&self) -> Self {
        Aggregation {
            pen: self.pen,
            guide: self.guide.clone(),
            channels: self.channels,
        }
    }

    /// p2 between pixels p and q (pixel indices of an image of n pixels).
    #[inline]
    fn p2(&self, p: usize, q: usize, n: usize) -> f32 {
        if self.pen.edge <= 0.0 || self.channels == 0 {
            return self.pen.p2;
        }
        let g = &self.guide;
        let diff = (0..self.channels)
            .map(|c| (g[c * n + p] - g[c * n + q]).abs())
            .sum::<f32>()
            / self.channels as f32;
        (self.pen.p2 / (1.0 + diff / self.pen.edge)).max(self.pen.p1)
    }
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

/// Mean over the 8 paths of L_r, costs and result pixel-major (C[p * D + d]).
fn aggregate_pixel_major(
    cost: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    agg: &Aggregation,
) -> Vec<f32> {
    let scale = 1.0 / PATHS.len() as f32;
    over_path_halves(cost.len(), |paths, total| {
        let mut path = vec![0f32; cost.len()];
        for &(dx, dy) in paths {
            aggregate_path(cost, &mut path, planes, h, w, dx, dy, agg);
            total
                .par_iter_mut()
                .zip(&path)
                .for_each(|(t, l)| *t += l * scale);
        }
    })
}

/// Runs `work` on the first and the second half of the paths in parallel, each adding into its own buffer of
/// `len` zeros, and returns their sum: the same sums in the same order on every run, however many threads.
fn over_path_halves(
    len: usize,
    work: impl Fn(&[(isize, isize)], &mut Vec<f32>) + Sync,
) -> Vec<f32> {
    let (a, b) = PATHS.split_at(PATHS.len() / 2);
    let (mut first, second) = rayon::join(
        || {
            let mut t = vec![0f32; len];
            work(a, &mut t);
            t
        },
        || {
            let mut t = vec![0f32; len];
            work(b, &mut t);
            t
        },
    );
    first.par_iter_mut().zip(&second).for_each(|(x, y)| *x += y);
    first
}

/// Pixels in an order where p - r comes before p.
fn visiting_order(
    h: usize,
    w: usize,
    dx: isize,
    dy: isize,
) -> impl Iterator<Item = (usize, usize)> {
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
    ys.into_iter()
        .flat_map(move |y| xs.clone().into_iter().map(move |x| (x, y)))
}

/// The pixel before (x, y) on the path, if inside the image.
fn predecessor(x: usize, y: usize, h: usize, w: usize, dx: isize, dy: isize) -> Option<usize> {
    let (px, py) = (x as isize - dx, y as isize - dy);
    (px >= 0 && py >= 0 && px < w as isize && py < h as isize)
        .then(|| py as usize * w + px as usize)
}

/// Which term of the recursion wins at plane `d` given the predecessor's costs: the plane it comes from
/// (`d`, `d - 1`, `d + 1` or the predecessor's best plane `kmin` for the p2 jump) and its value.
#[inline]
fn best_predecessor(prev: &[f32], d: usize, kmin: usize, p1: f32, p2: f32) -> (usize, f32) {
    let mut best = (d, prev[d]);
    if d > 0 && prev[d - 1] + p1 < best.1 {
        best = (d - 1, prev[d - 1] + p1);
    }
    if d + 1 < prev.len() && prev[d + 1] + p1 < best.1 {
        best = (d + 1, prev[d + 1] + p1);
    }
    if prev[kmin] + p2 < best.1 {
        best = (kmin, prev[kmin] + p2);
    }
    best
}

fn argmin(v: &[f32]) -> usize {
    let mut k = 0;
    for (i, &x) in v.iter().enumerate() {
        if x < v[k] {
            k = i;
        }
    }
    k
}

/// One path's costs L_r, pixel-major. Spread over threads without changing a value: a horizontal path's rows
/// are independent paths, and on the other paths each pixel's predecessor is in the row before, so a row's pixels
/// are independent once that row is done (the rows go in path order).
#[allow(clippy::too_many_arguments)]
fn aggregate_path(
    cost: &[f32],
    out: &mut [f32],
    planes: usize,
    h: usize,
    w: usize,
    dx: isize,
    dy: isize,
    agg: &Aggregation,
) {
    let row_len = w * planes;
    if row_len == 0 {
        return;
    }
    // L_r of pixel p from its cost and the predecessor q's L_r.
    let step = |p: usize, q: usize, prev: &[f32], o: &mut [f32]| {
        let c = &cost[p * planes..(p + 1) * planes];
        let kmin = argmin(prev);
        let min_prev = prev[kmin];
        let (p1, p2) = (agg.pen.p1, agg.p2(p, q, h * w));
        for d in 0..planes {
            o[d] = c[d] + best_predecessor(prev, d, kmin, p1, p2).1 - min_prev;
        }
    };
    if dy == 0 {
        out.par_chunks_mut(row_len).enumerate().for_each_init(
            || vec![0f32; planes],
            |prev, (y, row)| {
                for (x, _) in visiting_order(1, w, dx, 0) {
                    let p = y * w + x;
                    let o = x * planes;
                    match predecessor(x, 0, 1, w, dx, 0) {
                        None => {
                            row[o..o + planes].copy_from_slice(&cost[p * planes..(p + 1) * planes])
                        }
                        Some(qx) => {
                            prev.copy_from_slice(&row[qx * planes..(qx + 1) * planes]);
                            step(p, y * w + qx, prev, &mut row[o..o + planes]);
                        }
                    }
                }
            },
        );
        return;
    }
    let rows: Vec<usize> = if dy > 0 {
        (0..h).collect()
    } else {
        (0..h).rev().collect()
    };
    // Pixels per task: a row of a few hundred pixels is split in a few parts, not one task per pixel.
    let per_task = 64;
    for y in rows {
        let py = y as isize - dy;
        if py < 0 || py >= h as isize {
            out[y * row_len..(y + 1) * row_len]
                .copy_from_slice(&cost[y * row_len..(y + 1) * row_len]);
            continue;
        }
        let py = py as usize;
        // The row before (immutable) and this row (written), from one buffer.
        let (prev_row, row) = if py < y {
            let (a, b) = out.split_at_mut(y * row_len);
            (&a[py * row_len..(py + 1) * row_len], &mut b[..row_len])
        } else {
            let (a, b) = out.split_at_mut(py * row_len);
            (&b[..row_len], &mut a[y * row_len..(y + 1) * row_len])
        };
        row.par_chunks_mut(per_task * planes)
            .enumerate()
            .for_each(|(t, chunk)| {
                for (i, o) in chunk.chunks_exact_mut(planes).enumerate() {
                    let x = t * per_task + i;
                    let p = y * w + x;
                    match predecessor(x, y, h, w, dx, dy) {
                        None => o.copy_from_slice(&cost[p * planes..(p + 1) * planes]),
                        Some(q) => {
                            let qx = q - py * w;
                            step(p, q, &prev_row[qx * planes..(qx + 1) * planes], o);
                        }
                    }
                }
            });
    }
}

/// Gradient of the path mean with respect to the costs, given its gradient `grad` (both pixel-major): each
/// path is recomputed, then walked backwards, every L_r(p, d) passing its gradient to the term that won its
/// minimum and, negated, to the predecessor's best plane (the subtracted minimum).
fn aggregate_backward(
    cost: &[f32],
    grad: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    agg: &Aggregation,
) -> Vec<f32> {
    let scale = 1.0 / PATHS.len() as f32;
    over_path_halves(cost.len(), |paths, gcost| {
        let mut path = vec![0f32; cost.len()];
        let mut gpath = vec![0f32; cost.len()];
        for &(dx, dy) in paths {
            aggregate_path(cost, &mut path, planes, h, w, dx, dy, agg);
            gpath
                .iter_mut()
                .zip(grad)
                .for_each(|(g, &s)| *g = s * scale);
            let order: Vec<(usize, usize)> = visiting_order(h, w, dx, dy).collect();
            for &(x, y) in order.iter().rev() {
                let p = y * w + x;
                for d in 0..planes {
                    gcost[p * planes + d] += gpath[p * planes + d];
                }
                let Some(q) = predecessor(x, y, h, w, dx, dy) else {
                    continue;
                };
                let (lo, hi) = (q * planes, (q + 1) * planes);
                let kmin = argmin(&path[lo..hi]);
                let (p1, p2) = (agg.pen.p1, agg.p2(p, q, h * w));
                let mut sum = 0f32;
                for d in 0..planes {
                    let g = gpath[p * planes + d];
                    sum += g;
                    let (from, _) = best_predecessor(&path[lo..hi], d, kmin, p1, p2);
                    gpath[lo + from] += g;
                }
                gpath[lo + kmin] -= sum;
            }
        }
    })
}

/// The aggregation as a differentiable op on costs (D, h, w), plane-major: returns the path mean (D, h, w)
/// (training: the regulariser learns costs that the aggregation turns into the right depth).
pub struct SemiGlobal(pub Aggregation);

fn to_pixel_major(src: &[f32], planes: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; src.len()];
    if planes == 0 {
        return out;
    }
    out.par_chunks_mut(planes).enumerate().for_each(|(p, px)| {
        for (d, o) in px.iter_mut().enumerate() {
            *o = src[d * n + p];
        }
    });
    out
}

/// (pixels, planes) -> (planes, pixels), in parallel blocks of pixels: each block reads its pixels' planes once
/// and writes a run of every plane (a task per plane read the whole volume strided, once per plane). The census
/// costs, accumulated pixel by pixel, take it too.
pub(super) fn to_plane_major(src: &[f32], planes: usize, n: usize) -> Vec<f32> {
    assert_eq!(src.len(), planes * n, "to_plane_major: sizes");
    const BLOCK: usize = 2048;
    let mut out = vec![0f32; src.len()];
    let dst = super::conv::SharedMut(out.as_mut_ptr());
    src.par_chunks(BLOCK * planes.max(1))
        .enumerate()
        .for_each(|(b, block)| {
            let p0 = b * BLOCK;
            for (i, px) in block.chunks_exact(planes.max(1)).enumerate() {
                for (d, &v) in px.iter().enumerate() {
                    // SAFETY: block b alone writes pixels p0.. of every plane, all inside planes x n.
                    unsafe { *dst.get().add(d * n + p0 + i) = v };
                }
            }
        });
    out
}

impl CustomOp1 for SemiGlobal {
    fn name(&self) -> &'static str {
        "msder-semi-global"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (planes, h, w) = l.shape().dims3()?;
        let data = s.as_slice::<f32>()?;
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("semi-global: costs must be contiguous");
        };
        let cost = to_pixel_major(&data[a..b], planes, h * w);
        let total = aggregate_pixel_major(&cost, planes, h, w, &self.0);
        Ok((
            CpuStorage::F32(to_plane_major(&total, planes, h * w)),
            l.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (planes, h, w) = arg.dims3()?;
        let n = h * w;
        let cost = to_pixel_major(&arg.flatten_all()?.to_vec1::<f32>()?, planes, n);
        let g = to_pixel_major(
            &grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
            planes,
            n,
        );
        let gc = aggregate_backward(&cost, &g, planes, h, w, &self.0);
        Ok(Some(Tensor::from_vec(
            to_plane_major(&gc, planes, n),
            (planes, h, w),
            arg.device(),
        )?))
    }
}

/// The aggregation of logits (D, h, w) -> aggregated logits (D, h, w): minus the mean over the 8 paths of the
/// SGM path costs L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d±1) + p1, min_k L_r(p-r, k) + p2)
/// - min_k L_r(p-r, k), with C = -log softmax(logits) per pixel. Differentiable, so training sees it too.
pub fn semi_global_logits_tensor(logits: &Tensor, agg: Aggregation) -> candle_core::Result<Tensor> {
    // The op runs on the host (as the variance cost does): on a GPU the costs go there and back.
    let dev = logits.device().clone();
    let cost = candle_nn::ops::log_softmax(logits, 0)?
        .neg()?
        .to_device(&candle_core::Device::Cpu)?
        .contiguous()?;
    cost.apply_op1(SemiGlobal(agg))?.to_device(&dev)?.neg()
}

/// `semi_global_logits_tensor` on the host for inference (no gradient): logits (D, h, w) plane-major ->
/// aggregated logits, plane-major. The per-pixel log-softmax is candle's arithmetic in candle's order (the
/// maximum over the planes, the differences, a sum of their exps from 0 in plane order, its log, the differences
/// minus it, then negated), so the result is the tensor path's bits (tested), made in parallel and pixel-major at
/// once, where the tensor path ran eight single-threaded passes over the volume and a transpose.
pub fn semi_global_logits_host(
    logits: &[f32],
    (planes, h, w): (usize, usize, usize),
    agg: &Aggregation,
) -> Vec<f32> {
    let n = h * w;
    assert_eq!(logits.len(), planes * n, "semi-global: logits");
    let mut cost = vec![0f32; planes * n];
    if planes > 0 {
        cost.par_chunks_mut(planes).enumerate().for_each(|(p, px)| {
            for (k, o) in px.iter_mut().enumerate() {
                *o = logits[k * n + p];
            }
            let mut max = px[0];
            for &v in px.iter() {
                if max < v {
                    max = v;
                }
            }
            let mut sum = 0f32;
            for v in px.iter_mut() {
                *v -= max;
                sum += v.exp();
            }
            let log_sum = sum.ln();
            for v in px.iter_mut() {
                *v = -(*v - log_sum);
            }
        });
    }
    let total = aggregate_pixel_major(&cost, planes, h, w, agg);
    let mut out = to_plane_major(&total, planes, n);
    out.par_iter_mut().for_each(|v| *v = -*v);
    out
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

    /// The host reference with constant penalties p1 = 0.2, p2 = 1.
    fn constant_aggregation(logits: &[f32], planes: usize, h: usize, w: usize) -> Vec<f32> {
        let pen = SgmPenalties {
            p1: 0.2,
            p2: 1.0,
            edge: 0.0,
        };
        semi_global_logits_host(logits, (planes, h, w), &Aggregation::constant(pen))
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
        let out = constant_aggregation(&logits, planes, h, w);
        for p in 0..n {
            assert_eq!(argmax_at(&out, planes, n, p), 5, "pixel {p}");
        }
    }

    #[test]
    fn tensor_version_matches_the_host_version_and_its_gradient_finite_differences() {
        use candle_core::{Device, Var};
        let (planes, h, w) = (5, 4, 6);
        let n = planes * h * w;
        // Deterministic pseudo-random logits with no ties.
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let logits: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..3.0)).collect();
        // Guided p2 from a random 3-channel guide image, so both penalty paths are exercised.
        let guide: Vec<f32> = (0..3 * h * w).map(|_| rng.random_range(0.0..1.0)).collect();
        let pen = SgmPenalties {
            p1: 0.3,
            p2: 1.1,
            edge: 0.2,
        };
        let agg = || Aggregation::guided(pen, guide.clone(), 3);
        let host = semi_global_logits_host(&logits, (planes, h, w), &agg());
        let dev = Device::Cpu;
        let x = Var::from_vec(logits.clone(), (planes, h, w), &dev).unwrap();
        let y = semi_global_logits_tensor(x.as_tensor(), agg()).unwrap();
        let yv = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in host.iter().zip(&yv) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        // Loss = sum of weights * aggregated logits.
        let weights: Vec<f32> = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let wt = Tensor::from_vec(weights.clone(), (planes, h, w), &dev).unwrap();
        let loss = y.mul(&wt).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let f = |v: &[f32]| -> f64 {
            semi_global_logits_host(v, (planes, h, w), &agg())
                .iter()
                .zip(&weights)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum()
        };
        // The aggregation is piecewise linear in the costs: where a perturbation crosses a kink (two terms of a
        // minimum swapping), the analytic gradient is one of the one-sided slopes.
        let eps = 1e-3f32;
        let base = f(&logits);
        let mut worst = 0f64;
        for i in 0..n {
            let mut up = logits.clone();
            up[i] += eps;
            let mut down = logits.clone();
            down[i] -= eps;
            let (fu, fdn) = (f(&up), f(&down));
            let slopes = [
                (fu - fdn) / (2.0 * eps as f64),
                (fu - base) / eps as f64,
                (base - fdn) / eps as f64,
            ];
            let err = slopes
                .iter()
                .map(|s| (s - g[i] as f64).abs())
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(err);
        }
        assert!(worst < 2e-3, "largest gradient error {worst}");
    }

    /// The path walk before it was spread over threads: every pixel in visiting order, one at a time.
    #[allow(clippy::too_many_arguments)]
    fn aggregate_path_sequential(
        cost: &[f32],
        out: &mut [f32],
        planes: usize,
        h: usize,
        w: usize,
        dx: isize,
        dy: isize,
        agg: &Aggregation,
    ) {
        let mut prev = vec![0f32; planes];
        for (x, y) in visiting_order(h, w, dx, dy) {
            let p = y * w + x;
            let c = &cost[p * planes..(p + 1) * planes];
            let Some(q) = predecessor(x, y, h, w, dx, dy) else {
                out[p * planes..(p + 1) * planes].copy_from_slice(c);
                continue;
            };
            prev.copy_from_slice(&out[q * planes..(q + 1) * planes]);
            let kmin = argmin(&prev);
            let min_prev = prev[kmin];
            let (p1, p2) = (agg.pen.p1, agg.p2(p, q, h * w));
            let o = &mut out[p * planes..(p + 1) * planes];
            for d in 0..planes {
                o[d] = c[d] + best_predecessor(&prev, d, kmin, p1, p2).1 - min_prev;
            }
        }
    }

    #[test]
    fn parallel_paths_equal_the_sequential_walk_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        // Rows shorter and longer than a task (64 pixels), one row, one column, one pixel.
        for (planes, h, w) in [
            (5usize, 7usize, 9usize),
            (3, 4, 150),
            (4, 1, 70),
            (6, 30, 1),
            (2, 1, 1),
        ] {
            let n = h * w;
            let cost: Vec<f32> = (0..planes * n)
                .map(|_| rng.random_range(0.0..3.0))
                .collect();
            let guide: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let pen = SgmPenalties {
                p1: 0.3,
                p2: 1.7,
                edge: 0.2,
            };
            for agg in [
                Aggregation::constant(pen),
                Aggregation::guided(pen, guide, 3),
            ] {
                for &(dx, dy) in &PATHS {
                    let (mut want, mut got) = (vec![0f32; planes * n], vec![1f32; planes * n]);
                    aggregate_path_sequential(&cost, &mut want, planes, h, w, dx, dy, &agg);
                    aggregate_path(&cost, &mut got, planes, h, w, dx, dy, &agg);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "path ({dx}, {dy}), {planes}x{h}x{w}"
                    );
                }
            }
            let logits: Vec<f32> = (0..planes * n)
                .map(|_| rng.random_range(-2.0..2.0))
                .collect();
            let pixel_major = to_pixel_major(&logits, planes, n);
            let want: Vec<f32> = (0..n)
                .flat_map(|p| (0..planes).map(move |d| (p, d)))
                .map(|(p, d)| logits[d * n + p])
                .collect();
            assert_eq!(pixel_major, want, "to_pixel_major {planes}x{h}x{w}");
            assert_eq!(
                to_plane_major(&pixel_major, planes, n),
                logits,
                "round trip"
            );
        }
    }

    /// The parallel transpose puts every pixel's plane costs where the serial one did (blocks and a remainder).
    #[test]
    fn plane_major_is_the_transpose() {
        for (n, d) in [(5000, 8), (2048, 48), (3, 1), (0, 8)] {
            let per: Vec<f32> = (0..n * d).map(|i| i as f32 * 0.5 - 7.0).collect();
            let got = to_plane_major(&per, d, n);
            assert_eq!(got.len(), n * d);
            for p in 0..n {
                for k in 0..d {
                    assert_eq!(
                        got[k * n + p].to_bits(),
                        per[p * d + k].to_bits(),
                        "{n} x {d}"
                    );
                }
            }
        }
    }

    /// The inference path (`semi_global_logits_host`) is the tensor path's bits: constant and guided penalties,
    /// 48 planes (stage 1's) and a few, logits far apart (exps that underflow) and ties at the maximum.
    #[test]
    fn host_inference_path_is_the_tensor_path_bit_for_bit() {
        use candle_core::{Device, Tensor};
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(17);
        let pen = SgmPenalties {
            p1: 4.0,
            p2: 32.0,
            edge: 0.0,
        };
        for (planes, h, w) in [(48, 7, 9), (5, 3, 11), (1, 2, 2)] {
            let n = planes * h * w;
            let mut logits: Vec<f32> = (0..n).map(|_| rng.random_range(-90.0..20.0)).collect();
            if planes > 1 {
                logits[h * w] = logits[0];
            }
            let guide: Vec<f32> = (0..3 * h * w).map(|_| rng.random_range(0.0..1.0)).collect();
            let aggs = [
                Aggregation::constant(pen),
                Aggregation::constant(SgmPenalties {
                    p1: 0.3,
                    p2: 1.1,
                    edge: 0.0,
                }),
                Aggregation::guided(SgmPenalties { edge: 0.2, ..pen }, guide, 3),
            ];
            for agg in aggs {
                let t = Tensor::from_vec(logits.clone(), (planes, h, w), &Device::Cpu).unwrap();
                let want = semi_global_logits_tensor(&t, agg.clone_for_test())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let got = semi_global_logits_host(&logits, (planes, h, w), &agg);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{planes}x{h}x{w}");
            }
        }
    }

    #[test]
    fn guided_p2_is_lower_across_colour_edges() {
        let pen = SgmPenalties {
            p1: 0.5,
            p2: 8.0,
            edge: 0.1,
        };
        // 1 x 3 image, one channel: 0, 0, 1 (an edge between pixels 1 and 2).
        let agg = Aggregation::guided(pen, vec![0.0, 0.0, 1.0], 1);
        assert_eq!(agg.p2(1, 0, 3), 8.0);
        assert!((agg.p2(2, 1, 3) - 8.0 / 11.0).abs() < 1e-6);
        // Never under p1.
        let strong =
            Aggregation::guided(SgmPenalties { edge: 0.001, ..pen }, vec![0.0, 0.0, 1.0], 1);
        assert_eq!(strong.p2(2, 1, 3), 0.5);
        assert_eq!(Aggregation::constant(pen).p2(2, 1, 3), 8.0);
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
        let out = constant_aggregation(&logits, planes, h, w);
        for x in 0..w {
            assert_eq!(argmax_at(&out, planes, n, x), if x < 10 { 2 } else { 9 });
        }
    }
}
