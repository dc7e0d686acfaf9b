//! The unsupervised losses of a reference depth map (Khot et al. 2019's robust photometric consistency):
//! every source image is warped into the reference through the depth (bilinear, differentiable in depth); per
//! pixel and source, 0.85 (1 - SSIM) / 2 + 0.15 |I - I_s| + |grad I - grad I_s| (3x3 windows, channel means); per
//! pixel the mean of its `best` lowest sources among those that see it, so that occlusions and the image border
//! do not count; plus an edge-aware smoothness term on the depth relative to its mean.

use crate::camera::Camera;
use candle_core::{DType, Device, Result, Tensor};

/// Weights of the image terms (SSIM, L1, gradient L1).
const SSIM_WEIGHT: f64 = 0.85;
const L1_WEIGHT: f64 = 0.15;
const GRADIENT_WEIGHT: f64 = 1.0;
/// What a source that does not see a pixel costs when sorting (never selected before one that does).
const UNSEEN: f32 = 1e3;

/// Raw images for the photometric loss: (V, 3, H, W) in [0, 1].
pub fn raw_images(imgs: &[image::RgbImage], device: &Device) -> Result<Tensor> {
    let t: Vec<Tensor> = imgs
        .iter()
        .map(|img| {
            let (w, h) = (img.width() as usize, img.height() as usize);
            let mut data = vec![0f32; 3 * h * w];
            for (i, px) in img.pixels().enumerate() {
                for c in 0..3 {
                    data[c * h * w + i] = px.0[c] as f32 / 255.0;
                }
            }
            Tensor::from_vec(data, (3, h, w), device)
        })
        .collect::<Result<_>>()?;
    Tensor::stack(&t, 0)
}

/// Source image `src` (3, H, W) sampled bilinearly at the reference pixels' projections through `depth` (H, W);
/// returns the warped image (3, H, W) and where the projection lands inside with positive depth (H, W, 0/1).
pub fn warp_source(
    src: &Tensor,
    reference: &Camera,
    source: &Camera,
    depth: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (_, h, w) = src.dims3()?;
    let dev = src.device();
    // x_s ~ M [u v 1]^T d + b with M = K_s R_s R_r^T K_r^-1, b = K_s (t_s - R_s R_r^T t_r).
    let rel = source.r * reference.r.transpose();
    let kinv = reference
        .k
        .try_inverse()
        .ok_or_else(|| candle_core::Error::Msg("singular intrinsics".into()))?;
    let m = source.k * rel * kinv;
    let b = source.k * (source.t - rel * reference.t);
    let mut a = [vec![0f32; h * w], vec![0f32; h * w], vec![0f32; h * w]];
    for y in 0..h {
        for x in 0..w {
            for (r, row) in a.iter_mut().enumerate() {
                row[y * w + x] = (m[(r, 0)] * x as f64 + m[(r, 1)] * y as f64 + m[(r, 2)]) as f32;
            }
        }
    }
    let [a0, a1, a2] = a.map(|v| Tensor::from_vec(v, (h, w), dev));
    let (a0, a1, a2) = (a0?, a1?, a2?);
    let den = ((&a2 * depth)? + b[2])?;
    let xs = (((&a0 * depth)? + b[0])? / &den)?;
    let ys = (((&a1 * depth)? + b[1])? / &den)?;
    let (xd, yd, dd) = (xs.detach(), ys.detach(), den.detach());
    let inside = xd
        .ge(0f32)?
        .mul(&xd.le((w - 1) as f32)?)?
        .mul(&yd.ge(0f32)?)?
        .mul(&yd.le((h - 1) as f32)?)?
        .mul(&dd.gt(1e-6f32)?)?
        .to_dtype(DType::F32)?;
    // The cell's corner, clamped so that its four taps exist; the fractions stay differentiable.
    let x0 = xd.clamp(0f32, (w.max(2) - 2) as f32)?.floor()?;
    let y0 = yd.clamp(0f32, (h.max(2) - 2) as f32)?.floor()?;
    let fx = (&xs - &x0)?.clamp(0f32, 1f32)?;
    let fy = (&ys - &y0)?.clamp(0f32, 1f32)?;
    let idx = ((&y0 * w as f64)? + &x0)?
        .flatten_all()?
        .to_dtype(DType::U32)?
        .unsqueeze(0)?
        .broadcast_as((3, h * w))?
        .contiguous()?;
    let flat = src.reshape((3, h * w))?;
    let tap = |off: u32| -> Result<Tensor> {
        let i = (&idx + off as f64)?.to_dtype(DType::U32)?;
        flat.gather(&i, 1)?.reshape((3, h, w))
    };
    let (i00, i01, i10, i11) = (tap(0)?, tap(1)?, tap(w as u32)?, tap(w as u32 + 1)?);
    let one_x = (1.0 - &fx)?;
    let one_y = (1.0 - &fy)?;
    let top = (i00.broadcast_mul(&one_x)? + i01.broadcast_mul(&fx)?)?;
    let bottom = (i10.broadcast_mul(&one_x)? + i11.broadcast_mul(&fx)?)?;
    let warped = (top.broadcast_mul(&one_y)? + bottom.broadcast_mul(&fy)?)?;
    Ok((warped, inside))
}

