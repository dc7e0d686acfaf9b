//! Hand-crafted, parameter-free matching costs beside the learned ones: census transforms (Zabih & Woodfill) of
//! the full-resolution images, one per colour channel, compared by Hamming distance. Three uses in the forward
//! pass (`[depth]`):
//! - stage 1 (`census_weight`): at every plane, averaged over each stage-1 pixel's 4x4 block, added to the learned
//!   costs before the semi-global aggregation: a second, texture-driven opinion where the small network is
//!   confidently wrong;
//! - edge-aware upsampling (`edge_tolerance`) of the stage-1 depth into stage 2's plane centres;
//! - stage 2 (`census_weight_stage2`): over each pixel's 3x3 window at its own planes.

use super::aggregate::to_plane_major;
use super::upsample::{upsample4, upsample4_taps};
use crate::camera::ViewWarp;
use rayon::prelude::*;
use std::sync::Arc;

/// Half width of the census window (7x7: 48 comparison bits; 5x5 was 0.4 points worse on Middlebury bad-2px).
const RADIUS: i64 = 3;
const BITS: f32 = ((2 * RADIUS + 1) * (2 * RADIUS + 1) - 1) as f32;

/// Census bits of an h x w image plane: bit i is set when the i-th window neighbour is darker than the centre
/// (neighbours outside the image repeat the border).
pub fn census_transform(gray: &[f32], h: usize, w: usize) -> Vec<u64> {
    assert_eq!(gray.len(), h * w, "census: image size");
    let mut out = vec![0u64; h * w];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| census_row(gray, (h, w), y, row));
    out
}

/// Row y of `census_transform` into `row` (w codes). Interior pixels compare whole row segments against shifted
/// segments (no clamping, vectorisable), the RADIUS columns at each border clamp per tap.
fn census_row(gray: &[f32], (h, w): (usize, usize), y: usize, row: &mut [u64]) {
    let r = RADIUS as usize;
    #[cfg(target_arch = "x86_64")]
    if w >= 2 * r + 8 && std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; the row is w wide, and the image h x w.
        unsafe { census_row_avx2(gray, (h, w), y, row) };
        return;
    }
    row.iter_mut().for_each(|o| *o = 0);
    let centre = &gray[y * w..(y + 1) * w];
    let mut i = 0;
    for dy in -RADIUS..=RADIUS {
        let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
        let other = &gray[yy * w..(yy + 1) * w];
        for dx in -RADIUS..=RADIUS {
            if dx == 0 && dy == 0 {
                continue;
            }
            let bit = 1u64 << i;
            if w > 2 * r {
                // Interior: x + dx stays inside the row.
                let lo = r;
                let hi = w - r;
                let shifted = &other[(lo as i64 + dx) as usize..(hi as i64 + dx) as usize];
                for ((o, &c), &n) in row[lo..hi].iter_mut().zip(&centre[lo..hi]).zip(shifted) {
                    *o |= if n < c { bit } else { 0 };
                }
            }
            let border = (0..r.min(w)).chain(w.saturating_sub(r).max(r.min(w))..w);
            for x in border {
                let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                if other[xx] < centre[x] {
                    row[x] |= bit;
                }
            }
            i += 1;
        }
    }
}

/// `census_row` with AVX2, eight interior pixels at a time: each of the 48 comparisons of eight centres with
/// their shifted neighbours gives one byte of bits (VCMPPS, VMOVMSKPS: bit j for pixel j), each eight such bytes
/// an 8 x 8 bit matrix that a transpose turns into a byte per pixel, and a byte transpose of the six gives each
/// pixel its 48-bit code. The same comparisons (`<`, false for NaN), so the same bits; the border pixels and the
/// interior's last `% 8` go through `census_pixel`.
///
/// # Safety
/// The CPU must have AVX2; `gray` is h x w, `row` w long, and w >= 2 RADIUS + 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn census_row_avx2(gray: &[f32], (h, w): (usize, usize), y: usize, row: &mut [u64]) {
    use std::arch::x86_64::*;
    let r = RADIUS as usize;
    assert!(gray.len() == h * w && row.len() == w && w >= 2 * r + 8);
    // The 7 window rows (clamped at the image's top and bottom).
    let rows: Vec<&[f32]> = (-RADIUS..=RADIUS)
        .map(|dy| {
            let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
            &gray[yy * w..(yy + 1) * w]
        })
        .collect();
    let centre = rows[r];
    let end = r + (w - 2 * r) / 8 * 8;
    for x0 in (r..end).step_by(8) {
        // SAFETY (the loads): x0 - r >= 0 and x0 + r + 8 <= w, so every shifted load stays inside its row.
        let c = _mm256_loadu_ps(centre.as_ptr().add(x0));
        let mut groups = [0u64; 8];
        let mut i = 0;
        for (dyi, other) in rows.iter().enumerate() {
            for dxi in 0..2 * r + 1 {
                if dyi == r && dxi == r {
                    continue;
                }
                let n = _mm256_loadu_ps(other.as_ptr().add(x0 + dxi - r));
                let bits = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(n, c)) as u64;
                groups[i / 8] |= bits << (8 * (i % 8));
                i += 1;
            }
        }
        // Group g: byte k bit j = comparison 8 g + k of pixel j; transposed, byte j bit k.
        for g in groups.iter_mut().take(6) {
            *g = transpose_bits8(*g);
        }
        // Byte j of groups[g] is pixel j's bits 8 g .. 8 g + 8: a byte transpose (groups 6, 7 are zero).
        let v = |g: usize| _mm_cvtsi64_si128(groups[g] as i64);
        let (a0, a1) = (_mm_unpacklo_epi8(v(0), v(1)), _mm_unpacklo_epi8(v(2), v(3)));
        let (a2, a3) = (_mm_unpacklo_epi8(v(4), v(5)), _mm_setzero_si128());
        let (b0, b1) = (_mm_unpacklo_epi16(a0, a1), _mm_unpackhi_epi16(a0, a1));
        let (b2, b3) = (_mm_unpacklo_epi16(a2, a3), _mm_unpackhi_epi16(a2, a3));
        let out = row.as_mut_ptr().add(x0) as *mut __m128i;
        _mm_storeu_si128(out, _mm_unpacklo_epi32(b0, b2));
        _mm_storeu_si128(out.add(1), _mm_unpackhi_epi32(b0, b2));
        _mm_storeu_si128(out.add(2), _mm_unpacklo_epi32(b1, b3));
        _mm_storeu_si128(out.add(3), _mm_unpackhi_epi32(b1, b3));
    }
    for x in (0..r).chain(end..w) {
        row[x] = census_pixel(gray, (h, w), (x, y));
    }
}

/// The 8 x 8 bit matrix whose byte k bit j is a_kj, transposed: byte j bit k (three delta swaps).
#[inline]
fn transpose_bits8(mut x: u64) -> u64 {
    let t = (x ^ (x >> 7)) & 0x00AA_00AA_00AA_00AA;
    x ^= t ^ (t << 7);
    let t = (x ^ (x >> 14)) & 0x0000_CCCC_0000_CCCC;
    x ^= t ^ (t << 14);
    let t = (x ^ (x >> 28)) & 0x0000_0000_F0F0_F0F0;
    x ^ t ^ (t << 28)
}

/// The census code of pixel (x, y) alone, neighbours clamped at the borders (`census_row`'s bits).
fn census_pixel(gray: &[f32], (h, w): (usize, usize), (x, y): (usize, usize)) -> u64 {
    let c = gray[y * w + x];
    let mut bits = 0u64;
    let mut i = 0;
    for dy in -RADIUS..=RADIUS {
        let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
        for dx in -RADIUS..=RADIUS {
            if dx == 0 && dy == 0 {
                continue;
            }
            let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
            if gray[yy * w + xx] < c {
                bits |= 1 << i;
            }
            i += 1;
        }
    }
    bits
}

/// The channel planes of view `i` of a normalised (V, C, H, W) batch, host side.
pub fn view_channels(images: &[f32], i: usize, c: usize, n: usize) -> Vec<&[f32]> {
    (0..c)
        .map(|k| &images[(i * c + k) * n..(i * c + k + 1) * n])
        .collect()
}

/// Census codes of every view of a batch, one per colour channel (so that colour texture of even brightness
/// counts too): `codes[view][pixel * channels + channel]`.
pub struct CensusCodes {
    /// Shared, so that a run that infers several views can keep each view's codes for the next batches that use it.
    codes: Vec<Arc<Vec<u64>>>,
    channels: usize,
    size: (usize, usize),
}

/// One view's census codes from its `planes` (one per channel) of hh x ww pixels: pixel-major, the channels of a
/// pixel side by side (one cache line per lookup).
pub fn view_codes(planes: &[&[f32]], (hh, ww): (usize, usize)) -> Vec<u64> {
    let channels = planes.len();
    for p in planes {
        assert_eq!(p.len(), hh * ww, "census: image size");
    }
    let mut codes = vec![0u64; hh * ww * channels];
    // Each row's channel codes in a scratch row (in cache), then side by side: no whole-image plane per channel.
    codes
        .par_chunks_mut((ww * channels).max(1))
        .enumerate()
        .for_each_init(
            || vec![0u64; ww * channels],
            |scratch, (y, row)| {
                for (ch, plane) in planes.iter().enumerate() {
                    census_row(plane, (hh, ww), y, &mut scratch[ch * ww..(ch + 1) * ww]);
                }
                // One interleaving pass with contiguous stores (three passes of strided ones were slower).
                if channels == 3 {
                    let (c0, rest) = scratch.split_at(ww);
                    let (c1, c2) = rest.split_at(ww);
                    for (px, ((&a, &b), &c)) in
                        row.chunks_exact_mut(3).zip(c0.iter().zip(c1).zip(c2))
                    {
                        px.copy_from_slice(&[a, b, c]);
                    }
                } else {
                    for (x, px) in row.chunks_exact_mut(channels).enumerate() {
                        for (ch, code) in px.iter_mut().enumerate() {
                            *code = scratch[ch * ww + x];
                        }
                    }
                }
            },
        );
    codes
}

/// Differing bits between two pixels' three-channel codes: three POPCNTs, no loop.
#[inline(always)]
fn hamming3(a: &[u64; 3], b: &[u64; 3]) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones()
}

impl CensusCodes {
    /// From `views[i][channel]` planes of hh x ww pixels (reference first).
    pub fn new(views: &[Vec<&[f32]>], size: (usize, usize)) -> Self {
        let channels = views[0].len();
        let codes = views
            .iter()
            .map(|planes| {
                assert_eq!(planes.len(), channels, "census: channels per view");
                Arc::new(view_codes(planes, size))
            })
            .collect();
        CensusCodes {
            codes,
            channels,
            size,
        }
    }

    /// From codes `view_codes` made (reference first), each of `channels` per pixel of hh x ww.
    pub fn from_views(
        codes: Vec<Arc<Vec<u64>>>,
        channels: usize,
        (hh, ww): (usize, usize),
    ) -> Self {
        assert!(
            codes.iter().all(|c| c.len() == hh * ww * channels),
            "census: codes of another size"
        );
        CensusCodes {
            codes,
            channels,
            size: (hh, ww),
        }
    }

