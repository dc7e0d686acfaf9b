//! Convolutions computed directly from the input rows with AVX-512, without im2col columns or a gemm.
//!
//! Why: the network's convolutions have few channels (8 to 48 in and out), so the im2col + gemm path spends a
//! large share of its time building columns, and the gemm crate runs its 8-lane (AVX2) microkernel even where the
//! CPU has 16-lane registers. Here a block of 8 output channels x 48 pixels of one row stays in 24 registers while
//! every tap (c, ky, kx) adds its shifted input row times the 8 weights.
//!
//! Each output is the gemm's arithmetic exactly: the gemm's microkernel starts an accumulator at +0 and adds one
//! fused multiply-add per column row in the order (c, ky, kx) (one k-block: the network's C x k x k is at most 512,
//! the gemm's smallest depth block), and im2col puts 0 where a tap leaves the image. This kernel makes the same
//! FMAs in the same order, with zeros (masked loads, a zero row) where the input is outside, so the outputs are the
//! gemm path's bit for bit (tested).

use super::conv::Epilogue;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Output channels per register block.
pub(super) const CHANNEL_BLOCK: usize = 8;
/// Pixel vectors (16 lanes each) per register block: 8 x 3 accumulators + 3 inputs fit the 32 zmm registers.
const PIXEL_VECTORS: usize = 3;
const LANES: usize = 16;

/// Whether the direct kernel can run a convolution with `o` outputs and `c x k x k` taps on this CPU.
pub(super) fn applies(o: usize, ckk: usize, stride: usize, k: usize) -> bool {
    (1..=4).contains(&stride)
        && (1..=MAX_K).contains(&k)
        && o.is_multiple_of(CHANNEL_BLOCK)
        && o > 0
        && ckk <= 512
        && avx512()
}

/// The largest kernel the column masks are sized for.
const MAX_K: usize = 8;

fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The weight (O, C, k, k) reordered to (C, k, k, O): a tap's output channels side by side.
pub(super) fn taps_major(wt: &[f32], o: usize, ckk: usize) -> Vec<f32> {
    let mut t = vec![0f32; o * ckk];
    for oc in 0..o {
        for r in 0..ckk {
            t[r * o + oc] = wt[oc * ckk + r];
        }
    }
    t
}

/// One image's geometry and data: input (C, H, W), taps-major weights, kernel k, stride, padding.
pub(super) struct DirectConv<'a> {
    pub x: &'a [f32],
    pub taps: &'a [f32],
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
    pub epilogue: Epilogue<'a>,
}

