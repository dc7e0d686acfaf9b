//! A faster CPU conv2d for candle: a CustomOp2 (input, weight) that works tile by tile (a few output rows of one
//! image): the tile's im2col columns are built in cache and multiplied with the gemm crate (the one candle uses),
//! straight into the NCHW output; the backward pass rebuilds each tile's columns and does both gradient gemms
//! (weight: dy x cols^T, input: W^T x dy then col2im) in the same pass, so no (B, C*k*k, H*W) column tensor is ever
//! materialised and nothing goes through candle's slow conv backward (conv_transpose2d). Weights keep candle_nn's
//! names and shapes (`weight` (O, C, k, k), `bias` (O)), so model files do not depend on which convolution ran.
//! `set_stock_conv(true)` (or `MSDER_STOCK_CONV=1`) switches the network back to candle's conv2d, for checking and
//! for devices other than the CPU.

use super::{direct_conv, with_host_values};
use candle_core::{CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, Ordering};

/// Whether the forward pass keeps to im2col + gemm where the direct kernel would apply (tests compare the two).
static GEMM_CONV: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes the tiled convolution use im2col + gemm for every shape (true), or the direct kernel where it applies.
pub fn set_gemm_conv(gemm: bool) {
    GEMM_CONV.store(gemm, Ordering::Relaxed);
}

fn gemm_conv() -> bool {
    GEMM_CONV.load(Ordering::Relaxed)
}

/// 0 = not decided yet (read the environment), 1 = ours, 2 = stock candle.
static CONV_IMPL: AtomicU8 = AtomicU8::new(0);

/// Chooses candle's own conv2d (true) or the im2col + gemm one (false) for every network conv.
pub fn set_stock_conv(stock: bool) {
    CONV_IMPL.store(if stock { 2 } else { 1 }, Ordering::Relaxed);
}

pub fn stock_conv() -> bool {
    match CONV_IMPL.load(Ordering::Relaxed) {
        0 => {
            let stock = std::env::var("MSDER_STOCK_CONV").is_ok_and(|v| v == "1");
            set_stock_conv(stock);
            stock
        }
        v => v == 2,
    }
}

/// The geometry of one convolution: kernel, stride, zero padding (dilation 1, one group).
#[derive(Clone, Copy, Debug)]
pub struct TiledConv {
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
}

/// Floats in one tile's columns (C*k*k x pixels, 512 KiB): they stay in L2 next to the gemm's packed operands.
/// (Measured with `msder bench conv`: 2048 pixels for every shape was 10-20% slower on the wide layers.)
const TILE_COL_FLOATS: usize = 1 << 17;

/// A raw pointer shared by tasks (conv tiles, the variance cost's rows) that write disjoint parts of one buffer.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub(crate) *mut f32);
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// Through a method, so closures capture the Send + Sync wrapper and not the bare pointer field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

