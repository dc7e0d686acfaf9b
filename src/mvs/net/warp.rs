//! Homography warping of source features onto reference depth hypotheses, fused with the variance cost
//! (paper eq. 3) in one candle CustomOp: no per-view warped volume is ever stored; and `sample_at`, bilinear
//! sampling of features at given coordinates as a differentiable op. The projection is `camera::ViewWarp`, the
//! sampling `crate::sampling` (zero outside the image, pixel-centre coordinates).

use super::conv::SharedMut;
use crate::camera::ViewWarp;
use crate::sampling::{bilinear_taps, sample, sample_grad};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

fn slice_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Variance cost volume: inputs reference features (C, H, W), source features (S, C, H, W) and depth hypotheses
/// (D, H, W); output (D, C, H, W) = variance over the S + 1 views of the features warped to each hypothesis.
/// Hypotheses are constants (no gradient flows to them).
pub struct VarianceCost {
    pub warps: Vec<ViewWarp>,
}

struct Dims {
    c: usize,
    h: usize,
    w: usize,
    s: usize,
    d: usize,
}

impl VarianceCost {
    fn dims(&self, l1: &Layout, l2: &Layout, l3: &Layout) -> candle_core::Result<Dims> {
        let (c, h, w) = l1.shape().dims3()?;
        let (s, c2, h2, w2) = l2.shape().dims4()?;
        let (d, h3, w3) = l3.shape().dims3()?;
        if c2 != c || h2 != h || w2 != w || h3 != h || w3 != w || s != self.warps.len() {
            candle_core::bail!(
                "variance cost: shapes disagree (ref {:?}, sources {:?}, hypotheses {:?}, {} warps)",
                l1.shape(),
                l2.shape(),
                l3.shape(),
                self.warps.len()
            );
        }
        Ok(Dims { c, h, w, s, d })
    }

    /// Per (plane, pixel): each source's taps (or None outside / behind).
    fn source_taps(
        &self,
        hyp: &[f32],
        dims: &Dims,
        plane: usize,
        y: usize,
        x: usize,
    ) -> Vec<Option<[(usize, f32); 4]>> {
        let z = hyp[(plane * dims.h + y) * dims.w + x] as f64;
        self.warps
            .iter()
            .map(|wp| {
                let a = wp.ray(x as f64, y as f64);
                wp.project(&a, z)
                    .map(|(u, v)| bilinear_taps(u, v, dims.h, dims.w))
            })
            .collect()
    }
}

impl CustomOp3 for VarianceCost {
    fn name(&self) -> &'static str {
        "msder-variance-cost"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let dims = self.dims(l1, l2, l3)?;
        let (fr, fs, hyp) = (
            slice_of(s1, l1, "reference")?,
            slice_of(s2, l2, "sources")?,
            slice_of(s3, l3, "hypotheses")?,
        );
        let Dims { c, h, w, s, d } = dims;
        let sources = channels_last(fs, s, c, h * w);
        let out = variance_host(fr, &sources, hyp, &self.warps, (c, h, w, d));
        Ok((CpuStorage::F32(out), Shape::from((d, c, h, w))))
    }

    fn bwd(
        &self,
        fref: &Tensor,
        fsrc: &Tensor,
        hyps: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (c, h, w) = fref.dims3()?;
        let s = self.warps.len();
        let d = hyps.dim(0)?;
        let dims = Dims { c, h, w, s, d };
        let fr = fref.flatten_all()?.to_vec1::<f32>()?;
        let fs = fsrc.flatten_all()?.to_vec1::<f32>()?;
        let hyp = hyps.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let hw = h * w;
        let n = (s + 1) as f32;
        // Taps are the same for every channel: compute them once per (plane, pixel).
        let taps: Vec<Vec<Option<[(usize, f32); 4]>>> = (0..d * hw)
            .into_par_iter()
            .map(|i| self.source_taps(&hyp, &dims, i / hw, (i % hw) / w, i % w))
            .collect();
        // Each channel owns its planes of every gradient: parallel over channels without races.
        let per_channel: Vec<(Vec<f32>, Vec<f32>)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let mut gr = vec![0f32; hw];
                let mut gs = vec![0f32; s * hw];
                let mut vals = vec![0f32; s];
                for plane in 0..d {
                    for p in 0..hw {
                        let gv = g[(plane * c + ch) * hw + p];
                        if gv == 0.0 {
                            continue;
                        }
                        let t = &taps[plane * hw + p];
                        let f0 = fr[ch * hw + p];
                        let mut sum = f0;
                        for k in 0..s {
                            vals[k] = t[k].as_ref().map_or(0.0, |t| {
                                sample(&fs[(k * c + ch) * hw..(k * c + ch + 1) * hw], t)
                            });
                            sum += vals[k];
                        }
                        let mean = sum / n;
                        // d var / d f_k = 2 (f_k - mean) / n (the mean's own terms cancel).
                        gr[p] += gv * 2.0 * (f0 - mean) / n;
                        for k in 0..s {
                            if let Some(tk) = &t[k] {
                                let gk = gv * 2.0 * (vals[k] - mean) / n;
                                for &(idx, wt) in tk {
                                    gs[k * hw + idx] += gk * wt;
                                }
                            }
                        }
                    }
                }
                (gr, gs)
            })
            .collect();
        let mut grad_ref = vec![0f32; c * hw];
        let mut grad_src = vec![0f32; s * c * hw];
        for (ch, (gr, gs)) in per_channel.into_iter().enumerate() {
            grad_ref[ch * hw..(ch + 1) * hw].copy_from_slice(&gr);
            for k in 0..s {
                grad_src[(k * c + ch) * hw..(k * c + ch + 1) * hw]
                    .copy_from_slice(&gs[k * hw..(k + 1) * hw]);
            }
        }
        let dev = fref.device();
        Ok((
            Some(Tensor::from_vec(grad_ref, (c, h, w), dev)?),
            Some(Tensor::from_vec(grad_src, (s, c, h, w), dev)?),
            None,
        ))
    }
}

