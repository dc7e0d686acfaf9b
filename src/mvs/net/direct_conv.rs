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

/// Output channels per register block; with 2 or 3 pixel vectors of 16 lanes, 8 x 3 accumulators + 3 inputs fit
/// the 32 zmm registers.
pub(super) const CHANNEL_BLOCK: usize = 8;
const LANES: usize = 16;

/// Whether the direct kernel can run a convolution with `o` outputs and `c x k x k` taps on this CPU.
pub(super) fn applies(o: usize, ckk: usize, stride: usize, k: usize) -> bool {
    (1..=4).contains(&stride)
        && (1..=MAX_K).contains(&k)
        && o.is_multiple_of(CHANNEL_BLOCK)
        && o > 0
        && ckk <= 512
        // The AVX2 kernel only at stride 1 and up to 16 outputs, where it is faster than the gemm (`msder bench
        // conv`: 8 outputs 75-86 against 38-57 GFLOP/s); at stride 2 (53 against 73 GFLOP/s on 16 -> 16, with a
        // plain-loop column split) and at 32 outputs (90 against 95) the gemm is.
        && (avx512() || (avx2_fma() && stride == 1 && o <= 16))
}

/// The largest kernel the column masks are sized for.
const MAX_K: usize = 8;

/// Whether this CPU runs the direct kernels at all (AVX-512 F).
pub(super) fn available() -> bool {
    avx512()
}

/// Lanes whose index lies inside 0..len, for a 16-lane vector whose first lane reads index `start`.
#[cfg(target_arch = "x86_64")]
fn lane_mask(start: isize, len: usize) -> __mmask16 {
    let lo = (-start).clamp(0, LANES as isize);
    let hi = (len as isize - start).clamp(0, LANES as isize);
    if hi <= lo {
        0
    } else {
        (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as __mmask16
    }
}

/// AVX2 and FMA: the 8-lane kernel (`rows_avx2`), for CPUs without AVX-512.
fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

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
    /// 1, or the whole factor by which `x` (C, h / f, w / f) is nearest-upsampled to the (C, h, w) input
    /// (stride 1): each input row the kernel reads is made from its low-resolution row as it is needed.
    pub upsample: usize,
    /// Write the output channels-last (Ho, Wo, O) instead of (O, Ho, Wo); not with an added tensor.
    pub channels_last: bool,
}

