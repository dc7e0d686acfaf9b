//! Homography warping of source features onto reference depth hypotheses, fused with the variance cost
//! (paper eq. 3) in one candle CustomOp: no per-view warped volume is ever stored. The bilinear sampling here
//! (zero outside the image, pixel-centre coordinates) is shared with the Gauss-Newton refinement.

use crate::camera::Camera;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Maps a reference pixel (u, v) at depth z to source pixel coordinates: `x = m [u v 1]^T z + b`,
/// `(u', v') = (x0 / x2, x1 / x2)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewWarp {
    pub m: [f64; 9],
    pub b: [f64; 3],
}

impl ViewWarp {
    /// The warp from `reference` pixels to `source` pixels (both cameras at the feature resolution).
    pub fn new(reference: &Camera, source: &Camera) -> Self {
        let rel_r = source.r * reference.r.transpose();
        let m = source.k * rel_r * reference.k.try_inverse().expect("intrinsics are invertible");
        let b = source.k * (source.t - rel_r * reference.t);
        ViewWarp { m: m.transpose().as_slice().try_into().expect("3x3"), b: [b.x, b.y, b.z] }
    }

    /// `a = m [u v 1]^T`, the per-pixel direction part of the warp.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> [f64; 3] {
        let m = &self.m;
        [m[0] * u + m[1] * v + m[2], m[3] * u + m[4] * v + m[5], m[6] * u + m[7] * v + m[8]]
    }

    /// Source pixel of reference pixel (u, v) at depth z, or None behind the source camera.
    #[inline]
    pub fn project(&self, a: &[f64; 3], z: f64) -> Option<(f64, f64)> {
        let x2 = a[2] * z + self.b[2];
        if x2 <= 1e-9 {
            return None;
        }
        Some(((a[0] * z + self.b[0]) / x2, (a[1] * z + self.b[1]) / x2))
    }

    /// Source pixel and its derivative with respect to z.
    #[inline]
    pub fn project_with_derivative(&self, a: &[f64; 3], z: f64) -> Option<((f64, f64), (f64, f64))> {
        let x = [a[0] * z + self.b[0], a[1] * z + self.b[1], a[2] * z + self.b[2]];
        if x[2] <= 1e-9 {
            return None;
        }
        let inv = 1.0 / x[2];
        let du = (a[0] * x[2] - x[0] * a[2]) * inv * inv;
        let dv = (a[1] * x[2] - x[1] * a[2]) * inv * inv;
        Some(((x[0] * inv, x[1] * inv), (du, dv)))
    }
}

/// The four bilinear taps of (u, v) in an h x w plane: (flat index, weight); taps outside the image get weight 0
/// (grid_sample's zero padding with pixel-centre coordinates).
#[inline]
pub fn bilinear_taps(u: f64, v: f64, h: usize, w: usize) -> [(usize, f32); 4] {
    let x0 = u.floor();
    let y0 = v.floor();
    let fx = (u - x0) as f32;
    let fy = (v - y0) as f32;
    let (x0, y0) = (x0 as i64, y0 as i64);
    let tap = |x: i64, y: i64, wt: f32| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            (y as usize * w + x as usize, wt)
        } else {
            (0, 0.0)
        }
    };
    [
        tap(x0, y0, (1.0 - fx) * (1.0 - fy)),
        tap(x0 + 1, y0, fx * (1.0 - fy)),
        tap(x0, y0 + 1, (1.0 - fx) * fy),
        tap(x0 + 1, y0 + 1, fx * fy),
    ]
}

/// Bilinear sample of one plane.
#[inline]
pub fn sample(plane: &[f32], taps: &[(usize, f32); 4]) -> f32 {
    taps.iter().map(|&(i, w)| plane[i] * w).sum()
}