impl TiledConv {
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.padding - self.k) / self.stride + 1,
            (w + 2 * self.padding - self.k) / self.stride + 1,
        )
    }

    /// The output columns ox whose input column ox * stride + kx - padding lies inside 0..w.
    fn valid_cols(&self, kx: usize, w: usize, wo: usize) -> (usize, usize) {
        let p = self.padding as i64;
        let s = self.stride as i64;
        let lo = ((p - kx as i64).max(0) + s - 1) / s;
        let hi = ((w as i64 - 1 + p - kx as i64).div_euclid(s) + 1).clamp(0, wo as i64);
        (lo.min(wo as i64) as usize, hi.max(lo) as usize)
    }

    /// The CustomOp forward of both convolution ops: shapes checked, then `forward_tiles`.
    fn cpu_forward(
        &self,
        (xs, xl): (&CpuStorage, &Layout),
        (ws, wl): (&CpuStorage, &Layout),
        epilogue: Epilogue,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = xl.shape().dims4()?;
        let (o, wc, k, k2) = wl.shape().dims4()?;
        let biases = epilogue.bias.map_or(o, |bias| bias.len());
        let (ho, wo) = self.out_size(h, w);
        if epilogue
            .skip
            .is_some_and(|skip| skip.len() != b * o * ho * wo)
        {
            candle_core::bail!(
                "conv: the added tensor is not the output's shape {:?}",
                (b, o, ho, wo)
            );
        }
        if wc != c || k != self.k || k2 != self.k || biases != o {
            candle_core::bail!(
                "conv: weight {:?} ({biases} biases) does not fit input {:?}",
                wl.shape(),
                xl.shape()
            );
        }
        let x = slice_of(xs, xl, "input")?;
        let wt = slice_of(ws, wl, "weight")?;
        let y = self.forward_tiles(x, wt, (b, c, h, w), o, epilogue, !gemm_conv());
        Ok((CpuStorage::F32(y), Shape::from((b, o, ho, wo))))
    }

    /// The direct kernel over tiles: input (b, c, h, w) (stored at 1 / `upsample` of that size, nearest-upsampled
    /// as it is read), weight (o, c, k, k) -> (b, o, ho, wo), or (b, ho, wo, o) with `channels_last`.
    /// `direct_conv::applies` must hold.
    fn direct_tiles(
        &self,
        x: &[f32],
        wt: &[f32],
        (b, c, h, w): (usize, usize, usize, usize),
        o: usize,
        epilogue: Epilogue,
        (upsample, channels_last): (usize, bool),
    ) -> Vec<f32> {
        let (ho, wo) = self.out_size(h, w);
        let (ckk, hw) = (c * self.k * self.k, ho * wo);
        let image = c * (h / upsample) * (w / upsample);
        assert_eq!(x.len(), b * image, "conv: input size");
        let taps = direct_conv::taps_major(wt, o, ckk);
        // Every element is written by exactly one tile.
        let mut y: Vec<f32> = Vec::with_capacity(b * o * hw);
        #[allow(clippy::uninit_vec)]
        unsafe {
            y.set_len(b * o * hw)
        };
        let yp = SharedMut(y.as_mut_ptr());
        self.tiles(b, ho, wo, ckk)
            .into_par_iter()
            .for_each(|(bi, r0, r1)| {
                let conv = direct_conv::DirectConv {
                    x: &x[bi * image..(bi + 1) * image],
                    taps: &taps,
                    c,
                    h,
                    w,
                    o,
                    k: self.k,
                    stride: self.stride,
                    padding: self.padding,
                    epilogue: Epilogue {
                        skip: epilogue.skip.map(|s| &s[bi * o * hw..(bi + 1) * o * hw]),
                        ..epilogue
                    },
                    upsample,
                    channels_last,
                };
                // SAFETY: the caller checked `applies` (the CPU); tiles write disjoint rows of `y`.
                unsafe { conv.rows((r0, r1), yp.get().add(bi * o * hw)) };
            });
        y
    }

    /// The forward pass over tiles: input (b, c, h, w), weight (o, c, k, k) -> (b, o, ho, wo); `epilogue` adds a
    /// bias per output channel and a tensor (and applies a ReLU) to each tile after its gemm. With `allow_direct`, the
    /// shapes `direct_conv` covers go through it instead of im2col + gemm (the same bits).
    fn forward_tiles(
        &self,
        x: &[f32],
        wt: &[f32],
        (b, c, h, w): (usize, usize, usize, usize),
        o: usize,
        epilogue: Epilogue,
        allow_direct: bool,
    ) -> Vec<f32> {
        let (ho, wo) = self.out_size(h, w);
        let (ckk, hw) = (c * self.k * self.k, ho * wo);
        if allow_direct && direct_conv::applies(o, ckk, self.stride, self.k) {
            return self.direct_tiles(x, wt, (b, c, h, w), o, epilogue, (1, false));
        }
        // Every element is written by exactly one tile's gemm (which does not read its destination), so the
        // buffer needs no zeroing first.
        let mut y: Vec<f32> = Vec::with_capacity(b * o * hw);
        #[allow(clippy::uninit_vec)]
        unsafe {
            y.set_len(b * o * hw)
        };
        let yp = SharedMut(y.as_mut_ptr());
        let single_direct = allow_direct && o == 1 && direct_conv::available();
        self.tiles(b, ho, wo, ckk)
            .into_par_iter()
            .for_each(|(bi, r0, r1)| {
                let t = (r1 - r0) * wo;
                if o == 1 && self.stride == 1 {
                    // One output channel: a gemm with one column wastes most of its microkernel, so each output
                    // row is accumulated directly, one shifted input row per tap.
                    // SAFETY: tiles write disjoint rows of `y`.
                    let rows = unsafe {
                        std::slice::from_raw_parts_mut(yp.get().add(bi * hw + r0 * wo), t)
                    };
                    let image = &x[bi * c * h * w..(bi + 1) * c * h * w];
                    if single_direct {
                        let conv = direct_conv::DirectConv {
                            x: image,
                            taps: wt,
                            c,
                            h,
                            w,
                            o: 1,
                            k: self.k,
                            stride: 1,
                            padding: self.padding,
                            epilogue: Epilogue {
                                skip: epilogue.skip.map(|s| &s[bi * hw..(bi + 1) * hw]),
                                ..epilogue
                            },
                            upsample: 1,
                            channels_last: false,
                        };
                        // SAFETY: `single_direct` checked the CPU.
                        unsafe { conv.single_output_rows((r0, r1), rows) };
                        return;
                    }
                    self.single_output_rows((image, wt, (c, h, w), (r0, r1)), rows);
                } else {
                    with_scratch(ckk * t, 0, |cols, _| {
                        self.build_cols(
                            &x[bi * c * h * w..(bi + 1) * c * h * w],
                            c,
                            h,
                            w,
                            wo,
                            (r0, r1),
                            cols,
                        );
                        // y[bi, o, r0*wo + i] (t x O) = cols^T (t x CKK) x W^T (CKK x O); tiles write disjoint pixels.
                        unsafe {
                            gemm::gemm(
                                t,
                                o,
                                ckk,
                                yp.get().add(bi * o * hw + r0 * wo),
                                hw as isize,
                                1,
                                false,
                                cols.as_ptr(),
                                t as isize,
                                1,
                                wt.as_ptr(),
                                ckk as isize,
                                1,
                                0.0,
                                1.0,
                                false,
                                false,
                                false,
                                gemm::Parallelism::None,
                            );
                        }
                    });
                }
                if !epilogue.is_identity() {
                    // Bias, added tensor and ReLU on the tile while it is in cache: the same `y + b`, `+ s` and
                    // `max(0)` as candle's broadcast_add, add and relu, without a pass over the whole output for each.
                    for oc in 0..o {
                        let at = bi * o * hw + oc * hw + r0 * wo;
                        let row = unsafe { std::slice::from_raw_parts_mut(yp.get().add(at), t) };
                        if let Some(bias) = epilogue.bias {
                            row.iter_mut().for_each(|v| *v += bias[oc]);
                        }
                        if let Some(skip) = epilogue.skip {
                            row.iter_mut()
                                .zip(&skip[at..at + t])
                                .for_each(|(v, s)| *v += s);
                        }
                        if epilogue.relu {
                            row.iter_mut().for_each(|v| *v = v.max(0f32));
                        }
                    }
                }
            });
        y
    }

    /// Output rows `rows` of a one-channel, stride-1 convolution of one image `x` (C, H, W) with weight `wt`
    /// (1, C, k, k), written to `out` (rows x Wo): per output row, each tap adds its weight times the shifted
    /// input row (vectorised; the same additions in the same order with or without AVX2).
    fn single_output_rows(&self, args: SingleOutputArgs, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked above).
            return unsafe { self.single_output_rows_avx2(args, out) };
        }
        self.single_output_rows_body(args, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn single_output_rows_avx2(&self, args: SingleOutputArgs, out: &mut [f32]) {
        self.single_output_rows_body(args, out)
    }

    #[inline(always)]
    fn single_output_rows_body(&self, (x, wt, (c, h, w), rows): SingleOutputArgs, out: &mut [f32]) {
        let (k, p) = (self.k, self.padding as i64);
        let wo = self.out_size(h, w).1;
        for (oy, dst) in (rows.0..rows.1).zip(out.chunks_exact_mut(wo)) {
            dst.fill(0.0);
            for ci in 0..c {
                for ky in 0..k {
                    let iy = oy as i64 + ky as i64 - p;
                    if iy < 0 || iy >= h as i64 {
                        continue;
                    }
                    let src = &x[(ci * h + iy as usize) * w..(ci * h + iy as usize + 1) * w];
                    for kx in 0..k {
                        let (x0, x1) = self.valid_cols(kx, w, wo);
                        if x1 <= x0 {
                            continue;
                        }
                        let wv = wt[(ci * k + ky) * k + kx];
                        let off = (x0 as i64 + kx as i64 - p) as usize;
                        for (d, v) in dst[x0..x1].iter_mut().zip(&src[off..off + (x1 - x0)]) {
                            *d += wv * v;
                        }
                    }
                }
            }
        }
    }

    /// Output rows per tile: about TILE_COL_FLOATS / ckk pixels, and at least enough rows that tiles two apart never touch
    /// the same input rows (the backward pass scatters even tiles, then odd ones).
    fn tile_rows(&self, wo: usize, ho: usize, ckk: usize) -> usize {
        let min_rows = self.k.div_ceil(self.stride).max(1);
        let pixels = (TILE_COL_FLOATS / ckk.max(1)).clamp(256, 4096);
        pixels.div_ceil(wo.max(1)).max(min_rows).min(ho.max(1))
    }

    #[allow(clippy::too_many_arguments)]
    /// The columns of output rows oy0..oy1 of one image plane set `x` (C, H, W): row (c, ky, kx), column = pixel.
    fn build_cols(
        &self,
        x: &[f32],
        c: usize,
        h: usize,
        w: usize,
        wo: usize,
        rows: (usize, usize),
        cols: &mut [f32],
    ) {
        let (k, kk) = (self.k, self.k * self.k);
        let t = (rows.1 - rows.0) * wo;
        let s = self.stride;
        // Stride > 1: each input row is first split into its `s` column phases (phase q holds columns q, q+s, ...),
        // so every tap copies one contiguous run, as for stride 1, instead of a strided gather per element.
        let mut phases = vec![0f32; if s > 1 { w + s } else { 0 }];
        let phase_len = w.div_ceil(s);
        for ci in 0..c {
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            for ky in 0..k {
                for (j, oy) in (rows.0..rows.1).enumerate() {
                    let iy = (oy * s + ky) as i64 - self.padding as i64;
                    let inside = iy >= 0 && (iy as usize) < h;
                    let src = if inside {
                        &plane[iy as usize * w..(iy as usize + 1) * w]
                    } else {
                        &plane[..0]
                    };
                    if inside && s == 2 {
                        let (even, odd) = phases.split_at_mut(phase_len);
                        let pairs = src.chunks_exact(2);
                        if let [last] = pairs.remainder() {
                            even[w / 2] = *last;
                        }
                        for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
                            *e = pair[0];
                            *o = pair[1];
                        }
                    } else if inside && s > 2 {
                        for q in 0..s {
                            let dst = &mut phases[q * phase_len..(q + 1) * phase_len];
                            for (v, x) in dst.iter_mut().zip(src.iter().skip(q).step_by(s)) {
                                *v = *x;
                            }
                        }
                    }
                    for kx in 0..k {
                        let r = ci * kk + ky * k + kx;
                        let d = &mut cols[r * t + j * wo..r * t + (j + 1) * wo];
                        if !inside {
                            d.fill(0.0);
                            continue;
                        }
                        let (x0, x1) = self.valid_cols(kx, w, wo);
                        d[..x0].fill(0.0);
                        d[x1..].fill(0.0);
                        if x1 <= x0 {
                            continue;
                        }
                        // Input column of output column ox: ox * s + e.
                        let e = kx as i64 - self.padding as i64;
                        let (q, shift) = (e.rem_euclid(s as i64) as usize, e.div_euclid(s as i64));
                        let off = (x0 as i64 + shift) as usize;
                        let run = if s == 1 {
                            &src[off..off + (x1 - x0)]
                        } else {
                            &phases[q * phase_len + off..q * phase_len + off + (x1 - x0)]
                        };
                        d[x0..x1].copy_from_slice(run);
                    }
                }
            }
        }
    }

    /// Adds the column gradients of output rows `rows` into the input gradient `gx` (C, H, W) of one image.
    #[allow(clippy::too_many_arguments)]
    unsafe fn scatter_cols(
        &self,
        gcols: &[f32],
        gx: *mut f32,
        c: usize,
        h: usize,
        w: usize,
        wo: usize,
        rows: (usize, usize),
    ) {
        let (k, kk) = (self.k, self.k * self.k);
        let t = (rows.1 - rows.0) * wo;
        let s = self.stride;
        // Stride 2: the taps of one input row are summed into its two column phases (contiguous, vectorised
        // adds), which are then interleaved into the row once.
        let phase_len = w.div_ceil(2);
        let mut phases = vec![0f32; if s == 2 { 2 * phase_len } else { 0 }];
        for ci in 0..c {
            for ky in 0..k {
                for (j, oy) in (rows.0..rows.1).enumerate() {
                    let iy = (oy * s + ky) as i64 - self.padding as i64;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    let dst = gx.add(ci * h * w + iy as usize * w);
                    if s == 2 {
                        phases.fill(0.0);
                    }
                    for kx in 0..k {
                        let r = ci * kk + ky * k + kx;
                        let (x0, x1) = self.valid_cols(kx, w, wo);
                        if x1 <= x0 {
                            continue;
                        }
                        let src = &gcols[r * t + j * wo + x0..r * t + j * wo + x1];
                        let e = kx as i64 - self.padding as i64;
                        if s == 1 {
                            let d = std::slice::from_raw_parts_mut(
                                dst.add((x0 as i64 + e) as usize),
                                x1 - x0,
                            );
                            for (d, v) in d.iter_mut().zip(src) {
                                *d += v;
                            }
                        } else if s == 2 {
                            let (q, shift) = (e.rem_euclid(2) as usize, e.div_euclid(2));
                            let off = q * phase_len + (x0 as i64 + shift) as usize;
                            for (d, v) in phases[off..off + (x1 - x0)].iter_mut().zip(src) {
                                *d += v;
                            }
                        } else {
                            for (i, v) in src.iter().enumerate() {
                                *dst.add((((x0 + i) * s) as i64 + e) as usize) += v;
                            }
                        }
                    }
                    if s == 2 {
                        let row = std::slice::from_raw_parts_mut(dst, w);
                        let (even, odd) = phases.split_at(phase_len);
                        let mut pairs = row.chunks_exact_mut(2);
                        for ((pair, e), o) in (&mut pairs).zip(even).zip(odd) {
                            pair[0] += e;
                            pair[1] += o;
                        }
                        if let [last] = pairs.into_remainder() {
                            *last += even[w / 2];
                        }
                    }
                }
            }
        }
    }

    /// The tiles (image, first output row, end row) of a (B, ., Ho, Wo) output.
    fn tiles(&self, b: usize, ho: usize, wo: usize, ckk: usize) -> Vec<(usize, usize, usize)> {
        let rows = self.tile_rows(wo, ho, ckk);
        (0..b)
            .flat_map(|bi| {
                (0..ho)
                    .step_by(rows)
                    .map(move |r| (bi, r, (r + rows).min(ho)))
            })
            .collect()
    }
}