impl DirectConv<'_> {
    /// Writes output rows `r0..r1` of every output channel into `y`, the image's (O, Ho, Wo) output.
    ///
    /// # Safety
    /// `applies` must hold (AVX-512 F, or AVX2 and FMA, present), and `y` must point to O x Ho x Wo floats of
    /// which this call's rows are written by no one else meanwhile.
    pub(super) unsafe fn rows(&self, (r0, r1): (usize, usize), y: *mut f32) {
        #[cfg(target_arch = "x86_64")]
        if !avx512() {
            return self.rows_avx2((r0, r1), y);
        }
        // Blocks of 2 or 3 vectors, whichever leaves fewer unused lanes in the row's last block (3 on a tie:
        // fewer loads per multiply-add).
        let wo = self.out_size().1;
        let unused = |pb: usize| wo.div_ceil(pb * LANES) * pb * LANES - wo;
        #[cfg(target_arch = "x86_64")]
        if unused(2) < unused(3) {
            self.rows_avx512::<2>((r0, r1), y);
        } else {
            self.rows_avx512::<3>((r0, r1), y);
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("the direct convolution needs x86-64 ({r0}..{r1}, {y:?})");
    }

    pub(super) fn out_size(&self) -> (usize, usize) {
        let out = |n: usize| (n + 2 * self.padding - self.k) / self.stride + 1;
        (out(self.h), out(self.w))
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn rows_avx512<const PIXEL_VECTORS: usize>(
        &self,
        (r0, r1): (usize, usize),
        y: *mut f32,
    ) {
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
        let f = self.upsample.max(1);
        debug_assert!(f == 1 || (s == 1 && h.is_multiple_of(f) && w.is_multiple_of(f)));
        debug_assert!(!self.channels_last || self.epilogue.skip.is_none());
        let (hl, wl) = (h / f, w / f);
        let mut expanded = vec![0f32; if f > 1 { self.c * k * w } else { 0 }];
        let mut rows: Vec<*const f32> = Vec::with_capacity(self.c * k * s);
        for oy in r0..r1 {
            // The phases of this output row's input rows, in (c, ky, phase) order; zeros above or below the image.
            rows.clear();
            for ci in 0..self.c {
                for ky in 0..k {
                    let iy = (oy * s + ky) as isize - p;
                    let inside = iy >= 0 && (iy as usize) < h;
                    let src = if !inside {
                        &zero_row[..w]
                    } else if f > 1 {
                        let start = (ci * hl + iy as usize / f) * wl;
                        let dst = &mut expanded[(ci * k + ky) * w..(ci * k + ky + 1) * w];
                        upsample_row_avx512(&self.x[start..start + wl], f, dst);
                        dst
                    } else {
                        let start = (ci * h + iy as usize) * w;
                        &self.x[start..start + w]
                    };
                    if s == 1 {
                        rows.push(src.as_ptr());
                        continue;
                    }
                    let at = (ci * k + ky) * s * phase_len;
                    let dst = &mut split[at..at + s * phase_len];
                    if s == 2 {
                        let (even, odd) = dst.split_at_mut(phase_len);
                        deinterleave_avx512(src, even, odd);
                        rows.push(even.as_ptr());
                        rows.push(odd.as_ptr());
                        continue;
                    }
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
                        *m = lane_mask(start + (v * LANES) as isize, len);
                    }
                }
                let stores: [__mmask16; PIXEL_VECTORS] = std::array::from_fn(|v| {
                    let left = wo.saturating_sub(ox0 + v * LANES).min(LANES);
                    ((1u32 << left) - 1) as __mmask16
                });
                for ob in (0..self.o).step_by(CHANNEL_BLOCK) {
                    // The tap loop twice, with plain and with masked loads, so that neither tests per load.
                    let args = (rows.as_ptr(), s, self.c * k, k);
                    let taps = self.taps.as_ptr().add(ob);
                    let acc = if interior {
                        block_sums::<PIXEL_VECTORS, false>(
                            args,
                            (&phases, &starts, &masks),
                            taps,
                            self.o,
                        )
                    } else {
                        block_sums::<PIXEL_VECTORS, true>(
                            args,
                            (&phases, &starts, &masks),
                            taps,
                            self.o,
                        )
                    };
                    let ep = self.epilogue;
                    if self.channels_last {
                        // Per pixel its 8 channels of this block, one 8-lane store, through 8 x 8 transposes.
                        for v in 0..PIXEL_VECTORS {
                            if stores[v] == 0 {
                                break;
                            }
                            let vals: [__m512; CHANNEL_BLOCK] = std::array::from_fn(|j| {
                                let mut val = acc[j][v];
                                if let Some(b) = ep.bias {
                                    val = _mm512_add_ps(val, _mm512_set1_ps(b[ob + j]));
                                }
                                if ep.relu {
                                    val = _mm512_max_ps(val, _mm512_setzero_ps());
                                }
                                val
                            });
                            for half in 0..2 {
                                let part: [__m256; 8] = std::array::from_fn(|j| {
                                    if half == 0 {
                                        _mm512_castps512_ps256(vals[j])
                                    } else {
                                        _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(
                                            _mm512_castps_pd(vals[j]),
                                        ))
                                    }
                                });
                                let pixels = crate::mvs::net::warp::transpose8(part);
                                for (i, px) in pixels.iter().enumerate() {
                                    let ox = ox0 + v * LANES + half * 8 + i;
                                    if ox < wo {
                                        _mm256_storeu_ps(y.add((oy * wo + ox) * self.o + ob), *px);
                                    }
                                }
                            }
                        }
                        continue;
                    }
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

/// The accumulators of one block (8 output channels x `PB` pixel vectors): every tap (row r of `rows`' (c, ky)
/// rows, kx) adds its input lanes times its 8 weights (`taps`: the block's first channel of the taps-major weights,
/// `o` apart per tap). A function of its own so that the accumulators stay in registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::type_complexity)]
unsafe fn block_sums<const PB: usize, const MASKED: bool>(
    (rows, s, ck, k): (*const *const f32, usize, usize, usize),
    (phases, starts, masks): (&[usize; MAX_K], &[isize; MAX_K], &[[__mmask16; PB]; MAX_K]),
    taps: *const f32,
    o: usize,
) -> [[__m512; PB]; CHANNEL_BLOCK] {
    let mut acc = [[_mm512_setzero_ps(); PB]; CHANNEL_BLOCK];
    for r in 0..ck {
        let row_phases = rows.add(r * s);
        for kx in 0..k {
            let base = *row_phases.add(phases[kx]);
            let start = starts[kx];
            let mut xv = [_mm512_setzero_ps(); PB];
            for (v, x) in xv.iter_mut().enumerate() {
                let at = start + (v * LANES) as isize;
                *x = if MASKED {
                    // Masked-off lanes are not read (AVX-512 masked loads do not fault).
                    _mm512_maskz_loadu_ps(masks[kx][v], base.wrapping_offset(at))
                } else {
                    _mm512_loadu_ps(base.offset(at))
                };
            }
            let wrow = taps.add((r * k + kx) * o);
            for (j, accj) in acc.iter_mut().enumerate() {
                let wv = _mm512_set1_ps(*wrow.add(j));
                for (a, x) in accj.iter_mut().zip(&xv) {
                    *a = _mm512_fmadd_ps(*x, wv, *a);
                }
            }
        }
    }
    acc
}

/// `dst[i] = low[i / f]`: one row of a nearest upsampling by `f` (16 outputs per store for f = 4).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn upsample_row_avx512(low: &[f32], f: usize, dst: &mut [f32]) {
    let mut i = 0;
    if f == 4 {
        let spread = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
        while i + 4 <= low.len() {
            let four = _mm512_castps128_ps512(_mm_loadu_ps(low.as_ptr().add(i)));
            _mm512_storeu_ps(
                dst.as_mut_ptr().add(4 * i),
                _mm512_permutexvar_ps(spread, four),
            );
            i += 4;
        }
    }
    for (j, v) in low.iter().enumerate().skip(i) {
        dst[j * f..(j + 1) * f].fill(*v);
    }
}

/// Splits `src` into its even and odd columns (`even[i] = src[2i]`, `odd[i] = src[2i + 1]`), 32 at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn deinterleave_avx512(src: &[f32], even: &mut [f32], odd: &mut [f32]) {
    let pick_even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let pick_odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let mut i = 0;
    while i + 2 * LANES <= src.len() {
        let lo = _mm512_loadu_ps(src.as_ptr().add(i));
        let hi = _mm512_loadu_ps(src.as_ptr().add(i + LANES));
        _mm512_storeu_ps(
            even.as_mut_ptr().add(i / 2),
            _mm512_permutex2var_ps(lo, pick_even, hi),
        );
        _mm512_storeu_ps(
            odd.as_mut_ptr().add(i / 2),
            _mm512_permutex2var_ps(lo, pick_odd, hi),
        );
        i += 2 * LANES;
    }
    for (j, v) in src.iter().enumerate().skip(i) {
        if j % 2 == 0 {
            even[j / 2] = *v;
        } else {
            odd[j / 2] = *v;
        }
    }
}

/// Lanes of the AVX2 kernel's vectors.
const LANES_AVX2: usize = 8;

/// `lane_mask` for the AVX2 kernel: lanes whose index lies inside 0..len as all-ones, for an 8-lane vector whose
/// first lane reads index `start`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn lane_mask_avx2(start: isize, len: usize) -> __m256i {
    let at = _mm256_add_epi32(
        _mm256_set1_epi32(start.clamp(-16, len as isize + 16) as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    );
    _mm256_and_si256(
        _mm256_cmpgt_epi32(at, _mm256_set1_epi32(-1)),
        _mm256_cmpgt_epi32(_mm256_set1_epi32(len as i32), at),
    )
}

impl DirectConv<'_> {
    /// `rows` on a CPU with AVX2 and FMA but not AVX-512, at stride 1 (`applies`): blocks of 4 output channels x
    /// 24 pixels, masked loads as `_mm256_maskload_ps` (masked-off lanes read nothing and give 0), the same FMAs
    /// in the same (c, ky, kx) order, so the gemm path's bits (tested). The upsampled rows are made by a plain
    /// loop.
    ///
    /// # Safety
    /// AVX2 and FMA must be present, and `y` as for `rows`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(&self, (r0, r1): (usize, usize), y: *mut f32) {
        let (k, p, w, h) = (self.k, self.padding as isize, self.w, self.h);
        assert_eq!(
            self.stride, 1,
            "direct convolution: the AVX2 kernel is for stride 1"
        );
        let f = self.upsample.max(1);
        debug_assert!(f == 1 || (h.is_multiple_of(f) && w.is_multiple_of(f)));
        debug_assert!(!self.channels_last || self.epilogue.skip.is_none());
        let (hl, wl) = (h / f, w / f);
        // Upsampled rows by low-resolution row ly, every channel, in slot ly % k: an output row's k input rows
        // span at most k consecutive low-resolution rows, and a task's rows come in order, so each is expanded
        // once per task, not once per output row and kernel row (k f times as often: at 1600x1200 the FPN's
        // up_conv took 1.45x the time of detail1, the same 8 -> 8 conv without upsampling; 1.1x since). The
        // zero row and the expanded rows are in this thread's scratch buffers (fresh ones were zeroed for every
        // task, 60 KB at 640 pixels wide); only the zero row is cleared.
        let expanded_len = if f > 1 { self.c * k * w } else { 0 };
        super::conv::with_scratch(w, expanded_len, |zero_row, expanded| {
            zero_row.fill(0.0);
            let zero_row = &*zero_row;
            let mut slot_rows = vec![usize::MAX; k];
            let mut rows: Vec<*const f32> = Vec::with_capacity(self.c * k);
            for oy in r0..r1 {
                // This output row's input rows, in (c, ky) order; zeros above or below the image.
                rows.clear();
                for ci in 0..self.c {
                    for ky in 0..k {
                        let iy = (oy + ky) as isize - p;
                        let src = if iy < 0 || iy as usize >= h {
                            zero_row
                        } else if f > 1 {
                            let ly = iy as usize / f;
                            let slot = ly % k;
                            if slot_rows[slot] != ly {
                                for cj in 0..self.c {
                                    let start = (cj * hl + ly) * wl;
                                    let dst = &mut expanded[(slot * self.c + cj) * w..][..w];
                                    for (chunk, v) in
                                        dst.chunks_exact_mut(f).zip(&self.x[start..start + wl])
                                    {
                                        chunk.fill(*v);
                                    }
                                }
                                slot_rows[slot] = ly;
                            }
                            &expanded[(slot * self.c + ci) * w..][..w]
                        } else {
                            let start = (ci * h + iy as usize) * w;
                            &self.x[start..start + w]
                        };
                        rows.push(src.as_ptr());
                    }
                }
                self.row_blocks_avx2::<PLANAR_CHANNELS_AVX2, PLANAR_VECTORS_AVX2>(&rows, oy, y);
            }
        })
    }

    /// One output row of `rows_avx2` from its input rows (in (c, ky) order), in blocks of CB output channels x PB
    /// vectors of 8 pixels, then the epilogue. Channels-last output gathers the blocks of each group of 8 channels
    /// in a tile and writes it through one 8 x 8 transpose per pixel vector: blocks of 8 channels x 1 vector, as it
    /// had, load a weight per multiply-add (the FPN's last conv ran at 84 against 117 GFLOP/s for the same planar
    /// 8 -> 8 conv, 640x480).
    ///
    /// # Safety
    /// As for `rows_avx2`; `rows` output row `oy`'s input rows.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_blocks_avx2<const CB: usize, const PB: usize>(
        &self,
        rows: &[*const f32],
        oy: usize,
        y: *mut f32,
    ) {
        let (k, p, w) = (self.k, self.padding as isize, self.w);
        let (ho, wo) = self.out_size();
        let block = PB * LANES_AVX2;
        debug_assert!(!self.channels_last || CHANNEL_BLOCK.is_multiple_of(CB));
        // Channels-last: the finished blocks of the current group of 8 channels, [channel][pixel vector].
        let mut tile = [[_mm256_setzero_ps(); PB]; CHANNEL_BLOCK];
        for ox0 in (0..wo).step_by(block) {
            // Per tap column (stride 1): its first index, its masks, and whether all its lanes are inside.
            let mut masks = [[_mm256_setzero_si256(); PB]; MAX_K];
            let mut starts = [0isize; MAX_K];
            let mut interior = true;
            for kx in 0..k {
                let start = ox0 as isize + kx as isize - p;
                starts[kx] = start;
                interior &= start >= 0 && start as usize + block <= w;
                for (v, m) in masks[kx].iter_mut().enumerate() {
                    *m = lane_mask_avx2(start + (v * LANES_AVX2) as isize, w);
                }
            }
            let mut stores = [_mm256_setzero_si256(); PB];
            for (v, m) in stores.iter_mut().enumerate() {
                *m = lane_mask_avx2(0, wo.saturating_sub(ox0 + v * LANES_AVX2));
            }
            for ob in (0..self.o).step_by(CB) {
                let args = (rows.as_ptr(), self.c * k, k);
                let taps = self.taps.as_ptr().add(ob);
                let geometry = (&starts, &masks);
                let mut acc = if interior {
                    block_sums_avx2::<CB, PB, false>(args, geometry, taps, self.o)
                } else {
                    block_sums_avx2::<CB, PB, true>(args, geometry, taps, self.o)
                };
                let ep = self.epilogue;
                for (j, accj) in acc.iter_mut().enumerate() {
                    for (v, a) in accj.iter_mut().enumerate() {
                        if let Some(b) = ep.bias {
                            *a = _mm256_add_ps(*a, _mm256_set1_ps(b[ob + j]));
                        }
                        if let Some(skip) = ep.skip {
                            let at = ((ob + j) * ho + oy) * wo + ox0 + v * LANES_AVX2;
                            if ox0 + (v + 1) * LANES_AVX2 <= wo {
                                *a = _mm256_add_ps(*a, _mm256_loadu_ps(skip.as_ptr().add(at)));
                            } else if ox0 + v * LANES_AVX2 < wo {
                                *a = _mm256_add_ps(
                                    *a,
                                    _mm256_maskload_ps(skip.as_ptr().add(at), stores[v]),
                                );
                            }
                        }
                        if ep.relu {
                            *a = _mm256_max_ps(*a, _mm256_setzero_ps());
                        }
                    }
                }
                if self.channels_last {
                    let g = ob % CHANNEL_BLOCK;
                    tile[g..g + CB].copy_from_slice(&acc);
                    if g + CB < CHANNEL_BLOCK {
                        continue;
                    }
                    // Per pixel its group's 8 channels, one store, through an 8 x 8 transpose per vector.
                    let group = ob + CB - CHANNEL_BLOCK;
                    for v in 0..PB {
                        let ox = ox0 + v * LANES_AVX2;
                        if ox >= wo {
                            break;
                        }
                        let mut block = [_mm256_setzero_ps(); CHANNEL_BLOCK];
                        for (b, t) in block.iter_mut().zip(&tile) {
                            *b = t[v];
                        }
                        let pixels = crate::mvs::net::warp::transpose8(block);
                        for (i, px) in pixels.iter().enumerate() {
                            if ox + i < wo {
                                _mm256_storeu_ps(y.add((oy * wo + ox + i) * self.o + group), *px);
                            }
                        }
                    }
                    continue;
                }
                for (j, accj) in acc.iter().enumerate() {
                    for (v, a) in accj.iter().enumerate() {
                        let ox = ox0 + v * LANES_AVX2;
                        let at = y.add(((ob + j) * ho + oy) * wo + ox);
                        // A plain store where all 8 lanes are inside the row: a masked store (VMASKMOVPS) costs
                        // several times as much on AMD's cores (3 -> 8 channels, `msder bench conv`: 38 -> 52
                        // GFLOP/s).
                        if ox + LANES_AVX2 <= wo {
                            _mm256_storeu_ps(at, *a);
                        } else if ox < wo {
                            _mm256_maskstore_ps(at, stores[v], *a);
                        }
                    }
                }
            }
        }
    }
}

