//! Dual-branch FPN features: a semantic branch down to 1/4 resolution (FPN level 1, stage-1 features) and a
//! detail branch at full resolution; a 1x1 transition conv matches channels, the semantic map is upsampled
//! (nearest + 3x3 conv) and fused with the detail branch into FPN level 2 (stage-2 features).

use super::conv::Conv2d;
use super::model::Architecture;
use super::with_host_values;
use candle_core::{Result, Tensor};
use candle_nn::{Module, VarBuilder};
use rayon::prelude::*;

fn conv(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    Conv2d::load(cin, cout, k, stride, vb)
}

pub struct FeatureNet {
    detail: [Conv2d; 2],
    semantic: [Conv2d; 5],
    level1_out: Conv2d,
    transition: Conv2d,
    up_conv: Conv2d,
    fuse: Conv2d,
}

impl FeatureNet {
    pub fn new(a: &Architecture, vb: VarBuilder) -> Result<Self> {
        let (cs, cd) = (a.semantic_channels, a.detail_channels);
        let half = (cs / 2).max(4);
        Ok(FeatureNet {
            detail: [
                conv(3, cd, 3, 1, vb.pp("detail0"))?,
                conv(cd, cd, 3, 1, vb.pp("detail1"))?,
            ],
            semantic: [
                conv(3, half, 3, 1, vb.pp("semantic0"))?,
                conv(half, half, 3, 2, vb.pp("semantic1"))?,
                conv(half, cs, 3, 2, vb.pp("semantic2"))?,
                conv(cs, cs, 3, 1, vb.pp("semantic3"))?,
                conv(cs, cs, 3, 1, vb.pp("semantic4"))?,
            ],
            level1_out: conv(cs, a.stage1_channels, 1, 1, vb.pp("level1_out"))?,
            transition: conv(cs, cd, 1, 1, vb.pp("transition"))?,
            up_conv: conv(cd, cd, 3, 1, vb.pp("up_conv"))?,
            fuse: conv(cd, a.stage2_channels(), 3, 1, vb.pp("fuse"))?,
        })
    }

    /// Images (B, 3, H, W) with H, W multiples of 8 -> (level 1 (B, C1, H/4, W/4), level 2 (B, C2, H, W)).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (level1, fused) = self.level1_and_fused(x)?;
        Ok((level1, self.fuse.forward(&fused)?))
    }

    /// `forward` at inference with level 2 channels-last on the host ((C2, H, W) and the values (B, H, W, C2)),
    /// as the cost volumes read it: written so by the last conv where the direct kernel runs, instead of copied.
    pub fn forward_channels_last(
        &self,
        x: &Tensor,
    ) -> Result<(Tensor, ((usize, usize, usize), Vec<f32>))> {
        let (level1, fused) = self.level1_and_fused(x)?;
        if let Some((v, (_, h, w, c))) = self.fuse.forward_direct(&fused, (1, None, false), true)? {
            return Ok((level1, ((c, h, w), v)));
        }
        let level2 = self.fuse.forward(&fused)?;
        let (b, c, h, w) = level2.dims4()?;
        let v = with_host_values(&level2, |l| {
            crate::mvs::net::warp::channels_last(l, b, c, h * w)
        })?;
        Ok((level1, ((c, h, w), v)))
    }

    /// Level 1 and the input of the last conv, relu(up_conv(up(transition)) + detail).
    fn level1_and_fused(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, _, h, w) = x.dims4()?;
        let mut s = x.clone();
        for c in &self.semantic {
            s = c.forward_relu(&s)?;
        }
        let level1 = self.level1_out.forward(&s)?;
        let t = self.transition.forward(&s)?;
        let d = self.detail[1].forward_relu(&self.detail[0].forward_relu(x)?)?;
        let (_, _, th, tw) = t.dims4()?;
        // The direct kernel reads the upsampled rows as it needs them, and adds d and the ReLU as it writes.
        let factor = h / th.max(1);
        if th > 0 && (th * factor, tw * factor) == (h, w) {
            if let Some((v, dims)) =
                self.up_conv
                    .forward_direct(&t, (factor, Some(&d), true), false)?
            {
                return Ok((level1, Tensor::from_vec(v, dims, x.device())?));
            }
        }
        let t = upsample_nearest(&t, h, w)?;
        // relu(up_conv(t) + d), the sum and the ReLU done as up_conv's tiles are written.
        Ok((level1, self.up_conv.forward_add_relu(&t, &d)?))
    }
}

/// Nearest upsampling of (B, C, h, w) to (B, C, H, W) by whole factors, on the host at inference (candle's
/// `upsample_nearest2d` took 4.6 ms of a 640x512 view's 40 ms of features, for a copy); candle's op otherwise
/// (training needs its gradient). The same values as candle's (tested).
fn upsample_nearest(t: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, c, hl, wl) = t.dims4()?;
    if t.track_op()
        || !t.device().is_cpu()
        || hl == 0
        || wl == 0
        || !h.is_multiple_of(hl)
        || !w.is_multiple_of(wl)
    {
        return t.upsample_nearest2d(h, w);
    }
    let (fy, fx) = (h / hl, w / wl);
    let mut out = vec![0f32; b * c * h * w];
    with_host_values(&t.contiguous()?, |src| {
        out.par_chunks_mut(w).enumerate().for_each(|(row, dst)| {
            let (plane, oy) = (row / h, row % h);
            let src_row = &src[(plane * hl + oy / fy) * wl..(plane * hl + oy / fy + 1) * wl];
            for (d, v) in dst.chunks_exact_mut(fx).zip(src_row) {
                d.fill(*v);
            }
        })
    })?;
    Tensor::from_vec(out, (b, c, h, w), t.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn host_nearest_upsampling_is_candles() {
        for (b, c, hl, wl, f) in [(1, 8, 4, 5, 4), (2, 3, 7, 3, 2), (1, 1, 1, 1, 4)] {
            let n = b * c * hl * wl;
            let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let t = Tensor::from_vec(v, (b, c, hl, wl), &Device::Cpu).unwrap();
            let ours = upsample_nearest(&t, f * hl, f * wl).unwrap();
            let theirs = t.upsample_nearest2d(f * hl, f * wl).unwrap();
            assert_eq!(
                ours.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        }
    }
}