/// `TiledConv::single_output_rows`'s input: one image (C, H, W), the weight (1, C, k, k), (C, H, W), and the
/// output rows.
type SingleOutputArgs<'a> = (&'a [f32], &'a [f32], (usize, usize, usize), (usize, usize));

thread_local! {
    /// Per-thread column buffers, kept between calls: fresh ones per tile would be zeroed (memset) every time, and
    /// build_cols and the gemms overwrite every element anyway.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// Runs `f` on this thread's two scratch buffers of `na` and `nb` floats (stale contents: callers overwrite them).
/// `f` must not re-enter rayon (a stolen task would borrow the same buffers).
pub(super) fn with_scratch<R>(
    na: usize,
    nb: usize,
    f: impl FnOnce(&mut [f32], &mut [f32]) -> R,
) -> R {
    SCRATCH.with(|cell| {
        let mut bufs = cell.borrow_mut();
        let (a, b) = &mut *bufs;
        for (buf, n) in [(&mut *a, na), (&mut *b, nb)] {
            if buf.len() < n {
                buf.resize(n, 0.0);
            }
        }
        f(&mut a[..na], &mut b[..nb])
    })
}

fn slice_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, e)) => Ok(&s.as_slice::<f32>()?[a..e]),
        None => candle_core::bail!("conv: {what} must be contiguous"),
    }
}