/// Output channels x pixel vectors per block of the AVX2 kernel's planar output: 4 x 3 accumulators, 3 inputs and
/// a broadcast weight fill the 16 ymm registers (8 x 1 would load a weight per multiply-add).
const PLANAR_CHANNELS_AVX2: usize = 4;
const PLANAR_VECTORS_AVX2: usize = 3;

/// `block_sums` for the AVX2 kernel: CB output channels x PB vectors of 8 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::type_complexity)]
unsafe fn block_sums_avx2<const CB: usize, const PB: usize, const MASKED: bool>(
    (rows, ck, k): (*const *const f32, usize, usize),
    (starts, masks): (&[isize; MAX_K], &[[__m256i; PB]; MAX_K]),
    taps: *const f32,
    o: usize,
) -> [[__m256; PB]; CB] {
    let mut acc = [[_mm256_setzero_ps(); PB]; CB];
    for r in 0..ck {
        let base = *rows.add(r);
        for kx in 0..k {
            let mut xv = [_mm256_setzero_ps(); PB];
            for (v, x) in xv.iter_mut().enumerate() {
                let at = starts[kx] + (v * LANES_AVX2) as isize;
                *x = if MASKED {
                    // Masked-off lanes are not read (AVX masked loads do not fault).
                    _mm256_maskload_ps(base.wrapping_offset(at), masks[kx][v])
                } else {
                    _mm256_loadu_ps(base.offset(at))
                };
            }
            let wrow = taps.add((r * k + kx) * o);
            for (j, accj) in acc.iter_mut().enumerate() {
                let wv = _mm256_set1_ps(*wrow.add(j));
                for (a, x) in accj.iter_mut().zip(&xv) {
                    *a = _mm256_fmadd_ps(*x, wv, *a);
                }
            }
        }
    }
    acc
}

