//! Bilinear sampling of row-major planes with zero padding and pixel-centre coordinates (grid_sample's
//! convention): the network's warps and refinement sample features with it, fusion samples depth maps.

/// The four bilinear taps of (u, v) in an h x w plane: (flat index, weight); taps outside the image get weight 0
/// (grid_sample's zero padding with pixel-centre coordinates).
#[inline]
pub fn bilinear_taps(u: f64, v: f64, h: usize, w: usize) -> [(usize, f32); 4] {
    let x0 = u.floor();
    let y0 = v.floor();
    let fx = (u - x0) as f32;
    let fy = (v - y0) as f32;
    let (x0, y0) = (x0 as i64, y0 as i64);
    let tap = |x: i64, y: i64, wt: f32| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            (y as usize * w + x as usize, wt)
        } else {
            (0, 0.0)
        }
    };
    [
        tap(x0, y0, (1.0 - fx) * (1.0 - fy)),
        tap(x0 + 1, y0, fx * (1.0 - fy)),
        tap(x0, y0 + 1, (1.0 - fx) * fy),
        tap(x0 + 1, y0 + 1, fx * fy),
    ]
}

/// Bilinear sample of one plane.
#[inline]
pub fn sample(plane: &[f32], taps: &[(usize, f32); 4]) -> f32 {
    taps.iter().map(|&(i, w)| plane[i] * w).sum()
}

/// Gradient of a bilinear sample with respect to (u, v), zero padding included.
#[inline]
pub fn sample_grad(plane: &[f32], u: f64, v: f64, h: usize, w: usize) -> (f32, f32) {
    let x0 = u.floor();
    let y0 = v.floor();
    let fx = (u - x0) as f32;
    let fy = (v - y0) as f32;
    let (x0, y0) = (x0 as i64, y0 as i64);
    let at = |x: i64, y: i64| {
        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
            plane[y as usize * w + x as usize]
        } else {
            0.0
        }
    };
    let (a, b, c, d) = (
        at(x0, y0),
        at(x0 + 1, y0),
        at(x0, y0 + 1),
        at(x0 + 1, y0 + 1),
    );
    (
        (1.0 - fy) * (b - a) + fy * (d - c),
        (1.0 - fx) * (c - a) + fx * (d - b),
    )
}