    /// The nearest source pixels (or NONE) of row v's columns u0..u0 + out.len() at depth z: `nearest_row_avx2`
    /// where `avx2` (a CPU with AVX2, fewer than 2^31 pixels), else `nearest_row` (the same pixels).
    #[inline]
    fn nearest_columns(
        &self,
        warp: &ViewWarp,
        (v, u0): (usize, usize),
        z: f64,
        out: &mut [u32],
        avx2: bool,
    ) {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: `avx2` is only set from `kernels`, which checked the CPU and the image size.
            unsafe { nearest_row_avx2(warp, (v, u0), z, self.size, out) };
            return;
        }
        let _ = avx2;
        nearest_row(warp, (v, u0), z, self.size, out);
    }

    /// Differing bits between reference pixel (u, v) and source `s` (0 = the first source) at the nearest pixel
    /// of its projection at depth z through `warp`; None where the source does not see it (the per-pixel
    /// references in the tests).
    #[cfg(test)]
    fn hamming(
        &self,
        s: usize,
        warp: &ViewWarp,
        a: &[f64; 3],
        (u, v): (usize, usize),
        z: f64,
    ) -> Option<u32> {
        let q = nearest_pixel(warp, a, z, self.size);
        (q != NONE).then(|| self.hamming_at(s, v * self.size.1 + u, q as usize))
    }

    /// Full-resolution depth from the stage-1 map (h x w, a quarter of the size) that keeps depth edges sharp:
    /// bilinear where the four stage-1 neighbours of a pixel agree within `tolerance`, and otherwise the
    /// neighbour depth whose census cost over the pixel's 3x3 window (all sources) is lowest, so that a pixel
    /// takes the surface it shows instead of a blend of foreground and background.
    pub fn edge_aware_upsample(
        &self,
        stage1: &[f32],
        (h, w): (usize, usize),
        warps: &[ViewWarp],
        tolerance: f32,
    ) -> Vec<f32> {
        let (hh, ww) = self.size;
        assert_eq!((hh, ww), (4 * h, 4 * w), "census: stage-1 size");
        let mut up = upsample4(stage1, h, w);
        let avx2 = self.kernels().contains(&Kernel::Avx2);
        // Pixels 2i, 2i + 1 of a row (and rows 2j, 2j + 1) blend the same two stage-1 neighbours, so each 2x2
        // group of pixels has one candidate set. Its four windows cover a 4x4 patch: the costs (integer sums)
        // of each patch pixel are computed once per distinct candidate and summed per window, the same sums as
        // nine lookups per pixel and candidate, at 16 lookups per group and candidate instead of 36.
        up.par_chunks_mut(2 * ww)
            .enumerate()
            .for_each(|(pair, rows)| {
                let y = 2 * pair;
                let (y0, y1, _) = upsample4_taps(y, h);
                let py = rows.len() / ww;
                for x in (0..ww).step_by(2) {
                    let (x0, x1, _) = upsample4_taps(x, w);
                    let cand = [
                        stage1[y0 * w + x0],
                        stage1[y0 * w + x1],
                        stage1[y1 * w + x0],
                        stage1[y1 * w + x1],
                    ];
                    let lo = cand.iter().copied().fold(f32::INFINITY, f32::min);
                    let hi = cand.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    if !(hi - lo > tolerance) {
                        continue;
                    }
                    let px = 2.min(ww - x);
                    // The patch's rows and columns: y - 1 ..= y + py, x - 1 ..= x + px, inside the image.
                    let (wy0, wy1) = (y.saturating_sub(1), (y + py + 1).min(hh));
                    let (wx0, wx1) = (x.saturating_sub(1), (x + px + 1).min(ww));
                    let pw = wx1 - wx0;
                    // Per candidate: each patch pixel's (sum of differing bits, sources that see it).
                    let mut costs = [[(0u64, 0u64); 16]; 4];
                    for (c, &z) in cand.iter().enumerate() {
                        if let Some(same) =
                            cand[..c].iter().position(|&e| e.to_bits() == z.to_bits())
                        {
                            costs[c] = costs[same];
                            continue;
                        }
                        for wy in wy0..wy1 {
                            for (s, warp) in warps.iter().enumerate() {
                                // The patch row's source pixels at once (at most 4: one AVX2 vector).
                                let mut q = [NONE; 4];
                                self.nearest_columns(warp, (wy, wx0), z as f64, &mut q[..pw], avx2);
                                for (i, &q) in q[..pw].iter().enumerate() {
                                    if q == NONE {
                                        continue;
                                    }
                                    let cell = &mut costs[c][(wy - wy0) * pw + i];
                                    cell.0 +=
                                        self.hamming_at(s, wy * ww + wx0 + i, q as usize) as u64;
                                    cell.1 += 1;
                                }
                            }
                        }
                    }
                    for dy in 0..py {
                        for dx in 0..px {
                            let (cx, cy) = (x + dx, y + dy);
                            let out = &mut rows[dy * ww + cx];
                            let mut best = (f64::INFINITY, *out);
                            for (c, &z) in cand.iter().enumerate() {
                                let (mut sum, mut n) = (0u64, 0u64);
                                for wy in cy.saturating_sub(1)..(cy + 2).min(hh) {
                                    for wx in cx.saturating_sub(1)..(cx + 2).min(ww) {
                                        let cell = costs[c][(wy - wy0) * pw + wx - wx0];
                                        sum += cell.0;
                                        n += cell.1;
                                    }
                                }
                                if n > 0 && (sum as f64 / n as f64) < best.0 {
                                    best = (sum as f64 / n as f64, z);
                                }
                            }
                            *out = best.1;
                        }
                    }
                }
            });
        up
    }

    /// Census cost (d, H, W) in [0, 1] of per-pixel hypotheses `hyps` (d, H, W): the mean share of differing
    /// bits over the pixel's 3x3 window and the sources; 0.5 where no source sees the pixel. Three projections
    /// per pixel, plane and source instead of nine (the window through the warp's local affine map). Row by
    /// row: per (source, plane) the projections of a whole row first (vectorisable), then its lookups, which
    /// walk the source along one line instead of jumping between planes (the AVX2 kernel: the same per segment of
    /// a row, in bands of rows, so that the sources' codes stay in cache from row to row).
    pub fn pixel_cost(&self, warps: &[ViewWarp], hyps: &[f32], d: usize) -> Vec<f32> {
        self.pixel_cost_with(warps, hyps, d, self.kernel())
    }

    /// `pixel_cost` on the given kernel (one of `kernels`).
    fn pixel_cost_with(
        &self,
        warps: &[ViewWarp],
        hyps: &[f32],
        d: usize,
        kernel: Kernel,
    ) -> Vec<f32> {
        assert!(
            self.kernels().contains(&kernel),
            "census: {kernel:?} is not available here"
        );
        let wide = kernel == Kernel::Avx512;
        let (hh, ww) = self.size;
        let n = hh * ww;
        assert_eq!(hyps.len(), d * n, "census: hypotheses");
        assert!(n < NONE as usize, "census: image too large");
        let bits = BITS * self.channels as f32;
        let mut per = vec![0f32; n * d];
        // The AVX2 kernel takes bands of rows, the others one row at a time.
        let band = if kernel == Kernel::Avx2 {
            WINDOW_BAND
        } else {
            1
        };
        per.par_chunks_mut(ww * d * band).enumerate().for_each_init(
            || WindowScratch::new(ww, d),
            |sc, (b, rows)| {
                let y0 = b * band;
                if kernel == Kernel::Avx2 {
                    // Segment by segment, the band's rows top to bottom, all sources and planes at each: the
                    // sources' codes a segment's window reads at row y are most of those it reads at row y + 1,
                    // and those of every source stay in the L2 cache (a whole row's, read source after source, did
                    // not at 1600 pixels with four sources).
                    for x0 in (0..ww).step_by(WINDOW_SEGMENT) {
                        let cols = x0..(x0 + WINDOW_SEGMENT).min(ww);
                        for (i, row) in rows.chunks_exact_mut(ww * d).enumerate() {
                            let y = y0 + i;
                            sc.sum[cols.start * d..cols.end * d].fill(0);
                            sc.cnt[cols.start * d..cols.end * d].fill(0);
                            for (s, warp) in warps.iter().enumerate() {
                                // The segment's rays, shared by the source's planes.
                                #[cfg(target_arch = "x86_64")]
                                // SAFETY: `kernels` offers Avx2 only on a CPU with AVX2.
                                unsafe {
                                    segment_rays_avx2(warp, y, cols.clone(), &mut sc.rays)
                                };
                                for k in 0..d {
                                    let zs = &hyps[k * n + y * ww..k * n + (y + 1) * ww];
                                    #[cfg(target_arch = "x86_64")]
                                    // SAFETY: `kernels` offers Avx2 only on a CPU with AVX2 and for images of
                                    // fewer than 2^31 pixels; the columns are inside the row.
                                    unsafe {
                                        self.window_sums_avx2(
                                            s,
                                            warp,
                                            y,
                                            zs,
                                            cols.clone(),
                                            sc,
                                            (d, k),
                                        )
                                    };
                                }
                            }
                            window_costs(
                                &mut row[cols.start * d..cols.end * d],
                                &sc.sum[cols.start * d..cols.end * d],
                                &sc.cnt[cols.start * d..cols.end * d],
                                bits,
                            );
                        }
                    }
                    return;
                }
                let y = y0;
                let row = rows;
                sc.sum.iter_mut().for_each(|v| *v = 0);
                sc.cnt.iter_mut().for_each(|v| *v = 0);
                // Rows y - 1 ..= y + 1 of the reference, channel-planar, for the wide lookups.
                let r0 = y.saturating_sub(1);
                if wide {
                    self.planar_rows(r0, (y + 2).min(hh) - r0, &mut sc.planar);
                }
                for (s, warp) in warps.iter().enumerate() {
                    for k in 0..d {
                        let zs = &hyps[k * n + y * ww..k * n + (y + 1) * ww];
                        if wide {
                            #[cfg(target_arch = "x86_64")]
                            // SAFETY: `wide` implies AVX-512 F and VPOPCNTDQ, three channels and a width that
                            // is a multiple of 8 (`kernels`); the tap indices are NONE or source pixels.
                            unsafe {
                                self.window_sums_avx512(s, warp, (y, r0), zs, sc, (d, k))
                            };
                            continue;
                        }
                        local_affine_row(warp, y, zs, &mut sc.affine);
                        for dy in -1i64..=1 {
                            let wy = y as i64 + dy;
                            if wy < 0 || wy >= hh as i64 {
                                continue;
                            }
                            for dx in -1i64..=1 {
                                window_tap_row(&sc.affine, (dx, dy), (hh, ww), &mut sc.idx);
                                let wy = wy as usize;
                                // Window pixels outside the reference are skipped (x + dx in 0..ww).
                                let lo = (-dx).max(0) as usize;
                                let hi = (ww as i64 - dx.max(0)).max(0) as usize;
                                for x in lo..hi.max(lo) {
                                    let q = sc.idx[x];
                                    if q == NONE {
                                        continue;
                                    }
                                    let wx = (x as i64 + dx) as usize;
                                    sc.sum[x * d + k] +=
                                        self.hamming_at(s, wy * ww + wx, q as usize);
                                    sc.cnt[x * d + k] += 1;
                                }
                            }
                        }
                    }
                }
                window_costs(row, &sc.sum, &sc.cnt, bits);
            },
        );
        to_plane_major(&per, d, n)
    }

    /// Asks the cache for source `s`'s codes at pixel `q` (a lookup PREFETCH_AHEAD pixels ahead): the row's
    /// source pixels are known before its lookups start, and the lookups are bound by memory latency.
    #[inline(always)]
    fn prefetch(&self, s: usize, q: Option<&u32>) {
        #[cfg(target_arch = "x86_64")]
        if let Some(&q) = q {
            if q != NONE {
                let p = self.codes[s + 1]
                    .as_ptr()
                    .wrapping_add(q as usize * self.channels);
                // SAFETY: a prefetch is a hint; it never faults, whatever the address.
                unsafe {
                    std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                        p as *const i8,
                    )
                };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (s, q);
    }

    /// One (source, plane) of row y of `pixel_cost`, eight pixels at a time: the local affine maps
    /// (`local_affine_row_avx512`) and per window tap the eight pixels' source pixels (`affine_taps_avx512`: the
    /// scalar arithmetic in the same order, so the same pixels), then the source's three channel codes gathered,
    /// XORed with the reference's (`sc.planar`: rows r0.., channel-planar), VPOPCNTQ, summed over the taps per
    /// pixel, and added to the pixel's entry at plane k. Integer sums: the same numbers as the scalar loop.
    ///
    /// # Safety
    /// The CPU must have AVX-512 F and VPOPCNTDQ; three channels, a width that is a multiple of 8, and
    /// `sc.planar` filled by `planar_rows(r0, ..)` with the rows y - 1 ..= y + 1 that exist.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512vpopcntdq")]
    unsafe fn window_sums_avx512(
        &self,
        s: usize,
        warp: &ViewWarp,
        (y, r0): (usize, usize),
        zs: &[f32],
        sc: &mut WindowScratch,
        (d, k): (usize, usize),
    ) {
        use std::arch::x86_64::*;
        let (hh, ww) = self.size;
        local_affine_row_avx512(warp, y, zs, &mut sc.affine);
        let none = _mm512_set1_epi64(NONE as i64);
        let one = _mm512_set1_epi64(1);
        let src = self.codes[s + 1].as_ptr() as *const i64;
        // Eight pixels at a time through all nine taps, the sums in registers: the taps of neighbouring pixels
        // read neighbouring source pixels, so their cache lines are still there.
        for j in (0..ww).step_by(8) {
            let valid_here = sc.affine.valid_lanes[j / 8];
            if valid_here == 0 {
                continue;
            }
            let (mut sum, mut cnt) = (_mm512_setzero_si512(), _mm512_setzero_si512());
            for dy in -1i64..=1 {
                let wy = y as i64 + dy;
                if wy < 0 || wy >= hh as i64 {
                    continue;
                }
                let row = wy as usize - r0;
                for dx in -1i64..=1 {
                    // Lanes x = j..j + 8 whose window pixel x + dx is inside the reference.
                    let mut valid = valid_here;
                    if dx < 0 && j == 0 {
                        valid &= 0xfe;
                    }
                    if dx > 0 && j + 8 == ww {
                        valid &= 0x7f;
                    }
                    if valid == 0 {
                        continue;
                    }
                    let q = _mm512_cvtepu32_epi64(affine_taps_avx512(
                        &sc.affine,
                        j,
                        valid,
                        (dx, dy),
                        (hh, ww),
                    ));
                    let seen = _mm512_cmpneq_epi64_mask(q, none);
                    if seen == 0 {
                        continue;
                    }
                    // Reference pixels x + dx of the lanes that are seen (inside 0..ww); the masked load
                    // reads no other lane, and the pointer is formed with wrapping arithmetic.
                    let bits = differing_bits8(src, q, seen, |c| {
                        let base = sc.planar.as_ptr().wrapping_add((row * 3 + c) * ww + j);
                        _mm512_maskz_loadu_epi64(
                            seen,
                            base.wrapping_offset(dx as isize) as *const i64,
                        )
                    });
                    sum = _mm512_mask_add_epi64(sum, seen, sum, bits);
                    cnt = _mm512_mask_add_epi64(cnt, seen, cnt, one);
                }
            }
            let (mut sums, mut cnts) = ([0u64; 8], [0u64; 8]);
            _mm512_storeu_si512(sums.as_mut_ptr() as *mut __m512i, sum);
            _mm512_storeu_si512(cnts.as_mut_ptr() as *mut __m512i, cnt);
            for i in 0..8 {
                sc.sum[(j + i) * d + k] += sums[i] as u32;
                sc.cnt[(j + i) * d + k] += cnts[i] as u32;
            }
        }
    }

    /// One (source, plane) of row y's columns `cols` of `pixel_cost`, four pixels at a time (AVX2): the local
    /// affine maps (`local_affine_from_rays_avx2`, from the segment's rays in `sc.rays`) and per window tap the
    /// four pixels' source pixels (`TapTerms4::tap`, from registers), then lane by lane the Hamming distance of
    /// the seen lanes (`hamming3`'s three POPCNTs in general-purpose registers, while the vector pipes are busy
    /// with the taps' arithmetic; unchecked reads, since `hamming_at`'s bounds checks made census stage 2 about
    /// 1.3x slower), summed over the taps per pixel, and added to the pixel's entry at plane k. The last
    /// `cols.len() % 4` pixels take the scalar taps. Integer sums: the same numbers as the scalar loop.
    ///
    /// # Safety
    /// The CPU must have AVX2; three channels, fewer than 2^31 pixels, and `cols` inside the row.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn window_sums_avx2(
        &self,
        s: usize,
        warp: &ViewWarp,
        y: usize,
        zs: &[f32],
        cols: std::ops::Range<usize>,
        sc: &mut WindowScratch,
        (d, k): (usize, usize),
    ) {
        use std::arch::x86_64::*;
        let (hh, ww) = self.size;
        debug_assert!(self.channels == 3 && cols.end <= ww);
        local_affine_from_rays_avx2(warp, y, zs, cols.clone(), &sc.rays, &mut sc.affine);
        let a = &sc.affine;
        let (reference, src) = (self.codes[0].as_ptr(), self.codes[s + 1].as_ptr());
        let full = cols.start + cols.len() / 4 * 4;
        for j in (cols.start..full).step_by(4) {
            let valid = &a.valid[j..j + 4];
            if !valid.iter().any(|&v| v) {
                continue;
            }
            let lane = |i: usize| if valid[i] { -1i32 } else { 0 };
            let ok = _mm_set_epi32(lane(3), lane(2), lane(1), lane(0));
            let terms = Affine4::load(a, j).terms();
            let (mut sums, mut cnts) = ([0u32; 4], [0u32; 4]);
            for dy in -1i64..=1 {
                let wy = y as i64 + dy;
                if wy < 0 || wy >= hh as i64 {
                    continue;
                }
                for dx in -1i64..=1 {
                    // Lanes x = j..j + 4 whose window pixel x + dx is inside the reference.
                    let mut inside = ok;
                    if dx < 0 && j == 0 {
                        inside = _mm_and_si128(inside, _mm_set_epi32(-1, -1, -1, 0));
                    }
                    if dx > 0 && j + 4 == ww {
                        inside = _mm_and_si128(inside, _mm_set_epi32(0, -1, -1, -1));
                    }
                    let mut q = [NONE; 4];
                    _mm_storeu_si128(
                        q.as_mut_ptr() as *mut __m128i,
                        terms.tap((dx, dy), inside, (hh, ww)),
                    );
                    for (i, &qi) in q.iter().enumerate() {
                        if qi != NONE {
                            // SAFETY: a seen lane's window pixel x + dx is inside the row (`inside`), and its
                            // source pixel qi inside the source (`TapTerms4::tap`).
                            let wx = (j as i64 + i as i64 + dx) as usize;
                            let r =
                                &*(reference.add(3 * (wy as usize * ww + wx)) as *const [u64; 3]);
                            let c = &*(src.add(3 * qi as usize) as *const [u64; 3]);
                            sums[i] += hamming3(r, c);
                            cnts[i] += 1;
                        }
                    }
                }
            }
            for i in 0..4 {
                sc.sum[(j + i) * d + k] += sums[i];
                sc.cnt[(j + i) * d + k] += cnts[i];
            }
        }
        for x in full..cols.end {
            if !a.valid[x] {
                continue;
            }
            for dy in -1i64..=1 {
                let wy = y as i64 + dy;
                if wy < 0 || wy >= hh as i64 {
                    continue;
                }
                for dx in -1i64..=1 {
                    let (wx, q) = (x as i64 + dx, window_tap(a, x, (dx, dy), (hh, ww)));
                    if q == NONE || wx < 0 || wx >= ww as i64 {
                        continue;
                    }
                    sc.sum[x * d + k] +=
                        self.hamming_at(s, wy as usize * ww + wx as usize, q as usize);
                    sc.cnt[x * d + k] += 1;
                }
            }
        }
    }

    /// The kernels this CPU can run on these codes, slowest first: always the scalar one; the AVX2 one where the
    /// CPU has AVX2, for three channels and fewer than 2^31 pixels; the AVX-512 one (eight lookups at a time) on a
    /// CPU with AVX-512 F and VPOPCNTDQ, for three channels and a width that is a multiple of 8 (the padded
    /// batches').
    fn kernels(&self) -> Vec<Kernel> {
        let mut kernels = vec![Kernel::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            // The AVX2 kernels convert flat pixel indices through i32.
            let (hh, ww) = self.size;
            if self.channels == 3
                && std::arch::is_x86_feature_detected!("avx2")
                && hh * ww < i32::MAX as usize
            {
                kernels.push(Kernel::Avx2);
            }
            if self.channels == 3
                && ww.is_multiple_of(8)
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512vpopcntdq")
            {
                kernels.push(Kernel::Avx512);
            }
        }
        kernels
    }

    /// The fastest of `kernels`.
    fn kernel(&self) -> Kernel {
        *self.kernels().last().expect("the scalar kernel")
    }

    /// The reference's codes of rows y0..y0 + n, channel-planar (`planar[(row * 3 + c) * ww + u]`), so that the
    /// wide lookups load eight pixels' channel c at once.
    fn planar_rows(&self, y0: usize, n: usize, planar: &mut Vec<u64>) {
        let (_, ww) = self.size;
        let c = self.channels;
        planar.clear();
        planar.resize(n * c * ww, 0);
        for r in 0..n {
            let row = &self.codes[0][(y0 + r) * ww * c..(y0 + r + 1) * ww * c];
            for (u, px) in row.chunks_exact(c).enumerate() {
                for (ch, &code) in px.iter().enumerate() {
                    planar[(r * c + ch) * ww + u] = code;
                }
            }
        }
    }

    /// Differing bits between reference pixel `p` and source `s`'s pixel `q` (flat indices).
    #[inline(always)]
    fn hamming_at(&self, s: usize, p: usize, q: usize) -> u32 {
        let c = self.channels;
        if c == 3 {
            let a: &[u64; 3] = self.codes[0][p * 3..p * 3 + 3].try_into().unwrap();
            let b: &[u64; 3] = self.codes[s + 1][q * 3..q * 3 + 3].try_into().unwrap();
            return hamming3(a, b);
        }
        self.codes[0][p * c..p * c + c]
            .iter()
            .zip(&self.codes[s + 1][q * c..q * c + c])
            .map(|(a, b)| (a ^ b).count_ones())
            .sum()
    }

    /// Census cost (d, H/4, W/4) in [0, 1], row-major: the Hamming distance between the reference's codes and
    /// the source's at the nearest pixel of each full-resolution pixel's projection at each plane depth, as a
    /// share of the bits, averaged over the block's 16 pixels and the sources that see it. A plane no source
    /// sees at a pixel takes that pixel's mean over the planes that are seen (neutral), or 0.5 when none is.
    /// Per block row: for each full-resolution row, source and plane, the row's projections first, then its
    /// lookups (consecutive pixels, consecutive source pixels). The sums are integers, so the order in which
    /// they are added does not change them.
    pub fn stage1_cost(&self, warps: &[ViewWarp], planes: &[f32]) -> Vec<f32> {
        self.stage1_cost_with(warps, planes, self.kernel())
    }

    /// `stage1_cost` on the given kernel (one of `kernels`).
    fn stage1_cost_with(&self, warps: &[ViewWarp], planes: &[f32], kernel: Kernel) -> Vec<f32> {
        assert!(
            self.kernels().contains(&kernel),
            "census: {kernel:?} is not available here"
        );
        let wide = kernel == Kernel::Avx512;
        assert_eq!(
            self.codes.len(),
            warps.len() + 1,
            "census: one warp per source"
        );
        let (hh, ww) = self.size;
        assert!(hh * ww < NONE as usize, "census: image too large");
        let bits = BITS * self.channels as f32;
        let (h, w, d) = (hh / 4, ww / 4, planes.len());
        if h * w * d == 0 {
            // An image below one 4x4 block (or no planes) has no stage-1 pixel.
            return Vec::new();
        }
        let mut per_pixel = vec![0f32; h * w * d];
        // The AVX2 kernel takes bands of block rows, the others one block row at a time.
        let band = if kernel == Kernel::Avx2 {
            STAGE1_BAND
        } else {
            1
        };
        per_pixel
            .par_chunks_mut(w * d * band)
            .enumerate()
            .for_each_init(
                || {
                    (
                        vec![0u32; w * d],
                        vec![0u32; w * d],
                        vec![NONE; 4 * w],
                        Vec::new(),
                        vec![0u64; if kernel == Kernel::Scalar { 0 } else { 2 * ww }],
                    )
                },
                |(sum, count, idx, planar, lanes), (b, rows)| {
                    #[cfg(target_arch = "x86_64")]
                    if kernel == Kernel::Avx2 {
                        // SAFETY: `kernels` offers Avx2 only on a CPU with AVX2, for three channels and fewer than
                        // 2^31 pixels; the buffers are the sizes `stage1_band_avx2` asks for.
                        unsafe {
                            self.stage1_band_avx2(
                                warps,
                                planes,
                                b * band,
                                rows,
                                (sum, count, idx, planar, lanes),
                            )
                        };
                        return;
                    }
                    let (y, row) = (b, rows);
                    sum.iter_mut().for_each(|v| *v = 0);
                    count.iter_mut().for_each(|v| *v = 0);
                    if wide {
                        self.planar_rows(4 * y, 4, planar);
                    }
                    // The block's four rows innermost: at one plane their source lines are neighbours, so the
                    // second row's lookups find the first row's cache lines.
                    for (s, warp) in warps.iter().enumerate() {
                        for (k, &z) in planes.iter().enumerate() {
                            if wide {
                                // Per pixel over the block's four rows, then per block: one sum of four lanes per
                                // block and plane instead of two vector reductions per eight lookups.
                                lanes.iter_mut().for_each(|v| *v = 0);
                                for by in 0..4 {
                                    let reference = &planar[by * 3 * ww..(by + 1) * 3 * ww];
                                    #[cfg(target_arch = "x86_64")]
                                    // SAFETY: `wide` means `kernels` checked the CPU's AVX-512 F and VPOPCNTDQ,
                                    // three channels and a width that is a multiple of 8; `nearest_row` leaves
                                    // every index in `idx` NONE or a pixel of the source; `lanes` is 2 x ww
                                    // long.
                                    unsafe {
                                        nearest_row_avx512(
                                            warp,
                                            4 * y + by,
                                            z as f64,
                                            (hh, ww),
                                            idx,
                                        );
                                        stage1_row_avx512(reference, &self.codes[s + 1], idx, lanes)
                                    };
                                }
                                let (lane_sum, lane_count) = lanes.split_at(ww);
                                for x in 0..w {
                                    sum[x * d + k] +=
                                        lane_sum[4 * x..4 * x + 4].iter().sum::<u64>() as u32;
                                    count[x * d + k] +=
                                        lane_count[4 * x..4 * x + 4].iter().sum::<u64>() as u32;
                                }
                                continue;
                            }
                            for by in 0..4 {
                                let v = 4 * y + by;
                                nearest_row(warp, (v, 0), z as f64, (hh, ww), idx);
                                for (u, &q) in idx.iter().enumerate() {
                                    self.prefetch(s, idx.get(u + PREFETCH_AHEAD));
                                    if q == NONE {
                                        continue;
                                    }
                                    let x = u / 4;
                                    sum[x * d + k] += self.hamming_at(s, v * ww + u, q as usize);
                                    count[x * d + k] += 1;
                                }
                            }
                        }
                    }
                    for x in 0..w {
                        let (sum, count) = (&sum[x * d..(x + 1) * d], &count[x * d..(x + 1) * d]);
                        block_costs(&mut row[x * d..(x + 1) * d], |k| sum[k] as f32, count, bits);
                    }
                },
            );
        to_plane_major(&per_pixel, d, h * w)
    }

    /// `stage1_cost`'s block rows y0.. (as many as `rows` holds, each w x d costs), AVX2: segment by segment of
    /// `STAGE1_SEGMENT` columns, the band's block rows top to bottom, all sources and planes at each. A
    /// segment's lookups over all planes at one block row cover most of the source pixels they cover at the
    /// next, and at 1600 pixels a whole row's over 48 planes do not stay in the L2 cache (for a source above or
    /// below the reference, each plane moves the source line by rows). Scratch: `sum`, `count` w x d, `idx` 4 x w,
    /// `lanes` 2 x ww (`planar` is resized).
    ///
    /// # Safety
    /// The CPU must have AVX2; three channels and fewer than 2^31 pixels.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn stage1_band_avx2(
        &self,
        warps: &[ViewWarp],
        planes: &[f32],
        y0: usize,
        rows: &mut [f32],
        (sum, count, idx, planar, lanes): (
            &mut [u32],
            &mut [u32],
            &mut [u32],
            &mut Vec<u64>,
            &mut [u64],
        ),
    ) {
        let (hh, ww) = self.size;
        let (w, d) = (ww / 4, planes.len());
        let bits = BITS * self.channels as f32;
        assert!(
            sum.len() == w * d
                && count.len() == w * d
                && idx.len() == 4 * w
                && lanes.len() == 2 * ww,
            "census: stage-1 band buffers"
        );
        let nb = rows.len() / (w * d);
        self.planar_rows(4 * y0, 4 * nb, planar);
        let mut rays = vec![0f64; 4 * 3 * STAGE1_SEGMENT];
        for x0 in (0..4 * w).step_by(STAGE1_SEGMENT) {
            let cols = x0..(x0 + STAGE1_SEGMENT).min(4 * w);
            let blocks = cols.start / 4..cols.end / 4;
            for (b, row) in rows.chunks_exact_mut(w * d).enumerate() {
                let y = y0 + b;
                sum[blocks.start * d..blocks.end * d].fill(0);
                count[blocks.start * d..blocks.end * d].fill(0);
                for (s, warp) in warps.iter().enumerate() {
                    // The block rows' rays, shared by the planes.
                    let n = cols.len();
                    for by in 0..4 {
                        row_rays_avx2(
                            warp,
                            (4 * y + by, x0),
                            (n, n),
                            &mut rays[by * 3 * n..(by + 1) * 3 * n],
                        );
                    }
                    for (k, &z) in planes.iter().enumerate() {
                        // Per pixel over the block's four rows, then per block: one sum of four lanes per
                        // block and plane instead of two vector reductions per four lookups.
                        lanes[cols.clone()].fill(0);
                        lanes[ww + cols.start..ww + cols.end].fill(0);
                        for by in 0..4 {
                            let reference =
                                &planar[(4 * b + by) * 3 * ww..(4 * b + by + 1) * 3 * ww];
                            let idx = &mut idx[..n];
                            // `idx` is a multiple of 4 long (whole blocks) and ends inside the row;
                            // `nearest_row_from_rays_avx2` leaves every index NONE or a pixel of the source.
                            let row_rays = &rays[by * 3 * n..(by + 1) * 3 * n];
                            nearest_row_from_rays_avx2(warp, row_rays, z as f64, (hh, ww), idx);
                            stage1_row_avx2(reference, &self.codes[s + 1], (x0, idx), lanes);
                        }
                        let (lane_sum, lane_count) = lanes.split_at(ww);
                        for x in blocks.clone() {
                            sum[x * d + k] += lane_sum[4 * x..4 * x + 4].iter().sum::<u64>() as u32;
                            count[x * d + k] +=
                                lane_count[4 * x..4 * x + 4].iter().sum::<u64>() as u32;
                        }
                    }
                }
                for x in blocks.clone() {
                    let (sum, count) = (&sum[x * d..(x + 1) * d], &count[x * d..(x + 1) * d]);
                    block_costs(&mut row[x * d..(x + 1) * d], |k| sum[k] as f32, count, bits);
                }
            }
        }
    }
}