/// Pixel vectors per block of the one-output kernel: 8 accumulators of 16 lanes.
const SINGLE_VECTORS: usize = 8;

impl DirectConv<'_> {
    /// Output rows `r0..r1` of a one-output, stride-1 convolution into `out` ((r1 - r0) x Wo), with the
    /// arithmetic of `TiledConv::single_output_rows` (per output, from 0, each tap inside the image adds `weight *
    /// input`, a rounded product then a rounded sum, in (c, ky, kx) order; taps outside add nothing), 128 pixels
    /// per block in registers instead of a pass over the output row per tap. `taps` is the weight (1, C, k, k)
    /// (taps-major is the same order for one output).
    ///
    /// # Safety
    /// AVX-512 F must be present (`available`); `o` 1, stride 1, no upsampling, planar output.
    pub(super) unsafe fn single_output_rows(&self, (r0, r1): (usize, usize), out: &mut [f32]) {
        debug_assert!(self.o == 1 && self.stride == 1 && self.upsample <= 1 && !self.channels_last);
        #[cfg(target_arch = "x86_64")]
        self.single_output_rows_avx512((r0, r1), out);
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!(
            "the direct convolution needs x86-64 ({r0}..{r1}, {})",
            out.len()
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn single_output_rows_avx512(&self, (r0, r1): (usize, usize), out: &mut [f32]) {
        let (k, p, w, h) = (self.k, self.padding as isize, self.w, self.h);
        let wo = self.out_size().1;
        let block = SINGLE_VECTORS * LANES;
        for (oy, dst) in (r0..r1).zip(out.chunks_exact_mut(wo)) {
            let mut ox0 = 0;
            while ox0 < wo {
                let mut acc = [_mm512_setzero_ps(); SINGLE_VECTORS];
                // Lanes of output columns that exist.
                let stores: [__mmask16; SINGLE_VECTORS] =
                    std::array::from_fn(|v| lane_mask((ox0 + v * LANES) as isize, wo));
                // A block whose every tap reads inside the row needs no lane masks: the same sums, in about a
                // third of the instructions.
                let interior = ox0 as isize >= p
                    && (ox0 + block + k - 1) as isize - p <= w as isize
                    && ox0 + block <= wo;
                for ci in 0..self.c {
                    for ky in 0..k {
                        let iy = oy as isize + ky as isize - p;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let row = self.x.as_ptr().add((ci * h + iy as usize) * w);
                        for kx in 0..k {
                            let wv = _mm512_set1_ps(self.taps[(ci * k + ky) * k + kx]);
                            let start = (ox0 + kx) as isize - p;
                            if interior {
                                // SAFETY: start >= 0 and start + block <= w (`interior`).
                                let base = row.add(start as usize);
                                for (v, a) in acc.iter_mut().enumerate() {
                                    let xv = _mm512_loadu_ps(base.add(v * LANES));
                                    *a = _mm512_add_ps(*a, _mm512_mul_ps(wv, xv));
                                }
                                continue;
                            }
                            for (v, a) in acc.iter_mut().enumerate() {
                                let at = start + (v * LANES) as isize;
                                // Output lanes whose input column is inside: the others add nothing.
                                let m = stores[v] & lane_mask(at, w);
                                let xv = _mm512_maskz_loadu_ps(m, row.wrapping_offset(at));
                                *a = _mm512_mask_add_ps(*a, m, *a, _mm512_mul_ps(wv, xv));
                            }
                        }
                    }
                }
                let ep = self.epilogue;
                for (v, a) in acc.iter().enumerate() {
                    if stores[v] == 0 {
                        break;
                    }
                    let at = ox0 + v * LANES;
                    let mut val = *a;
                    if let Some(b) = ep.bias {
                        val = _mm512_add_ps(val, _mm512_set1_ps(b[0]));
                    }
                    if let Some(skip) = ep.skip {
                        let sv = _mm512_maskz_loadu_ps(stores[v], skip.as_ptr().add(oy * wo + at));
                        val = _mm512_add_ps(val, sv);
                    }
                    if ep.relu {
                        val = _mm512_max_ps(val, _mm512_setzero_ps());
                    }
                    _mm512_mask_storeu_ps(dst.as_mut_ptr().add(at), stores[v], val);
                }
                ox0 += block;
            }
        }
    }
}

/// One output row of the upsampled convolution from its two column phases, added to the skip row `dst` in place:
/// `dst[2j] = max(even[j] + bias, 0) + dst[2j]`, `dst[2j + 1] = max(odd[j] + bias, 0) + dst[2j + 1]` (16 pairs at a
/// time with AVX-512; the same operations either way).
pub(super) fn interleave_relu_add(even: &[f32], odd: &[f32], bias: f32, dst: &mut [f32]) {
    let pairs = dst.len() / 2;
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: AVX-512 F is present.
        done = unsafe { interleave_relu_add_avx512(&even[..pairs], &odd[..pairs], bias, dst) };
    }
    for j in done..pairs {
        dst[2 * j] += (even[j] + bias).max(0.0);
        dst[2 * j + 1] += (odd[j] + bias).max(0.0);
    }
}