/// 3x3 means without padding: (3, H, W) -> (3, H - 2, W - 2). Nine shifted views summed: candle's avg_pool2d has
/// no gradient with a stride below its window.
fn box3(t: &Tensor) -> Result<Tensor> {
    let (_, h, w) = t.dims3()?;
    let mut sum: Option<Tensor> = None;
    for dy in 0..3 {
        for dx in 0..3 {
            let part = t.narrow(1, dy, h - 2)?.narrow(2, dx, w - 2)?;
            sum = Some(match sum {
                None => part,
                Some(s) => (s + part)?,
            });
        }
    }
    sum.expect("nine parts") / 9.0
}

/// The interior (rows and columns 1..n-1) of a (.., H, W) tensor.
fn interior(t: &Tensor) -> Result<Tensor> {
    let n = t.rank();
    let (h, w) = (t.dim(n - 2)?, t.dim(n - 1)?);
    t.narrow(n - 2, 1, h - 2)?.narrow(n - 1, 1, w - 2)
}

/// Per-pixel photometric cost of a warped source against the reference, on the interior (H - 2, W - 2).
fn pixel_cost(reference: &Tensor, warped: &Tensor) -> Result<Tensor> {
    let (c1, c2) = (0.01f64 * 0.01, 0.03f64 * 0.03);
    let mx = box3(reference)?;
    let my = box3(warped)?;
    let sx = (box3(&reference.sqr()?)? - mx.sqr()?)?;
    let sy = (box3(&warped.sqr()?)? - my.sqr()?)?;
    let sxy = (box3(&(reference * warped)?)? - (&mx * &my)?)?;
    let num = ((((&mx * &my)? * 2.0)? + c1)? * ((sxy * 2.0)? + c2)?)?;
    let den = (((mx.sqr()? + my.sqr()?)? + c1)? * ((sx + sy)? + c2)?)?;
    let ssim = (num / den)?;
    let dssim = ((1.0 - ssim)? * 0.5)?.clamp(0f32, 1f32)?;
    let l1 = (interior(reference)? - interior(warped)?)?.abs()?;
    let grad = |t: &Tensor| -> Result<(Tensor, Tensor)> {
        let (_, h, w) = t.dims3()?;
        let gx = (t.narrow(2, 2, w - 2)? - t.narrow(2, 1, w - 2)?)?.narrow(1, 1, h - 2)?;
        let gy = (t.narrow(1, 2, h - 2)? - t.narrow(1, 1, h - 2)?)?.narrow(2, 1, w - 2)?;
        Ok((gx, gy))
    };
    let (rx, ry) = grad(reference)?;
    let (wx, wy) = grad(warped)?;
    let g = ((rx - wx)?.abs()? + (ry - wy)?.abs()?)?;
    let per_channel = (((dssim * SSIM_WEIGHT)? + (l1 * L1_WEIGHT)?)? + (g * GRADIENT_WEIGHT)?)?;
    per_channel.mean(0)
}

