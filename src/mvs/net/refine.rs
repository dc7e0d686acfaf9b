//! Parameter-free Gauss-Newton depth refinement (paper eqs. 6-11, as Fast-MVSNet does it). For a reference pixel p
//! with depth d, the residual of source i is r_i = F_i(pi_i(p, d)) - F_0(p) (one entry per feature channel); its
//! Jacobian in d is J_i = dF_i/d(u, v) * d(u, v)/dd, with dF_i/d(u, v) from central differences of bilinear samples.
//! The step is delta = -(J^T r) / (J^T J + eps), clamped to `max_step`, and kept only where the residual falls.
//!
//! Two implementations share the bilinear sampling of `crate::sampling`: a fused per-pixel loop for inference, and one composed of
//! differentiable candle ops (through `sample_at`) for training. Tests check that they agree.

use super::warp::sample_at;
use crate::camera::ViewWarp;
use crate::sampling::bilinear_taps;
use candle_core::{Result, Tensor};
use rayon::prelude::*;

/// Settings of one Gauss-Newton step.
#[derive(Clone, Copy, Debug)]
pub struct GnParams {
    /// Damping added to J^T J.
    pub eps: f32,
    /// Largest |delta| per step (depth units) ...
    pub max_step: f32,
    /// ... or, when set, this times the pixel's depth squared (a bound that follows inverse-depth plane spacing).
    pub max_step_per_depth_sq: Option<f32>,
}

impl GnParams {
    /// The largest |delta| at depth `d`.
    #[inline]
    fn bound(&self, d: f64) -> f64 {
        self.max_step_per_depth_sq
            .map_or(self.max_step as f64, |k| k as f64 * d * d)
    }
}

/// Per-pixel statistics of one step (for tests and diagnostics).
#[derive(Clone, Debug, Default)]
pub struct GnStats {
    pub accepted: usize,
    pub considered: usize,
}

fn inside(u: f64, v: f64, h: usize, w: usize) -> bool {
    u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64
}

/// Sum over sources and channels of squared residuals at depth `z` for pixel (x, y); None if any source used at the
/// initial depth leaves the image.
#[allow(clippy::too_many_arguments)]
fn residual_energy(
    z: f64,
    x: usize,
    y: usize,
    used: &[bool],
    (f_ref, f_ref8): (&[f32], Option<&[f32; 8]>),
    f_src: &[&[f32]],
    warps: &[ViewWarp],
    c: usize,
    h: usize,
    w: usize,
) -> Option<f64> {
    let hw = h * w;
    let p = y * w + x;
    let mut e = 0.0f64;
    for (k, wp) in warps.iter().enumerate() {
        if !used[k] {
            continue;
        }
        let (u, v) = wp.project(&wp.ray(x as f64, y as f64), z)?;
        if !inside(u, v, h, w) {
            return None;
        }
        let taps = bilinear_taps(u, v, h, w);
        let mut buf = [0f32; MAX_PIXEL_CHANNELS];
        let samples = sample_pixel(f_src[k], c, &taps, &mut buf);
        #[cfg(target_arch = "x86_64")]
        if let Some(f8) = f_ref8 {
            // SAFETY: `f_ref8` is only given with AVX2 present and eight channels (`sums8_apply`).
            unsafe { squared_residuals8(samples, f8, &mut e) };
            continue;
        }
        let _ = f_ref8;
        for (ch, &s) in samples.iter().enumerate() {
            let r = s - f_ref[ch * hw + p];
            e += (r as f64) * (r as f64);
        }
    }
    Some(e)
}

/// Whether the eight-channel AVX2 sums below apply: AVX2 present and C = 8.
fn sums8_apply(c: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    return c == 8 && std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = c;
        false
    }
}

/// `e += r * r` over the eight channels in channel order, r = sample - reference (f32, widened to f64): the
/// differences, widening and squares eight (four) lanes at a time, the sum in the scalar loop's order, so the
/// same bits.
///
/// # Safety
/// The CPU must have AVX2; both slices hold eight values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn squared_residuals8(samples: &[f32], reference: &[f32; 8], e: &mut f64) {
    use std::arch::x86_64::*;
    assert!(samples.len() >= 8);
    let r = _mm256_sub_ps(
        _mm256_loadu_ps(samples.as_ptr()),
        _mm256_loadu_ps(reference.as_ptr()),
    );
    let mut rr = [0f64; 8];
    for (half, r) in [_mm256_castps256_ps128(r), _mm256_extractf128_ps::<1>(r)]
        .into_iter()
        .enumerate()
    {
        let r = _mm256_cvtps_pd(r);
        _mm256_storeu_pd(rr[4 * half..].as_mut_ptr(), _mm256_mul_pd(r, r));
    }
    for v in rr {
        *e += v;
    }
}