/// The whole 16-pair groups of `interleave_relu_add`; returns how many pairs it wrote.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn interleave_relu_add_avx512(
    even: &[f32],
    odd: &[f32],
    bias: f32,
    dst: &mut [f32],
) -> usize {
    let low = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let high = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let (b, zero) = (_mm512_set1_ps(bias), _mm512_setzero_ps());
    let mut j = 0;
    while j + LANES <= even.len() {
        let e = _mm512_max_ps(
            _mm512_add_ps(_mm512_loadu_ps(even.as_ptr().add(j)), b),
            zero,
        );
        let o = _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(odd.as_ptr().add(j)), b), zero);
        for (half, pick) in [(0, low), (LANES, high)] {
            let at = 2 * j + half;
            let v = _mm512_add_ps(
                _mm512_permutex2var_ps(e, pick, o),
                _mm512_loadu_ps(dst.as_ptr().add(at)),
            );
            _mm512_storeu_ps(dst.as_mut_ptr().add(at), v);
        }
        j += LANES;
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_interleave_is_the_scalar_one() {
        for pairs in [0, 1, 15, 16, 17, 40, 161] {
            let v = |n: usize, s: f32| {
                (0..n)
                    .map(|i| ((i as f32 + s) * 0.77).sin())
                    .collect::<Vec<_>>()
            };
            let (even, odd, skip) = (v(pairs + 1, 0.0), v(pairs + 1, 3.0), v(2 * pairs, 7.0));
            let mut fast = skip.clone();
            interleave_relu_add(&even, &odd, -0.1, &mut fast);
            let plain: Vec<f32> = (0..2 * pairs)
                .map(|i| {
                    let p = if i % 2 == 0 { even[i / 2] } else { odd[i / 2] };
                    (p - 0.1).max(0.0) + skip[i]
                })
                .collect();
            assert_eq!(fast, plain, "{pairs} pairs");
        }
    }
}