impl CustomOp2 for TiledConv {
    fn name(&self) -> &'static str {
        "msder-tiled-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_forward((xs, xl), (ws, wl), Epilogue::default())
    }

    fn bwd(
        &self,
        x: &Tensor,
        wt: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, c, h, w) = x.dims4()?;
        let (o, _, k, _) = wt.dims4()?;
        let (ho, wo) = self.out_size(h, w);
        let (ckk, hw) = (c * k * k, ho * wo);
        // Read the CPU buffers in place (x and dy are large: copying them would cost as much as a gemm).
        let (x, wt, gy) = (x.contiguous()?, wt.contiguous()?, gy.contiguous()?);
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = wt.storage_and_layout();
        let (gs, gl) = gy.storage_and_layout();
        let (
            candle_core::Storage::Cpu(xs),
            candle_core::Storage::Cpu(ws),
            candle_core::Storage::Cpu(gs),
        ) = (&*xs, &*ws, &*gs)
        else {
            candle_core::bail!("conv: the tiled convolution runs on the CPU only");
        };
        let xv = slice_of(xs, xl, "input")?;
        let wv = slice_of(ws, wl, "weight")?;
        let gyv = slice_of(gs, gl, "output gradient")?;
        let mut gx = vec![0f32; b * c * h * w];
        let gxp = SharedMut(gx.as_mut_ptr());
        let tiles = self.tiles(b, ho, wo, ckk);
        let rows = self.tile_rows(wo, ho, ckk);
        let mut gw = vec![0f32; o * ckk];
        // Even tiles, then odd: tiles of one parity never scatter into the same input rows.
        for parity in 0..2 {
            let mine: Vec<(usize, usize, usize)> = tiles
                .iter()
                .copied()
                .filter(|&(_, r0, _)| (r0 / rows) % 2 == parity)
                .collect();
            let part = mine
                .into_par_iter()
                .fold(
                    || vec![0f32; o * ckk],
                    |mut gw_part, (bi, r0, r1)| {
                        let t = (r1 - r0) * wo;
                        with_scratch(ckk * t, ckk * t, |cols, gcols| {
                            self.build_cols(
                                &xv[bi * c * h * w..(bi + 1) * c * h * w],
                                c,
                                h,
                                w,
                                wo,
                                (r0, r1),
                                cols,
                            );
                            let gyt = gyv[bi * o * hw + r0 * wo..].as_ptr();
                            unsafe {
                                // gW (O x CKK) += dy (O x t) x cols^T (t x CKK).
                                gemm::gemm(
                                    o,
                                    ckk,
                                    t,
                                    gw_part.as_mut_ptr(),
                                    1,
                                    ckk as isize,
                                    true,
                                    gyt,
                                    1,
                                    hw as isize,
                                    cols.as_ptr(),
                                    t as isize,
                                    1,
                                    1.0,
                                    1.0,
                                    false,
                                    false,
                                    false,
                                    gemm::Parallelism::None,
                                );
                                // dcols (CKK x t) = W^T (CKK x O) x dy (O x t), then col2im.
                                gemm::gemm(
                                    ckk,
                                    t,
                                    o,
                                    gcols.as_mut_ptr(),
                                    1,
                                    t as isize,
                                    false,
                                    wv.as_ptr(),
                                    ckk as isize,
                                    1,
                                    gyt,
                                    1,
                                    hw as isize,
                                    0.0,
                                    1.0,
                                    false,
                                    false,
                                    false,
                                    gemm::Parallelism::None,
                                );
                                self.scatter_cols(
                                    gcols,
                                    gxp.get().add(bi * c * h * w),
                                    c,
                                    h,
                                    w,
                                    wo,
                                    (r0, r1),
                                );
                            }
                        });
                        gw_part
                    },
                )
                .reduce(
                    || vec![0f32; o * ckk],
                    |mut a, b| {
                        for (x, y) in a.iter_mut().zip(&b) {
                            *x += y;
                        }
                        a
                    },
                );
            for (a, p) in gw.iter_mut().zip(&part) {
                *a += p;
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, (b, c, h, w), dev)?),
            Some(Tensor::from_vec(gw, (o, c, k, k), dev)?),
        ))
    }
}

/// What is done to each output of a convolution after its multiply-adds, in this order: `+ bias` (per output
/// channel), `+ skip` (a tensor of the output's shape), `max(0)`.
#[derive(Clone, Copy, Default)]
pub(super) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub skip: Option<&'a [f32]>,
    pub relu: bool,
}

impl Epilogue<'_> {
    fn is_identity(&self) -> bool {
        self.bias.is_none() && self.skip.is_none() && !self.relu
    }
}

/// Inference-only convolution with the bias, an optional added tensor and an optional ReLU applied tile by tile
/// (no gradient: used only when nothing is tracked).
struct FusedConv {
    conv: TiledConv,
    bias: Vec<f32>,
    skip: Option<Tensor>,
    relu: bool,
}

