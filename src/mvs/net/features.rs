//! Dual-branch FPN features: a semantic branch down to 1/4 resolution (FPN level 1, stage-1 features) and a
//! detail branch at full resolution; a 1x1 transition conv matches channels, the semantic map is upsampled
//! (nearest + 3x3 conv) and fused with the detail branch into FPN level 2 (stage-2 features).

use super::conv::Conv2d;
use super::model::Architecture;
use candle_core::{Result, Tensor};
use candle_nn::{Module, VarBuilder};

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
        let (_, _, h, w) = x.dims4()?;
        let mut s = x.clone();
        for c in &self.semantic {
            s = c.forward_relu(&s)?;
        }
        let level1 = self.level1_out.forward(&s)?;
        let t = self.transition.forward(&s)?.upsample_nearest2d(h, w)?;
        let t = self.up_conv.forward(&t)?;
        let d = self.detail[1].forward_relu(&self.detail[0].forward_relu(x)?)?;
        let level2 = self.fuse.forward(&(t + d)?.relu()?)?;
        Ok((level1, level2))
    }
}