/// The channel loop of `gauss_newton_step_channels_last` for eight channels: per channel r = s0 - reference,
/// gu = 0.5 (s_u+ - s_u-), gv = 0.5 (s_v+ - s_v-) (f32 differences widened to f64), j = gu du + gv dv, then
/// a += j r, b += j j, e += r r in channel order. The same operations as the scalar loop lane by lane (no fused
/// multiply-adds), the three sums in its order, so the same bits.
///
/// # Safety
/// The CPU must have AVX2; every slice holds eight values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn step_sums8(
    [s0, s_up, s_um, s_vp, s_vm]: [&[f32]; 5],
    reference: &[f32; 8],
    (du, dv): (f64, f64),
    sums: &mut [f64; 3],
) {
    use std::arch::x86_64::*;
    for x in [s0, s_up, s_um, s_vp, s_vm] {
        assert!(x.len() >= 8);
    }
    let ld = |x: &[f32]| _mm256_loadu_ps(x.as_ptr());
    let r = _mm256_sub_ps(ld(s0), ld(reference));
    let gu = _mm256_sub_ps(ld(s_up), ld(s_um));
    let gv = _mm256_sub_ps(ld(s_vp), ld(s_vm));
    let (half, du, dv) = (_mm256_set1_pd(0.5), _mm256_set1_pd(du), _mm256_set1_pd(dv));
    let (mut jr, mut jj, mut rr) = ([0f64; 8], [0f64; 8], [0f64; 8]);
    let halves = |v: __m256| [_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v)];
    for (i, ((r, gu), gv)) in halves(r)
        .into_iter()
        .zip(halves(gu))
        .zip(halves(gv))
        .enumerate()
    {
        let r = _mm256_cvtps_pd(r);
        let gu = _mm256_mul_pd(half, _mm256_cvtps_pd(gu));
        let gv = _mm256_mul_pd(half, _mm256_cvtps_pd(gv));
        let j = _mm256_add_pd(_mm256_mul_pd(gu, du), _mm256_mul_pd(gv, dv));
        _mm256_storeu_pd(jr[4 * i..].as_mut_ptr(), _mm256_mul_pd(j, r));
        _mm256_storeu_pd(jj[4 * i..].as_mut_ptr(), _mm256_mul_pd(j, j));
        _mm256_storeu_pd(rr[4 * i..].as_mut_ptr(), _mm256_mul_pd(r, r));
    }
    for ch in 0..8 {
        sums[0] += jr[ch];
        sums[1] += jj[ch];
        sums[2] += rr[ch];
    }
}

/// The most channels `sample_pixel` takes (the variance kernels' limit too).
const MAX_PIXEL_CHANNELS: usize = 64;

/// `sample_channel` of every channel at once, into `buf` (returned as the first `c` values): for the network's
/// eight-channel level 2 a fixed-size loop that the compiler vectorises across the channels, with each channel's
/// products and sums in `sample_channel`'s order from the same start (`Sum`'s neutral element), so the same bits.
#[inline(always)]
fn sample_pixel<'a>(
    hwc: &[f32],
    c: usize,
    taps: &[(usize, f32); 4],
    buf: &'a mut [f32; MAX_PIXEL_CHANNELS],
) -> &'a [f32] {
    assert!(c <= MAX_PIXEL_CHANNELS, "Gauss-Newton: {c} channels");
    if c == 8 {
        let start: f32 = std::iter::empty::<f32>().sum();
        let mut acc = [start; 8];
        for &(i, w) in taps {
            let px: &[f32; 8] = hwc[i * 8..i * 8 + 8].try_into().expect("eight channels");
            for (a, &x) in acc.iter_mut().zip(px) {
                *a += x * w;
            }
        }
        buf[..8].copy_from_slice(&acc);
    } else {
        for (ch, o) in buf[..c].iter_mut().enumerate() {
            *o = sample_channel(hwc, c, ch, taps);
        }
    }
    &buf[..c]
}

