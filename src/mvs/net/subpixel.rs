//! Sub-pixel refinement of the final depth on the images themselves (`[depth] subpixel_steps`): a windowed
//! Gauss-Newton step in inverse depth, as Lucas-Kanade does it along the epipolar line.
//!
//! Why: the stage-2 census cost is piecewise constant in depth (its codes are looked up at the nearest source
//! pixel), so the cascade's depth is only as precise as stage 1's soft-argmin, about 0.2 px of disparity on
//! Middlebury; the feature Gauss-Newton step is bounded to one stage-2 interval. Within 1% on a pair with 7 px
//! of disparity needs 0.07 px.
//!
//! Per source and pixel q at its own inverse depth rho_q, the residual is the zero-mean (over q's window) source
//! colour at q's projection minus the zero-mean reference colour, and J_q its derivative in rho (the exact
//! derivative of the bilinear interpolant). Pixel p's step solves the window's normal equations with every
//! neighbour moved to p's inverse depth, linearised: rho_q's residual there is r_q + J_q (rho_p - rho_q), so
//! delta_p = -(sum J r + rho_p sum J^2 - sum J^2 rho) / (sum J^2 + lambda_p), sums over the window and the sources.
//! lambda_p is a Gaussian prior on the shift: the residual's noise variance (twice the reference image's noise
//! variance) over the prior's variance, `prior_px` pixels of motion along the widest source's epipolar line.
//! Each step and the total change are bounded to `max_px` pixels of that motion: this polishes a match, it does
//! not make a new one. Textureless windows (small sum J^2) therefore keep their depth. Neighbours more than
//! `edge_px` pixels of motion per pixel of distance from the centre's depth are another surface and do not count.

use crate::camera::ViewWarp;
use rayon::prelude::*;

/// Settings of the refinement (`[depth] subpixel_*`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SubpixelParams {
    /// Gauss-Newton steps (0 = off).
    pub steps: usize,
    /// Window radius in pixels: (2 radius + 1)^2 pixels.
    pub radius: usize,
    /// Standard deviation of the prior on the shift, in pixels of epipolar motion.
    pub prior_px: f64,
    /// Largest change of a pixel's depth, per step and in all, in pixels of epipolar motion.
    pub max_px: f64,
    /// Window pixels whose depth differs from the centre's by more than this many pixels of epipolar motion per
    /// pixel of distance from it do not count (another surface across a depth edge).
    pub edge_px: f64,
}