/// Gradient of a bilinear sample with respect to (u, v), zero padding included.
#[inline]
pub fn sample_grad(plane: &[f32], u: f64, v: f64, h: usize, w: usize) -> (f32, f32) {
    let x0 = u.floor();
    let y0 = v.floor();
    let fx = (u - x0) as f32;
    let fy = (v - y0) as f32;
    let (x0, y0) = (x0 as i64, y0 as i64);
    let at = |x: i64, y: i64| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            plane[y as usize * w + x as usize]
        } else {
            0.0
        }
    };
    let (a, b, c, d) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
    ((1.0 - fy) * (b - a) + fy * (d - c), (1.0 - fx) * (c - a) + fx * (d - b))
}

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
    fn source_taps(&self, hyp: &[f32], dims: &Dims, plane: usize, y: usize, x: usize) -> Vec<Option<[(usize, f32); 4]>> {
        let z = hyp[(plane * dims.h + y) * dims.w + x] as f64;
        self.warps
            .iter()
            .map(|wp| {
                let a = wp.ray(x as f64, y as f64);
                wp.project(&a, z).map(|(u, v)| bilinear_taps(u, v, dims.h, dims.w))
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
        let (fr, fs, hyp) = (slice_of(s1, l1, "reference")?, slice_of(s2, l2, "sources")?, slice_of(s3, l3, "hypotheses")?);
        let Dims { c, h, w, s, d } = dims;
        let hw = h * w;
        let n = (s + 1) as f32;
        let mut out = vec![0f32; d * c * hw];
        out.par_chunks_mut(c * hw).enumerate().for_each(|(plane, o)| {
            let mut taps = vec![None; s];
            for y in 0..h {
                for x in 0..w {
                    let z = hyp[(plane * h + y) * w + x] as f64;
                    for (k, wp) in self.warps.iter().enumerate() {
                        let a = wp.ray(x as f64, y as f64);
                        taps[k] = wp.project(&a, z).map(|(u, v)| bilinear_taps(u, v, h, w));
                    }
                    let p = y * w + x;
                    for ch in 0..c {
                        let f0 = fr[ch * hw + p];
                        let (mut sum, mut sq) = (f0, f0 * f0);
                        for (k, t) in taps.iter().enumerate() {
                            if let Some(t) = t {
                                let f = sample(&fs[(k * c + ch) * hw..(k * c + ch + 1) * hw], t);
                                sum += f;
                                sq += f * f;
                            }
                        }
                        let mean = sum / n;
                        o[ch * hw + p] = (sq / n - mean * mean).max(0.0);
                    }
                }
            }
        });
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
                            vals[k] = t[k].as_ref().map_or(0.0, |t| sample(&fs[(k * c + ch) * hw..(k * c + ch + 1) * hw], t));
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
                grad_src[(k * c + ch) * hw..(k * c + ch + 1) * hw].copy_from_slice(&gs[k * hw..(k + 1) * hw]);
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

/// Variance cost of `reference` (C, H, W) and `sources` (S, C, H, W) over `hypotheses` (D, H, W) -> (D, C, H, W).
/// Runs on the CPU (inputs on another device are copied there and the result copied back).
pub fn variance_cost(reference: &Tensor, sources: &Tensor, hypotheses: &Tensor, warps: &[ViewWarp]) -> candle_core::Result<Tensor> {
    let dev = reference.device().clone();
    let cpu = candle_core::Device::Cpu;
    let r = reference.to_device(&cpu)?.contiguous()?;
    let s = sources.to_device(&cpu)?.contiguous()?;
    let h = hypotheses.to_device(&cpu)?.detach().contiguous()?;
    r.apply_op3(&s, &h, VarianceCost { warps: warps.to_vec() })?.to_device(&dev)
}

/// Bilinear sampling of features (C, H, W) at points (K, 2) given as (u, v) pixel coordinates -> (C, K), with
/// gradients for the features and for the coordinates. The differentiable building block of the Gauss-Newton
/// step used in training.
pub struct SampleAt;

impl CustomOp2 for SampleAt {
    fn name(&self) -> &'static str {
        "msder-sample-at"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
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
                *oi = if u.is_finite() && v.is_finite() { sample(plane, &bilinear_taps(u, v, h, w)) } else { 0.0 };
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((c, k))))
    }

    fn bwd(&self, feat: &Tensor, coords: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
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
        Ok((Some(Tensor::from_vec(gfeat, (c, h, w), dev)?), Some(Tensor::from_vec(gcoord, (k, 2), dev)?)))
    }
}

/// Differentiable bilinear sampling of `features` (C, H, W) at `coords` (K, 2) -> (C, K).
pub fn sample_at(features: &Tensor, coords: &Tensor) -> candle_core::Result<Tensor> {
    features.contiguous()?.apply_op2(&coords.contiguous()?, SampleAt)
}
