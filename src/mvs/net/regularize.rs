//! Cost regularisation with 2D convolutions only (candle has no conv3d): a spatial branch (a small 2D
//! encoder-decoder applied to every depth plane with shared weights) and a depth-context branch (a per-plane 1x1
//! reduction, then 2D convs across the D plane channels). Their logits are summed.

use super::conv::Conv2d;
use candle_core::{Result, Tensor};
use candle_nn::{Module, VarBuilder};

fn conv(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    Conv2d::load(cin, cout, k, stride, vb)
}

pub struct CostRegularizer {
    s_in: Conv2d,
    s_down: Conv2d,
    s_mid: Conv2d,
    s_up: Conv2d,
    s_out: Conv2d,
    c_reduce: Conv2d,
    c_mix: [Conv2d; 2],
    planes: usize,
}

impl CostRegularizer {
    /// `channels` of the cost, `width` of the spatial branch, `planes` D.
    pub fn new(channels: usize, width: usize, planes: usize, vb: VarBuilder) -> Result<Self> {
        Ok(CostRegularizer {
            s_in: conv(channels, width, 3, 1, vb.pp("s_in"))?,
            s_down: conv(width, 2 * width, 3, 2, vb.pp("s_down"))?,
            s_mid: conv(2 * width, 2 * width, 3, 1, vb.pp("s_mid"))?,
            s_up: conv(2 * width, width, 3, 1, vb.pp("s_up"))?,
            s_out: conv(width, 1, 3, 1, vb.pp("s_out"))?,
            c_reduce: conv(channels, 1, 1, 1, vb.pp("c_reduce"))?,
            c_mix: [
                conv(planes, planes, 3, 1, vb.pp("c_mix0"))?,
                conv(planes, planes, 3, 1, vb.pp("c_mix1"))?,
            ],
            planes,
        })
    }

    /// Spatial logits and the per-plane 1x1 reduction of a chunk of planes: cost (d, C, h, w) -> ((d, h, w), (d, h, w)).
    pub fn planes_forward(&self, cost: &Tensor) -> Result<(Tensor, Tensor)> {
        let (d, _, h, w) = cost.dims4()?;
        let x0 = self.s_in.forward_relu(cost)?;
        let x1 = self.s_mid.forward_relu(&self.s_down.forward_relu(&x0)?)?;
        let up = self.s_up.forward_upsampled_relu_add(&x1, x0)?;
        let spatial = self.s_out.forward(&up)?.reshape((d, h, w))?;
        let reduced = self.c_reduce.forward(cost)?.reshape((d, h, w))?;
        Ok((spatial, reduced))
    }

    /// Combines the chunks: logits (D, h, w) = spatial + depth-context(reduced).
    pub fn combine(&self, spatial: &Tensor, reduced: &Tensor) -> Result<Tensor> {
        spatial + self.context(reduced)?
    }

    /// The depth-context logits (D, h, w) of the reduced planes (D, h, w): 2D convs across the plane channels.
    pub fn context(&self, reduced: &Tensor) -> Result<Tensor> {
        let (d, h, w) = reduced.dims3()?;
        if d != self.planes {
            candle_core::bail!("regulariser built for {} planes, got {d}", self.planes);
        }
        let r = reduced.reshape((1, d, h, w))?;
        self.c_mix[1]
            .forward(&self.c_mix[0].forward_relu(&r)?)?
            .reshape((d, h, w))
    }

    /// The whole cost at once (training).
    pub fn forward(&self, cost: &Tensor) -> Result<Tensor> {
        let (s, r) = self.planes_forward(cost)?;
        self.combine(&s, &r)
    }
}