/// One reference row's stage-1 lookups, eight pixels at a time: the source's three channel codes gathered at
/// `idx` (lanes whose index is NONE masked off), XORed with the reference's (`reference`: the row's codes
/// channel-planar, 3 x ww), VPOPCNTQ, and each pixel's differing bits and a count of 1 added to its lane
/// (`lanes`: ww sums, then ww counts), where it is seen. Integer sums: the same numbers as the scalar loop.
///
/// # Safety
/// The CPU must have AVX-512 F and VPOPCNTDQ; `idx.len()` must be a multiple of 8 with `reference.len() == 3 *
/// idx.len()` and `lanes.len() == 2 * idx.len()`, and every index must be NONE or below `source.len() / 3`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vpopcntdq")]
unsafe fn stage1_row_avx512(reference: &[u64], source: &[u64], idx: &[u32], lanes: &mut [u64]) {
    use std::arch::x86_64::*;
    let ww = idx.len();
    debug_assert!(ww.is_multiple_of(8) && reference.len() == 3 * ww && lanes.len() == 2 * ww);
    let none = _mm512_set1_epi64(NONE as i64);
    let one = _mm512_set1_epi64(1);
    let src = source.as_ptr() as *const i64;
    for j in (0..ww).step_by(8) {
        // SAFETY (all loads and stores): j + 8 <= ww, so idx[j..j + 8], reference[c * ww + j..][..8] and
        // lanes[j..][..8], lanes[ww + j..][..8] are in bounds; the gathers read only lanes whose index is a
        // source pixel.
        if j + 8 + PREFETCH_AHEAD <= ww {
            for &q in &idx[j + PREFETCH_AHEAD..j + PREFETCH_AHEAD + 8] {
                if q != NONE {
                    _mm_prefetch::<_MM_HINT_T0>(src.wrapping_add(3 * q as usize) as *const i8);
                }
            }
        }
        let q = _mm512_cvtepu32_epi64(_mm256_loadu_si256(idx.as_ptr().add(j) as *const __m256i));
        let seen: __mmask8 = _mm512_cmpneq_epi64_mask(q, none);
        if seen == 0 {
            continue;
        }
        let bits = differing_bits8(src, q, seen, |c| {
            _mm512_loadu_si512(reference.as_ptr().add(c * ww + j) as *const _)
        });
        for (at, add) in [(j, bits), (ww + j, one)] {
            let p = lanes.as_mut_ptr().add(at) as *mut __m512i;
            let old = _mm512_loadu_si512(p);
            _mm512_storeu_si512(p, _mm512_mask_add_epi64(old, seen, old, add));
        }
    }
}

/// The differing bits of eight pixels (lanes): the source's three channel codes gathered at pixels `q` (lanes not
/// in `seen` are not read and give the reference's own bits, so callers mask them), XORed with `reference(c)`, the
/// reference's codes of channel c in the same lanes, and counted by VPOPCNTQ.
///
/// # Safety
/// The CPU must have AVX-512 F and VPOPCNTDQ; every lane in `seen` must hold a source pixel, and `reference` must
/// be safe to call.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vpopcntdq")]
#[inline]
unsafe fn differing_bits8(
    src: *const i64,
    q: std::arch::x86_64::__m512i,
    seen: std::arch::x86_64::__mmask8,
    reference: impl Fn(usize) -> std::arch::x86_64::__m512i,
) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    let q3 = _mm512_add_epi64(_mm512_add_epi64(q, q), q);
    let mut bits = _mm512_setzero_si512();
    for c in 0..3 {
        let at = _mm512_add_epi64(q3, _mm512_set1_epi64(c as i64));
        let s = _mm512_mask_i64gather_epi64::<8>(_mm512_setzero_si512(), seen, at, src);
        bits = _mm512_add_epi64(bits, _mm512_popcnt_epi64(_mm512_xor_si512(reference(c), s)));
    }
    bits
}