/// The photometric loss of `depth` (H, W) for the reference `images[0]` (V, 3, H, W raw) and its sources, and the
/// share of interior pixels some source sees. The mean over the `best` lowest-cost sources that see each pixel.
pub fn photometric_loss(
    images: &Tensor,
    cameras: &[Camera],
    depth: &Tensor,
    best: usize,
) -> Result<(Tensor, f64)> {
    let v = images.dim(0)?;
    let reference = images.get(0)?;
    let mut costs = Vec::with_capacity(v - 1);
    let mut seen = Vec::with_capacity(v - 1);
    for s in 1..v {
        let (warped, inside) = warp_source(&images.get(s)?, &cameras[0], &cameras[s], depth)?;
        let inside = interior(&inside)?;
        let c = pixel_cost(&reference, &warped)?;
        // Unseen pixels cost UNSEEN, without a gradient.
        let c = ((&c * &inside)? + ((1.0 - &inside)? * UNSEEN as f64)?)?;
        costs.push(c);
        seen.push(inside);
    }
    let (hh, ww) = costs[0].dims2()?;
    // (pixels, sources), each row sorted by cost.
    let costs = Tensor::stack(&costs, 2)?.reshape((hh * ww, v - 1))?;
    let seen = Tensor::stack(&seen, 2)?.reshape((hh * ww, v - 1))?;
    let k = best.clamp(1, v - 1);
    let order = costs
        .detach()
        .arg_sort_last_dim(true)?
        .narrow(1, 0, k)?
        .contiguous()?;
    let chosen = costs.gather(&order, 1)?;
    let chosen_seen = seen.gather(&order, 1)?;
    let count = chosen_seen.sum_keepdim(1)?;
    let any = count.gt(0f32)?.to_dtype(DType::F32)?;
    let per_pixel = ((chosen * &chosen_seen)?.sum_keepdim(1)? / count.clamp(1f32, f32::MAX)?)?;
    let n_seen = any.sum_all()?.to_scalar::<f32>()? as f64;
    let loss = ((per_pixel * &any)?.sum_all()? / n_seen.max(1.0))?;
    Ok((loss, n_seen / (hh * ww) as f64))
}

/// Edge-aware smoothness of `depth` (H, W) relative to its mean, against the reference image (3, H, W):
/// |d/dx depth| / mean depth x exp(-10 |d/dx I|) and likewise in y.
pub fn smoothness_loss(reference: &Tensor, depth: &Tensor) -> Result<Tensor> {
    let (h, w) = depth.dims2()?;
    let mean = depth.mean_all()?.detach();
    let d = depth.broadcast_div(&mean)?;
    let dx = (d.narrow(1, 1, w - 1)? - d.narrow(1, 0, w - 1)?)?.abs()?;
    let dy = (d.narrow(0, 1, h - 1)? - d.narrow(0, 0, h - 1)?)?.abs()?;
    let ix = (reference.narrow(2, 1, w - 1)? - reference.narrow(2, 0, w - 1)?)?
        .abs()?
        .mean(0)?;
    let iy = (reference.narrow(1, 1, h - 1)? - reference.narrow(1, 0, h - 1)?)?
        .abs()?
        .mean(0)?;
    let wx = (ix * -10.0)?.exp()?;
    let wy = (iy * -10.0)?.exp()?;
    ((dx * wx)?.mean_all()? + (dy * wy)?.mean_all()?)? / 2.0
}