impl CustomOp2 for FusedConv {
    fn name(&self) -> &'static str {
        "msder-tiled-conv-bias"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let epilogue = Epilogue {
            bias: Some(&self.bias),
            skip: None,
            relu: self.relu,
        };
        match &self.skip {
            None => self.conv.cpu_forward((xs, xl), (ws, wl), epilogue),
            Some(skip) => with_host_values(&skip.contiguous()?, |sk| {
                let epilogue = Epilogue {
                    skip: Some(sk),
                    ..epilogue
                };
                self.conv.cpu_forward((xs, xl), (ws, wl), epilogue)
            })?,
        }
    }
}

/// A 2D convolution (dilation 1, one group) with candle_nn's parameter layout.
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
    stock: candle_nn::Conv2d,
}

impl Conv2d {
    pub fn new(weight: Tensor, bias: Option<Tensor>, stride: usize, padding: usize) -> Self {
        let cfg = candle_nn::Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        };
        let stock = candle_nn::Conv2d::new(weight.clone(), bias.clone(), cfg);
        Conv2d {
            weight,
            bias,
            stride,
            padding,
            stock,
        }
    }

    /// `k` x `k` conv with "same" padding for stride 1, initialised like candle_nn::conv2d.
    pub fn load(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = candle_nn::Conv2dConfig {
            padding: k / 2,
            stride,
            ..Default::default()
        };
        let c = candle_nn::conv2d(cin, cout, k, cfg, vb)?;
        Ok(Conv2d::new(
            c.weight().clone(),
            c.bias().cloned(),
            stride,
            k / 2,
        ))
    }
}

/// Adds the multiply-adds of a convolution (2 x B x O x C x k x k x Ho x Wo) to the running profile part.
fn count_flops(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<()> {
    let (b, c, h, w) = x.dims4()?;
    let (o, _, k, _) = weight.dims4()?;
    let (ho, wo) = TiledConv { k, stride, padding }.out_size(h, w);
    crate::profile::add_flops(2 * (b * o * c * k * k * ho * wo) as u64);
    Ok(())
}

impl Conv2d {
    /// `relu(conv(x))`: with the bias and the ReLU fused into the tiles at inference (same values as the
    /// separate ops).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        match self.forward_fused(x, None, true)? {
            Some(y) => {
                count_flops(x, &self.weight, self.stride, self.padding)?;
                Ok(y)
            }
            None => self.forward(x)?.relu(),
        }
    }

    /// `relu(conv(x) + skip)`: at inference the addition and the ReLU are done as each tile is written (same
    /// values as the separate ops), which saves two passes over a full-resolution tensor.
    pub fn forward_add_relu(&self, x: &Tensor, skip: &Tensor) -> Result<Tensor> {
        match self.forward_fused(x, Some(skip), true)? {
            Some(y) => {
                count_flops(x, &self.weight, self.stride, self.padding)?;
                Ok(y)
            }
            None => (self.forward(x)? + skip)?.relu(),
        }
    }

    /// Inference through the direct kernel on host values, where it applies (else None: the caller runs the
    /// tensor ops): `relu(conv(up(x)) + skip)` with `up` a nearest upsampling of x (B, C, h, w) by `upsample`
    /// (1: none), the output (B, O, Ho, Wo), or (B, Ho, Wo, O) with `channels_last`. Saves the passes over
    /// full-resolution tensors that the upsampling and a channels-last copy make.
    pub fn forward_direct(
        &self,
        x: &Tensor,
        (upsample, skip, relu): (usize, Option<&Tensor>, bool),
        channels_last: bool,
    ) -> Result<Option<(Vec<f32>, (usize, usize, usize, usize))>> {
        let (b, c, hl, wl) = x.dims4()?;
        let (o, wc, k, _) = self.weight.dims4()?;
        let Some(bias) = &self.bias else {
            return Ok(None);
        };
        let (h, w) = (hl * upsample.max(1), wl * upsample.max(1));
        let geometry = self.geometry()?;
        let (ho, wo) = geometry.out_size(h, w);
        if stock_conv()
            || gemm_conv()
            || wc != c
            || !x.device().is_cpu()
            || x.track_op()
            || self.weight.track_op()
            || bias.track_op()
            || (upsample > 1 && self.stride != 1)
            || (channels_last && skip.is_some())
            || skip.is_some_and(|s| s.track_op() || s.dims() != [b, o, ho, wo])
            || !direct_conv::applies(o, c * k * k, self.stride, k)
        {
            return Ok(None);
        }
        crate::profile::add_flops(2 * (b * o * c * k * k * ho * wo) as u64);
        let bias = bias.flatten_all()?.to_vec1::<f32>()?;
        let run = |sk: Option<&[f32]>| {
            with_host_values(&x.contiguous()?, |xv| {
                with_host_values(&self.weight.contiguous()?, |wv| {
                    let epilogue = Epilogue {
                        bias: Some(&bias),
                        skip: sk,
                        relu,
                    };
                    geometry.direct_tiles(
                        xv,
                        wv,
                        (b, c, h, w),
                        o,
                        epilogue,
                        (upsample.max(1), channels_last),
                    )
                })
            })?
        };
        let y = match skip {
            Some(s) => with_host_values(&s.contiguous()?, |sk| run(Some(sk)))??,
            None => run(None)?,
        };
        let dims = if channels_last {
            (b, ho, wo, o)
        } else {
            (b, o, ho, wo)
        };
        Ok(Some((y, dims)))
    }

    /// The fused path, when it applies: our conv on the CPU, a bias, and nothing to differentiate.
    fn forward_fused(
        &self,
        x: &Tensor,
        skip: Option<&Tensor>,
        relu: bool,
    ) -> Result<Option<Tensor>> {
        let Some(bias) = &self.bias else {
            return Ok(None);
        };
        if stock_conv()
            || !x.device().is_cpu()
            || x.track_op()
            || self.weight.track_op()
            || bias.track_op()
            || skip.is_some_and(|s| s.track_op() || !s.device().is_cpu())
        {
            return Ok(None);
        }
        let op = FusedConv {
            conv: self.geometry()?,
            bias: bias.flatten_all()?.to_vec1::<f32>()?,
            skip: skip.cloned(),
            relu,
        };
        Ok(Some(
            x.contiguous()?.apply_op2(&self.weight.contiguous()?, op)?,
        ))
    }

    fn geometry(&self) -> Result<TiledConv> {
        let (_, _, k, _) = self.weight.dims4()?;
        Ok(TiledConv {
            k,
            stride: self.stride,
            padding: self.padding,
        })
    }
}