/// `stage1_row_avx512` four pixels at a time (AVX2): the source's three channel codes read at `idx`,
/// XORed with the reference's (`reference`: the row's codes channel-planar, 3 x ww), counted
/// (`differing_bits4`), and each pixel's differing bits and a count of 1 added to its lane (`lanes`: ww sums,
/// then ww counts), where it is seen. Integer sums: the same numbers as the scalar loop.
///
/// # Safety
/// The CPU must have AVX2; `idx` (the columns u0..) must be a multiple of 4 long, `reference.len()` 3 x ww and
/// `lanes.len()` 2 x ww for some ww >= u0 + `idx.len()`, and every index must be NONE or below `source.len() / 3`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn stage1_row_avx2(
    reference: &[u64],
    source: &[u64],
    (u0, idx): (usize, &[u32]),
    lanes: &mut [u64],
) {
    use std::arch::x86_64::*;
    let ww = reference.len() / 3;
    assert!(
        idx.len().is_multiple_of(4) && u0 + idx.len() <= ww && lanes.len() == 2 * ww,
        "census: stage-1 row buffers"
    );
    // Columns u0.. of the row's reference codes and lanes.
    let (reference, lanes) = (reference.as_ptr().add(u0), lanes.as_mut_ptr().add(u0));
    let none = _mm256_set1_epi64x(NONE as i64);
    let src = source.as_ptr() as *const i64;
    for j in (0..idx.len()).step_by(4) {
        // SAFETY (all loads and stores): u0 + j + 4 <= u0 + idx.len() <= ww, so idx[j..j + 4], the reference's
        // [c * ww + u0 + j..][..4] and the lanes' [u0 + j..][..4], [ww + u0 + j..][..4] are in bounds;
        // `differing_bits4` reads seen lanes' source pixels and pixel 0 for the others.
        if j + 4 + PREFETCH_AHEAD <= idx.len() {
            for &q in &idx[j + PREFETCH_AHEAD..j + PREFETCH_AHEAD + 4] {
                if q != NONE {
                    _mm_prefetch::<_MM_HINT_T0>(src.wrapping_add(3 * q as usize) as *const i8);
                }
            }
        }
        let q = _mm256_cvtepu32_epi64(_mm_loadu_si128(idx.as_ptr().add(j) as *const __m128i));
        let seen = _mm256_xor_si256(_mm256_cmpeq_epi64(q, none), _mm256_set1_epi64x(-1));
        if _mm256_testz_si256(seen, seen) == 1 {
            continue;
        }
        let bits = differing_bits4(src, q, seen, |c| {
            _mm256_loadu_si256(reference.add(c * ww + j) as *const __m256i)
        });
        for (at, add) in [
            (j, _mm256_and_si256(bits, seen)),
            (ww + j, _mm256_srli_epi64::<63>(seen)),
        ] {
            let p = lanes.add(at) as *mut __m256i;
            _mm256_storeu_si256(p, _mm256_add_epi64(_mm256_loadu_si256(p), add));
        }
    }
}

/// `differing_bits8` in four lanes (AVX2, which has no vector popcount): each seen lane's three channel codes read
/// by one masked load (the 3 x 8 bytes of its pixel; lanes not in `seen` read pixel 0) and transposed into one
/// vector per channel (three VPGATHERQQ instead took a third of the stage-2 kernel's samples on Zen 3), XORed
/// with `reference(c)`, counted per byte by nibble lookups (VPSHUFB), the byte counts added (at most 24), and
/// summed per lane (VPSADBW). Lanes not in `seen` (all-ones or zero lanes) hold garbage; callers mask them.
///
/// # Safety
/// The CPU must have AVX2; every lane in `seen` must hold a source pixel, and `reference` must be safe to call.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn differing_bits4(
    src: *const i64,
    q: std::arch::x86_64::__m256i,
    seen: std::arch::x86_64::__m256i,
    reference: impl Fn(usize) -> std::arch::x86_64::__m256i,
) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let nibble_bits = _mm256_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3,
        3, 4,
    );
    let low = _mm256_set1_epi8(0x0f);
    let q3 = _mm256_and_si256(_mm256_add_epi64(_mm256_add_epi64(q, q), q), seen);
    let mut at = [0i64; 4];
    _mm256_storeu_si256(at.as_mut_ptr() as *mut __m256i, q3);
    // Lane i: [ch0, ch1, ch2, 0] of its pixel (the fourth element is not read: it may lie past the codes).
    let three = _mm256_setr_epi64x(-1, -1, -1, 0);
    let px = |i: usize| _mm256_maskload_epi64(src.offset(at[i] as isize), three);
    let (l0, l1, l2, l3) = (px(0), px(1), px(2), px(3));
    // [a0 a1 c0 c1], [b0 b1 . .], [a2 a3 c2 c3], [b2 b3 . .] -> [a0..a3], [b0..b3], [c0..c3].
    let (t0, t1) = (_mm256_unpacklo_epi64(l0, l1), _mm256_unpackhi_epi64(l0, l1));
    let (t2, t3) = (_mm256_unpacklo_epi64(l2, l3), _mm256_unpackhi_epi64(l2, l3));
    let channels = [
        _mm256_permute2x128_si256::<0x20>(t0, t2),
        _mm256_permute2x128_si256::<0x20>(t1, t3),
        _mm256_permute2x128_si256::<0x31>(t0, t2),
    ];
    let mut bytes = _mm256_setzero_si256();
    for (c, s) in channels.into_iter().enumerate() {
        let x = _mm256_xor_si256(reference(c), s);
        let lo = _mm256_shuffle_epi8(nibble_bits, _mm256_and_si256(x, low));
        let hi = _mm256_shuffle_epi8(
            nibble_bits,
            _mm256_and_si256(_mm256_srli_epi16::<4>(x), low),
        );
        bytes = _mm256_add_epi8(bytes, _mm256_add_epi8(lo, hi));
    }
    _mm256_sad_epu8(bytes, _mm256_setzero_si256())
}

/// The instructions the census costs run on (`CensusCodes::kernels`). Every kernel gives the same costs, bit for
/// bit: the projections make the scalar code's IEEE operations in its order, and the sums are integers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    /// Portable code.
    Scalar,
    /// Projections and lookups four pixels at a time (AVX2; the popcounts by nibble lookups, as AVX2 has no
    /// vector popcount).
    Avx2,
    /// Projections and lookups eight pixels at a time (AVX-512 F and VPOPCNTDQ).
    Avx512,
}

/// Columns per segment of the AVX2 window sums (`pixel_cost`): a segment's source codes over three rows and its
/// planes' shifts, about 24 bytes x 3 x 160 pixels, fit the L1 cache (census stage 2 at 1600x1200 took 1.65-1.76 s
/// with them, 1.79-1.84 s with whole rows, three alternated rounds).
const WINDOW_SEGMENT: usize = 128;

/// Columns per segment and block rows per task of the AVX2 stage-1 costs (`stage1_band_avx2`).
const STAGE1_SEGMENT: usize = 64;
const STAGE1_BAND: usize = 8;

/// Rows per task of the AVX2 window sums: the band's first row reads three new source rows per source, the others
/// one each.
const WINDOW_BAND: usize = 16;

/// How many lookups ahead `CensusCodes::prefetch` asks for.
const PREFETCH_AHEAD: usize = 16;

/// No source pixel (outside the source, behind its camera, or not finite).
const NONE: u32 = u32::MAX;

/// The nearest source pixel (flat index) of the projection `ViewWarp::project` gives, or NONE: the same
/// arithmetic, with the Option and the integer conversion replaced by comparisons so that a row vectorises.
#[inline(always)]
fn nearest_pixel(warp: &ViewWarp, a: &[f64; 3], z: f64, (hh, ww): (usize, usize)) -> u32 {
    let x2 = a[2] * z + warp.b[2];
    let su = ((a[0] * z + warp.b[0]) / x2).round();
    let sv = ((a[1] * z + warp.b[1]) / x2).round();
    // NaN fails every comparison, so non-finite projections are NONE as they were.
    if x2 > 1e-9 && su >= 0.0 && su < ww as f64 && sv >= 0.0 && sv < hh as f64 {
        sv as u32 * ww as u32 + su as u32
    } else {
        NONE
    }
}

/// `nearest_pixel` of reference pixels (u, v), u in u0..u0 + out.len(), at depth z.
#[inline(always)]
fn nearest_row(
    warp: &ViewWarp,
    (v, u0): (usize, usize),
    z: f64,
    size: (usize, usize),
    out: &mut [u32],
) {
    for (u, o) in out.iter_mut().enumerate() {
        *o = nearest_pixel(warp, &warp.ray((u0 + u) as f64, v as f64), z, size);
    }
}

/// `nearest_row` eight pixels at a time (AVX-512): the same IEEE operations in the same order as
/// `nearest_pixel` and `ViewWarp::ray` (no fused multiply-add), so the same pixels; the last `out.len() % 8` pixels
/// through `nearest_pixel`. (The compiled scalar loop converted and range-checked each index in scalar code and
/// spilled its vectors: about 16 cycles per projection.)
///
/// # Safety
/// The CPU must have AVX-512 F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn nearest_row_avx512(
    warp: &ViewWarp,
    v: usize,
    z: f64,
    (hh, ww): (usize, usize),
    out: &mut [u32],
) {
    use std::arch::x86_64::*;
    let b = &warp.b;
    let vf = v as f64;
    let zv = _mm512_set1_pd(z);
    let ray = |i: usize, uf: __m512d| ray_lanes(warp, i, uf, vf);
    let full = out.len() / 8 * 8;
    for j in (0..full).step_by(8) {
        let uf = lane_columns(j);
        let x2 = _mm512_add_pd(_mm512_mul_pd(ray(2, uf), zv), _mm512_set1_pd(b[2]));
        let coord = |i: usize| {
            let n = _mm512_add_pd(_mm512_mul_pd(ray(i, uf), zv), _mm512_set1_pd(b[i]));
            round_half_away(_mm512_div_pd(n, x2))
        };
        let ahead = _mm512_cmp_pd_mask::<_CMP_GT_OQ>(x2, _mm512_set1_pd(1e-9));
        let idx = pixel_index(coord(0), coord(1), ahead, (hh, ww));
        // SAFETY: j + 8 <= out.len().
        _mm256_storeu_si256(out.as_mut_ptr().add(j) as *mut __m256i, idx);
    }
    for (u, o) in out.iter_mut().enumerate().skip(full) {
        *o = nearest_pixel(warp, &warp.ray(u as f64, vf), z, (hh, ww));
    }
}

/// Component i of `ViewWarp::ray` at columns `uf` of row `row`: m[3i] * u + m[3i + 1] * row + m[3i + 2], left to
/// right, as the scalar code computes it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn ray_lanes(
    warp: &ViewWarp,
    i: usize,
    uf: std::arch::x86_64::__m512d,
    row: f64,
) -> std::arch::x86_64::__m512d {
    use std::arch::x86_64::*;
    let m = &warp.m;
    _mm512_add_pd(
        _mm512_add_pd(
            _mm512_mul_pd(_mm512_set1_pd(m[3 * i]), uf),
            _mm512_set1_pd(m[3 * i + 1] * row),
        ),
        _mm512_set1_pd(m[3 * i + 2]),
    )
}

/// The columns j..j + 8 as f64 lanes (exact integers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn lane_columns(j: usize) -> std::arch::x86_64::__m512d {
    use std::arch::x86_64::*;
    _mm512_add_pd(
        _mm512_set1_pd(j as f64),
        _mm512_set_pd(7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.0),
    )
}

/// `f64::round` (half away from zero) of eight lanes, as LLVM lowers it for SSE4.1 and later: truncate
/// x + copysign(0.5 - 2^-54, x), which rounds every finite x as `round` does and keeps NaN and infinities.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn round_half_away(x: std::arch::x86_64::__m512d) -> std::arch::x86_64::__m512d {
    use std::arch::x86_64::*;
    let sign = _mm512_and_si512(_mm512_castpd_si512(x), _mm512_set1_epi64(i64::MIN));
    let half = _mm512_or_si512(
        sign,
        _mm512_castpd_si512(_mm512_set1_pd(0.49999999999999994)),
    );
    _mm512_roundscale_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(_mm512_add_pd(
        x,
        _mm512_castsi512_pd(half),
    ))
}

/// The flat pixel sv * ww + su of rounded coordinates in the lanes of `ok` that fall inside the hh x ww image,
/// NONE in the others (NaN fails every comparison). The index is formed in f64, exact below 2^53, as the scalar
/// code's u32 arithmetic forms it below 2^32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pixel_index(
    su: std::arch::x86_64::__m512d,
    sv: std::arch::x86_64::__m512d,
    ok: std::arch::x86_64::__mmask8,
    (hh, ww): (usize, usize),
) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let (zero, wf, hf) = (
        _mm512_setzero_pd(),
        _mm512_set1_pd(ww as f64),
        _mm512_set1_pd(hh as f64),
    );
    let inside = ok
        & _mm512_cmp_pd_mask::<_CMP_GE_OQ>(su, zero)
        & _mm512_cmp_pd_mask::<_CMP_LT_OQ>(su, wf)
        & _mm512_cmp_pd_mask::<_CMP_GE_OQ>(sv, zero)
        & _mm512_cmp_pd_mask::<_CMP_LT_OQ>(sv, hf);
    let flat = _mm512_add_pd(_mm512_mul_pd(sv, wf), su);
    _mm512_mask_cvttpd_epu32(_mm256_set1_epi32(NONE as i32), inside, flat)
}

/// Per pixel of a row: its projection (cu, cv) and the steps (gxu, gxv), (gyu, gyv) to its right and lower
/// neighbours' projections at the pixel's own depth (the warp's local affine map), valid where all three
/// projections are. One array per quantity, so that eight pixels load as one vector.
struct AffineRow {
    cu: Vec<f64>,
    cv: Vec<f64>,
    gxu: Vec<f64>,
    gxv: Vec<f64>,
    gyu: Vec<f64>,
    gyv: Vec<f64>,
    valid: Vec<bool>,
    /// `valid` of pixels 8i..8i + 8 as a lane mask (the wide path's).
    valid_lanes: Vec<u8>,
}

impl AffineRow {
    fn new(ww: usize) -> Self {
        AffineRow {
            cu: vec![0.0; ww],
            cv: vec![0.0; ww],
            gxu: vec![0.0; ww],
            gxv: vec![0.0; ww],
            gyu: vec![0.0; ww],
            gyv: vec![0.0; ww],
            valid: vec![false; ww],
            valid_lanes: vec![0; ww.div_ceil(8)],
        }
    }
}

/// Per-task buffers of `pixel_cost`: the row's local affine maps, one window tap's source pixels, and the
/// per (pixel, plane) sums and counts.
struct WindowScratch {
    affine: AffineRow,
    /// The AVX2 kernel's rays of a segment (`segment_rays_avx2`).
    rays: Vec<f64>,
    idx: Vec<u32>,
    sum: Vec<u32>,
    cnt: Vec<u32>,
    /// The wide lookups' reference rows, channel-planar.
    planar: Vec<u64>,
}