/// Source features (S, C, H, W) channels-last (S, H, W, C): the C values of one bilinear tap side by side.
/// Built once per stage and shared by its plane chunks (`SourceFeatures`).
pub fn channels_last(fs: &[f32], s: usize, c: usize, hw: usize) -> Vec<f32> {
    assert_eq!(fs.len(), s * c * hw, "variance cost: source features");
    const BLOCK: usize = 4096;
    let mut out = vec![0f32; s * hw * c];
    for (k, dst_k) in out.chunks_mut(hw * c).enumerate() {
        dst_k
            .par_chunks_mut(BLOCK * c)
            .enumerate()
            .for_each(|(b, dst)| {
                let p0 = b * BLOCK;
                let n = dst.len() / c;
                for ch in 0..c {
                    let plane = &fs[(k * c + ch) * hw + p0..(k * c + ch) * hw + p0 + n];
                    for (p, &v) in plane.iter().enumerate() {
                        dst[p * c + ch] = v;
                    }
                }
            });
    }
    out
}

/// The inverse of `channels_last` for one view: (H, W, C) -> (C, H, W).
pub fn planar(hwc: &[f32], c: usize, hw: usize) -> Vec<f32> {
    assert_eq!(hwc.len(), c * hw, "features: size");
    let mut out = vec![0f32; c * hw];
    out.par_chunks_mut(hw).enumerate().for_each(|(ch, plane)| {
        for (p, o) in plane.iter_mut().enumerate() {
            *o = hwc[p * c + ch];
        }
    });
    out
}

/// The variance cost on the host: reference (C, H, W), channels-last sources (S, H, W, C), hypotheses (D, H, W)
/// -> (D, C, H, W). One task per (plane, row), so that a chunk of one plane still uses every core. The
/// network's channel counts get kernels whose per-pixel accumulators live in registers.
pub fn variance_host(
    fr: &[f32],
    fs_hwc: &[f32],
    hyp: &[f32],
    warps: &[ViewWarp],
    (c, h, w, d): (usize, usize, usize, usize),
) -> Vec<f32> {
    assert_eq!(
        fs_hwc.len(),
        warps.len() * h * w * c,
        "variance cost: sources"
    );
    let sources: Vec<&[f32]> = fs_hwc.chunks(h * w * c).collect();
    variance_host_views(fr, &sources, hyp, warps, (c, h, w, d))
}

/// `variance_host` with each source's channels-last features (H, W, C) on its own.
pub fn variance_host_views(
    fr: &[f32],
    fs_hwc: &[&[f32]],
    hyp: &[f32],
    warps: &[ViewWarp],
    dims: (usize, usize, usize, usize),
) -> Vec<f32> {
    let kernel = *variance_kernels(dims.0).last().expect("the scalar kernel");
    variance_on(fr, fs_hwc, hyp, warps, dims, kernel)
}

/// The instructions the variance cost runs on (`variance_kernels`); every kernel gives the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum VarianceKernel {
    /// Portable code.
    Scalar,
    /// The portable code compiled for AVX2, and for 8 or 16 channels `variance_row_avx2`.
    Avx2,
    /// `variance_row_avx512` (AVX-512 F; offered for 8 or 16 channels only).
    Avx512,
}

/// The variance kernels this CPU has for `c` channels, slowest first.
fn variance_kernels(c: usize) -> Vec<VarianceKernel> {
    let mut kernels = vec![VarianceKernel::Scalar];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        kernels.push(VarianceKernel::Avx2);
        if std::arch::is_x86_feature_detected!("avx512f") && matches!(c, 8 | 16) {
            kernels.push(VarianceKernel::Avx512);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = c;
    kernels
}

/// `variance_host_views` on the given kernel (one of `variance_kernels`).
fn variance_on(
    fr: &[f32],
    fs_hwc: &[&[f32]],
    hyp: &[f32],
    warps: &[ViewWarp],
    (c, h, w, d): (usize, usize, usize, usize),
    kernel: VarianceKernel,
) -> Vec<f32> {
    assert!(
        variance_kernels(c).contains(&kernel),
        "variance cost: {kernel:?} is not available here"
    );
    let hw = h * w;
    assert!(
        fs_hwc.len() == warps.len() && fs_hwc.iter().all(|f| f.len() == hw * c),
        "variance cost: sources"
    );
    assert_eq!(hyp.len(), d * hw, "variance cost: hypotheses");
    assert!(
        c <= MAX_COST_CHANNELS,
        "variance cost: {c} channels (at most {MAX_COST_CHANNELS})"
    );
    // Every element is written by exactly one (plane, row) task.
    let mut out: Vec<f32> = Vec::with_capacity(d * c * hw);
    #[allow(clippy::uninit_vec)]
    unsafe {
        out.set_len(d * c * hw)
    };
    let dst = SharedMut(out.as_mut_ptr());
    let args = (fr, fs_hwc, hyp, warps, (h, w));
    #[cfg(target_arch = "x86_64")]
    if kernel != VarianceKernel::Scalar && matches!(c, 8 | 16) {
        // Tasks of one row and one segment of columns, every plane at each: what a segment's planes read of the
        // sources is nearly the same (the planes project a pixel or so apart) and stays in cache, where a whole
        // row per plane (four sources x two tap rows x 1600 pixels x 32 bytes at 1600x1200: the whole L2 cache)
        // did not. That holds for stage 2's few planes around one depth; stage 1's planes span the depth range and
        // share no taps, and there tasks of one row and plane were faster (1.3x the time with segments at
        // 1600x1200), so a cost of many planes keeps them. The last segment takes the row's last w % 8 pixels
        // through `variance_row`.
        let groups = w / 8;
        let (per_segment, plane_tasks) = if d <= VARIANCE_SEGMENT_PLANES {
            (VARIANCE_SEGMENT / 8, 1)
        } else {
            (groups.max(1), d)
        };
        let planes = if plane_tasks == 1 { d } else { 1 };
        let segments = groups.div_ceil(per_segment).max(1);
        let wide = kernel == VarianceKernel::Avx512;
        (0..h * segments * plane_tasks)
            .into_par_iter()
            .for_each(|t| {
                // Task t: row y, a segment, and its planes plane0.. (all d, or one).
                let (row_task, segment) = (t / segments, t % segments);
                let (y, plane0) = (row_task / plane_tasks, row_task % plane_tasks * planes);
                let gs = segment * per_segment..((segment + 1) * per_segment).min(groups);
                for plane in plane0..plane0 + planes {
                    // SAFETY: this CPU has AVX2, and AVX-512 F where `wide` (`variance_kernels`); the task alone
                    // writes these columns of row y of its planes.
                    unsafe {
                        match (wide, c) {
                            (true, 8) => {
                                variance_row_avx512::<1>(args, (y, plane), gs.clone(), dst)
                            }
                            (true, _) => {
                                variance_row_avx512::<2>(args, (y, plane), gs.clone(), dst)
                            }
                            (false, 8) => variance_row_avx2::<1>(args, (y, plane), gs.clone(), dst),
                            (false, _) => variance_row_avx2::<2>(args, (y, plane), gs.clone(), dst),
                        }
                    }
                    if segment + 1 == segments {
                        variance_row_any(c, args, y * d + plane, dst, groups * 8);
                    }
                }
            });
        return out;
    }
    (0..d * h).into_par_iter().for_each(|t| {
        #[cfg(target_arch = "x86_64")]
        if kernel != VarianceKernel::Scalar {
            // SAFETY: this CPU has AVX2 (`variance_kernels`).
            return unsafe { variance_row_any_avx2(c, args, t, dst) };
        }
        variance_row_any(c, args, t, dst, 0)
    });
    out
}

/// Columns per task of the vector variance kernels (a multiple of 8), for costs of at most
/// `VARIANCE_SEGMENT_PLANES` planes.
const VARIANCE_SEGMENT: usize = 128;
const VARIANCE_SEGMENT_PLANES: usize = 16;

/// `variance_row` for 8 x `V` channels, eight pixels at a time: their projections into each source in 8-lane
/// f64 vectors (the same operations as `ViewWarp::ray` / `project`, and as `bilinear_taps` for the taps and their
/// weights), then per pixel its channels in 8-lane f32 vectors (a tap's channels are one load), with the
/// reference read and the cost written through 8 x 8 transposes. Every value is computed by the same operations
/// in the same order as `variance_row`, so the cost is the same bits (tested); `variance_on` sends the row's last
/// `w % 8` pixels through `variance_row`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn variance_row_avx512<const V: usize>(
    args: VarianceArgs,
    at: (usize, usize),
    gs: std::ops::Range<usize>,
    dst: SharedMut,
) {
    variance_row_groups::<V, true>(args, at, gs, dst)
}