/// The refined depth map (H x W, 0 = none) from the reference image and the sources' (C, H, W) planar, with the
/// warps from the reference to each source at this resolution. Pixels no source sees keep their depth.
pub fn refine_on_images(
    depth: &[f32],
    reference: &[f32],
    sources: &[&[f32]],
    warps: &[ViewWarp],
    (c, h, w): (usize, usize, usize),
    params: &SubpixelParams,
) -> Vec<f32> {
    let n = h * w;
    assert!(
        depth.len() == n
            && reference.len() == c * n
            && sources.len() == warps.len()
            && sources.iter().all(|s| s.len() == c * n),
        "sub-pixel refinement: shapes"
    );
    let mut out = depth.to_vec();
    // (Bilinear taps need two columns and two rows.)
    if params.steps == 0 || w < 2 || h < 2 || warps.is_empty() {
        return out;
    }
    let r = params.radius;
    // Noise of the reference image (its channels' mean), floored so that a noiseless image still has a prior.
    let grey: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|p| (0..c).map(|ch| reference[ch * n + p]).sum::<f32>() / c as f32)
        .collect();
    let sigma = (crate::noise::noise_sigma(&grey, w, h) as f64).max(1e-3);
    let lambda_per_px2 = 2.0 * sigma * sigma / (params.prior_px * params.prior_px);
    // Pixels of epipolar motion per unit inverse depth at the input depth (the widest source), 0 where none.
    let motion: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|p| {
            let z = depth[p] as f64;
            if !(z > 0.0) {
                return 0.0;
            }
            let (x, y) = ((p % w) as f64, (p / w) as f64);
            warps
                .iter()
                .filter_map(|wp| wp.project_with_derivative(&wp.ray(x, y), z))
                .map(|(_, (du, dv))| (du * du + dv * dv).sqrt() * z * z)
                .fold(0.0, f64::max) as f32
        })
        .collect();
    let rho0: Vec<f32> = depth
        .par_iter()
        .map(|&z| {
            if z > 0.0 {
                (1.0 / z as f64) as f32
            } else {
                0.0
            }
        })
        .collect();
    let mut rho = rho0.clone();
    let boxes = BoxFilter::new(w, h, r, c);
    // Per source: the colour differences and their inverse-depth derivatives (channels-last, H x W x C), their
    // window means.
    let mut diff = vec![0f32; c * n];
    let mut jac = vec![0f32; c * n];
    let mut diff_mean = vec![0f32; c * n];
    let mut jac_mean = vec![0f32; c * n];
    let mut seen = vec![false; n];
    let mut scratch = vec![0f32; c * n];
    // How far a neighbour's inverse depth may be from the centre's, per pixel of distance.
    let tolerance: Vec<f32> = motion
        .par_iter()
        .map(|&m| {
            if m > 0.0 {
                params.edge_px as f32 / m
            } else {
                -1.0
            }
        })
        .collect();
    for _ in 0..params.steps {
        let (mut jr, mut jj) = (vec![0f32; n], vec![0f32; n]);
        for (src, wp) in sources.iter().zip(warps) {
            sample_source(
                &rho,
                reference,
                src,
                wp,
                (c, h, w),
                &mut diff,
                &mut jac,
                &mut seen,
            );
            boxes.mean(&diff, &mut diff_mean, &mut scratch);
            boxes.mean(&jac, &mut jac_mean, &mut scratch);
            // Zero-mean residual (source minus reference, less its window mean: an offset in brightness between the
            // views does not count) and derivative.
            jr.par_chunks_mut(w)
                .zip(jj.par_chunks_mut(w))
                .enumerate()
                .for_each(|(y, (a, b))| {
                    let row = y * w * c..(y + 1) * w * c;
                    let (d, dm) = (&diff[row.clone()], &diff_mean[row.clone()]);
                    let (j, jm) = (&jac[row.clone()], &jac_mean[row]);
                    for x in 0..w {
                        let seen = seen[y * w + x] as u8 as f32;
                        for ch in x * c..(x + 1) * c {
                            let res = d[ch] - dm[ch];
                            let jx = (j[ch] - jm[ch]) * seen;
                            a[x] += jx * res;
                            b[x] += jx * jx;
                        }
                    }
                });
        }
        let [sum_jr, sum_jj, sum_jj_d] = window_sums_alike(&jr, &jj, &rho, &tolerance, (w, h, r));
        rho.par_iter_mut().enumerate().for_each(|(p, q)| {
            let m = motion[p] as f64;
            if !(m > 0.0) || !(*q > 0.0) {
                return;
            }
            // sum J r + rho_p sum J^2 - sum J^2 rho_q = sum J r - sum J^2 (rho_q - rho_p).
            let a = sum_jr[p] as f64 - sum_jj_d[p] as f64;
            let delta = -a / (sum_jj[p] as f64 + lambda_per_px2 * m * m);
            let bound = params.max_px / m;
            let start = rho0[p] as f64;
            let next = (*q as f64 + delta.clamp(-bound, bound)).clamp(start - bound, start + bound);
            if next > 0.0 && next.is_finite() {
                *q = next as f32;
            }
        });
    }
    out.par_iter_mut()
        .zip(&rho)
        .zip(&rho0)
        .for_each(|((o, &q), &q0)| {
            if q != q0 {
                *o = (1.0 / q as f64) as f32;
            }
        });
    out
}