impl WindowScratch {
    fn new(ww: usize, d: usize) -> Self {
        WindowScratch {
            affine: AffineRow::new(ww),
            rays: Vec::new(),
            idx: vec![NONE; ww],
            sum: vec![0; ww * d],
            cnt: vec![0; ww * d],
            planar: Vec::new(),
        }
    }
}

/// The local affine map of the warp at every pixel x of row y, at depth `zs[x]`: the arithmetic of three
/// `ViewWarp::project` calls (finite results only), with the Options replaced by a validity flag so that the
/// row vectorises (an invalid pixel's map is computed but never used).
#[inline(always)]
fn local_affine_row(warp: &ViewWarp, y: usize, zs: &[f32], out: &mut AffineRow) {
    for (x, &z) in zs.iter().enumerate() {
        local_affine_pixel(warp, (x, y), z, out);
    }
}

/// `local_affine_row` of pixel (x, y) alone.
#[inline(always)]
fn local_affine_pixel(warp: &ViewWarp, (x, y): (usize, usize), z: f32, out: &mut AffineRow) {
    let (xf, yf, z) = (x as f64, y as f64, z as f64);
    let b = warp.b;
    let project = |a: [f64; 3]| {
        let x2 = a[2] * z + b[2];
        let (u, v) = ((a[0] * z + b[0]) / x2, (a[1] * z + b[1]) / x2);
        (u, v, x2 > 1e-9 && u.is_finite() && v.is_finite())
    };
    let (cu, cv, ok_c) = project(warp.ray(xf, yf));
    let (eu, ev, ok_e) = project(warp.ray(xf + 1.0, yf));
    let (fu, fv, ok_f) = project(warp.ray(xf, yf + 1.0));
    (out.cu[x], out.cv[x]) = (cu, cv);
    (out.gxu[x], out.gxv[x]) = (eu - cu, ev - cv);
    (out.gyu[x], out.gyv[x]) = (fu - cu, fv - cv);
    out.valid[x] = ok_c & ok_e & ok_f;
}

/// The source pixel of window tap (dx, dy) of every pixel of a row through its local affine map, or NONE.
#[inline(always)]
fn window_tap_row(a: &AffineRow, tap: (i64, i64), size: (usize, usize), out: &mut [u32]) {
    for (x, o) in out.iter_mut().enumerate() {
        *o = window_tap(a, x, tap, size);
    }
}

/// `window_tap_row` of pixel x alone.
#[inline(always)]
fn window_tap(a: &AffineRow, x: usize, (dx, dy): (i64, i64), (hh, ww): (usize, usize)) -> u32 {
    let (fx, fy) = (dx as f64, dy as f64);
    let su = (a.cu[x] + fx * a.gxu[x] + fy * a.gyu[x]).round();
    let sv = (a.cv[x] + fx * a.gxv[x] + fy * a.gyv[x]).round();
    if a.valid[x] && su >= 0.0 && su < ww as f64 && sv >= 0.0 && sv < hh as f64 {
        sv as u32 * ww as u32 + su as u32
    } else {
        NONE
    }
}

/// `local_affine_row` eight pixels at a time (AVX-512): the same operations in the same order, with the validity
/// as lane masks (`valid_lanes`, the only validity the wide path reads; `valid` is the scalar path's).
///
/// # Safety
/// The CPU must have AVX-512 F, and `zs.len()` must be a multiple of 8 no longer than the row's arrays.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn local_affine_row_avx512(warp: &ViewWarp, y: usize, zs: &[f32], out: &mut AffineRow) {
    use std::arch::x86_64::*;
    debug_assert!(zs.len().is_multiple_of(8) && zs.len() <= out.cu.len());
    let b = &warp.b;
    let yf = y as f64;
    let ray = |i: usize, uf: __m512d, row: f64| ray_lanes(warp, i, uf, row);
    let inf = _mm512_set1_pd(f64::INFINITY);
    let finite = |x: __m512d| {
        let abs = _mm512_castsi512_pd(_mm512_and_si512(
            _mm512_castpd_si512(x),
            _mm512_set1_epi64(i64::MAX),
        ));
        _mm512_cmp_pd_mask::<_CMP_LT_OQ>(abs, inf)
    };
    for j in (0..zs.len()).step_by(8) {
        // SAFETY: j + 8 <= zs.len() <= the arrays' length.
        let z = _mm512_cvtps_pd(_mm256_loadu_ps(zs.as_ptr().add(j)));
        let project = |uf: __m512d, row: f64| {
            let x2 = _mm512_add_pd(_mm512_mul_pd(ray(2, uf, row), z), _mm512_set1_pd(b[2]));
            let u = _mm512_div_pd(
                _mm512_add_pd(_mm512_mul_pd(ray(0, uf, row), z), _mm512_set1_pd(b[0])),
                x2,
            );
            let v = _mm512_div_pd(
                _mm512_add_pd(_mm512_mul_pd(ray(1, uf, row), z), _mm512_set1_pd(b[1])),
                x2,
            );
            let ok =
                _mm512_cmp_pd_mask::<_CMP_GT_OQ>(x2, _mm512_set1_pd(1e-9)) & finite(u) & finite(v);
            (u, v, ok)
        };
        let uf = lane_columns(j);
        let (cu, cv, ok_c) = project(uf, yf);
        let (eu, ev, ok_e) = project(_mm512_add_pd(uf, _mm512_set1_pd(1.0)), yf);
        let (fu, fv, ok_f) = project(uf, yf + 1.0);
        for (arr, val) in [
            (&mut out.cu, cu),
            (&mut out.cv, cv),
            (&mut out.gxu, _mm512_sub_pd(eu, cu)),
            (&mut out.gxv, _mm512_sub_pd(ev, cv)),
            (&mut out.gyu, _mm512_sub_pd(fu, cu)),
            (&mut out.gyv, _mm512_sub_pd(fv, cv)),
        ] {
            _mm512_storeu_pd(arr.as_mut_ptr().add(j), val);
        }
        out.valid_lanes[j / 8] = ok_c & ok_e & ok_f;
    }
}

/// `window_tap_row` of pixels j..j + 8 in the lanes of `valid`, in registers: the same arithmetic in the same
/// order, so the same source pixels (NONE outside `valid` and outside the source).
///
/// # Safety
/// The CPU must have AVX-512 F, and j + 8 must be at most the row's length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn affine_taps_avx512(
    a: &AffineRow,
    j: usize,
    valid: std::arch::x86_64::__mmask8,
    (dx, dy): (i64, i64),
    size: (usize, usize),
) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let (fx, fy) = (_mm512_set1_pd(dx as f64), _mm512_set1_pd(dy as f64));
    let at = |v: &Vec<f64>| _mm512_loadu_pd(v.as_ptr().add(j));
    let coord = |c: &Vec<f64>, gx: &Vec<f64>, gy: &Vec<f64>| {
        round_half_away(_mm512_add_pd(
            _mm512_add_pd(at(c), _mm512_mul_pd(fx, at(gx))),
            _mm512_mul_pd(fy, at(gy)),
        ))
    };
    pixel_index(
        coord(&a.cu, &a.gxu, &a.gyu),
        coord(&a.cv, &a.gxv, &a.gyv),
        valid,
        size,
    )
}

/// `nearest_row` of row v's columns u0..u0 + out.len(), four pixels at a time (AVX2): the same IEEE operations in
/// the same order as `nearest_pixel` and `ViewWarp::ray` (no fused multiply-add), so the same pixels; the last
/// `out.len() % 4` pixels through `nearest_pixel`.
///
/// # Safety
/// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn nearest_row_avx2(
    warp: &ViewWarp,
    (v, u0): (usize, usize),
    z: f64,
    (hh, ww): (usize, usize),
    out: &mut [u32],
) {
    use std::arch::x86_64::*;
    let vf = v as f64;
    let full = out.len() / 4 * 4;
    for j in (0..full).step_by(4) {
        let uf = lane_columns4(u0 + j);
        let rays = [0, 1, 2].map(|i| ray_lanes4(warp, i, uf, vf));
        let idx = nearest4(warp, rays, z, (hh, ww));
        // SAFETY: j + 4 <= out.len().
        _mm_storeu_si128(out.as_mut_ptr().add(j) as *mut __m128i, idx);
    }
    for (u, o) in out.iter_mut().enumerate().skip(full) {
        *o = nearest_pixel(warp, &warp.ray((u0 + u) as f64, vf), z, (hh, ww));
    }
}

/// The rays (`ViewWarp::ray`, as `ray_lanes4` makes them) of row v's columns u0..u0 + n through `warp`,
/// component by component, `stride` apart in `rays` (3 x n with stride n): they do not depend on the depth, so a
/// row's planes share them.
///
/// # Safety
/// The CPU must have AVX2; n must be a multiple of 4, at most `stride`, and `rays` at least 2 stride + n long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row_rays_avx2(
    warp: &ViewWarp,
    (v, u0): (usize, usize),
    (n, stride): (usize, usize),
    rays: &mut [f64],
) {
    use std::arch::x86_64::*;
    assert!(n.is_multiple_of(4) && n <= stride && rays.len() >= 2 * stride + n);
    let vf = v as f64;
    for j in (0..n).step_by(4) {
        let uf = lane_columns4(u0 + j);
        for i in 0..3 {
            // SAFETY: i stride + j + 4 <= 2 stride + n.
            _mm256_storeu_pd(
                rays.as_mut_ptr().add(i * stride + j),
                ray_lanes4(warp, i, uf, vf),
            );
        }
    }
}

/// `nearest_row_avx2` from the row's rays (`row_rays_avx2`, 3 x out.len(), out.len() a multiple of 4): the same
/// operations on the same values, so the same pixels.
///
/// # Safety
/// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn nearest_row_from_rays_avx2(
    warp: &ViewWarp,
    rays: &[f64],
    z: f64,
    size: (usize, usize),
    out: &mut [u32],
) {
    use std::arch::x86_64::*;
    let n = out.len();
    assert!(n.is_multiple_of(4) && rays.len() == 3 * n);
    for j in (0..n).step_by(4) {
        // SAFETY: i n + j + 4 <= 3 n, j + 4 <= n.
        let ray = [0, 1, 2].map(|i| _mm256_loadu_pd(rays.as_ptr().add(i * n + j)));
        let idx = nearest4(warp, ray, z, size);
        _mm_storeu_si128(out.as_mut_ptr().add(j) as *mut __m128i, idx);
    }
}

/// `nearest_pixel` of four pixels from their rays (`ray_lanes4`): the same IEEE operations in the same order.
///
/// # Safety
/// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn nearest4(
    warp: &ViewWarp,
    ray: [std::arch::x86_64::__m256d; 3],
    z: f64,
    size: (usize, usize),
) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::*;
    let (b, zv) = (&warp.b, _mm256_set1_pd(z));
    let x2 = _mm256_add_pd(_mm256_mul_pd(ray[2], zv), _mm256_set1_pd(b[2]));
    let coord = |i: usize| {
        let n = _mm256_add_pd(_mm256_mul_pd(ray[i], zv), _mm256_set1_pd(b[i]));
        half_away4(_mm256_div_pd(n, x2))
    };
    let ahead = _mm256_cmp_pd::<_CMP_GT_OQ>(x2, _mm256_set1_pd(1e-9));
    pixel_index4(coord(0), coord(1), ahead, size)
}

/// `ray_lanes` in four lanes (AVX2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn ray_lanes4(
    warp: &ViewWarp,
    i: usize,
    uf: std::arch::x86_64::__m256d,
    row: f64,
) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    let m = &warp.m;
    _mm256_add_pd(
        _mm256_add_pd(
            _mm256_mul_pd(_mm256_set1_pd(m[3 * i]), uf),
            _mm256_set1_pd(m[3 * i + 1] * row),
        ),
        _mm256_set1_pd(m[3 * i + 2]),
    )
}

/// The columns j..j + 4 as f64 lanes (exact integers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn lane_columns4(j: usize) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    _mm256_add_pd(_mm256_set1_pd(j as f64), _mm256_set_pd(3.0, 2.0, 1.0, 0.0))
}

/// `round_half_away` in four lanes (AVX2); the kernels take `half_away4`, which gives the same integers.
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn round_half_away4(x: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(half_away4(x))
}

/// `round_half_away4` without its final truncation: x + copysign(0.5 - 2^-54, x), for callers that convert the
/// result with truncation (`pixel_index4_lanes`'s VCVTTPD2DQ). The conversion truncates toward zero exactly as
/// the rounding did, and a sum beyond the i32 range (or NaN) stays beyond it, so the integers are the same; the
/// skipped VROUNDPD was one of the few vector operations of every stage-2 window tap and stage-1 projection.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn half_away4(x: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    let sign = _mm256_and_pd(x, _mm256_set1_pd(-0.0));
    _mm256_add_pd(x, _mm256_or_pd(sign, _mm256_set1_pd(0.49999999999999994)))
}

/// `pixel_index` in four lanes (AVX2; `ok` a lane mask of all-ones or zero lanes): `pixel_index4_lanes` with
/// `ok` as 32-bit lanes.
///
/// # Safety
/// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pixel_index4(
    su: std::arch::x86_64::__m256d,
    sv: std::arch::x86_64::__m256d,
    ok: std::arch::x86_64::__m256d,
    size: (usize, usize),
) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::*;
    let low = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
    let ok32 = _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(_mm256_castpd_si256(ok), low));
    pixel_index4_lanes(su, sv, ok32, size)
}

/// `pixel_index` in four lanes (AVX2) of rounded coordinates, `ok` a mask of all-ones or zero 32-bit lanes.
/// The bounds are checked on the truncated integers: a coordinate in 0..n converts exactly, and one below 0
/// (-0 aside, which `pixel_index` takes as 0 too), at or beyond n, beyond the i32 range or NaN converts to a
/// value that is n or more as an unsigned integer (i32::MIN for the last two), so one unsigned comparison per
/// coordinate gives `pixel_index`'s pixels. The flat index is an exact i32 product and sum below 2^31.
///
/// # Safety
/// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pixel_index4_lanes(
    su: std::arch::x86_64::__m256d,
    sv: std::arch::x86_64::__m256d,
    ok: std::arch::x86_64::__m128i,
    (hh, ww): (usize, usize),
) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::*;
    let (iu, iv) = (_mm256_cvttpd_epi32(su), _mm256_cvttpd_epi32(sv));
    // Unsigned i < n as a signed comparison with both sides' sign bits flipped.
    let flip = _mm_set1_epi32(i32::MIN);
    let below = |i: __m128i, n: usize| {
        _mm_cmpgt_epi32(_mm_set1_epi32(n as i32 ^ i32::MIN), _mm_xor_si128(i, flip))
    };
    let inside = _mm_and_si128(ok, _mm_and_si128(below(iu, ww), below(iv, hh)));
    let flat = _mm_add_epi32(_mm_mullo_epi32(iv, _mm_set1_epi32(ww as i32)), iu);
    // NONE (all ones) outside.
    _mm_or_si128(flat, _mm_cmpeq_epi32(inside, _mm_setzero_si128()))
}

/// `local_affine_row` of the columns `cols`, four pixels at a time (AVX2): `segment_rays_avx2`, then
/// `local_affine_from_rays_avx2` (the tests' entry; `pixel_cost` makes the rays once per source and row).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn local_affine_row_avx2(
    warp: &ViewWarp,
    y: usize,
    zs: &[f32],
    cols: std::ops::Range<usize>,
    out: &mut AffineRow,
) {
    let mut rays = Vec::new();
    for part in cols.clone().step_by(WINDOW_SEGMENT) {
        let seg = part..(part + WINDOW_SEGMENT).min(cols.end);
        segment_rays_avx2(warp, y, seg.clone(), &mut rays);
        local_affine_from_rays_avx2(warp, y, zs, seg, &rays, out);
    }
}