/// `variance_row_avx512` on a CPU without AVX-512: the projections in two 4-lane f64 halves, the same operations
/// (so the same bits, tested), the rest the same code.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn variance_row_avx2<const V: usize>(
    args: VarianceArgs,
    at: (usize, usize),
    gs: std::ops::Range<usize>,
    dst: SharedMut,
) {
    variance_row_groups::<V, false>(args, at, gs, dst)
}

/// The body of `variance_row_avx512` (`AVX512`) and `variance_row_avx2`, inlined into each. No closures: a closure
/// here would not inherit the callers' target features, and its intrinsics would become calls.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn variance_row_groups<const V: usize, const AVX512: bool>(
    args: VarianceArgs,
    (y, plane): (usize, usize),
    gs: std::ops::Range<usize>,
    dst: SharedMut,
) {
    use std::arch::x86_64::*;
    let (fr, fs_hwc, hyp, warps, (h, w)) = args;
    let c = 8 * V;
    let hw = h * w;
    let n = _mm256_set1_ps((warps.len() + 1) as f32);
    let (one, zero) = (_mm256_set1_ps(1.0), _mm256_setzero_ps());
    let (wi, hi) = (_mm256_set1_epi32(w as i32), _mm256_set1_epi32(h as i32));
    for g in gs {
        let x0 = g * 8;
        let p0 = y * w + x0;
        // Per pixel and channel block: the running sum and sum of squares, from the reference's features.
        let mut sum = [[zero; V]; 8];
        let mut sq = [[zero; V]; 8];
        for vb in 0..V {
            let mut rows = [zero; 8];
            for (r, row) in rows.iter_mut().enumerate() {
                *row = _mm256_loadu_ps(fr.as_ptr().add((vb * 8 + r) * hw + p0));
            }
            let px = transpose8(rows);
            for i in 0..8 {
                sum[i][vb] = px[i];
                sq[i][vb] = _mm256_mul_ps(px[i], px[i]);
            }
        }
        let zs = hyp.as_ptr().add(plane * hw + p0);
        for (k, wp) in warps.iter().enumerate() {
            let projected = if AVX512 {
                project8_avx512(wp, (x0, y), zs)
            } else {
                project8_avx2(wp, (x0, y), zs)
            };
            let Some((seen, fx, fy, ix, iy)) = projected else {
                continue;
            };
            let (gx, gy) = (_mm256_sub_ps(one, fx), _mm256_sub_ps(one, fy));
            let mut idx = [[0i32; 8]; 4];
            let mut wt = [[0f32; 8]; 4];
            for (tap, (dx, dy, weight)) in [
                (0, 0, _mm256_mul_ps(gx, gy)),
                (1, 0, _mm256_mul_ps(fx, gy)),
                (0, 1, _mm256_mul_ps(gx, fy)),
                (1, 1, _mm256_mul_ps(fx, fy)),
            ]
            .into_iter()
            .enumerate()
            {
                let tx = _mm256_add_epi32(ix, _mm256_set1_epi32(dx));
                let ty = _mm256_add_epi32(iy, _mm256_set1_epi32(dy));
                let minus = _mm256_set1_epi32(-1);
                let inside = _mm256_and_si256(
                    _mm256_and_si256(_mm256_cmpgt_epi32(tx, minus), _mm256_cmpgt_epi32(ty, minus)),
                    _mm256_and_si256(_mm256_cmpgt_epi32(wi, tx), _mm256_cmpgt_epi32(hi, ty)),
                );
                let at = _mm256_add_epi32(_mm256_mullo_epi32(ty, wi), tx);
                _mm256_storeu_si256(
                    idx[tap].as_mut_ptr() as *mut __m256i,
                    _mm256_and_si256(at, inside),
                );
                _mm256_storeu_ps(
                    wt[tap].as_mut_ptr(),
                    _mm256_and_ps(weight, _mm256_castsi256_ps(inside)),
                );
            }
            let src = fs_hwc[k].as_ptr();
            for i in 0..8 {
                if seen & (1 << i) == 0 {
                    continue;
                }
                for vb in 0..V {
                    let mut f = zero;
                    for tap in 0..4 {
                        let at = idx[tap][i] as usize * c + vb * 8;
                        let tv = _mm256_loadu_ps(src.add(at));
                        f = _mm256_add_ps(f, _mm256_mul_ps(tv, _mm256_set1_ps(wt[tap][i])));
                    }
                    sum[i][vb] = _mm256_add_ps(sum[i][vb], f);
                    sq[i][vb] = _mm256_add_ps(sq[i][vb], _mm256_mul_ps(f, f));
                }
            }
        }
        for vb in 0..V {
            let mut var = [zero; 8];
            for (i, v) in var.iter_mut().enumerate() {
                let mean = _mm256_div_ps(sum[i][vb], n);
                *v = _mm256_max_ps(
                    _mm256_sub_ps(_mm256_div_ps(sq[i][vb], n), _mm256_mul_ps(mean, mean)),
                    zero,
                );
            }
            let rows = transpose8(var);
            for (r, row) in rows.iter().enumerate() {
                // SAFETY: task (plane, y) alone writes row y of every channel of this plane.
                _mm256_storeu_ps(dst.get().add((plane * c + vb * 8 + r) * hw + p0), *row);
            }
        }
    }
}