/// One source's colour differences from the reference (channels-last) and their derivatives in inverse depth at
/// every pixel's projection, and whether the source sees the pixel (in front, inside). Pixels it does not see
/// sample the nearest border position, so the window means stay defined, and get no derivative. (Not
/// `sampling::sample_grad`: the taps here are clamped inside, shared by the channels and the derivative.)
#[allow(clippy::too_many_arguments)]
fn sample_source(
    rho: &[f32],
    reference: &[f32],
    src: &[f32],
    wp: &ViewWarp,
    (c, h, w): (usize, usize, usize),
    diff: &mut [f32],
    jac: &mut [f32],
    seen: &mut [bool],
) {
    let n = h * w;
    seen.par_chunks_mut(w)
        .zip(diff.par_chunks_mut(w * c))
        .zip(jac.par_chunks_mut(w * c))
        .enumerate()
        .for_each(|(y, ((seen, diff), jac))| {
            // The row's projections first, branch-free so that they vectorise: x = m [u v 1]^T z + b, its
            // derivative in z is m [u v 1]^T, and d(u, v)/d rho = d(u, v)/dz x dz/d rho, dz/d rho = -z^2.
            let (m, b) = (&wp.m, &wp.b);
            let (mut us, mut vs) = (vec![0f64; w], vec![0f64; w]);
            let (mut dus, mut dvs) = (vec![0f32; w], vec![0f32; w]);
            let yf = y as f64;
            let (c0, c1, c2) = (m[1] * yf + m[2], m[4] * yf + m[5], m[7] * yf + m[8]);
            for (x, (((u, v), du), dv)) in us
                .iter_mut()
                .zip(&mut vs)
                .zip(&mut dus)
                .zip(&mut dvs)
                .enumerate()
            {
                let q = rho[y * w + x] as f64;
                let xf = x as f64;
                let a = [m[0] * xf + c0, m[3] * xf + c1, m[6] * xf + c2];
                let z = if q > 0.0 { 1.0 / q } else { 0.0 };
                let p = [a[0] * z + b[0], a[1] * z + b[1], a[2] * z + b[2]];
                let front = q > 0.0 && p[2] > 1e-9;
                let inv = if front { 1.0 / p[2] } else { 0.0 };
                *u = if front { p[0] * inv } else { -1.0 };
                *v = if front { p[1] * inv } else { -1.0 };
                let z2 = z * z * inv * inv;
                *du = (-(a[0] * p[2] - p[0] * a[2]) * z2) as f32;
                *dv = (-(a[1] * p[2] - p[1] * a[2]) * z2) as f32;
            }
            // Each pixel's taps and weights, then the channels one plane at a time.
            let (mut taps, mut fxs, mut fys) = (vec![0usize; w], vec![0f32; w], vec![0f32; w]);
            for (x, seen) in seen.iter_mut().enumerate() {
                let (u, v) = (us[x], vs[x]);
                *seen = u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64;
                let (uc, vc) = (u.clamp(0.0, (w - 1) as f64), v.clamp(0.0, (h - 1) as f64));
                // Taps (x0, y0) .. (x0 + 1, y0 + 1), x0 <= w - 2 and y0 <= h - 2 (w, h >= 2).
                let x0 = (uc as usize).min(w - 2);
                let y0 = (vc as usize).min(h - 2);
                (fxs[x], fys[x]) = ((uc - x0 as f64) as f32, (vc - y0 as f64) as f32);
                taps[x] = y0 * w + x0;
            }
            for ch in 0..c {
                let plane = &src[ch * n..(ch + 1) * n];
                let reference = &reference[ch * n + y * w..ch * n + (y + 1) * w];
                for x in 0..w {
                    let (i00, fx, fy) = (taps[x], fxs[x], fys[x]);
                    let s = &plane[i00..i00 + w + 2];
                    let (a, b, cc, d) = (s[0], s[1], s[w], s[w + 1]);
                    let top = a + fx * (b - a);
                    let bottom = cc + fx * (d - cc);
                    diff[x * c + ch] = top + fy * (bottom - top) - reference[x];
                    // The exact derivatives of the bilinear interpolant.
                    let gu = (1.0 - fy) * (b - a) + fy * (d - cc);
                    let gv = bottom - top;
                    jac[x * c + ch] = if seen[x] {
                        gu * dus[x] + gv * dvs[x]
                    } else {
                        0.0
                    };
                }
            }
        });
}