/// A 3x3 kernel's taps folded for one output phase of a 2x nearest upsampling: output row 2i + a reads upsampled
/// rows 2i + a - 1 ..= 2i + a + 1, which are low-resolution rows i - 1 + a and i + a only (phase 0: taps 0 | 1 + 2;
/// phase 1: taps 0 + 1 | 2). Returns the two folded weights of `taps`.
fn fold_taps(taps: [f32; 3], phase: usize) -> [f32; 2] {
    if phase == 0 {
        [taps[0], taps[1] + taps[2]]
    } else {
        [taps[0] + taps[1], taps[2]]
    }
}

/// The 2x2 kernels (4 O, C, 2, 2) that compute a 3x3 conv of a 2x nearest-upsampled input at the low resolution:
/// kernel set 2a + b (O kernels) gives the output pixels (2i + a, 2j + b).
fn phase_weights(w: &[f32], o: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0f32; 4 * o * c * 4];
    for (a, b) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        for oc in 0..o {
            for ci in 0..c {
                let k = &w[(oc * c + ci) * 9..(oc * c + ci + 1) * 9];
                // Fold the columns of each kernel row, then the rows.
                let rows: Vec<[f32; 2]> = (0..3)
                    .map(|ky| fold_taps([k[ky * 3], k[ky * 3 + 1], k[ky * 3 + 2]], b))
                    .collect();
                let dst = &mut out[(((2 * a + b) * o + oc) * c + ci) * 4..][..4];
                for dx in 0..2 {
                    let [r0, r1] = fold_taps([rows[0][dx], rows[1][dx], rows[2][dx]], a);
                    dst[dx] = r0;
                    dst[2 + dx] = r1;
                }
            }
        }
    }
    out
}

/// The last step of `Conv2d::forward_upsampled_relu_add`: skip (B, O, H, W) += relu(phase + bias), the phases
/// (B, 4 O, H/2 + 1, W/2 + 1) interleaved into rows, written over the skip's storage.
struct InterleaveReluAdd {
    bias: Vec<f32>,
    /// (O, H, W).
    dims: (usize, usize, usize),
}