/// Eight pixels' bilinear sampling positions in one source: the lanes that project in front of its camera (a bit
/// mask), the fractional parts (fx, fy) in f32 and the whole parts (ix, iy) in i32 (i32::MIN outside +-2^31).
#[cfg(target_arch = "x86_64")]
type Projection8 = (
    u8,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256i,
    std::arch::x86_64::__m256i,
);

/// Pixels x0..x0 + 8 of row y at depths `zs[..8]` projected through `wp` in 8-lane f64 vectors: the same
/// operations as `ViewWarp::ray` / `project` and `bilinear_taps`; None where no lane is in front of the camera.
///
/// # Safety
/// The CPU must have AVX-512 F, and `zs` must point to 8 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
#[inline]
unsafe fn project8_avx512(
    wp: &ViewWarp,
    (x0, y): (usize, usize),
    zs: *const f32,
) -> Option<Projection8> {
    use std::arch::x86_64::*;
    let z = _mm512_cvtps_pd(_mm256_loadu_ps(zs));
    let u = _mm512_add_pd(
        _mm512_set1_pd(x0 as f64),
        _mm512_setr_pd(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0),
    );
    let v = _mm512_set1_pd(y as f64);
    let m = |i: usize| _mm512_set1_pd(wp.m[i]);
    let b = |i: usize| _mm512_set1_pd(wp.b[i]);
    let ray = |r: usize| {
        _mm512_add_pd(
            _mm512_add_pd(_mm512_mul_pd(m(3 * r), u), _mm512_mul_pd(m(3 * r + 1), v)),
            m(3 * r + 2),
        )
    };
    let (a0, a1, a2) = (ray(0), ray(1), ray(2));
    let x2 = _mm512_add_pd(_mm512_mul_pd(a2, z), b(2));
    // `project` returns None where x2 <= 1e-9 (not-less-or-equal keeps NaN, as the scalar test does).
    let seen = _mm512_cmp_pd_mask::<_CMP_NLE_UQ>(x2, _mm512_set1_pd(1e-9));
    if seen == 0 {
        return None;
    }
    let su = _mm512_div_pd(_mm512_add_pd(_mm512_mul_pd(a0, z), b(0)), x2);
    let sv = _mm512_div_pd(_mm512_add_pd(_mm512_mul_pd(a1, z), b(1)), x2);
    let fu = _mm512_roundscale_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(su);
    let fv = _mm512_roundscale_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(sv);
    let fx = _mm512_cvtpd_ps(_mm512_sub_pd(su, fu));
    let fy = _mm512_cvtpd_ps(_mm512_sub_pd(sv, fv));
    // Whole coordinates in i32: outside +-2^31 they become i32::MIN, outside the image as they were.
    Some((
        seen,
        fx,
        fy,
        _mm512_cvttpd_epi32(fu),
        _mm512_cvttpd_epi32(fv),
    ))
}

