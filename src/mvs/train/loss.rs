//! The paper's multi-stage loss (eqs. 12-14): per stage, smooth-L1 between the predicted and true depth over
//! valid pixels, normalised by that stage's plane interval; weighted sum over stages plus lambda x the same for
//! the refined depth. Unlabeled samples (pseudo-labels) weight it by `pseudo_label` and add the photometric and
//! smoothness losses of `photometric`.

use super::data::Sample;
use super::photometric::{photometric_loss, smoothness_loss};
use crate::mvs::net::MsderNet;
use crate::mvs::DepthConfig;
use candle_core::{Result, Tensor};

/// Loss weights.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    pub stage1: f64,
    pub stage2: f64,
    /// lambda for the refined depth (1.0 in the paper).
    pub refined: f64,
    /// Unlabeled samples: the weight of their pseudo-label loss (the three terms above), of the photometric loss
    /// and of the smoothness loss of the refined depth (`photometric`), and how many sources per pixel count.
    pub pseudo_label: f64,
    pub photometric: f64,
    pub smoothness: f64,
    pub best_sources: usize,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            stage1: 0.5,
            stage2: 1.0,
            refined: 1.0,
            pseudo_label: 1.0,
            photometric: 0.0,
            smoothness: 0.0,
            best_sources: 1,
        }
    }
}

impl LossWeights {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let w = [
            self.stage1,
            self.stage2,
            self.refined,
            self.pseudo_label,
            self.photometric,
            self.smoothness,
        ];
        if !w.iter().all(|x| *x >= 0.0 && x.is_finite()) || self.best_sources == 0 {
            return Err("loss weights must be >= 0 and best_sources >= 1".into());
        }
        Ok(())
    }
}

/// Mean smooth-L1 of (pred - gt) / interval over the pixels where `mask` is 1; pred, gt, mask have one shape.
pub fn smooth_l1(pred: &Tensor, gt: &Tensor, mask: &Tensor, interval: f64) -> Result<Tensor> {
    let n = mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
    let a = ((pred - gt)? / interval)?.abs()?;
    let q = a.clamp(0f32, 1f32)?;
    // 0.5 a^2 below 1, a - 0.5 above, written so both branches keep their gradient.
    let l = q.mul(&(&a - (&q * 0.5)?)?)?;
    l.mul(mask)?.sum_all()? / n
}

/// Ground truth at 1/4 resolution: the mean of the central 2x2 full-resolution pixels of each 4x4 block when all
/// four are valid (the quarter-resolution pixel centre lies between them), else 0.
pub fn downsample_gt(gt: &[f32], h: usize, w: usize) -> Vec<f32> {
    let (hq, wq) = (h / 4, w / 4);
    let mut out = vec![0f32; hq * wq];
    for y in 0..hq {
        for x in 0..wq {
            let v = [
                gt[(4 * y + 1) * w + 4 * x + 1],
                gt[(4 * y + 1) * w + 4 * x + 2],
                gt[(4 * y + 2) * w + 4 * x + 1],
                gt[(4 * y + 2) * w + 4 * x + 2],
            ];
            if v.iter().all(|&d| d > 0.0) {
                out[y * wq + x] = v.iter().sum::<f32>() / 4.0;
            }
        }
    }
    out
}

/// The loss of one sample, and the refined depth for reporting.
pub fn sample_loss(
    net: &MsderNet,
    cfg: &DepthConfig,
    s: &Sample,
    weights: LossWeights,
) -> Result<(Tensor, f64)> {
    let out = net.forward(&s.batch, cfg, true)?;
    let (hh, ww) = out.depth2.dims2()?;
    let dev = out.depth2.device().clone();
    let lo = s.batch.depth_min as f32;
    let hi = s.batch.depth_max as f32;
    let in_range = |d: f32| if d >= lo && d <= hi { 1f32 } else { 0f32 };
    let gt = Tensor::from_vec(s.gt.clone(), (hh, ww), &dev)?;
    let ones = vec![1f32; s.gt.len()];
    let weight = s.weight.as_deref().unwrap_or(&ones);
    let mask = Tensor::from_vec(
        s.gt.iter()
            .zip(weight)
            .map(|(&d, &w)| in_range(d) * w)
            .collect::<Vec<_>>(),
        (hh, ww),
        &dev,
    )?;
    let gt_q = downsample_gt(&s.gt, hh, ww);
    // The weights' quarter-resolution mean; 0 where a central pixel has a weight of 0 (as for the depth).
    let weight_q = downsample_gt(weight, hh, ww);
    let mask_q = Tensor::from_vec(
        gt_q.iter()
            .zip(&weight_q)
            .map(|(&d, &w)| in_range(d) * w)
            .collect::<Vec<_>>(),
        (hh / 4, ww / 4),
        &dev,
    )?;
    let gt_q = Tensor::from_vec(gt_q, (hh / 4, ww / 4), &dev)?;
    let l1 = smooth_l1(&out.depth1, &gt_q, &mask_q, out.interval1)?;
    let l2 = smooth_l1(&out.depth2, &gt, &mask, out.interval2)?;
    let lr = smooth_l1(&out.refined, &gt, &mask, out.interval2)?;
    let mut total = ((l1 * weights.stage1)? + (l2 * weights.stage2)? + (lr * weights.refined)?)?;
    if let Some(raw) = &s.raw {
        total = (total * weights.pseudo_label)?;
        if weights.photometric > 0.0 {
            let (photo, _) =
                photometric_loss(raw, &s.batch.cameras, &out.refined, weights.best_sources)?;
            total = (total + (photo * weights.photometric)?)?;
        }
        if weights.smoothness > 0.0 {
            let smooth = smoothness_loss(&raw.get(0)?, &out.refined)?;
            total = (total + (smooth * weights.smoothness)?)?;
        }
    }
    Ok((total, out.interval2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn smooth_l1_values() {
        let dev = Device::Cpu;
        let p = Tensor::new(&[0.5f32, 3.0, 10.0], &dev).unwrap();
        let g = Tensor::new(&[0.0f32, 0.0, 0.0], &dev).unwrap();
        let m = Tensor::new(&[1.0f32, 1.0, 0.0], &dev).unwrap();
        let l = smooth_l1(&p, &g, &m, 1.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - (0.125 + 2.5) / 2.0).abs() < 1e-6, "{l}");
    }
}