impl candle_core::InplaceOp2 for InterleaveReluAdd {
    fn name(&self) -> &'static str {
        "msder-interleave-relu-add"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (o, h, w) = self.dims;
        let (hl, wl) = (h / 2, w / 2);
        let (hp, wp) = (hl + 1, wl + 1);
        let (CpuStorage::F32(y), CpuStorage::F32(ph)) = (s1, s2) else {
            candle_core::bail!("interleave: f32 only");
        };
        let (Some((y0, y1)), Some((p0, p1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("interleave: contiguous tensors only");
        };
        let (y, ph) = (&mut y[y0..y1], &ph[p0..p1]);
        let b = y.len() / (o * h * w).max(1);
        if y.len() != b * o * h * w || ph.len() != b * 4 * o * hp * wp {
            candle_core::bail!(
                "interleave: {} outputs, {} phase values for {b}x{o}x{h}x{w}",
                y.len(),
                ph.len()
            );
        }
        y.par_chunks_mut(w).enumerate().for_each(|(row, dst)| {
            let (plane, oy) = (row / h, row % h);
            let (bi, oc) = (plane / o, plane % o);
            let (i, a) = (oy / 2, oy % 2);
            let phase_row = |pb: usize| {
                let p = (bi * 4 * o + (2 * a + pb) * o + oc) * hp + i + a;
                &ph[p * wp..(p + 1) * wp]
            };
            let (even, odd) = (&phase_row(0)[..wl], &phase_row(1)[1..]);
            direct_conv::interleave_relu_add(even, odd, self.bias[oc], dst);
        });
        Ok(())
    }
}

impl Conv2d {
    /// `relu(conv(upsample_nearest2d(x, 2h, 2w))) + skip` for a 3x3, stride-1 conv with a bias, where `skip` is
    /// (B, O, 2h, 2w). At inference it never builds the upsampled input: each of the four output phases is a 2x2
    /// conv of `x` itself (folded weights, `phase_weights`), all four in one gemm with 4 O outputs (4/9 of the
    /// multiply-adds), and the bias, ReLU and skip are added as the phases are interleaved. The folded sums
    /// reassociate the additions, so values differ from the plain ops by rounding only. Elsewhere (training, the
    /// stock conv, other shapes) it runs the plain ops.
    ///
    /// `skip` is consumed: at inference the result is written into its storage (after `contiguous`, which copies
    /// only a strided tensor), which keeps one full-resolution activation less alive (58 MB per plane at 1600x1200),
    /// so the caller must hold no other handle on that storage.
    pub fn forward_upsampled_relu_add(&self, x: &Tensor, skip: Tensor) -> Result<Tensor> {
        let (b, c, hl, wl) = x.dims4()?;
        let (sb, o, h, w) = skip.dims4()?;
        let (wo, wc, k, _) = self.weight.dims4()?;
        let fast = self.bias.is_some()
            && k == 3
            && self.stride == 1
            && self.padding == 1
            && (sb, wo, wc) == (b, o, c)
            && (h, w) == (2 * hl, 2 * wl)
            && !stock_conv()
            && x.device().is_cpu()
            && !x.track_op()
            && !skip.track_op()
            && !self.weight.track_op()
            && !self.bias.as_ref().is_some_and(|b| b.track_op());
        if !fast {
            return self.forward_relu(&x.upsample_nearest2d(h, w)?)? + skip;
        }
        let bias = self
            .bias
            .as_ref()
            .expect("checked above")
            .to_vec1::<f32>()?;
        let folded = with_host_values(&self.weight, |wv| phase_weights(wv, o, c))?;
        let folded = Tensor::from_vec(folded, (4 * o, c, 2, 2), x.device())?;
        let geometry = TiledConv {
            k: 2,
            stride: 1,
            padding: 1,
        };
        count_flops(x, &folded, 1, 1)?;
        // phases (B, 4 O, h + 1, w + 1): phase 2a + b's output (i, j) is at (i + a, j + b).
        let phases = x.contiguous()?.apply_op2(&folded, geometry)?;
        let skip = skip.contiguous()?;
        skip.inplace_op2(
            &phases,
            &InterleaveReluAdd {
                bias,
                dims: (o, h, w),
            },
        )?;
        Ok(skip)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        count_flops(x, &self.weight, self.stride, self.padding)?;
        if stock_conv() || !x.device().is_cpu() {
            return self.stock.forward(x);
        }
        if let Some(y) = self.forward_fused(x, None, false)? {
            return Ok(y);
        }
        let op = self.geometry()?;
        let y = x.contiguous()?.apply_op2(&self.weight.contiguous()?, op)?;
        let o = self.weight.dim(0)?;
        match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, o, 1, 1))?),
            None => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    fn rand_vec(n: usize, rng: &mut impl Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// (batch, in channels, out channels, height, width, kernel, stride) of the conv tests.
    const CONV_SHAPES: &[(usize, usize, usize, usize, usize, usize, usize)] = &[
        (1, 3, 4, 9, 7, 3, 1),
        (2, 5, 3, 8, 10, 3, 2),
        (3, 4, 6, 6, 6, 1, 1),
        (2, 2, 3, 7, 9, 3, 2),
        // Several tiles per image (TILE_COL_FLOATS / (C*k*k) pixels each): the tile seams and the even/odd
        // scatter, with odd widths for the stride-2 column phases.
        (2, 3, 4, 50, 90, 3, 1),
        (1, 4, 5, 181, 163, 3, 2),
        (1, 16, 3, 63, 61, 3, 2),
        // The generic strided path (the network uses strides 1 and 2 only).
        (1, 2, 3, 10, 13, 3, 3),
        (1, 2, 3, 9, 700, 3, 1),
        // Outputs in blocks of 8 (the direct kernel on AVX-512), stride 1 and 2.
        (2, 5, 8, 19, 23, 3, 1),
        (1, 6, 16, 21, 37, 3, 2),
        // One output channel (the row path), 3x3 over several tiles and 1x1.
        (2, 8, 1, 50, 90, 3, 1),
        (1, 3, 1, 9, 7, 1, 1),
    ];

    #[test]
    fn fused_bias_and_relu_equal_the_separate_ops_bit_for_bit() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for &(b, c, o, h, w, k, stride) in CONV_SHAPES {
            let x =
                Tensor::from_vec(rand_vec(b * c * h * w, &mut rng), (b, c, h, w), &dev).unwrap();
            let wt =
                Tensor::from_vec(rand_vec(o * c * k * k, &mut rng), (o, c, k, k), &dev).unwrap();
            let bias = Tensor::from_vec(rand_vec(o, &mut rng), o, &dev).unwrap();
            let conv = Conv2d::new(wt.clone(), Some(bias.clone()), stride, k / 2);
            let op = TiledConv {
                k,
                stride,
                padding: k / 2,
            };
            let plain = x
                .apply_op2(&wt, op)
                .unwrap()
                .broadcast_add(&bias.reshape((1, o, 1, 1)).unwrap())
                .unwrap();
            let bits = |t: &Tensor| {
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            };
            assert!(
                conv.forward_fused(&x, None, false).unwrap().is_some(),
                "the fused path applies"
            );
            let skip = Tensor::from_vec(rand_vec(plain.elem_count(), &mut rng), plain.dims(), &dev)
                .unwrap();
            assert_eq!(
                bits(&conv.forward_add_relu(&x, &skip).unwrap()),
                bits(&(&plain + &skip).unwrap().relu().unwrap()),
                "bias + skip + relu, {b}x{c}x{h}x{w} k{k} s{stride}"
            );
            assert_eq!(
                bits(&conv.forward(&x).unwrap()),
                bits(&plain),
                "bias, {b}x{c}x{h}x{w} k{k} s{stride}"
            );
            assert_eq!(
                bits(&conv.forward_relu(&x).unwrap()),
                bits(&plain.relu().unwrap()),
                "bias + relu, {b}x{c}x{h}x{w} k{k} s{stride}"
            );
        }
    }

    #[test]
    fn the_direct_kernel_equals_im2col_and_gemm_bit_for_bit() {
        if !direct_conv::applies(8, 72, 1, 3) {
            eprintln!("skipped: the direct convolution needs AVX-512 F or AVX2 and FMA, which this CPU lacks");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        // (batch, in, out, height, width, kernel, padding): the network's shapes (3 -> 16, 8 -> 8, 16 -> 16,
        // 32 -> 32, 48 -> 48 planes, 1x1 transitions, the folded 2x2 upsampling conv with 32 outputs) at odd sizes:
        // rows narrower than one 16-lane vector, widths off the 48-pixel block, several tiles, a 2x1 image.
        for &(b, c, o, h, w, k, padding) in &[
            (1, 3, 16, 9, 7, 3, 1),
            (2, 8, 8, 50, 90, 3, 1),
            (1, 16, 16, 13, 49, 3, 1),
            (1, 32, 32, 21, 47, 3, 1),
            (1, 48, 48, 17, 33, 3, 1),
            (1, 32, 8, 11, 61, 1, 0),
            (2, 16, 32, 9, 17, 2, 1),
            // Two pixels (a one-pixel output is not compared: there the gemm crate switches to its gemv, which
            // sums in another order).
            (1, 8, 16, 2, 1, 3, 1),
            (1, 4, 8, 3, 200, 3, 1),
            (1, 2, 8, 130, 70, 3, 1),
            // One output (the regulariser's last conv and its 1x1 reduction).
            (2, 8, 1, 50, 90, 3, 1),
            (1, 8, 1, 9, 300, 1, 0),
            (1, 3, 1, 5, 7, 3, 1),
            // Rows wide enough for unmasked interior blocks between masked border ones.
            (1, 8, 1, 7, 400, 3, 1),
        ] {
            for stride in [1, 2] {
                if stride == 2 && k != 3 {
                    continue;
                }
                let x = rand_vec(b * c * h * w, &mut rng);
                let mut wt = rand_vec(o * c * k * k, &mut rng);
                // Exact zeros among the inputs' products (as after a ReLU) and a zero weight.
                wt[0] = 0.0;
                let x: Vec<f32> = x.iter().map(|&v| if v < -0.8 { 0.0 } else { v }).collect();
                let bias = rand_vec(o, &mut rng);
                let op = TiledConv { k, stride, padding };
                if op.out_size(h, w) == (1, 1) {
                    continue; // the gemm's gemv (above)
                }
                let (ho, wo) = op.out_size(h, w);
                let skip = rand_vec(b * o * ho * wo, &mut rng);
                let with = |add_bias: bool, skip, relu| Epilogue {
                    bias: add_bias.then_some(&bias[..]),
                    skip,
                    relu,
                };
                for (name, epilogue) in [
                    ("none", with(false, None, false)),
                    ("bias", with(true, None, false)),
                    ("bias, relu", with(true, None, true)),
                    ("bias, skip, relu", with(true, Some(&skip), true)),
                ] {
                    let gemm = op.forward_tiles(&x, &wt, (b, c, h, w), o, epilogue, false);
                    let direct = op.forward_tiles(&x, &wt, (b, c, h, w), o, epilogue, true);
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&direct),
                        bits(&gemm),
                        "{b}x{c}x{h}x{w} -> {o}, k{k} s{stride} p{padding}, epilogue {name}"
                    );
                }
            }
        }
    }

    #[test]
    fn direct_host_paths_equal_the_tensor_ops_bit_for_bit() {
        if !direct_conv::applies(8, 72, 1, 3) {
            eprintln!("skipped: the direct convolution needs AVX-512 F or AVX2 and FMA, which this CPU lacks");
            return;
        }
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        // (batch, in, out, low-resolution height, width, factor): up_conv's shape (x4), odd low-resolution sizes.
        for (b, c, o, hl, wl, f) in [(1, 8, 8, 5, 7, 4), (2, 3, 16, 3, 9, 4), (1, 4, 8, 4, 3, 2)] {
            let (h, w) = (f * hl, f * wl);
            let x = Tensor::from_vec(rand_vec(b * c * hl * wl, &mut rng), (b, c, hl, wl), &dev)
                .unwrap();
            let wt = Tensor::from_vec(rand_vec(o * c * 9, &mut rng), (o, c, 3, 3), &dev).unwrap();
            let bias = Tensor::from_vec(rand_vec(o, &mut rng), o, &dev).unwrap();
            let conv = Conv2d::new(wt, Some(bias), 1, 1);
            let skip =
                Tensor::from_vec(rand_vec(b * o * h * w, &mut rng), (b, o, h, w), &dev).unwrap();
            let up = x.upsample_nearest2d(h, w).unwrap();
            let (fast, dims) = conv
                .forward_direct(&x, (f, Some(&skip), true), false)
                .unwrap()
                .expect("the direct kernel applies");
            assert_eq!(dims, (b, o, h, w));
            let plain = conv.forward_add_relu(&up, &skip).unwrap();
            let plain = plain.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(
                bits(&fast),
                bits(&plain),
                "upsampled x{f}, {b}x{c}x{hl}x{wl}"
            );
            // Channels-last output: the planar output transposed, with and without the ReLU.
            for relu in [false, true] {
                let (last, dims) = conv
                    .forward_direct(&up, (1, None, relu), true)
                    .unwrap()
                    .expect("the direct kernel applies");
                assert_eq!(dims, (b, h, w, o));
                let planar = if relu {
                    conv.forward_relu(&up).unwrap()
                } else {
                    conv.forward(&up).unwrap()
                };
                let planar = planar.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let transposed = crate::mvs::net::warp::channels_last(&planar, b, o, h * w);
                assert_eq!(
                    bits(&last),
                    bits(&transposed),
                    "channels-last, relu {relu}, {b}x{c}x{h}x{w}"
                );
            }
        }
    }

    #[test]
    fn the_upsampled_conv_equals_upsampling_then_convolving() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // (batch, in, out, low-resolution height, width): one tile and several, odd low-resolution sizes, 1x1.
        for (b, c, o, hl, wl) in [
            (1, 16, 8, 4, 5),
            (3, 16, 8, 64, 80),
            (2, 5, 3, 33, 7),
            (1, 2, 1, 1, 1),
        ] {
            let x = Tensor::from_vec(rand_vec(b * c * hl * wl, &mut rng), (b, c, hl, wl), &dev)
                .unwrap();
            let skip = Tensor::from_vec(
                rand_vec(b * o * 4 * hl * wl, &mut rng),
                (b, o, 2 * hl, 2 * wl),
                &dev,
            )
            .unwrap();
            let wt = Tensor::from_vec(rand_vec(o * c * 9, &mut rng), (o, c, 3, 3), &dev).unwrap();
            let bias = Tensor::from_vec(rand_vec(o, &mut rng), o, &dev).unwrap();
            let conv = Conv2d::new(wt, Some(bias), 1, 1);
            let fast = conv
                .forward_upsampled_relu_add(&x, skip.copy().unwrap())
                .unwrap();
            let plain = (conv
                .stock
                .forward(&x.upsample_nearest2d(2 * hl, 2 * wl).unwrap())
                .unwrap()
                .relu()
                .unwrap()
                + &skip)
                .unwrap();
            assert_eq!(fast.dims(), plain.dims());
            let diff = max_abs_diff(&fast, &plain);
            // Sums of up to 9 C products in another order: rounding only.
            assert!(
                diff < 2e-5 * c as f32,
                "{b}x{c}x{hl}x{wl} -> {o}: differs by {diff}"
            );
        }
    }

    #[test]
    fn forward_and_gradients_match_stock_candle() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for &(b, c, o, h, w, k, stride) in CONV_SHAPES {
            let x = Var::from_vec(rand_vec(b * c * h * w, &mut rng), (b, c, h, w), &dev).unwrap();
            let wt = Var::from_vec(rand_vec(o * c * k * k, &mut rng), (o, c, k, k), &dev).unwrap();
            let bias = Var::from_vec(rand_vec(o, &mut rng), o, &dev).unwrap();
            let conv = Conv2d::new(
                wt.as_tensor().clone(),
                Some(bias.as_tensor().clone()),
                stride,
                k / 2,
            );
            let ours = conv.forward(x.as_tensor()).unwrap();
            let stock = conv.stock.forward(x.as_tensor()).unwrap();
            assert_eq!(ours.dims(), stock.dims());
            let probe =
                Tensor::from_vec(rand_vec(ours.elem_count(), &mut rng), ours.dims(), &dev).unwrap();
            let diff = max_abs_diff(&ours, &stock);
            assert!(diff < 1e-5, "forward differs by {diff}");
            let go = ours
                .mul(&probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gs = stock
                .mul(&probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &wt, &bias] {
                let a = go.get(v.as_tensor()).unwrap();
                let s = gs.get(v.as_tensor()).unwrap();
                let d = max_abs_diff(a, s);
                let scale = s
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    .max(1.0);
                assert!(
                    d < 1e-4 * scale,
                    "gradient differs by {d} (shape {:?}, stride {stride})",
                    v.dims()
                );
            }
        }
    }
}