/// `project8_avx512` in two halves of four f64 lanes (AVX2): the same operations, so the same values.
///
/// # Safety
/// The CPU must have AVX2, and `zs` must point to 8 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn project8_avx2(
    wp: &ViewWarp,
    (x0, y): (usize, usize),
    zs: *const f32,
) -> Option<Projection8> {
    use std::arch::x86_64::*;
    let m = |i: usize| _mm256_set1_pd(wp.m[i]);
    let b = |i: usize| _mm256_set1_pd(wp.b[i]);
    let v = _mm256_set1_pd(y as f64);
    let half = |h: usize| {
        let z = _mm256_cvtps_pd(_mm_loadu_ps(zs.add(4 * h)));
        let u = _mm256_add_pd(
            _mm256_set1_pd((x0 + 4 * h) as f64),
            _mm256_setr_pd(0.0, 1.0, 2.0, 3.0),
        );
        let ray = |r: usize| {
            _mm256_add_pd(
                _mm256_add_pd(_mm256_mul_pd(m(3 * r), u), _mm256_mul_pd(m(3 * r + 1), v)),
                m(3 * r + 2),
            )
        };
        let (a0, a1, a2) = (ray(0), ray(1), ray(2));
        let x2 = _mm256_add_pd(_mm256_mul_pd(a2, z), b(2));
        let seen = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_NLE_UQ>(x2, _mm256_set1_pd(1e-9)));
        let su = _mm256_div_pd(_mm256_add_pd(_mm256_mul_pd(a0, z), b(0)), x2);
        let sv = _mm256_div_pd(_mm256_add_pd(_mm256_mul_pd(a1, z), b(1)), x2);
        let fu = _mm256_round_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(su);
        let fv = _mm256_round_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(sv);
        (
            seen as u8,
            _mm256_cvtpd_ps(_mm256_sub_pd(su, fu)),
            _mm256_cvtpd_ps(_mm256_sub_pd(sv, fv)),
            _mm256_cvttpd_epi32(fu),
            _mm256_cvttpd_epi32(fv),
        )
    };
    let (lo, hi) = (half(0), half(1));
    let seen = lo.0 | hi.0 << 4;
    if seen == 0 {
        return None;
    }
    Some((
        seen,
        _mm256_set_m128(hi.1, lo.1),
        _mm256_set_m128(hi.2, lo.2),
        _mm256_set_m128i(hi.3, lo.3),
        _mm256_set_m128i(hi.4, lo.4),
    ))
}

/// The 8 x 8 transpose of eight 8-lane vectors (row r lane i -> row i lane r).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn transpose8(
    r: [std::arch::x86_64::__m256; 8],
) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ]
}

/// `variance_row` for `c` channels, with per-pixel accumulators sized for the network's channel counts.
#[inline(always)]
fn variance_row_any(c: usize, args: VarianceArgs, t: usize, dst: SharedMut, x_from: usize) {
    match c {
        8 => variance_row::<8>(8, args, t, dst, x_from),
        16 => variance_row::<16>(16, args, t, dst, x_from),
        32 => variance_row::<32>(32, args, t, dst, x_from),
        _ => variance_row::<MAX_COST_CHANNELS>(c, args, t, dst, x_from),
    }
}

/// `variance_row_any` compiled for AVX2: a pixel's 8 channels are one 256-bit vector. Rust never fuses a
/// multiply and an add on its own, so the results are the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn variance_row_any_avx2(c: usize, args: VarianceArgs, t: usize, dst: SharedMut) {
    variance_row_any(c, args, t, dst, 0)
}

/// Feature channels the variance cost takes (`DepthConfig::validate` holds the architecture to it).
pub const MAX_COST_CHANNELS: usize = 64;

type VarianceArgs<'a> = (
    &'a [f32],
    &'a [&'a [f32]],
    &'a [f32],
    &'a [ViewWarp],
    (usize, usize),
);

/// Row `t / d` of plane `t % d` of the variance cost (d planes), `c` <= N channels, from column `x_from` on.
#[inline(always)]
fn variance_row<const N: usize>(
    c: usize,
    (fr, fs_hwc, hyp, warps, (h, w)): VarianceArgs,
    t: usize,
    dst: SharedMut,
    x_from: usize,
) {
    let hw = h * w;
    let n = (warps.len() + 1) as f32;
    // Row-major over (row, plane): a row's planes one after the other, while its source taps are in cache.
    let d = hyp.len() / hw;
    let (y, plane) = (t / d, t % d);
    for x in x_from..w {
        let p = y * w + x;
        let z = hyp[plane * hw + p] as f64;
        let (mut sum, mut sq) = ([0f32; N], [0f32; N]);
        for ch in 0..c {
            let f0 = fr[ch * hw + p];
            sum[ch] = f0;
            sq[ch] = f0 * f0;
        }
        for (k, wp) in warps.iter().enumerate() {
            let a = wp.ray(x as f64, y as f64);
            let Some((u, v)) = wp.project(&a, z) else {
                continue;
            };
            // Interpolated values (zero padding outside): per channel the taps in order, as
            // `sampling::sample` adds them.
            let mut f = [0f32; N];
            for (idx, wt) in bilinear_taps(u, v, h, w) {
                let tap = &fs_hwc[k][idx * c..(idx + 1) * c];
                for ch in 0..c {
                    f[ch] += tap[ch] * wt;
                }
            }
            for ch in 0..c {
                sum[ch] += f[ch];
                sq[ch] += f[ch] * f[ch];
            }
        }
        for ch in 0..c {
            let mean = sum[ch] / n;
            // SAFETY: task (plane, y) alone writes row y of every channel of this plane.
            unsafe {
                *dst.get().add((plane * c + ch) * hw + p) = (sq[ch] / n - mean * mean).max(0.0);
            }
        }
    }
}

/// Source features channels-last (H, W, C), one buffer per source, for the plane chunks of inference: made once
/// per stage from a tensor, or shared with the per-view maps a run keeps (no copy).
pub struct SourceFeatures {
    hwc: Vec<Arc<Vec<f32>>>,
}

impl SourceFeatures {
    /// From source features (S, C, H, W).
    pub fn new(sources: &Tensor) -> candle_core::Result<Self> {
        let (s, c, h, w) = sources.dims4()?;
        let hw = h * w;
        let hwc = super::with_host_values(sources, |fs| {
            fs.chunks(c * hw)
                .take(s)
                .map(|f| Arc::new(channels_last(f, 1, c, hw)))
                .collect()
        })?;
        Ok(SourceFeatures { hwc })
    }

    /// From each source's channels-last features (H, W, C).
    pub fn from_views(views: Vec<Arc<Vec<f32>>>) -> Self {
        SourceFeatures { hwc: views }
    }

    /// Each source's features (H, W, C), row-major.
    pub fn channels_last(&self) -> Vec<&[f32]> {
        self.hwc.iter().map(|f| &f[..]).collect()
    }
}