/// Per pixel p, the sums of J r, J^2 and J^2 (rho_q - rho_p) over the window's pixels q whose inverse depth is
/// within `tolerance[p]` x their distance from p (the Chebyshev distance, in pixels): a surface's depth changes
/// gradually from pixel to pixel, even slanted, while a neighbour across a depth edge (another surface) would
/// pull p towards its own match. A negative tolerance keeps nothing.
fn window_sums_alike(
    jr: &[f32],
    jj: &[f32],
    rho: &[f32],
    tolerance: &[f32],
    (w, h, r): (usize, usize, usize),
) -> [Vec<f32>; 3] {
    let n = w * h;
    let (mut s_jr, mut s_jj, mut s_jjd) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    s_jr.par_chunks_mut(w)
        .zip(s_jj.par_chunks_mut(w))
        .zip(s_jjd.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((a, b), d))| {
            let (centre, tol) = (&rho[y * w..(y + 1) * w], &tolerance[y * w..(y + 1) * w]);
            for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                let dy = yy.abs_diff(y);
                let row = yy * w;
                for dx in -(r as isize)..=r as isize {
                    let dist = dy.max(dx.unsigned_abs()) as f32;
                    // Centre pixels x whose neighbour x + dx is inside the row.
                    let (x0, x1) = (
                        (-dx).max(0) as usize,
                        (w as isize - dx.max(0)).max(0) as usize,
                    );
                    if x0 >= x1 {
                        continue;
                    }
                    let q0 = (row as isize + x0 as isize + dx) as usize;
                    let len = x1 - x0;
                    let neighbours = rho[q0..q0 + len]
                        .iter()
                        .zip(&jr[q0..q0 + len])
                        .zip(&jj[q0..q0 + len]);
                    let centres = centre[x0..x1].iter().zip(&tol[x0..x1]);
                    let sums = a[x0..x1].iter_mut().zip(&mut b[x0..x1]).zip(&mut d[x0..x1]);
                    for ((((&rq, &jrq), &jjq), (&rp, &t)), ((a, b), d)) in
                        neighbours.zip(centres).zip(sums)
                    {
                        let delta = rq - rp;
                        let keep = if delta.abs() <= t * dist { 1.0 } else { 0.0 };
                        *a += keep * jrq;
                        *b += keep * jjq;
                        *d += keep * jjq * delta;
                    }
                }
            }
        });
    [s_jr, s_jj, s_jjd]
}

/// Means over (2 r + 1)^2 windows clipped at the borders of a w x h image of c interleaved channels: the
/// window's columns added (2 r + 1 shifted rows, vectorised), then its rows, each divided by its count.
struct BoxFilter {
    w: usize,
    h: usize,
    r: usize,
    c: usize,
    /// 1 / (the window's width at column x), per channel value of a row.
    inv_width: Vec<f32>,
}

impl BoxFilter {
    fn new(w: usize, h: usize, r: usize, c: usize) -> Self {
        let inv_width = (0..w * c)
            .map(|i| {
                let x = i / c;
                1.0 / ((x + r + 1).min(w) - x.saturating_sub(r)) as f32
            })
            .collect();
        BoxFilter {
            w,
            h,
            r,
            c,
            inv_width,
        }
    }