impl DirectConv<'_> {
    /// Writes output rows `r0..r1` of every output channel into `y`, the image's (O, Ho, Wo) output.
    ///
    /// # Safety
    /// `applies` must hold (AVX-512 F present), and `y` must point to O x Ho x Wo floats of which this call's
    /// rows are written by no one else meanwhile.
    pub(super) unsafe fn rows(&self, (r0, r1): (usize, usize), y: *mut f32) {
        #[cfg(target_arch = "x86_64")]
        self.rows_avx512((r0, r1), y);
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("the direct convolution needs x86-64 ({r0}..{r1}, {y:?})");
    }

    pub(super) fn out_size(&self) -> (usize, usize) {
        let out = |n: usize| (n + 2 * self.padding - self.k) / self.stride + 1;
        (out(self.h), out(self.w))
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn rows_avx512(&self, (r0, r1): (usize, usize), y: *mut f32) {
        let (k, s, p, w, h) = (self.k, self.stride, self.padding as isize, self.w, self.h);
        let (ho, wo) = self.out_size();
        let block = PIXEL_VECTORS * LANES;
        // Stride s reads input column s * ox + kx - p: the row is split into its s column phases (phase q holds
        // columns q, q + s, ...), and tap kx reads phase (kx - p) mod s from index ox + (kx - p) div s, so every
        // tap loads contiguous lanes. Stride 1 has one phase, the row itself.
        let phase_len = w.div_ceil(s);
        let phase_of = |kx: usize| {
            let e = kx as isize - p;
            (e.rem_euclid(s as isize) as usize, e.div_euclid(s as isize))
        };
        // Columns in phase q.
        let len_of = |q: usize| if q < w { (w - q).div_ceil(s) } else { 0 };
        let zero_row = vec![0f32; phase_len * s];
        let mut split = vec![0f32; if s > 1 { self.c * k * s * phase_len } else { 0 }];
        // Lanes whose phase index lies inside 0..len, for a vector whose first lane reads index `start`.
        let inside_mask = |start: isize, len: usize| -> __mmask16 {
            let lo = (-start).clamp(0, LANES as isize);
            let hi = (len as isize - start).clamp(0, LANES as isize);
            if hi <= lo {
                0
            } else {
                (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as __mmask16
            }
        };
        let mut rows: Vec<*const f32> = Vec::with_capacity(self.c * k * s);
        for oy in r0..r1 {
            // The phases of this output row's input rows, in (c, ky, phase) order; zeros above or below the image.
            rows.clear();
            for ci in 0..self.c {
                for ky in 0..k {
                    let iy = (oy * s + ky) as isize - p;
                    let inside = iy >= 0 && (iy as usize) < h;
                    let src = if inside {
                        let start = (ci * h + iy as usize) * w;
                        &self.x[start..start + w]
                    } else {
                        &zero_row[..w]
                    };
                    if s == 1 {
                        rows.push(src.as_ptr());
                        continue;
                    }
                    let at = (ci * k + ky) * s * phase_len;
                    let dst = &mut split[at..at + s * phase_len];
                    for q in 0..s {
                        let phase = &mut dst[q * phase_len..(q + 1) * phase_len];
                        for (d, v) in phase.iter_mut().zip(src.iter().skip(q).step_by(s)) {
                            *d = *v;
                        }
                        rows.push(phase.as_ptr());
                    }
                }
            }
            let mut ox0 = 0;
            while ox0 < wo {
                // Per tap column: its phase, its first index, and whether all its lanes are inside (plain loads).
                let mut masks = [[0 as __mmask16; PIXEL_VECTORS]; MAX_K];
                let mut starts = [0isize; MAX_K];
                let mut phases = [0usize; MAX_K];
                let mut interior = true;
                for kx in 0..k {
                    let (q, shift) = phase_of(kx);
                    let (start, len) = (ox0 as isize + shift, len_of(q));
                    phases[kx] = q;
                    starts[kx] = start;
                    interior &= start >= 0 && start as usize + block <= len;
                    for (v, m) in masks[kx].iter_mut().enumerate() {
                        *m = inside_mask(start + (v * LANES) as isize, len);
                    }
                }
                let stores: [__mmask16; PIXEL_VECTORS] = std::array::from_fn(|v| {
                    let left = wo.saturating_sub(ox0 + v * LANES).min(LANES);
                    ((1u32 << left) - 1) as __mmask16
                });
                for ob in (0..self.o).step_by(CHANNEL_BLOCK) {
                    let mut acc = [[_mm512_setzero_ps(); PIXEL_VECTORS]; CHANNEL_BLOCK];
                    for r in 0..self.c * k {
                        for kx in 0..k {
                            let base = rows[r * s + phases[kx]];
                            let xv: [__m512; PIXEL_VECTORS] = std::array::from_fn(|v| {
                                let at = starts[kx] + (v * LANES) as isize;
                                if interior {
                                    _mm512_loadu_ps(base.offset(at))
                                } else {
                                    // Masked-off lanes are not read (AVX-512 masked loads do not fault).
                                    _mm512_maskz_loadu_ps(masks[kx][v], base.wrapping_offset(at))
                                }
                            });
                            let wrow = self.taps.as_ptr().add((r * k + kx) * self.o + ob);
                            for (j, accj) in acc.iter_mut().enumerate() {
                                let wv = _mm512_set1_ps(*wrow.add(j));
                                for (a, x) in accj.iter_mut().zip(&xv) {
                                    *a = _mm512_fmadd_ps(*x, wv, *a);
                                }
                            }
                        }
                    }
                    let ep = self.epilogue;
                    for (j, accj) in acc.iter().enumerate() {
                        let oc = ob + j;
                        let at = (oc * ho + oy) * wo + ox0;
                        let bias = ep.bias.map(|b| _mm512_set1_ps(b[oc]));
                        for (v, a) in accj.iter().enumerate() {
                            if stores[v] == 0 {
                                break;
                            }
                            let mut val = *a;
                            if let Some(b) = bias {
                                val = _mm512_add_ps(val, b);
                            }
                            if let Some(skip) = ep.skip {
                                let sv = _mm512_maskz_loadu_ps(
                                    stores[v],
                                    skip.as_ptr().add(at + v * LANES),
                                );
                                val = _mm512_add_ps(val, sv);
                            }
                            if ep.relu {
                                val = _mm512_max_ps(val, _mm512_setzero_ps());
                            }
                            _mm512_mask_storeu_ps(y.add(at + v * LANES), stores[v], val);
                        }
                    }
                }
                ox0 += block;
            }
        }
    }
}