/// `variance_cost` for inference (no gradient): the sources already channels-last.
pub fn variance_cost_inference(
    reference: &Tensor,
    sources: &SourceFeatures,
    hypotheses: &Tensor,
    warps: &[ViewWarp],
) -> candle_core::Result<Tensor> {
    let dev = reference.device().clone();
    let (c, h, w) = reference.dims3()?;
    let (d, h2, w2) = hypotheses.dims3()?;
    if (h2, w2) != (h, w)
        || sources.hwc.len() != warps.len()
        || sources.hwc.iter().any(|f| f.len() != h * w * c)
    {
        candle_core::bail!(
            "variance cost: reference {:?}, hypotheses {:?} and {} sources disagree",
            reference.dims(),
            hypotheses.dims(),
            warps.len()
        );
    }
    let out = super::with_host_values(reference, |fr| {
        super::with_host_values(hypotheses, |hyp| {
            variance_host_views(fr, &sources.channels_last(), hyp, warps, (c, h, w, d))
        })
    })??;
    Tensor::from_vec(out, (d, c, h, w), &dev)
}

/// Variance cost of `reference` (C, H, W) and `sources` (S, C, H, W) over `hypotheses` (D, H, W) -> (D, C, H, W).
/// Runs on the CPU (inputs on another device are copied there and the result copied back).
pub fn variance_cost(
    reference: &Tensor,
    sources: &Tensor,
    hypotheses: &Tensor,
    warps: &[ViewWarp],
) -> candle_core::Result<Tensor> {
    let dev = reference.device().clone();
    let cpu = candle_core::Device::Cpu;
    let r = reference.to_device(&cpu)?.contiguous()?;
    let s = sources.to_device(&cpu)?.contiguous()?;
    let h = hypotheses.to_device(&cpu)?.detach().contiguous()?;
    r.apply_op3(
        &s,
        &h,
        VarianceCost {
            warps: warps.to_vec(),
        },
    )?
    .to_device(&dev)
}

/// Bilinear sampling of features (C, H, W) at points (K, 2) given as (u, v) pixel coordinates -> (C, K), with
/// gradients for the features and for the coordinates. The differentiable building block of the Gauss-Newton
/// step used in training.
pub struct SampleAt;

impl CustomOp2 for SampleAt {
    fn name(&self) -> &'static str {
        "msder-sample-at"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (c, h, w) = l1.shape().dims3()?;
        let (k, two) = l2.shape().dims2()?;
        if two != 2 {
            candle_core::bail!("sample-at: coordinates must be (K, 2)");
        }
        let f = slice_of(s1, l1, "features")?;
        let q = slice_of(s2, l2, "coordinates")?;
        let hw = h * w;
        let mut out = vec![0f32; c * k];
        out.par_chunks_mut(k).enumerate().for_each(|(ch, o)| {
            let plane = &f[ch * hw..(ch + 1) * hw];
            for (i, oi) in o.iter_mut().enumerate() {
                let (u, v) = (q[2 * i] as f64, q[2 * i + 1] as f64);
                *oi = if u.is_finite() && v.is_finite() {
                    sample(plane, &bilinear_taps(u, v, h, w))
                } else {
                    0.0
                };
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((c, k))))
    }

    fn bwd(
        &self,
        feat: &Tensor,
        coords: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (c, h, w) = feat.dims3()?;
        let k = coords.dim(0)?;
        let f = feat.flatten_all()?.to_vec1::<f32>()?;
        let q = coords.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let hw = h * w;
        let per_channel: Vec<(Vec<f32>, Vec<f32>)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let plane = &f[ch * hw..(ch + 1) * hw];
                let mut gf = vec![0f32; hw];
                let mut gq = vec![0f32; 2 * k];
                for i in 0..k {
                    let gv = g[ch * k + i];
                    let (u, v) = (q[2 * i] as f64, q[2 * i + 1] as f64);
                    if gv == 0.0 || !u.is_finite() || !v.is_finite() {
                        continue;
                    }
                    for (idx, wt) in bilinear_taps(u, v, h, w) {
                        gf[idx] += gv * wt;
                    }
                    let (du, dv) = sample_grad(plane, u, v, h, w);
                    gq[2 * i] += gv * du;
                    gq[2 * i + 1] += gv * dv;
                }
                (gf, gq)
            })
            .collect();
        let mut gfeat = Vec::with_capacity(c * hw);
        let mut gcoord = vec![0f32; 2 * k];
        for (gf, gq) in per_channel {
            gfeat.extend(gf);
            for (a, b) in gcoord.iter_mut().zip(gq) {
                *a += b;
            }
        }
        let dev = feat.device();
        Ok((
            Some(Tensor::from_vec(gfeat, (c, h, w), dev)?),
            Some(Tensor::from_vec(gcoord, (k, 2), dev)?),
        ))
    }
}

