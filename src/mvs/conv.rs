//! A faster CPU conv2d for candle: im2col as a CustomOp (its backward is col2im), with the products done by
//! candle's gemm-backed matmul (weight x columns, so the output needs no transpose), so forward and both gradients are gemms instead of candle's slow conv backward
//! (conv_transpose2d). Weights keep candle_nn's names and shapes (`weight` (O, C, k, k), `bias` (O)), so model
//! files do not depend on which convolution ran. `set_stock_conv(true)` (or `MSDER_STOCK_CONV=1`) switches the
//! network back to candle's conv2d, for checking and for devices other than the CPU.

use candle_core::{CpuStorage, CustomOp1, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, Ordering};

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

/// Patches of a (B, C, H, W) input laid out as (B, C*k*k, Ho*Wo): row (c, ky, kx) is the input plane c shifted
/// by (ky, kx) and strided, zero outside the padded image. With this layout the rows are built from contiguous
/// runs of the input, and `weight (O, C*k*k) x cols` lands directly in (B, O, Ho*Wo), the output layout.
pub struct Im2Col {
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
}

impl Im2Col {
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
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "msder-im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = l.shape().dims4()?;
        let x = match l.contiguous_offsets() {
            Some((a, e)) => &s.as_slice::<f32>()?[a..e],
            None => candle_core::bail!("im2col: input must be contiguous"),
        };
        let (ho, wo) = self.out_size(h, w);
        let (k, kk) = (self.k, self.k * self.k);
        let mut out = vec![0f32; b * c * kk * ho * wo];
        out.par_chunks_mut(ho * wo)
            .enumerate()
            .for_each(|(row, dst)| {
                let (bi, r) = (row / (c * kk), row % (c * kk));
                let (ci, ky, kx) = (r / kk, (r % kk) / k, r % k);
                let plane = &x[(bi * c + ci) * h * w..(bi * c + ci + 1) * h * w];
                let (x0, x1) = self.valid_cols(kx, w, wo);
                for oy in 0..ho {
                    let iy = (oy * self.stride + ky) as i64 - self.padding as i64;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    let d = &mut dst[oy * wo..(oy + 1) * wo];
                    if self.stride == 1 {
                        let off = x0 + kx - self.padding;
                        d[x0..x1].copy_from_slice(&src[off..off + (x1 - x0)]);
                    } else {
                        for ox in x0..x1 {
                            d[ox] = src[ox * self.stride + kx - self.padding];
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((b, c * kk, ho * wo))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, c, h, w) = arg.dims4()?;
        let (ho, wo) = self.out_size(h, w);
        let (k, kk) = (self.k, self.k * self.k);
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut gx = vec![0f32; b * c * h * w];
        // col2im: each (batch, channel) plane is owned by one task and gathers its k*k shifted rows.
        gx.par_chunks_mut(h * w)
            .enumerate()
            .for_each(|(plane_idx, gp)| {
                let (bi, ci) = (plane_idx / c, plane_idx % c);
                for ky in 0..k {
                    for kx in 0..k {
                        let row = &g[((bi * c + ci) * kk + ky * k + kx) * ho * wo..][..ho * wo];
                        let (x0, x1) = self.valid_cols(kx, w, wo);
                        for oy in 0..ho {
                            let iy = (oy * self.stride + ky) as i64 - self.padding as i64;
                            if iy < 0 || iy as usize >= h {
                                continue;
                            }
                            let dst = &mut gp[iy as usize * w..(iy as usize + 1) * w];
                            let src = &row[oy * wo..(oy + 1) * wo];
                            for ox in x0..x1 {
                                dst[ox * self.stride + kx - self.padding] += src[ox];
                            }
                        }
                    }
                }
            });
        Ok(Some(Tensor::from_vec(gx, (b, c, h, w), arg.device())?))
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

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if stock_conv() || !x.device().is_cpu() {
            return self.stock.forward(x);
        }
        let (b, _, h, w) = x.dims4()?;
        let (o, c, k, _) = self.weight.dims4()?;
        let op = Im2Col {
            k,
            stride: self.stride,
            padding: self.padding,
        };
        let (ho, wo) = op.out_size(h, w);
        let cols = x.contiguous()?.apply_op1(op)?;
        let wt = self.weight.reshape((o, c * k * k))?;
        let y = wt.broadcast_matmul(&cols)?.reshape((b, o, ho, wo))?;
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

    fn rand_vec(n: usize, rng: &mut impl Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn forward_and_gradients_match_stock_candle() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for &(b, c, o, h, w, k, stride) in &[
            (1, 3, 4, 9, 7, 3, 1),
            (2, 5, 3, 8, 10, 3, 2),
            (3, 4, 6, 6, 6, 1, 1),
            (2, 2, 3, 7, 9, 3, 2),
        ] {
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
            let diff = (&ours - &stock)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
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
                let d = (a - s)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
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