/// Row stride of `segment_rays_avx2`'s rays: a segment's columns, the one after, rounded up to whole vectors.
const RAY_STRIDE: usize = WINDOW_SEGMENT + 8;

/// The rays (`ray_lanes4`) that `local_affine_from_rays_avx2` projects for the columns `cols` (at most
/// `WINDOW_SEGMENT`) of row y: row y's at columns cols.start.. up to one past the last whole vector (the pixels'
/// own and their right neighbours'), row y + 1's at the pixels' own columns; component by component, `RAY_STRIDE`
/// apart. They do not depend on the depth, so the planes of a source share them.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn segment_rays_avx2(
    warp: &ViewWarp,
    y: usize,
    cols: std::ops::Range<usize>,
    rays: &mut Vec<f64>,
) {
    assert!(cols.len() <= WINDOW_SEGMENT);
    rays.resize(6 * RAY_STRIDE, 0.0);
    let n = cols.len();
    // (WINDOW_SEGMENT + 1) rounded up to 4 is at most RAY_STRIDE.
    let (this_row, next_row) = rays.split_at_mut(3 * RAY_STRIDE);
    let count = (n + 1).div_ceil(4) * 4;
    row_rays_avx2(warp, (y, cols.start), (count, RAY_STRIDE), this_row);
    row_rays_avx2(
        warp,
        (y + 1, cols.start),
        (n.div_ceil(4) * 4, RAY_STRIDE),
        next_row,
    );
}

/// `local_affine_row` of the columns `cols` (at most `WINDOW_SEGMENT`), four pixels at a time (AVX2), from
/// their rays (`segment_rays_avx2`, the same values `ray_lanes4` gives: the right neighbour's ray at x + 1 is
/// the ray of column x + 1, exactly): the same operations in the same order; the validity as the scalar path's
/// flags. The last `cols.len() % 4` pixels through `local_affine_pixel`.
///
/// # Safety
/// The CPU must have AVX2; `rays` made by `segment_rays_avx2` for row y and `cols`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn local_affine_from_rays_avx2(
    warp: &ViewWarp,
    y: usize,
    zs: &[f32],
    cols: std::ops::Range<usize>,
    rays: &[f64],
    out: &mut AffineRow,
) {
    use std::arch::x86_64::*;
    assert!(cols.end <= zs.len() && zs.len() <= out.cu.len() && zs.len() <= out.valid.len());
    assert!(cols.len() <= WINDOW_SEGMENT && rays.len() >= 6 * RAY_STRIDE);
    let b = &warp.b;
    // SAFETY (the loads): offsets below (WINDOW_SEGMENT + 1) rounded up to 4, rows below 6.
    let ray = |row: usize, i: usize, at: usize| {
        _mm256_loadu_pd(rays.as_ptr().add((row * 3 + i) * RAY_STRIDE + at))
    };
    let inf = _mm256_set1_pd(f64::INFINITY);
    let finite = |x: __m256d| {
        let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), x);
        _mm256_cmp_pd::<_CMP_LT_OQ>(abs, inf)
    };
    let full = cols.start + cols.len() / 4 * 4;
    for j in (cols.start..full).step_by(4) {
        // SAFETY: j + 4 <= cols.end <= zs.len() <= the arrays' length.
        let z = _mm256_cvtps_pd(_mm_loadu_ps(zs.as_ptr().add(j)));
        let project = |a: [__m256d; 3]| {
            let x2 = _mm256_add_pd(_mm256_mul_pd(a[2], z), _mm256_set1_pd(b[2]));
            let u = _mm256_div_pd(
                _mm256_add_pd(_mm256_mul_pd(a[0], z), _mm256_set1_pd(b[0])),
                x2,
            );
            let v = _mm256_div_pd(
                _mm256_add_pd(_mm256_mul_pd(a[1], z), _mm256_set1_pd(b[1])),
                x2,
            );
            let ahead = _mm256_cmp_pd::<_CMP_GT_OQ>(x2, _mm256_set1_pd(1e-9));
            (
                u,
                v,
                _mm256_and_pd(ahead, _mm256_and_pd(finite(u), finite(v))),
            )
        };
        let at = j - cols.start;
        let (cu, cv, ok_c) = project([0, 1, 2].map(|i| ray(0, i, at)));
        let (eu, ev, ok_e) = project([0, 1, 2].map(|i| ray(0, i, at + 1)));
        let (fu, fv, ok_f) = project([0, 1, 2].map(|i| ray(1, i, at)));
        for (arr, val) in [
            (&mut out.cu, cu),
            (&mut out.cv, cv),
            (&mut out.gxu, _mm256_sub_pd(eu, cu)),
            (&mut out.gxv, _mm256_sub_pd(ev, cv)),
            (&mut out.gyu, _mm256_sub_pd(fu, cu)),
            (&mut out.gyv, _mm256_sub_pd(fv, cv)),
        ] {
            _mm256_storeu_pd(arr.as_mut_ptr().add(j), val);
        }
        let ok = _mm256_movemask_pd(_mm256_and_pd(ok_c, _mm256_and_pd(ok_e, ok_f)));
        for i in 0..4 {
            out.valid[j + i] = ok >> i & 1 == 1;
        }
    }
    for x in full..cols.end {
        local_affine_pixel(warp, (x, y), zs[x], out);
    }
}

/// The local affine maps of four pixels of an `AffineRow` in registers (AVX2), for their window taps.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Affine4 {
    cu: std::arch::x86_64::__m256d,
    cv: std::arch::x86_64::__m256d,
    gxu: std::arch::x86_64::__m256d,
    gxv: std::arch::x86_64::__m256d,
    gyu: std::arch::x86_64::__m256d,
    gyv: std::arch::x86_64::__m256d,
}

#[cfg(target_arch = "x86_64")]
impl Affine4 {
    /// Pixels j..j + 4 of the row.
    ///
    /// # Safety
    /// The CPU must have AVX2, and j + 4 must be at most the row's length.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn load(a: &AffineRow, j: usize) -> Self {
        use std::arch::x86_64::*;
        let at = |v: &Vec<f64>| _mm256_loadu_pd(v[j..j + 4].as_ptr());
        Affine4 {
            cu: at(&a.cu),
            cv: at(&a.cv),
            gxu: at(&a.gxu),
            gxv: at(&a.gxv),
            gyu: at(&a.gyu),
            gyv: at(&a.gyv),
        }
    }

    /// The parts of `window_tap`'s arithmetic that depend on dx or on dy alone, for all nine taps: c + dx gx
    /// per dx and dy gy per dy, each coordinate (the same operations, so each tap is one addition away).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn terms(self) -> TapTerms4 {
        use std::arch::x86_64::*;
        let f = |d: i64| _mm256_set1_pd(d as f64);
        let along_x =
            |c: __m256d, gx: __m256d| [-1, 0, 1].map(|d| _mm256_add_pd(c, _mm256_mul_pd(f(d), gx)));
        let along_y = |gy: __m256d| [-1, 0, 1].map(|d| _mm256_mul_pd(f(d), gy));
        TapTerms4 {
            xu: along_x(self.cu, self.gxu),
            xv: along_x(self.cv, self.gxv),
            yu: along_y(self.gyu),
            yv: along_y(self.gyv),
        }
    }
}

/// `Affine4::terms`: per dx in -1..=1 (index dx + 1) c + dx gx, per dy dy gy, for u and v.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct TapTerms4 {
    xu: [std::arch::x86_64::__m256d; 3],
    xv: [std::arch::x86_64::__m256d; 3],
    yu: [std::arch::x86_64::__m256d; 3],
    yv: [std::arch::x86_64::__m256d; 3],
}

#[cfg(target_arch = "x86_64")]
impl TapTerms4 {
    /// `window_tap` of the four pixels at tap (dx, dy) in the 32-bit lanes of `ok` (all-ones or zero): the
    /// same arithmetic in the same order, (c + dx gx) + dy gy rounded half away from zero, so the same source
    /// pixels (NONE outside `ok` and outside the source).
    ///
    /// # Safety
    /// The CPU must have AVX2, and the image must have fewer than 2^31 pixels.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn tap(
        &self,
        (dx, dy): (i64, i64),
        ok: std::arch::x86_64::__m128i,
        size: (usize, usize),
    ) -> std::arch::x86_64::__m128i {
        use std::arch::x86_64::*;
        let (ix, iy) = ((dx + 1) as usize, (dy + 1) as usize);
        let su = half_away4(_mm256_add_pd(self.xu[ix], self.yu[iy]));
        let sv = half_away4(_mm256_add_pd(self.xv[ix], self.yv[iy]));
        pixel_index4_lanes(su, sv, ok, size)
    }
}

/// `pixel_cost`'s costs from the window sums and counts of differing bits (0.5 where no source saw the window).
fn window_costs(out: &mut [f32], sum: &[u32], cnt: &[u32], bits: f32) {
    for ((o, &s), &c) in out.iter_mut().zip(sum).zip(cnt) {
        *o = if c > 0 {
            s as f32 / (c as f32 * bits)
        } else {
            0.5
        };
    }
}