/// Differentiable bilinear sampling of `features` (C, H, W) at `coords` (K, 2) -> (C, K).
pub fn sample_at(features: &Tensor, coords: &Tensor) -> candle_core::Result<Tensor> {
    features
        .contiguous()?
        .apply_op2(&coords.contiguous()?, SampleAt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use candle_core::{Device, Var};
    use nalgebra::{Matrix3, Vector3};
    use rand::{Rng, SeedableRng};

    fn cams() -> Vec<Camera> {
        let k = Matrix3::new(6.0, 0.0, 3.2, 0.0, 6.5, 2.7, 0.0, 0.0, 1.0);
        let mk = |rx: f64, ry: f64, t: Vector3<f64>| {
            let r = nalgebra::Rotation3::from_euler_angles(rx, ry, 0.02).into_inner();
            Camera::new(k, r, t, 7, 6)
        };
        vec![
            mk(0.0, 0.0, Vector3::zeros()),
            mk(0.05, -0.08, Vector3::new(0.4, 0.05, 0.1)),
            mk(-0.03, 0.1, Vector3::new(-0.5, 0.1, -0.05)),
        ]
    }

    /// The warps from the first camera to each of the others.
    fn warps_from_first(cams: &[Camera]) -> Vec<ViewWarp> {
        cams[1..]
            .iter()
            .map(|c| ViewWarp::new(&cams[0], c))
            .collect()
    }

    /// Slow reference: plain loops in f64 with an explicit bilinear sample, zero outside.
    #[allow(clippy::too_many_arguments)]
    fn reference_cost(
        fr: &[f32],
        fs: &[f32],
        hyp: &[f32],
        c: usize,
        h: usize,
        w: usize,
        d: usize,
        cams: &[Camera],
    ) -> Vec<f64> {
        let s = cams.len() - 1;
        let at = |k: usize, ch: usize, x: i64, y: i64| -> f64 {
            if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                0.0
            } else {
                fs[((k * c + ch) * h + y as usize) * w + x as usize] as f64
            }
        };
        let mut out = vec![0.0; d * c * h * w];
        for plane in 0..d {
            for y in 0..h {
                for x in 0..w {
                    let z = hyp[(plane * h + y) * w + x] as f64;
                    let world = cams[0].back_project(x as f64, y as f64, z);
                    for ch in 0..c {
                        let mut vals = vec![fr[(ch * h + y) * w + x] as f64];
                        for k in 0..s {
                            let v = match cams[k + 1].project(&world) {
                                Some((u, v, _)) => {
                                    let (x0, y0) = (u.floor(), v.floor());
                                    let (fx, fy) = (u - x0, v - y0);
                                    let (x0, y0) = (x0 as i64, y0 as i64);
                                    at(k, ch, x0, y0) * (1.0 - fx) * (1.0 - fy)
                                        + at(k, ch, x0 + 1, y0) * fx * (1.0 - fy)
                                        + at(k, ch, x0, y0 + 1) * (1.0 - fx) * fy
                                        + at(k, ch, x0 + 1, y0 + 1) * fx * fy
                                }
                                None => 0.0,
                            };
                            vals.push(v);
                        }
                        let n = vals.len() as f64;
                        let mean = vals.iter().sum::<f64>() / n;
                        out[((plane * c + ch) * h + y) * w + x] =
                            vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
                    }
                }
            }
        }
        out
    }

    fn random_inputs(seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>, (usize, usize, usize, usize)) {
        let (c, h, w, d) = (3, 6, 7, 4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let fr = (0..c * h * w)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let fs = (0..2 * c * h * w)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let hyp = (0..d * h * w).map(|_| rng.random_range(2.0..6.0)).collect();
        (fr, fs, hyp, (c, h, w, d))
    }

    #[test]
    fn forward_matches_slow_reference() {
        let cams = cams();
        let warps = warps_from_first(&cams);
        let (fr, fs, hyp, (c, h, w, d)) = random_inputs(1);
        let dev = Device::Cpu;
        let tr = Tensor::from_vec(fr.clone(), (c, h, w), &dev).unwrap();
        let ts = Tensor::from_vec(fs.clone(), (2, c, h, w), &dev).unwrap();
        let th = Tensor::from_vec(hyp.clone(), (d, h, w), &dev).unwrap();
        let got = variance_cost(&tr, &ts, &th, &warps)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let want = reference_cost(&fr, &fs, &hyp, c, h, w, d, &cams);
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "worst abs difference {worst}");
        assert!(want.iter().any(|&v| v > 0.1), "test data too tame");
    }

    /// The kernel `variance_host` replaced (one task per plane, sources transposed per call), kept as the
    /// bit-for-bit reference of the row-parallel one.
    fn variance_per_plane(
        fr: &[f32],
        fs: &[f32],
        hyp: &[f32],
        warps: &[ViewWarp],
        (c, h, w, d): (usize, usize, usize, usize),
    ) -> Vec<f32> {
        let s = warps.len();
        let hw = h * w;
        let n = (s + 1) as f32;
        let mut fs_hwc = vec![0f32; s * hw * c];
        for k in 0..s {
            for ch in 0..c {
                for p in 0..hw {
                    fs_hwc[(k * hw + p) * c + ch] = fs[(k * c + ch) * hw + p];
                }
            }
        }
        let mut out = vec![0f32; d * c * hw];
        for plane in 0..d {
            let (mut sum, mut sq) = (vec![0f32; c], vec![0f32; c]);
            for y in 0..h {
                for x in 0..w {
                    let p = y * w + x;
                    let z = hyp[plane * hw + p] as f64;
                    for ch in 0..c {
                        sum[ch] = fr[ch * hw + p];
                        sq[ch] = fr[ch * hw + p] * fr[ch * hw + p];
                    }
                    for (k, wp) in warps.iter().enumerate() {
                        let a = wp.ray(x as f64, y as f64);
                        let Some((u, v)) = wp.project(&a, z) else {
                            continue;
                        };
                        let taps = bilinear_taps(u, v, h, w);
                        for ch in 0..c {
                            let mut f = 0.0f32;
                            for &(idx, wt) in &taps {
                                f += fs_hwc[(k * hw + idx) * c + ch] * wt;
                            }
                            sum[ch] += f;
                            sq[ch] += f * f;
                        }
                    }
                    for ch in 0..c {
                        let mean = sum[ch] / n;
                        out[(plane * c + ch) * hw + p] = (sq[ch] / n - mean * mean).max(0.0);
                    }
                }
            }
        }
        out
    }

    #[test]
    fn row_parallel_kernel_is_bit_identical_to_the_per_plane_one() {
        // Odd sizes, 1..16 channels, and a third source behind the reference (sees nothing at any depth).
        let mut cams = cams();
        let back =
            nalgebra::Rotation3::from_euler_angles(0.0, std::f64::consts::PI, 0.0).into_inner();
        let k = cams[0].k;
        // 8 and 16 channels over several 8-pixel groups and a tail (the vector kernels).
        for (c, h, w, d) in [
            (3, 6, 7, 4),
            (16, 9, 13, 3),
            (1, 1, 5, 2),
            (8, 11, 1, 5),
            (8, 10, 37, 3),
            (16, 5, 24, 2),
            // Rows of several column segments, the last one partial, and a tail.
            (8, 3, 2 * VARIANCE_SEGMENT + 21, 2),
            (16, 2, VARIANCE_SEGMENT + 9, 3),
            // Stage 2's eight planes, and the most planes a segment task takes.
            (8, 3, VARIANCE_SEGMENT + 17, 8),
            (16, 2, 40, VARIANCE_SEGMENT_PLANES),
            // More planes than segments are made for: a task per row and plane.
            (8, 2, VARIANCE_SEGMENT + 3, VARIANCE_SEGMENT_PLANES + 1),
        ] {
            cams.truncate(3);
            let resized: Vec<Camera> = cams
                .iter()
                .map(|cam| Camera::new(k, cam.r, cam.t, w as u32, h as u32))
                .chain([Camera::new(
                    k,
                    back,
                    Vector3::new(0.0, 0.0, -1.0),
                    w as u32,
                    h as u32,
                )])
                .collect();
            let warps = warps_from_first(&resized);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64((c * h * w * d) as u64);
            let hw = h * w;
            let fr: Vec<f32> = (0..c * hw).map(|_| rng.random_range(-1.0..1.0)).collect();
            let fs: Vec<f32> = (0..warps.len() * c * hw)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let hyp: Vec<f32> = (0..d * hw).map(|_| rng.random_range(0.5..6.0)).collect();
            let want = variance_per_plane(&fr, &fs, &hyp, &warps, (c, h, w, d));
            let hwc = channels_last(&fs, warps.len(), c, hw);
            let got = variance_host(&fr, &hwc, &hyp, &warps, (c, h, w, d));
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{c}x{h}x{w}, {d} planes");
            // Every kernel this CPU has, not only the fastest.
            let sources: Vec<&[f32]> = hwc.chunks(hw * c).collect();
            for kernel in variance_kernels(c) {
                let got = variance_on(&fr, &sources, &hyp, &warps, (c, h, w, d), kernel);
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "{kernel:?}, {c}x{h}x{w}, {d} planes"
                );
            }
            // The test covers a view that sees nothing: the source behind the reference projects nowhere.
            assert!((0..d * hw).all(|i| warps[2]
                .project(
                    &warps[2].ray((i % w) as f64, ((i / w) % h) as f64),
                    hyp[i] as f64
                )
                .is_none()));
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let cams = cams();
        let warps = warps_from_first(&cams);
        let (fr, fs, hyp, (c, h, w, d)) = random_inputs(2);
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let g: Vec<f32> = (0..d * c * h * w)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let gt = Tensor::from_vec(g.clone(), (d, c, h, w), &dev).unwrap();
        let th = Tensor::from_vec(hyp.clone(), (d, h, w), &dev).unwrap();
        let vr = Var::from_vec(fr.clone(), (c, h, w), &dev).unwrap();
        let vs = Var::from_vec(fs.clone(), (2, c, h, w), &dev).unwrap();
        let loss = variance_cost(vr.as_tensor(), vs.as_tensor(), &th, &warps)
            .unwrap()
            .mul(&gt)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let gr = grads
            .get(vr.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let gs = grads
            .get(vs.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // The cost is quadratic in the features: central differences in f64 are exact up to rounding.
        let loss_at = |fr: &[f32], fs: &[f32]| -> f64 {
            reference_cost(fr, fs, &hyp, c, h, w, d, &cams)
                .iter()
                .zip(&g)
                .map(|(a, b)| a * *b as f64)
                .sum()
        };
        let eps = 1e-2f32;
        for i in (0..fr.len()).step_by(5) {
            let (mut a, mut b) = (fr.clone(), fr.clone());
            a[i] += eps;
            b[i] -= eps;
            let fd = (loss_at(&a, &fs) - loss_at(&b, &fs)) / (2.0 * eps as f64);
            assert!(
                (fd - gr[i] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
                "ref grad {i}: fd {fd} vs {}",
                gr[i]
            );
        }
        let mut nonzero = 0;
        for i in (0..fs.len()).step_by(3) {
            let (mut a, mut b) = (fs.clone(), fs.clone());
            a[i] += eps;
            b[i] -= eps;
            let fd = (loss_at(&fr, &a) - loss_at(&fr, &b)) / (2.0 * eps as f64);
            assert!(
                (fd - gs[i] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
                "src grad {i}: fd {fd} vs {}",
                gs[i]
            );
            nonzero += (fd.abs() > 1e-3) as usize;
        }
        assert!(
            nonzero > 10,
            "too few source features receive gradient: {nonzero}"
        );
    }

    #[test]
    fn sample_at_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (c, h, w) = (2, 5, 6);
        let f: Vec<f32> = (0..c * h * w)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let q: Vec<f32> = (0..8)
            .map(|i| {
                if i % 2 == 0 {
                    rng.random_range(-0.7..5.7)
                } else {
                    rng.random_range(-0.7..4.7)
                }
            })
            .collect();
        let vf = Var::from_vec(f.clone(), (c, h, w), &dev).unwrap();
        let vq = Var::from_vec(q.clone(), (4, 2), &dev).unwrap();
        let out = sample_at(vf.as_tensor(), vq.as_tensor()).unwrap();
        let wts = Tensor::from_vec(
            (0..c * 4).map(|i| i as f32 * 0.3 - 1.0).collect::<Vec<_>>(),
            (c, 4),
            &dev,
        )
        .unwrap();
        let grads = out
            .mul(&wts)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gq = grads
            .get(vq.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let loss = |q: &[f32]| -> f64 {
            let t = sample_at(
                &Tensor::from_vec(f.clone(), (c, h, w), &dev).unwrap(),
                &Tensor::from_vec(q.to_vec(), (4, 2), &dev).unwrap(),
            )
            .unwrap();
            t.mul(&wts)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        for i in 0..8 {
            let (mut a, mut b) = (q.clone(), q.clone());
            a[i] += 1e-3;
            b[i] -= 1e-3;
            let fd = (loss(&a) - loss(&b)) / 2e-3;
            assert!(
                (fd - gq[i] as f64).abs() < 2e-2 * (1.0 + fd.abs()),
                "coord {i}: fd {fd} vs {}",
                gq[i]
            );
        }
    }
}