/// `sampling::sample` of channel `ch` of channels-last features (H, W, C): the same taps, products and order.
#[inline(always)]
fn sample_channel(hwc: &[f32], c: usize, ch: usize, taps: &[(usize, f32); 4]) -> f32 {
    taps.iter().map(|&(i, w)| hwc[i * c + ch] * w).sum()
}

/// One fused Gauss-Newton step over a whole depth map (H, W) with features f_ref (C, H, W) and f_src (S, C, H, W).
pub fn gauss_newton_step(
    depth: &[f32],
    f_ref: &[f32],
    f_src: &[f32],
    warps: &[ViewWarp],
    (c, h, w): (usize, usize, usize),
    params: GnParams,
) -> (Vec<f32>, GnStats) {
    let hwc = super::warp::channels_last(f_src, warps.len(), c, h * w);
    let sources: Vec<&[f32]> = hwc.chunks(h * w * c).collect();
    gauss_newton_step_channels_last(depth, f_ref, &sources, warps, (c, h, w), params)
}

/// `gauss_newton_step` with each source channels-last (H, W, C), as the variance cost reads them: a tap's
/// channels share a cache line. The same arithmetic in the same order, so the same depths.
pub fn gauss_newton_step_channels_last(
    depth: &[f32],
    f_ref: &[f32],
    f_src: &[&[f32]],
    warps: &[ViewWarp],
    (c, h, w): (usize, usize, usize),
    params: GnParams,
) -> (Vec<f32>, GnStats) {
    gauss_newton_step_with(
        depth,
        (f_ref, sums8_apply(c)),
        f_src,
        warps,
        (c, h, w),
        params,
    )
}

/// `gauss_newton_step_channels_last`, with the eight-channel AVX2 sums where `sums8` (from `sums8_apply`), the
/// scalar loops where not.
fn gauss_newton_step_with(
    depth: &[f32],
    (f_ref, sums8): (&[f32], bool),
    f_src: &[&[f32]],
    warps: &[ViewWarp],
    (c, h, w): (usize, usize, usize),
    params: GnParams,
) -> (Vec<f32>, GnStats) {
    let hw = h * w;
    assert!(
        f_src.len() == warps.len() && f_src.iter().all(|f| f.len() == hw * c),
        "Gauss-Newton: source features"
    );
    let rows: Vec<(Vec<f32>, usize, usize)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut out = depth[y * w..(y + 1) * w].to_vec();
            let (mut acc, mut cons) = (0, 0);
            let mut used = vec![false; warps.len()];
            let mut samples = [[0f32; MAX_PIXEL_CHANNELS]; 5];
            for x in 0..w {
                let d = depth[y * w + x] as f64;
                if d <= 0.0 {
                    continue;
                }
                let p = y * w + x;
                // The reference's eight channels of the pixel, for the vector sums (every source reads them).
                let f_ref8: Option<[f32; 8]> =
                    sums8.then(|| std::array::from_fn(|ch| f_ref[ch * hw + p]));
                let (mut a_sum, mut b_sum, mut e0) = (0.0f64, 0.0f64, 0.0f64);
                for (k, wp) in warps.iter().enumerate() {
                    used[k] = false;
                    let a = wp.ray(x as f64, y as f64);
                    let Some(((u, v), (du, dv))) = wp.project_with_derivative(&a, d) else {
                        continue;
                    };
                    if !inside(u, v, h, w) {
                        continue;
                    }
                    used[k] = true;
                    let t0 = bilinear_taps(u, v, h, w);
                    let (tup, tum) = (
                        bilinear_taps(u + 1.0, v, h, w),
                        bilinear_taps(u - 1.0, v, h, w),
                    );
                    let (tvp, tvm) = (
                        bilinear_taps(u, v + 1.0, h, w),
                        bilinear_taps(u, v - 1.0, h, w),
                    );
                    let source = f_src[k];
                    // The five samples of every channel first (vectorised across the channels).
                    let [b0, b_up, b_um, b_vp, b_vm] = &mut samples;
                    let s0 = sample_pixel(source, c, &t0, b0);
                    let (s_up, s_um) = (
                        sample_pixel(source, c, &tup, b_up),
                        sample_pixel(source, c, &tum, b_um),
                    );
                    let (s_vp, s_vm) = (
                        sample_pixel(source, c, &tvp, b_vp),
                        sample_pixel(source, c, &tvm, b_vm),
                    );
                    #[cfg(target_arch = "x86_64")]
                    if let Some(f8) = &f_ref8 {
                        let mut sums = [a_sum, b_sum, e0];
                        // SAFETY: `f_ref8` is only made with AVX2 present and eight channels (`sums8_apply`).
                        unsafe {
                            step_sums8([s0, s_up, s_um, s_vp, s_vm], f8, (du, dv), &mut sums)
                        };
                        [a_sum, b_sum, e0] = sums;
                        continue;
                    }
                    for ch in 0..c {
                        let r = (s0[ch] - f_ref[ch * hw + p]) as f64;
                        let gu = 0.5 * (s_up[ch] - s_um[ch]) as f64;
                        let gv = 0.5 * (s_vp[ch] - s_vm[ch]) as f64;
                        let j = gu * du + gv * dv;
                        a_sum += j * r;
                        b_sum += j * j;
                        e0 += r * r;
                    }
                }
                if !used.iter().any(|&u| u) {
                    continue;
                }
                cons += 1;
                let bound = params.bound(d);
                let delta = (-a_sum / (b_sum + params.eps as f64)).clamp(-bound, bound);
                let d1 = d + delta;
                if d1 <= 0.0 {
                    continue;
                }
                let energy = residual_energy(
                    d1,
                    x,
                    y,
                    &used,
                    (f_ref, f_ref8.as_ref()),
                    f_src,
                    warps,
                    c,
                    h,
                    w,
                );
                if let Some(e1) = energy {
                    if e1 < e0 {
                        out[x] = d1 as f32;
                        acc += 1;
                    }
                }
            }
            (out, acc, cons)
        })
        .collect();
    let mut result = Vec::with_capacity(hw);
    let mut stats = GnStats::default();
    for (r, a, c) in rows {
        result.extend(r);
        stats.accepted += a;
        stats.considered += c;
    }
    (result, stats)
}