/// One stage-1 pixel's costs over its planes from the sums and counts of differing bits: seen planes first, in
/// plane order; the unseen ones take their mean (0.5 when none is seen).
#[inline]
fn block_costs(out: &mut [f32], sum: impl Fn(usize) -> f32, count: &[u32], bits: f32) {
    let (mut seen_sum, mut seen) = (0f32, 0usize);
    for (k, o) in out.iter_mut().enumerate() {
        if count[k] > 0 {
            *o = sum(k) / (count[k] as f32 * bits);
            seen_sum += *o;
            seen += 1;
        }
    }
    let neutral = if seen == 0 {
        0.5
    } else {
        seen_sum / seen as f32
    };
    for (o, &n) in out.iter_mut().zip(count) {
        if n == 0 {
            *o = neutral;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use nalgebra::{Matrix3, Vector3};

    fn camera(tx: f64, w: u32, h: u32) -> Camera {
        Camera::new(
            Matrix3::new(
                40.0,
                0.0,
                w as f64 / 2.0,
                0.0,
                40.0,
                h as f64 / 2.0,
                0.0,
                0.0,
                1.0,
            ),
            Matrix3::identity(),
            Vector3::new(tx, 0.0, 0.0),
            w,
            h,
        )
    }

    /// A random-dot texture: census distinguishes every position.
    fn texture(h: usize, w: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..h * w)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32
            })
            .collect()
    }

    /// The per-pixel kernels the row kernels replaced: the references they must match bit for bit, with the
    /// per-pixel projection and lookup they used.
    impl CensusCodes {
        /// Differing bits between reference pixel (u, v) and source `s`'s pixel (x, y), None outside the source.
        #[inline]
        fn hamming_px_reference(
            &self,
            s: usize,
            (u, v): (usize, usize),
            (x, y): (i64, i64),
        ) -> Option<u32> {
            let (hh, ww) = self.size;
            if x < 0 || y < 0 || x >= ww as i64 || y >= hh as i64 {
                return None;
            }
            let c = self.channels;
            let p = (v * ww + u) * c;
            let q = (y as usize * ww + x as usize) * c;
            Some(
                self.codes[0][p..p + c]
                    .iter()
                    .zip(&self.codes[s + 1][q..q + c])
                    .map(|(a, b)| (a ^ b).count_ones())
                    .sum(),
            )
        }

        /// Differing bits between reference pixel (u, v) and source `s` (0 = the first source) at the nearest pixel
        /// of its projection at depth z through `warp`; None where the source does not see it.
        #[inline]
        fn hamming_reference(
            &self,
            s: usize,
            warp: &ViewWarp,
            a: &[f64; 3],
            (u, v): (usize, usize),
            z: f64,
        ) -> Option<u32> {
            let (su, sv) = warp.project(a, z)?;
            if !(su.is_finite() && sv.is_finite()) {
                return None;
            }
            self.hamming_px_reference(s, (u, v), (su.round() as i64, sv.round() as i64))
        }

        /// Census cost (d, H, W) in [0, 1] of per-pixel hypotheses `hyps` (d, H, W): the mean share of differing
        /// bits over the pixel's 3x3 window and the sources; 0.5 where no source sees the pixel. Three projections
        /// per pixel, plane and source instead of nine (the window through the warp's local affine map).
        fn pixel_cost_reference(&self, warps: &[ViewWarp], hyps: &[f32], d: usize) -> Vec<f32> {
            let (hh, ww) = self.size;
            let n = hh * ww;
            assert_eq!(hyps.len(), d * n, "census: hypotheses");
            let bits = BITS * self.channels as f32;
            let mut per = vec![0f32; n * d];
            per.par_chunks_mut(ww * d).enumerate().for_each(|(y, row)| {
                let (mut sum, mut cnt) = (vec![0u32; d], vec![0u32; d]);
                for x in 0..ww {
                    sum.iter_mut().for_each(|v| *v = 0);
                    cnt.iter_mut().for_each(|v| *v = 0);
                    let (xf, yf) = (x as f64, y as f64);
                    for (s, warp) in warps.iter().enumerate() {
                        // The window through the local affine map of the warp (the centre and its two neighbours'
                        // projections): exact for rectified pairs and to first order elsewhere.
                        let rays = [
                            warp.ray(xf, yf),
                            warp.ray(xf + 1.0, yf),
                            warp.ray(xf, yf + 1.0),
                        ];
                        for k in 0..d {
                            let z = hyps[k * n + y * ww + x] as f64;
                            let proj = |a: &[f64; 3]| {
                                warp.project(a, z)
                                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                            };
                            let (Some(c), Some(ex), Some(ey)) =
                                (proj(&rays[0]), proj(&rays[1]), proj(&rays[2]))
                            else {
                                continue;
                            };
                            let (gx, gy) = ((ex.0 - c.0, ex.1 - c.1), (ey.0 - c.0, ey.1 - c.1));
                            for dy in -1i64..=1 {
                                let wy = y as i64 + dy;
                                if wy < 0 || wy >= hh as i64 {
                                    continue;
                                }
                                for dx in -1i64..=1 {
                                    let wx = x as i64 + dx;
                                    if wx < 0 || wx >= ww as i64 {
                                        continue;
                                    }
                                    let (fx, fy) = (dx as f64, dy as f64);
                                    let su = (c.0 + fx * gx.0 + fy * gy.0).round() as i64;
                                    let sv = (c.1 + fx * gx.1 + fy * gy.1).round() as i64;
                                    let px = (wx as usize, wy as usize);
                                    if let Some(h) = self.hamming_px_reference(s, px, (su, sv)) {
                                        sum[k] += h;
                                        cnt[k] += 1;
                                    }
                                }
                            }
                        }
                    }
                    for k in 0..d {
                        row[x * d + k] = if cnt[k] > 0 {
                            sum[k] as f32 / (cnt[k] as f32 * bits)
                        } else {
                            0.5
                        };
                    }
                }
            });
            to_plane_major(&per, d, n)
        }

        /// Census cost (d, H/4, W/4) in [0, 1], row-major: the Hamming distance between the reference's codes and
        /// the source's at the nearest pixel of each full-resolution pixel's projection at each plane depth, as a
        /// share of the bits, averaged over the block's 16 pixels and the sources that see it. A plane no source
        /// sees at a pixel takes that pixel's mean over the planes that are seen (neutral), or 0.5 when none is.
        fn stage1_cost_reference(&self, warps: &[ViewWarp], planes: &[f32]) -> Vec<f32> {
            assert_eq!(
                self.codes.len(),
                warps.len() + 1,
                "census: one warp per source"
            );
            let (hh, ww) = self.size;
            let channels = self.channels;
            let bits = BITS * channels as f32;
            let (h, w, d) = (hh / 4, ww / 4, planes.len());
            let mut per_pixel = vec![0f32; h * w * d];
            per_pixel
                .par_chunks_mut(w * d)
                .enumerate()
                .for_each(|(y, row)| {
                    let mut sum = vec![0f32; d];
                    let mut count = vec![0u32; d];
                    for x in 0..w {
                        sum.iter_mut().for_each(|s| *s = 0.0);
                        count.iter_mut().for_each(|c| *c = 0);
                        for by in 0..4 {
                            let v = 4 * y + by;
                            for bx in 0..4 {
                                let u = 4 * x + bx;
                                for (s, warp) in warps.iter().enumerate() {
                                    let a = warp.ray(u as f64, v as f64);
                                    for (k, &z) in planes.iter().enumerate() {
                                        if let Some(diff) =
                                            self.hamming_reference(s, warp, &a, (u, v), z as f64)
                                        {
                                            sum[k] += diff as f32;
                                            count[k] += 1;
                                        }
                                    }
                                }
                            }
                        }
                        block_costs(&mut row[x * d..(x + 1) * d], |k| sum[k], &count, bits);
                    }
                });
            to_plane_major(&per_pixel, d, h * w)
        }
    }

    /// The per-pixel transform `census_transform` replaced (clamping every tap): the reference it must match.
    /// The reference: `census_pixel` at every pixel (the row kernels compare whole row segments instead).
    fn census_transform_per_pixel(gray: &[f32], h: usize, w: usize) -> Vec<u64> {
        (0..h * w)
            .map(|p| census_pixel(gray, (h, w), (p % w, p / w)))
            .collect()
    }

    #[test]
    fn row_census_equals_the_per_pixel_one_at_any_size() {
        // Odd sizes, images narrower and shorter than the window, ties (quantised values) and NaN-free noise.
        for (h, w, seed) in [
            (1, 1, 1),
            (2, 5, 2),
            (7, 7, 3),
            (6, 9, 4),
            (13, 3, 5),
            (31, 57, 6),
            (64, 80, 7),
            (5, 14, 8),
            (9, 37, 9),
        ] {
            let mut img = texture(h, w, seed);
            img.iter_mut().for_each(|v| *v = (*v / 2_097_152.0).floor());
            assert_eq!(
                census_transform(&img, h, w),
                census_transform_per_pixel(&img, h, w),
                "{h}x{w}"
            );
            // A view's codes: the channels' codes side by side per pixel (three channels, and the general case).
            for channels in [3, 1, 2] {
                let planes: Vec<Vec<f32>> = (0..channels)
                    .map(|c| texture(h, w, seed * 7 + c as u64))
                    .collect();
                let refs: Vec<&[f32]> = planes.iter().map(|p| &p[..]).collect();
                let per: Vec<Vec<u64>> = planes
                    .iter()
                    .map(|p| census_transform_per_pixel(p, h, w))
                    .collect();
                let want: Vec<u64> = (0..h * w)
                    .flat_map(|i| per.iter().map(move |c| c[i]))
                    .collect();
                assert_eq!(
                    view_codes(&refs, (h, w)),
                    want,
                    "view codes, {h}x{w}x{channels}"
                );
            }
        }
    }

    /// A reference, a source shifted and rotated a little, and one behind the reference (sees nothing).
    fn three_sources(hh: usize, ww: usize) -> Vec<ViewWarp> {
        let c0 = camera(0.0, ww as u32, hh as u32);
        let mut c1 = camera(0.4, ww as u32, hh as u32);
        c1.r = nalgebra::Rotation3::from_euler_angles(0.03, -0.05, 0.02).into_inner();
        let mut c2 = camera(-0.3, ww as u32, hh as u32);
        c2.t = Vector3::new(-0.3, 0.1, 0.2);
        let mut behind = camera(0.0, ww as u32, hh as u32);
        behind.r =
            nalgebra::Rotation3::from_euler_angles(0.0, std::f64::consts::PI, 0.0).into_inner();
        behind.t = Vector3::new(0.0, 0.0, -0.5);
        [c1, c2, behind]
            .iter()
            .map(|c| ViewWarp::new(&c0, c))
            .collect()
    }

    #[test]
    fn row_kernels_are_bit_identical_to_the_per_pixel_ones() {
        for (hh, ww, channels, seed) in [
            (32usize, 64usize, 3usize, 1u64),
            (12, 20, 1, 2),
            (4, 4, 2, 3),
            (36, 28, 3, 4),
            (20, 48, 3, 8),
            // Odd sizes (stage 1 uses the whole 4x4 blocks inside), a single column and a single row.
            (13, 17, 3, 5),
            (7, 1, 2, 6),
            (1, 9, 1, 7),
            // Two bands and two segments of both AVX2 kernels (stage 1: 6 block rows), the second of each partial.
            (27, 2 * WINDOW_SEGMENT - 26, 3, 9),
        ] {
            let warps = three_sources(hh, ww);
            let views: Vec<Vec<Vec<f32>>> = (0..4)
                .map(|v| {
                    (0..channels)
                        .map(|c| texture(hh, ww, seed * 10 + v * 3 + c as u64))
                        .collect()
                })
                .collect();
            let planes_of: Vec<Vec<&[f32]>> = views
                .iter()
                .map(|v| v.iter().map(|p| &p[..]).collect())
                .collect();
            let codes = CensusCodes::new(&planes_of, (hh, ww));
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let planes: Vec<f32> = (0..11).map(|k| 0.6 + 0.35 * k as f32).collect();
            let got = codes.stage1_cost(&warps, &planes);
            if hh >= 4 && ww >= 4 {
                let want = codes.stage1_cost_reference(&warps, &planes);
                assert_eq!(bits(&got), bits(&want), "stage 1, {hh}x{ww}x{channels}");
                // Every kernel this CPU has (AVX-512: three channels, width a multiple of 8).
                for kernel in codes.kernels() {
                    let got = codes.stage1_cost_with(&warps, &planes, kernel);
                    assert_eq!(bits(&got), bits(&want), "stage 1, {kernel:?}, {hh}x{ww}");
                }
            } else {
                // (The per-pixel kernel panicked here: a zero chunk size.)
                assert!(got.is_empty());
            }
            // Per-pixel hypotheses: smooth, plus noise, plus some behind every camera (negative).
            let d = 5;
            let mut rng = seed;
            let hyps: Vec<f32> = (0..d * hh * ww)
                .map(|i| {
                    rng = rng
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    let noise = (rng >> 40) as f32 / (1u64 << 24) as f32;
                    if i % 97 == 0 {
                        -1.0
                    } else {
                        1.0 + (i % ww) as f32 * 0.02 + noise
                    }
                })
                .collect();
            let got = codes.pixel_cost(&warps, &hyps, d);
            let want = codes.pixel_cost_reference(&warps, &hyps, d);
            assert_eq!(bits(&got), bits(&want), "stage 2, {hh}x{ww}x{channels}");
            for kernel in codes.kernels() {
                let got = codes.pixel_cost_with(&warps, &hyps, d, kernel);
                assert_eq!(bits(&got), bits(&want), "stage 2, {kernel:?}, {hh}x{ww}");
            }
            // The sources that see the reference are counted (not the neutral 0.5), the behind-source sees nothing.
            let seen = got.iter().filter(|&&c| c != 0.5).count();
            assert!(
                hh < 12 || seen > got.len() / 2,
                "{seen} of {} seen, {hh}x{ww} (at 4x4 the shifted sources see nothing)",
                got.len()
            );
            // (Negative hypotheses lie behind the reference, where the turned-round camera does see them.)
            let ahead: Vec<f32> = hyps.iter().map(|z| z.abs()).collect();
            for kernel in codes.kernels() {
                assert!(codes
                    .pixel_cost_with(&warps[2..], &ahead, d, kernel)
                    .iter()
                    .all(|&c| c == 0.5));
            }
        }
    }

    #[test]
    fn census_bits_follow_the_neighbours() {
        // A horizontal ramp: the left neighbours (dx < 0) are darker, the others not.
        let (h, w) = (7, 7);
        let g: Vec<f32> = (0..h * w).map(|i| (i % w) as f32).collect();
        let c = census_transform(&g, h, w);
        let mut want = 0u64;
        let mut i = 0;
        for dy in -RADIUS..=RADIUS {
            for dx in -RADIUS..=RADIUS {
                if dx == 0 && dy == 0 {
                    continue;
                }
                if dx < 0 {
                    want |= 1 << i;
                }
                i += 1;
            }
        }
        assert_eq!(c[3 * w + 3], want);
        assert_eq!(c[3 * w + 3].count_ones() as i64, RADIUS * (2 * RADIUS + 1));
    }

    #[test]
    fn cost_is_lowest_at_the_true_plane() {
        // A fronto-parallel plane at depth 2 seen by a camera shifted along x: the source image is the reference
        // shifted right by f * B / Z = 40 * 0.4 / 2 = 8 px.
        let (hh, ww) = (32usize, 64usize);
        let reference = texture(hh, ww, 7);
        let shift = 8usize;
        let source: Vec<f32> = (0..hh * ww)
            .map(|i| {
                let (y, x) = (i / ww, i % ww);
                if x >= shift {
                    reference[y * ww + x - shift]
                } else {
                    0.0
                }
            })
            .collect();
        let c0 = camera(0.0, ww as u32, hh as u32);
        let c1 = camera(0.4, ww as u32, hh as u32);
        // At depth 2 the reference pixel x is the source pixel x + 8.
        let warps = [ViewWarp::new(&c0, &c1)];
        let planes: Vec<f32> = (0..9).map(|k| 1.2 + 0.2 * k as f32).collect();
        let codes = CensusCodes::new(&[vec![&reference[..]], vec![&source[..]]], (hh, ww));
        let cost = codes.stage1_cost(&warps, &planes);
        let (h, w) = (hh / 4, ww / 4);
        assert_eq!(cost.len(), planes.len() * h * w);
        let true_k = 4; // depth 2.0
        let mut checked = 0;
        for y in 1..h - 1 {
            for x in 1..w - 3 {
                let p = y * w + x;
                let best = (0..planes.len())
                    .min_by(|&a, &b| cost[a * h * w + p].total_cmp(&cost[b * h * w + p]))
                    .unwrap();
                assert_eq!(best, true_k, "pixel ({x}, {y})");
                assert!(
                    cost[true_k * h * w + p] < 0.05,
                    "{}",
                    cost[true_k * h * w + p]
                );
                checked += 1;
            }
        }
        assert!(checked > 50);
    }

    /// `edge_aware_upsample` as it was, pixel by pixel: nine lookups per pixel, candidate and source.
    fn edge_aware_per_pixel(
        codes: &CensusCodes,
        stage1: &[f32],
        (h, w): (usize, usize),
        warps: &[ViewWarp],
        tolerance: f32,
    ) -> Vec<f32> {
        let (hh, ww) = codes.size;
        let mut up = upsample4(stage1, h, w);
        for y in 0..hh {
            let (y0, y1, _) = upsample4_taps(y, h);
            for x in 0..ww {
                let (x0, x1, _) = upsample4_taps(x, w);
                let cand = [
                    stage1[y0 * w + x0],
                    stage1[y0 * w + x1],
                    stage1[y1 * w + x0],
                    stage1[y1 * w + x1],
                ];
                let lo = cand.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = cand.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                if !(hi - lo > tolerance) {
                    continue;
                }
                let mut best = (f64::INFINITY, up[y * ww + x]);
                for &z in &cand {
                    let (mut sum, mut n) = (0u64, 0u64);
                    for wy in y.saturating_sub(1)..(y + 2).min(hh) {
                        for wx in x.saturating_sub(1)..(x + 2).min(ww) {
                            for (s, warp) in warps.iter().enumerate() {
                                let a = warp.ray(wx as f64, wy as f64);
                                if let Some(d) = codes.hamming(s, warp, &a, (wx, wy), z as f64) {
                                    sum += d as u64;
                                    n += 1;
                                }
                            }
                        }
                    }
                    if n > 0 && (sum as f64 / n as f64) < best.0 {
                        best = (sum as f64 / n as f64, z);
                    }
                }
                up[y * ww + x] = best.1;
            }
        }
        up
    }

    /// Rounding cases, a multiple of 8: halves, their neighbours one ulp either side, signed zeros, large values,
    /// NaN, infinities.
    fn rounding_cases() -> Vec<f64> {
        let mut xs = vec![
            0.0,
            -0.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
            -1e300,
        ];
        for k in [
            0.0f64,
            1.0,
            2.0,
            3.0,
            7.0,
            1023.0,
            4096.0,
            2f64.powi(51),
            2f64.powi(52),
        ] {
            for h in [k + 0.5, -(k + 0.5)] {
                xs.extend([
                    h,
                    f64::from_bits(h.to_bits() - 1),
                    f64::from_bits(h.to_bits() + 1),
                ]);
            }
            xs.extend([k, -k, 0.49999999999999994, -0.49999999999999994]);
        }
        while !xs.len().is_multiple_of(8) {
            xs.push(0.25);
        }
        xs
    }

    /// Depths of a row of n pixels that project, lie behind, are zero or are not finite.
    fn affine_depths(n: usize) -> Vec<f32> {
        (0..n)
            .map(|x| match x % 11 {
                3 => -1.0,
                5 => 0.0,
                7 => f32::NAN,
                9 => f32::INFINITY,
                _ => 0.7 + 0.13 * x as f32,
            })
            .collect()
    }

    /// Rows (v, depth) of `nearest_row` checks: the first, middle and last, behind the camera, nearly zero.
    fn nearest_row_cases(hh: usize) -> [(usize, f64); 5] {
        [
            (0usize, 0.8),
            (hh / 2, 1.7),
            (hh - 1, 3.1),
            (1, -0.5),
            (2, 1e-12),
        ]
    }

    /// The integer bounds of `pixel_index4_lanes` are the scalar tests' (`window_tap`, `nearest_pixel`) at every
    /// kind of rounded coordinate: inside, -0, just outside either end, beyond the i32 and u32 ranges, infinite,
    /// NaN, with the lane switched on and off.
    #[test]
    fn integer_pixel_bounds_are_the_scalar_ones() {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            if !std::arch::is_x86_feature_detected!("avx2") {
                eprintln!("skipped: no AVX2 on this CPU");
                return;
            }
            let (hh, ww) = (7usize, 13usize);
            let mut coords: Vec<f64> = rounding_cases().iter().map(|x| x.round()).collect();
            coords.extend([
                -1.0,
                1.0,
                6.0,
                7.0,
                12.0,
                13.0,
                14.0,
                2147483647.0,
                2147483648.0,
                4294967295.0,
                4294967296.0,
                4294967309.0,
                -2147483648.0,
                -2147483649.0,
                -4294967296.0,
            ]);
            let scalar = |su: f64, sv: f64, ok: bool| {
                if ok && su >= 0.0 && su < ww as f64 && sv >= 0.0 && sv < hh as f64 {
                    sv as u32 * ww as u32 + su as u32
                } else {
                    NONE
                }
            };
            for (i, &sv) in coords.iter().enumerate() {
                for us in coords.chunks(4) {
                    let mut su = [0.0f64; 4];
                    su[..us.len()].copy_from_slice(us);
                    let ok = [i % 3 != 0, true, i % 2 == 0, true];
                    let mut got = [0u32; 4];
                    // SAFETY: AVX2 checked above; four lanes in and out.
                    unsafe {
                        let lane = |b: bool| if b { -1i32 } else { 0 };
                        let mask =
                            _mm_set_epi32(lane(ok[3]), lane(ok[2]), lane(ok[1]), lane(ok[0]));
                        let idx = pixel_index4_lanes(
                            _mm256_loadu_pd(su.as_ptr()),
                            _mm256_set1_pd(sv),
                            mask,
                            (hh, ww),
                        );
                        _mm_storeu_si128(got.as_mut_ptr() as *mut __m128i, idx);
                    }
                    for l in 0..4 {
                        assert_eq!(
                            got[l],
                            scalar(su[l], sv, ok[l]),
                            "({:e}, {sv:e}), lane on: {}",
                            su[l],
                            ok[l]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn avx2_projections_are_the_scalar_ones() {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            if !std::arch::is_x86_feature_detected!("avx2") {
                eprintln!("skipped: no AVX2 on this CPU");
                return;
            }
            // Popcounts: all-zero, all-one and random codes, each lane's three channels against the reference's,
            // lanes not seen left out.
            let mut rng = 0x2545f4914f6cdd1du64;
            let mut next = || {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                rng
            };
            let source: Vec<u64> = (0..4 * 3 * 8)
                .map(|i| match i % 7 {
                    0 => 0,
                    1 => u64::MAX,
                    _ => next(),
                })
                .collect();
            let reference: Vec<u64> = (0..3 * 4).map(|_| next()).collect();
            for (q, seen) in [
                ([0i64, 5, 9, 31], [-1i64, -1, -1, -1]),
                ([3, 0, 17, 2], [0, -1, 0, -1]),
            ] {
                let mut got = [0u64; 4];
                // SAFETY: AVX2 checked above; the seen lanes index source pixels (32 of them).
                unsafe {
                    let bits = differing_bits4(
                        source.as_ptr() as *const i64,
                        _mm256_loadu_si256(q.as_ptr() as *const __m256i),
                        _mm256_loadu_si256(seen.as_ptr() as *const __m256i),
                        |c| _mm256_loadu_si256(reference[4 * c..].as_ptr() as *const __m256i),
                    );
                    _mm256_storeu_si256(got.as_mut_ptr() as *mut __m256i, bits);
                }
                for lane in 0..4 {
                    if seen[lane] == 0 {
                        continue;
                    }
                    let want: u32 = (0..3)
                        .map(|c| {
                            (reference[4 * c + lane] ^ source[3 * q[lane] as usize + c])
                                .count_ones()
                        })
                        .sum();
                    assert_eq!(got[lane], want as u64, "popcount, lane {lane}");
                }
            }
            for lanes in rounding_cases().chunks_exact(4) {
                let mut got = [0f64; 4];
                // SAFETY: AVX2 checked above; four lanes in and out.
                unsafe {
                    _mm256_storeu_pd(
                        got.as_mut_ptr(),
                        round_half_away4(_mm256_loadu_pd(lanes.as_ptr())),
                    )
                };
                for (g, x) in got.iter().zip(lanes) {
                    assert_eq!(g.to_bits(), x.round().to_bits(), "round({x:e})");
                }
            }
            // The kernels skip the truncation: the truncating conversion gives the same integers, at the i32
            // limits, NaN and infinities included.
            let mut xs = rounding_cases();
            for k in [2f64.powi(31), 2f64.powi(31) - 1.0, 2f64.powi(31) + 1.0] {
                for h in [k, k + 0.5, k - 0.5, -k, -k + 0.5, -k - 0.5] {
                    xs.extend([
                        h,
                        f64::from_bits(h.to_bits() - 1),
                        f64::from_bits(h.to_bits() + 1),
                    ]);
                }
            }
            use rand::{Rng, SeedableRng};
            let mut rng = rand::rngs::StdRng::seed_from_u64(7);
            xs.extend((0..4000).map(|_| rng.random_range(-2000.0..2000.0)));
            while !xs.len().is_multiple_of(4) {
                xs.push(0.5);
            }
            for lanes in xs.chunks_exact(4) {
                let (mut got, mut want) = ([0i32; 4], [0i32; 4]);
                // SAFETY: AVX2 checked above; four lanes in and out.
                unsafe {
                    let x = _mm256_loadu_pd(lanes.as_ptr());
                    _mm_storeu_si128(
                        got.as_mut_ptr() as *mut __m128i,
                        _mm256_cvttpd_epi32(half_away4(x)),
                    );
                    _mm_storeu_si128(
                        want.as_mut_ptr() as *mut __m128i,
                        _mm256_cvttpd_epi32(round_half_away4(x)),
                    );
                }
                assert_eq!(got, want, "{lanes:?}");
            }
            // Whole rows with tails (widths 3, 13: not a multiple of 4), through warps that see, shift and
            // look away; the affine maps over the whole row, tail included.
            for (hh, ww) in [(9usize, 13usize), (16, 24), (5, 3), (30, 8), (7, 1)] {
                let warps = three_sources(hh, ww);
                for warp in &warps {
                    for (v, z) in nearest_row_cases(hh) {
                        let (mut want, mut got) = (vec![0u32; ww], vec![1u32; ww]);
                        nearest_row(warp, (v.min(hh - 1), 0), z, (hh, ww), &mut want);
                        // SAFETY: AVX2 checked above; a small image.
                        unsafe {
                            nearest_row_avx2(warp, (v.min(hh - 1), 0), z, (hh, ww), &mut got)
                        };
                        assert_eq!(got, want, "nearest row {v} at {z}, {hh}x{ww}");
                        // From a later column (a segment of the row).
                        for u0 in [1, ww / 2, ww - 1] {
                            let mut part = vec![1u32; ww - u0];
                            // SAFETY: as above.
                            unsafe {
                                nearest_row_avx2(warp, (v.min(hh - 1), u0), z, (hh, ww), &mut part)
                            };
                            assert_eq!(part, want[u0..], "nearest row {v} from {u0}, {hh}x{ww}");
                        }
                    }
                    let zs = affine_depths(ww);
                    for y in [0, hh / 2, hh - 1] {
                        let (mut want, mut got) = (AffineRow::new(ww), AffineRow::new(ww));
                        local_affine_row(warp, y, &zs, &mut want);
                        // SAFETY: AVX2 checked above; zs is as long as the rows.
                        unsafe { local_affine_row_avx2(warp, y, &zs, 0..ww, &mut got) };
                        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        for (g, w) in [
                            (&got.cu, &want.cu),
                            (&got.cv, &want.cv),
                            (&got.gxu, &want.gxu),
                            (&got.gxv, &want.gxv),
                            (&got.gyu, &want.gyu),
                            (&got.gyv, &want.gyv),
                        ] {
                            assert_eq!(bits(g), bits(w), "affine row {y}, {hh}x{ww}");
                        }
                        assert_eq!(got.valid, want.valid, "validity, row {y}");
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                let mut taps = vec![0u32; ww];
                                window_tap_row(&want, (dx, dy), (hh, ww), &mut taps);
                                for j in (0..ww / 4 * 4).step_by(4) {
                                    let lane = |i: usize| if got.valid[j + i] { -1i32 } else { 0 };
                                    let mut lanes = [0u32; 4];
                                    // SAFETY: AVX2 checked above; j + 4 <= the row's length.
                                    unsafe {
                                        let ok = _mm_set_epi32(lane(3), lane(2), lane(1), lane(0));
                                        let idx = Affine4::load(&got, j).terms().tap(
                                            (dx, dy),
                                            ok,
                                            (hh, ww),
                                        );
                                        _mm_storeu_si128(lanes.as_mut_ptr() as *mut __m128i, idx)
                                    };
                                    assert_eq!(
                                        lanes[..],
                                        taps[j..j + 4],
                                        "tap ({dx}, {dy}) at {j}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn vector_projections_are_the_scalar_ones() {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            if !std::arch::is_x86_feature_detected!("avx512f") {
                eprintln!("skipped: no AVX-512 F on this CPU");
                return;
            }
            let xs = rounding_cases();
            for lanes in xs.chunks_exact(8) {
                let mut got = [0f64; 8];
                // SAFETY: AVX-512 F checked above; eight lanes in and out.
                unsafe {
                    _mm512_storeu_pd(
                        got.as_mut_ptr(),
                        round_half_away(_mm512_loadu_pd(lanes.as_ptr())),
                    )
                };
                for (g, x) in got.iter().zip(lanes) {
                    assert_eq!(g.to_bits(), x.round().to_bits(), "round({x:e})");
                }
            }
            // Whole rows, with tails, through warps that see, shift and look away.
            for (hh, ww) in [(9usize, 13usize), (16, 24), (5, 3), (30, 8)] {
                let warps = three_sources(hh, ww);
                for warp in &warps {
                    for (v, z) in nearest_row_cases(hh) {
                        let (mut want, mut got) = (vec![0u32; ww], vec![1u32; ww]);
                        nearest_row(warp, (v, 0), z, (hh, ww), &mut want);
                        // SAFETY: AVX-512 F checked above.
                        unsafe { nearest_row_avx512(warp, v, z, (hh, ww), &mut got) };
                        assert_eq!(got, want, "nearest row {v} at {z}, {hh}x{ww}");
                    }
                    // Local affine maps at depths that project, lie behind, are zero or not finite.
                    let n8 = ww / 8 * 8;
                    if n8 == 0 {
                        continue;
                    }
                    let zs = affine_depths(n8);
                    for y in [0, hh / 2, hh - 1] {
                        let (mut want, mut got) = (AffineRow::new(ww), AffineRow::new(ww));
                        local_affine_row(warp, y, &zs, &mut want);
                        // SAFETY: AVX-512 F checked above; zs is a multiple of 8 long, within the rows.
                        unsafe { local_affine_row_avx512(warp, y, &zs, &mut got) };
                        let bits =
                            |v: &[f64]| v[..n8].iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        for (g, w) in [
                            (&got.cu, &want.cu),
                            (&got.cv, &want.cv),
                            (&got.gxu, &want.gxu),
                            (&got.gxv, &want.gxv),
                            (&got.gyu, &want.gyu),
                            (&got.gyv, &want.gyv),
                        ] {
                            assert_eq!(bits(g), bits(w), "affine row {y}, {hh}x{ww}");
                        }
                        let lanes: Vec<bool> = (0..n8)
                            .map(|x| got.valid_lanes[x / 8] >> (x % 8) & 1 == 1)
                            .collect();
                        assert_eq!(lanes[..], want.valid[..n8], "validity, row {y}");
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                let mut taps = vec![0u32; ww];
                                window_tap_row(&want, (dx, dy), (hh, ww), &mut taps);
                                for j in (0..n8).step_by(8) {
                                    let mut lanes = [0u32; 8];
                                    // SAFETY: AVX-512 F checked above; j + 8 <= the row's length.
                                    unsafe {
                                        _mm256_storeu_si256(
                                            lanes.as_mut_ptr() as *mut __m256i,
                                            affine_taps_avx512(
                                                &got,
                                                j,
                                                got.valid_lanes[j / 8],
                                                (dx, dy),
                                                (hh, ww),
                                            ),
                                        )
                                    };
                                    assert_eq!(
                                        lanes[..],
                                        taps[j..j + 8],
                                        "tap ({dx}, {dy}) at {j}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn grouped_edge_aware_upsampling_is_the_per_pixel_one() {
        // Random stage-1 depths (many edges, repeated candidates from a few levels), two sources, one of them
        // seeing only part of the reference; sizes down to one stage-1 pixel.
        for (h, w, seed) in [(6usize, 9usize, 1u64), (1, 1, 2), (3, 2, 3), (8, 16, 4)] {
            let (hh, ww) = (4 * h, 4 * w);
            let images = [
                texture(hh, ww, seed),
                texture(hh, ww, seed + 10),
                texture(hh, ww, seed + 20),
            ];
            let codes = CensusCodes::new(
                &[
                    vec![&images[0][..]],
                    vec![&images[1][..]],
                    vec![&images[2][..]],
                ],
                (hh, ww),
            );
            let c0 = camera(0.0, ww as u32, hh as u32);
            let warps = [
                ViewWarp::new(&c0, &camera(0.3, ww as u32, hh as u32)),
                ViewWarp::new(&c0, &camera(-2.5, ww as u32, hh as u32)),
            ];
            let levels = [1.5f32, 2.0, 2.5, 4.0];
            let stage1: Vec<f32> = texture(h, w, seed + 30)
                .iter()
                .map(|v| levels[*v as usize % 4])
                .collect();
            let grouped = codes.edge_aware_upsample(&stage1, (h, w), &warps, 0.3);
            let reference = edge_aware_per_pixel(&codes, &stage1, (h, w), &warps, 0.3);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&grouped), bits(&reference), "{h}x{w}");
        }
    }

    #[test]
    fn edge_aware_upsampling_keeps_a_depth_edge_that_bilinear_blends() {
        // A foreground strip (depth 2, columns 26..42) before a background (depth 4), rendered into the source by
        // forward warping (source x = reference x + 16 / z, the nearer surface wins).
        let (hh, ww) = (32usize, 64usize);
        let reference = texture(hh, ww, 11);
        let depth = |x: usize| if (26..42).contains(&x) { 2.0f32 } else { 4.0 };
        let mut source = texture(hh, ww, 12);
        let mut zbuf = vec![f32::INFINITY; hh * ww];
        for y in 0..hh {
            for x in 0..ww {
                let z = depth(x);
                let sx = x + (16.0 / z) as usize;
                if sx < ww && z < zbuf[y * ww + sx] {
                    zbuf[y * ww + sx] = z;
                    source[y * ww + sx] = reference[y * ww + x];
                }
            }
        }
        let c0 = camera(0.0, ww as u32, hh as u32);
        let c1 = camera(0.4, ww as u32, hh as u32);
        let warps = [ViewWarp::new(&c0, &c1)];
        let codes = CensusCodes::new(&[vec![&reference[..]], vec![&source[..]]], (hh, ww));
        let (h, w) = (hh / 4, ww / 4);
        // The ideal stage-1 map: each block's depth at its centre.
        let stage1: Vec<f32> = (0..h * w).map(|p| depth(4 * (p % w) + 2)).collect();
        let sharp = codes.edge_aware_upsample(&stage1, (h, w), &warps, 0.5);
        let blend = upsample4(&stage1, h, w);
        let (mut n, mut sharp_ok, mut blend_ok) = (0, 0, 0);
        for y in 4..hh - 4 {
            for x in 20..48 {
                let gt = depth(x);
                n += 1;
                sharp_ok += ((sharp[y * ww + x] - gt).abs() < 1e-6) as usize;
                blend_ok += ((blend[y * ww + x] - gt).abs() < 1e-6) as usize;
            }
        }
        println!(
            "exact depth near the edges: edge-aware {sharp_ok} / {n}, bilinear {blend_ok} / {n}"
        );
        assert!(sharp_ok as f64 > 0.95 * n as f64, "{sharp_ok} / {n}");
        assert!(
            10 * (n - sharp_ok) <= n - blend_ok,
            "{sharp_ok} vs {blend_ok} of {n}"
        );
        // Away from edges (all four neighbours equal) both are the same.
        assert_eq!(sharp[16 * ww + 33], blend[16 * ww + 33]);
    }
}