    /// `out` = the means of `values`; `rows` is scratch of the same size.
    fn mean(&self, values: &[f32], out: &mut [f32], rows: &mut [f32]) {
        let (w, h, r, c) = (self.w, self.h, self.r, self.c);
        let len = w * c;
        assert!(
            values.len() == len * h && out.len() == len * h && rows.len() == len * h,
            "box filter: size"
        );
        rows.par_chunks_mut(len)
            .zip(values.par_chunks(len))
            .for_each(|(o, v)| {
                o.copy_from_slice(v);
                for dx in 1..=r.min(w - 1) {
                    let shift = dx * c;
                    // o[x] += v[x + dx] and o[x + dx] += v[x].
                    for (a, &b) in o[..len - shift].iter_mut().zip(&v[shift..]) {
                        *a += b;
                    }
                    for (a, &b) in o[shift..].iter_mut().zip(&v[..len - shift]) {
                        *a += b;
                    }
                }
                for (a, &inv) in o.iter_mut().zip(&self.inv_width) {
                    *a *= inv;
                }
            });
        let rows = &*rows;
        out.par_chunks_mut(len).enumerate().for_each(|(y, o)| {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            o.copy_from_slice(&rows[y0 * len..(y0 + 1) * len]);
            for yy in y0 + 1..y1 {
                for (a, &b) in o.iter_mut().zip(&rows[yy * len..(yy + 1) * len]) {
                    *a += b;
                }
            }
            let inv = 1.0 / (y1 - y0) as f32;
            o.iter_mut().for_each(|a| *a *= inv);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use nalgebra::{Matrix3, Vector3};
    use rand::{Rng, SeedableRng};

    #[test]
    fn box_means_are_the_windows_means() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for (w, h) in [(67, 13), (5, 3), (1, 1)] {
            let v: Vec<f32> = (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect();
            for r in [0, 1, 4, 20] {
                let (mut got, mut scratch) = (vec![0f32; w * h], vec![0f32; w * h]);
                BoxFilter::new(w, h, r, 1).mean(&v, &mut got, &mut scratch);
                for y in 0..h {
                    for x in 0..w {
                        let (mut want, mut count) = (0f64, 0);
                        for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                            for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                                want += v[yy * w + xx] as f64;
                                count += 1;
                            }
                        }
                        let want = want / count as f64;
                        assert!(
                            (got[y * w + x] as f64 - want).abs() < 1e-5,
                            "{w}x{h} r {r} at ({x}, {y}): {} against {want}",
                            got[y * w + x]
                        );
                    }
                }
            }
        }
    }

    /// The window sums keep exactly the neighbours within the tolerance x their distance (against a direct loop).
    #[test]
    fn window_sums_keep_the_neighbours_within_the_tolerance() {
        let (w, h, r) = (23, 9, 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let rho: Vec<f32> = (0..w * h).map(|_| rng.random_range(1.0..1.2)).collect();
        let jr: Vec<f32> = (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect();
        let jj: Vec<f32> = (0..w * h).map(|_| rng.random_range(0.0..1.0)).collect();
        let tol: Vec<f32> = (0..w * h)
            .map(|i| if i % 7 == 0 { -1.0 } else { 0.02 })
            .collect();
        let [a, b, d] = window_sums_alike(&jr, &jj, &rho, &tol, (w, h, r));
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let mut want = [0f64; 3];
                for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                    for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                        let q = yy * w + xx;
                        let dist = yy.abs_diff(y).max(xx.abs_diff(x)) as f32;
                        let delta = rho[q] - rho[p];
                        if delta.abs() <= tol[p] * dist {
                            want[0] += jr[q] as f64;
                            want[1] += jj[q] as f64;
                            want[2] += (jj[q] * delta) as f64;
                        }
                    }
                }
                for (got, want) in [a[p], b[p], d[p]].iter().zip(want) {
                    assert!(
                        (*got as f64 - want).abs() < 1e-4,
                        "({x}, {y}): {got} against {want}"
                    );
                }
            }
        }
    }

    /// A rectified pair of w x h cameras (focal 100, baseline 0.1: disparity = 10 / depth) and its warp.
    fn stereo_pair(w: usize, h: usize) -> (f64, ViewWarp) {
        let f = 100.0;
        let k = Matrix3::new(
            f,
            0.0,
            w as f64 / 2.0,
            0.0,
            f,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        );
        let baseline = 0.1;
        let left = Camera::new(k, Matrix3::identity(), Vector3::zeros(), w as u32, h as u32);
        let right = Camera::new(
            k,
            Matrix3::identity(),
            Vector3::new(-baseline, 0.0, 0.0),
            w as u32,
            h as u32,
        );
        (f * baseline, ViewWarp::new(&left, &right))
    }

    /// A smooth random texture (sums of sines), so that bilinear sampling is close to a true sub-pixel shift.
    fn wave_texture(seed: u64) -> impl Fn(f64, f64, usize) -> f32 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let waves: Vec<(f64, f64, f64, f64)> = (0..12)
            .map(|_| {
                (
                    rng.random_range(0.1..0.6),
                    rng.random_range(0.1..0.6),
                    rng.random_range(0.0..6.3),
                    rng.random_range(0.2..1.0),
                )
            })
            .collect();
        move |x, y, ch| {
            waves
                .iter()
                .enumerate()
                .map(|(i, &(a, b, ph, amp))| {
                    amp * (a * x + b * y * (1.0 + ch as f64 * 0.1) + ph + i as f64).sin()
                })
                .sum::<f64>() as f32
        }
    }

    /// Planar (C, H, W) image whose pixel (x, y) is texture(x + shift(x), y).
    fn render(
        (c, h, w): (usize, usize, usize),
        texture: &impl Fn(f64, f64, usize) -> f32,
        shift: impl Fn(usize) -> f64,
    ) -> Vec<f32> {
        let mut v = vec![0f32; c * w * h];
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    v[ch * w * h + y * w + x] = texture(x as f64 + shift(x), y as f64, ch);
                }
            }
        }
        v
    }

    /// A rectified pair whose right image is the left one shifted by a known sub-pixel disparity: from depths
    /// a quarter pixel off (either way), the refinement lands within 0.01 px of the truth (median) on textured
    /// pixels, and a textureless image keeps its depth.
    #[test]
    fn recovers_a_sub_pixel_shift_and_leaves_flat_images_alone() {
        let (w, h, c) = (96usize, 40usize, 3usize);
        let (fb, warp) = stereo_pair(w, h);
        let (f, baseline) = (fb, 1.0);
        let disparity = 5.3f64;
        let z = f * baseline / disparity;
        let texture = wave_texture(7);
        let image = |shift: f64| render((c, h, w), &texture, |_| shift);
        // Left pixel x sees the right pixel x - disparity: right(x) = left(x + disparity).
        let (reference, source) = (image(0.0), image(disparity));
        let params = SubpixelParams {
            steps: 2,
            radius: 2,
            prior_px: 0.25,
            max_px: 0.5,
            edge_px: 2.0,
        };
        for off in [-0.25, 0.25] {
            let z0 = f * baseline / (disparity + off);
            let depth = vec![z0 as f32; w * h];
            let out = refine_on_images(&depth, &reference, &[&source], &[warp], (c, h, w), &params);
            // Pixels whose window and match are inside both images.
            let mut errors = Vec::new();
            for y in 6..h - 6 {
                for x in 12..w - 6 {
                    errors.push((f * baseline / out[y * w + x] as f64 - disparity).abs());
                }
            }
            errors.sort_by(f64::total_cmp);
            let (median, worst) = (errors[errors.len() / 2], errors[errors.len() - 1]);
            assert!(
                median < 0.01 && worst < 0.05,
                "offset {off}: disparity errors median {median}, worst {worst} px (depth {z})"
            );
        }
        let flat = vec![0.5f32; c * w * h];
        let depth = vec![(f * baseline / 5.0) as f32; w * h];
        let out = refine_on_images(&depth, &flat, &[&flat], &[warp], (c, h, w), &params);
        assert_eq!(out, depth, "a flat image moves nothing");
        // Depth 0 stays 0, and steps 0 is the identity.
        let mut holes = vec![z0_of(f, baseline, disparity); w * h];
        holes[5] = 0.0;
        let out = refine_on_images(&holes, &reference, &[&source], &[warp], (c, h, w), &params);
        assert_eq!(out[5], 0.0);
        let off = SubpixelParams { steps: 0, ..params };
        assert_eq!(
            refine_on_images(&holes, &reference, &[&source], &[warp], (c, h, w), &off),
            holes
        );
    }

    fn z0_of(f: f64, baseline: f64, disparity: f64) -> f32 {
        (f * baseline / disparity) as f32
    }
}