/// The same step composed of differentiable candle ops: depth (H, W), f_ref (C, H, W), f_src (S, C, H, W) -> (H, W).
/// Gradients flow to the features and to the input depth (through the residuals and Jacobians).
pub fn gauss_newton_step_tensor(
    depth: &Tensor,
    f_ref: &Tensor,
    f_src: &Tensor,
    warps: &[ViewWarp],
    params: GnParams,
) -> Result<Tensor> {
    let (h, w) = depth.dims2()?;
    let (c, _, _) = f_ref.dims3()?;
    let hw = h * w;
    let dev = depth.device();
    let d = depth.reshape((1, hw))?;
    let d_host = d.detach().flatten_all()?.to_vec1::<f32>()?;
    let f0 = f_ref.reshape((c, hw))?;
    let shift =
        |du: f32, dv: f32| -> Result<Tensor> { Tensor::from_vec(vec![du, dv], (1, 2), dev) };
    let (su_p, su_m, sv_p, sv_m) = (
        shift(1.0, 0.0)?,
        shift(-1.0, 0.0)?,
        shift(0.0, 1.0)?,
        shift(0.0, -1.0)?,
    );
    let mut a_sum = Tensor::zeros((1, hw), candle_core::DType::F32, dev)?;
    let mut b_sum = a_sum.clone();
    let mut e0 = a_sum.clone();
    let mut per_source = Vec::new();
    for (k, wp) in warps.iter().enumerate() {
        let mut rays = vec![vec![0f32; hw]; 3];
        for y in 0..h {
            for x in 0..w {
                let a = wp.ray(x as f64, y as f64);
                for i in 0..3 {
                    rays[i][y * w + x] = a[i] as f32;
                }
            }
        }
        // Which pixels use this source: in front and inside at the (detached) current depth.
        let mask: Vec<f32> = (0..hw)
            .map(|p| {
                let a = [rays[0][p] as f64, rays[1][p] as f64, rays[2][p] as f64];
                let z = d_host[p] as f64;
                let ok = z > 0.0 && wp.project(&a, z).is_some_and(|(u, v)| inside(u, v, h, w));
                ok as u8 as f32
            })
            .collect();
        let a: Vec<Tensor> = rays
            .into_iter()
            .map(|r| Tensor::from_vec(r, (1, hw), dev))
            .collect::<Result<_>>()?;
        let mask = Tensor::from_vec(mask, (1, hw), dev)?;
        let xs: Vec<Tensor> = (0..3)
            .map(|i| d.mul(&a[i])? + wp.b[i])
            .collect::<Result<_>>()?;
        let x2 = xs[2].clamp(1e-9f32, f32::MAX)?;
        let u = xs[0].div(&x2)?;
        let v = xs[1].div(&x2)?;
        let x2sq = x2.sqr()?;
        let du = (a[0].mul(&x2)? - xs[0].mul(&a[2])?)?.div(&x2sq)?;
        let dv = (a[1].mul(&x2)? - xs[1].mul(&a[2])?)?.div(&x2sq)?;
        let q = Tensor::stack(&[u.squeeze(0)?, v.squeeze(0)?], 1)?;
        let fk = f_src.get(k)?;
        let fq = sample_at(&fk, &q)?;
        let gu = ((sample_at(&fk, &q.broadcast_add(&su_p)?)?
            - sample_at(&fk, &q.broadcast_add(&su_m)?)?)?
            * 0.5)?;
        let gv = ((sample_at(&fk, &q.broadcast_add(&sv_p)?)?
            - sample_at(&fk, &q.broadcast_add(&sv_m)?)?)?
            * 0.5)?;
        let j = (gu.broadcast_mul(&du)? + gv.broadcast_mul(&dv)?)?;
        let r = (fq - &f0)?;
        a_sum = (a_sum + j.mul(&r)?.sum_keepdim(0)?.mul(&mask)?)?;
        b_sum = (b_sum + j.sqr()?.sum_keepdim(0)?.mul(&mask)?)?;
        e0 = (e0 + r.sqr()?.sum_keepdim(0)?.mul(&mask)?)?;
        per_source.push((a, mask, fk));
    }
    let raw = (a_sum.neg()? / (b_sum + params.eps as f64)?)?;
    let delta = match params.max_step_per_depth_sq {
        None => raw.clamp(-params.max_step, params.max_step)?,
        Some(k) => {
            let bound = (d.detach().sqr()? * k as f64)?;
            raw.minimum(&bound)?.maximum(&bound.neg()?)?
        }
    };
    let d1 = (&d + delta)?;
    // Residual at the new depth, from detached values: the accept decision is a constant mask.
    let d1_host = d1.detach().flatten_all()?.to_vec1::<f32>()?;
    let e0_host = e0.detach().flatten_all()?.to_vec1::<f32>()?;
    let f_ref_host = f_ref.detach().flatten_all()?.to_vec1::<f32>()?;
    let f_src_hwc = super::warp::channels_last(
        &f_src.detach().flatten_all()?.to_vec1::<f32>()?,
        warps.len(),
        c,
        hw,
    );
    let f_src_host: Vec<&[f32]> = f_src_hwc.chunks(hw * c).collect();
    let masks: Vec<Vec<f32>> = per_source
        .iter()
        .map(|(_, m, _)| m.flatten_all()?.to_vec1::<f32>())
        .collect::<Result<_>>()?;
    let accept: Vec<u8> = (0..hw)
        .into_par_iter()
        .map(|p| {
            let (y, x) = (p / w, p % w);
            let used: Vec<bool> = masks.iter().map(|m| m[p] > 0.5).collect();
            if !used.iter().any(|&u| u) || d1_host[p] <= 0.0 {
                return 0;
            }
            match residual_energy(
                d1_host[p] as f64,
                x,
                y,
                &used,
                (&f_ref_host, None),
                &f_src_host,
                warps,
                c,
                h,
                w,
            ) {
                Some(e1) => (e1 < e0_host[p] as f64) as u8,
                None => 0,
            }
        })
        .collect();
    let accept = Tensor::from_vec(accept, (1, hw), dev)?;
    accept.where_cond(&d1, &d)?.reshape((h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::sample;
    use rand::{Rng, SeedableRng};

    /// The eight-channel AVX2 sums give the scalar loops' depths bit for bit, over sources that see, shift, and
    /// see nothing (behind the camera), with signed zeros and exact differences among the features.
    #[test]
    fn eight_channel_sums_are_the_scalar_ones() {
        let (c, h, w) = (8, 13, 21);
        let hw = h * w;
        if !sums8_apply(c) {
            eprintln!("skipped: no AVX2 on this CPU");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut feature = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|i| match i % 13 {
                    0 => -0.0,
                    1 => 0.0,
                    2 => 0.5,
                    _ => rng.random_range(-2.0..2.0),
                })
                .collect()
        };
        let f_ref = feature(c * hw);
        let planar: Vec<f32> = feature(3 * c * hw);
        let hwc = super::super::warp::channels_last(&planar, 3, c, hw);
        let f_src: Vec<&[f32]> = hwc.chunks(hw * c).collect();
        let cams = [0.1, -0.2, 0.05].map(|tx| crate::camera::Camera {
            k: nalgebra::Matrix3::new(20.0, 0.0, 10.0, 0.0, 20.0, 6.0, 0.0, 0.0, 1.0),
            r: nalgebra::Matrix3::identity(),
            t: nalgebra::Vector3::new(tx, 0.0, 0.0),
            width: w as u32,
            height: h as u32,
        });
        let reference = crate::camera::Camera {
            t: nalgebra::Vector3::zeros(),
            ..cams[0].clone()
        };
        let mut warps: Vec<ViewWarp> = cams.iter().map(|s| ViewWarp::new(&reference, s)).collect();
        // The third source looks away: every pixel projects behind it.
        warps[2].b = [0.0, 0.0, -1e3];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let depth: Vec<f32> = (0..hw)
            .map(|i| {
                if i % 17 == 0 {
                    0.0
                } else {
                    rng.random_range(1.0..4.0)
                }
            })
            .collect();
        let params = GnParams {
            eps: 1e-6,
            max_step: 0.5,
            max_step_per_depth_sq: None,
        };
        let (fast, fs) =
            gauss_newton_step_with(&depth, (&f_ref, true), &f_src, &warps, (c, h, w), params);
        let (slow, ss) =
            gauss_newton_step_with(&depth, (&f_ref, false), &f_src, &warps, (c, h, w), params);
        assert!(ss.accepted > 10 && ss.accepted < ss.considered, "{ss:?}");
        assert_eq!((fs.accepted, fs.considered), (ss.accepted, ss.considered));
        for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "pixel {i}");
        }
    }

    /// The channels-last sample is the planar one bit for bit (the refinement read (C, H, W) planes before), at
    /// random points inside, across the borders and outside, at an odd size.
    #[test]
    fn channels_last_samples_are_the_planar_ones() {
        for c in [5, 8] {
            channels_last_samples_are_the_planar_ones_with(c);
        }
    }

    fn channels_last_samples_are_the_planar_ones_with(c: usize) {
        let (h, w) = (7, 11);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Signed zeros among the values: a sum of zero products keeps its sign only from the same start.
        let planar: Vec<f32> = (0..c * h * w)
            .map(|i| match i % 9 {
                0 => -0.0,
                1 => 0.0,
                _ => rng.random_range(-2.0..2.0),
            })
            .collect();
        let hwc = super::super::warp::channels_last(&planar, 1, c, h * w);
        // Integer points too (weights 1 and 0), so some samples are sums of zero products.
        for i in 0..2000 {
            let (u, v) = if i % 4 == 0 {
                (rng.random_range(0..w) as f64, rng.random_range(0..h) as f64)
            } else {
                (
                    rng.random_range(-2.0..w as f64 + 1.0),
                    rng.random_range(-2.0..h as f64 + 1.0),
                )
            };
            let taps = bilinear_taps(u, v, h, w);
            let mut buf = [0f32; MAX_PIXEL_CHANNELS];
            let all = sample_pixel(&hwc, c, &taps, &mut buf);
            for ch in 0..c {
                let want = sample(&planar[ch * h * w..(ch + 1) * h * w], &taps);
                assert_eq!(
                    sample_channel(&hwc, c, ch, &taps).to_bits(),
                    want.to_bits(),
                    "({u}, {v}) channel {ch}"
                );
                // All channels at once (the eight-channel path is vectorised), signed zeros included.
                assert_eq!(
                    all[ch].to_bits(),
                    want.to_bits(),
                    "({u}, {v}) all channels, {ch}"
                );
            }
        }
    }
}
