//! 4x bilinear upsampling of stage-1 maps to the full resolution: the cascade's stage-2 plane centres and the
//! confidence use it, and the census's edge-aware upsampling shares its taps (so it lives below both).

use rayon::prelude::*;

/// The two source rows (or columns) of a map of `n` rows that output row `i` of a 4x bilinear upsampling blends,
/// and the weight of the second (pixel-centre aligned, clamped at the borders).
#[inline]
pub fn upsample4_taps(i: usize, n: usize) -> (usize, usize, f32) {
    let s = ((i as f64 + 0.5) / 4.0 - 0.5).clamp(0.0, (n - 1) as f64);
    let i0 = (s.floor() as usize).min(n.saturating_sub(2));
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, (s - i0 as f64) as f32)
}

/// Bilinear upsampling of a (h, w) map by 4 to (4h, 4w), pixel-centre aligned (host side: the stage-1 depth is
/// detached, and candle's upsample_bilinear2d has no backward anyway).
pub fn upsample4(src: &[f32], h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (4 * h, 4 * w);
    let mut out = vec![0f32; oh * ow];
    if ow == 0 {
        return out;
    }
    out.par_chunks_mut(ow).enumerate().for_each(|(y, row)| {
        let (y0, y1, fy) = upsample4_taps(y, h);
        for (x, o) in row.iter_mut().enumerate() {
            let (x0, x1, fx) = upsample4_taps(x, w);
            let a = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
            let b = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
            *o = a * (1.0 - fy) + b * fy;
        }
    });
    out
}
