//! Whether a pixel's depth could be measured at all: the reference image's local contrast against its noise level.
//! On a textureless backdrop (black cloth, a saturated wall) every cost agrees and the aggregation carries one
//! depth across it with a high, flat-cost confidence; what was never matched must not read as measured. Fusion's
//! photometric filter (`fusion.texture_multiple`) compares the confidence times this weight with its threshold.

use rayon::prelude::*;

/// The image noise floor in grey levels: 8-bit quantisation alone is 1/sqrt(12) = 0.29; clean renders and
/// heavily compressed photos estimate below it.
pub const NOISE_FLOOR: f32 = 0.5;

/// The grey level (0-255) of a colour: the mean of R, G and B.
#[inline(always)]
pub fn grey_level(r: u8, g: u8, b: u8) -> f32 {
    (r as f32 + g as f32 + b as f32) / 3.0
}

/// The grey level (mean of R, G and B) from which a pixel counts as saturated: its texture, if any, was clipped.
pub const SATURATED_GREY: f32 = 250.0;

/// What the calibrated confidence reads from a reference image (at its depth map's size): the texture ratio over
/// (2 radius + 1)^2 windows and the saturated pixels (grey level at least `SATURATED_GREY`).
pub fn calibration_inputs(img: &image::RgbImage, radius: usize) -> (Vec<f32>, Vec<bool>) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let g = grey(img);
    let saturated = g.iter().map(|&v| v >= SATURATED_GREY).collect();
    (texture_ratio(&g, w, h, radius), saturated)
}

/// Grey levels of an RGB image.
pub fn grey(img: &image::RgbImage) -> Vec<f32> {
    img.pixels().map(|p| grey_level(p[0], p[1], p[2])).collect()
}

// The image's noise level lives in `crate::noise` (the network's sub-pixel step uses it too, and may not depend on
// fusion); nothing outside this module needs it from here.
use crate::noise::noise_sigma;

/// Box means over (2 radius + 1)^2 windows clipped at the borders, and the same for the squares.
fn box_moments(v: &[f32], w: usize, h: usize, radius: usize) -> (Vec<f64>, Vec<f64>) {
    let stride = w + 1;
    // Integral images (f64: exact enough for 255^2 over millions of pixels).
    let mut s1 = vec![0f64; stride * (h + 1)];
    let mut s2 = vec![0f64; stride * (h + 1)];
    for y in 0..h {
        let (mut r1, mut r2) = (0f64, 0f64);
        for x in 0..w {
            let a = v[y * w + x] as f64;
            r1 += a;
            r2 += a * a;
            s1[(y + 1) * stride + x + 1] = s1[y * stride + x + 1] + r1;
            s2[(y + 1) * stride + x + 1] = s2[y * stride + x + 1] + r2;
        }
    }
    let mut m1 = vec![0f64; w * h];
    let mut m2 = vec![0f64; w * h];
    m1.par_chunks_mut(w)
        .zip(m2.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (r1, r2))| {
            let (y0, y1) = (y.saturating_sub(radius), (y + radius + 1).min(h));
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(radius), (x + radius + 1).min(w));
                let n = ((y1 - y0) * (x1 - x0)) as f64;
                let rect = |s: &[f64]| {
                    s[y1 * stride + x1] - s[y0 * stride + x1] - s[y1 * stride + x0]
                        + s[y0 * stride + x0]
                };
                r1[x] = rect(&s1) / n;
                r2[x] = rect(&s2) / n;
            }
        });
    (m1, m2)
}

/// The grey image averaged over 3x3 (texture at the scale the costs match) and the image's noise level (at least
/// `NOISE_FLOOR`); averaging nine pixels cuts that noise to a third.
fn smoothed(grey: &[f32], w: usize, h: usize) -> (Vec<f32>, f32) {
    let noise = noise_sigma(grey, w, h).max(NOISE_FLOOR);
    let smooth = box_moments(grey, w, h, 1)
        .0
        .iter()
        .map(|&v| v as f32)
        .collect();
    (smooth, noise)
}

/// Per pixel: 1 - exp(-(s / (multiple * sigma / 3))^2). s is the standard deviation, over the
/// (2 radius + 1)^2 window, of the grey image averaged over 3x3, sigma the image's noise level (at least
/// `NOISE_FLOOR`; see `smoothed`). Near 0 where the window holds only noise, 0.63 at `multiple` noise
/// deviations, above 0.98 at twice that. `multiple` <= 0 turns it off (every weight 1).
pub fn texture_weight(grey: &[f32], w: usize, h: usize, radius: usize, multiple: f32) -> Vec<f32> {
    if multiple <= 0.0 || w == 0 || h == 0 {
        return vec![1.0; w * h];
    }
    let (smooth, noise) = smoothed(grey, w, h);
    let sigma = noise as f64 / 3.0;
    let scale = 1.0 / (multiple as f64 * sigma).powi(2);
    let (m1, m2) = box_moments(&smooth, w, h, radius);
    m1.iter()
        .zip(&m2)
        .map(|(&mean, &sq)| {
            let var = (sq - mean * mean).max(0.0);
            (1.0 - (-var * scale).exp()) as f32
        })
        .collect()
}

/// Per pixel: s / (sigma / 3), in units of the noise left after the 3x3 average (about 1 where there is only
/// noise), where s is the deviation of the 3x3-averaged grey image over the pixels of the (2 radius + 1)^2 window
/// that look like the centre: within `SIMILAR_NOISE` noise deviations plus `SIMILAR_SHARE` of the brighter of the
/// two levels. A backdrop pixel beside an object's silhouette then sees only backdrop, not the object's edge in
/// its window (the edge would make a carried-in depth look measured), while a textured surface keeps its texture.
/// The input of the calibrated confidence (`calibration`).
pub fn texture_ratio(grey: &[f32], w: usize, h: usize, radius: usize) -> Vec<f32> {
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let (smooth, noise) = smoothed(grey, w, h);
    let sigma = noise / 3.0;
    let base = SIMILAR_NOISE * sigma;
    let mut out = vec![0f32; w * h];
    // Window offset by window offset over a whole row (elementwise, so it vectorises), in the same order per pixel
    // as a loop over its window would sum: rows of the window, then columns.
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (y0, y1) = (y.saturating_sub(radius), (y + radius + 1).min(h));
        let centre = &smooth[y * w..(y + 1) * w];
        let (mut n, mut s1, mut s2) = (vec![0f64; w], vec![0f64; w], vec![0f64; w]);
        let r = radius as isize;
        for yy in y0..y1 {
            let line = &smooth[yy * w..(yy + 1) * w];
            for dx in -r..=r {
                // Pixels x whose neighbour x + dx is inside the row.
                let (xa, xb) = (
                    (-dx).max(0) as usize,
                    (w as isize - dx.max(0)).max(0) as usize,
                );
                if xa >= xb {
                    continue;
                }
                let shifted = &line[(xa as isize + dx) as usize..(xb as isize + dx) as usize];
                for ((((&v, &c), n), s1), s2) in shifted
                    .iter()
                    .zip(&centre[xa..xb])
                    .zip(&mut n[xa..xb])
                    .zip(&mut s1[xa..xb])
                    .zip(&mut s2[xa..xb])
                {
                    let m = ((v - c).abs() <= base + SIMILAR_SHARE * v.max(c)) as u8 as f64;
                    let d = (v - c) as f64;
                    *n += m;
                    *s1 += m * d;
                    *s2 += m * (d * d);
                }
            }
        }
        for (x, o) in row.iter_mut().enumerate() {
            let mean = s1[x] / n[x];
            *o = ((s2[x] / n[x] - mean * mean).max(0.0).sqrt() / sigma as f64) as f32;
        }
    });
    out
}

/// What "looks like the centre" means for `texture_ratio`, against (2, 0.05) and (3, 0.2) on the generated 32-view
/// dark ring and the two dark-backdrop rings (issue 20's note; all three within a point of each other): (2, 0.05)
/// lost object points on both rings; (3, 0.2) kept them too, but with a larger calibration error on the check
/// scenes (0.069 against 0.055) and more dark points.
const SIMILAR_NOISE: f32 = 3.0;
const SIMILAR_SHARE: f32 = 0.1;

/// Pixels that took the depth of a surface their colour does not belong to: at a depth edge, a pixel whose colour
/// is much nearer (half the distance) the mean colour of the window's pixels on other surfaces than that of the
/// pixels on its own surface. "Other" is a depth more than `rel` away, none (0 or not finite), or, with
/// `texture`, a texture weight under 0.5 (a backdrop whose carried-in depth matches the object's). These are the
/// halo a foreground object's depth spreads over the backdrop at its silhouette, which every view repeats and the
/// geometric check cannot see. A pixel with no neighbour on its own surface is one too.
pub fn wrong_side_of_edge(
    depth: &[f32],
    rgb: &[u8],
    texture: Option<&[f32]>,
    (w, h): (usize, usize),
    radius: usize,
    rel: f32,
) -> Vec<bool> {
    let mut out = vec![false; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (y0, y1) = (y.saturating_sub(radius), (y + radius + 1).min(h));
        for (x, o) in row.iter_mut().enumerate() {
            let i = y * w + x;
            let d = depth[i];
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let (x0, x1) = (x.saturating_sub(radius), (x + radius + 1).min(w));
            let (mut same, mut other) = ([0f32; 3], [0f32; 3]);
            let (mut n_same, mut n_other) = (0u32, 0u32);
            for yy in y0..y1 {
                for xx in x0..x1 {
                    let j = yy * w + xx;
                    if j == i {
                        continue;
                    }
                    let dj = depth[j];
                    let on_same = dj > 0.0
                        && dj.is_finite()
                        && (dj - d).abs() <= rel * d
                        && texture.is_none_or(|t| t[j] >= 0.5);
                    let (sum, n) = if on_same {
                        (&mut same, &mut n_same)
                    } else {
                        (&mut other, &mut n_other)
                    };
                    for c in 0..3 {
                        sum[c] += rgb[3 * j + c] as f32;
                    }
                    *n += 1;
                }
            }
            if n_other == 0 {
                continue;
            }
            // No neighbour on its own (textured) surface: a lone depth among other surfaces' pixels.
            if n_same == 0 {
                *o = true;
                continue;
            }
            let dist = |sum: &[f32; 3], n: u32| {
                (0..3)
                    .map(|c| (rgb[3 * i + c] as f32 - sum[c] / n as f32).powi(2))
                    .sum::<f32>()
            };
            *o = 4.0 * dist(&other, n_other) < dist(&same, n_same);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn noisy(
        w: usize,
        h: usize,
        sigma: f64,
        seed: u64,
        base: impl Fn(usize, usize) -> f64,
    ) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..w * h)
            .map(|i| {
                // Box-Muller.
                let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
                let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                (base(i % w, i / w) + sigma * n) as f32
            })
            .collect()
    }

    #[test]
    fn a_halo_at_a_silhouette_is_on_the_wrong_side_of_the_edge() {
        // A bright square (depth 100) on a black backdrop (depth 200); its depth spreads 2 pixels over the backdrop.
        let (w, h) = (40, 30);
        let inside = |x: usize, y: usize| (10..30).contains(&x) && (8..22).contains(&y);
        let fat = |x: usize, y: usize| (8..32).contains(&x) && (6..24).contains(&y);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if fat(i % w, i / w) { 100.0 } else { 200.0 })
            .collect();
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = if inside(i % w, i / w) { 200 } else { 5 };
                [v, v, v]
            })
            .collect();
        let wrong = wrong_side_of_edge(&depth, &rgb, None, (w, h), 3, 0.02);
        for y in 0..h {
            for x in 0..w {
                let halo = fat(x, y) && !inside(x, y);
                assert_eq!(wrong[y * w + x], halo, "({x}, {y})");
            }
        }
    }

    #[test]
    fn the_noise_estimate_finds_the_noise_and_ignores_smooth_content() {
        let (w, h) = (200, 150);
        for sigma in [1.0, 3.0, 8.0] {
            // A smooth ramp plus noise: the estimate is the noise alone.
            let g = noisy(w, h, sigma, 7, |x, y| {
                40.0 + 0.5 * x as f64 + 0.3 * y as f64
            });
            let est = noise_sigma(&g, w, h) as f64;
            assert!(
                (est - sigma).abs() < 0.08 * sigma,
                "sigma {sigma}: estimated {est}"
            );
        }
        assert_eq!(noise_sigma(&[1.0; 4], 2, 2), 0.0);
    }

    #[test]
    fn texture_weight_is_low_on_noise_and_high_on_texture() {
        let (w, h) = (120, 80);
        // Left half flat (noise only), right half a checkerboard of 4-pixel squares, 20 grey levels apart.
        let g = noisy(w, h, 1.5, 3, |x, y| {
            if x < w / 2 {
                20.0
            } else if (x / 4 + y / 4) % 2 == 0 {
                100.0
            } else {
                120.0
            }
        });
        let t = texture_weight(&g, w, h, 4, 2.0);
        let at = |x: usize, y: usize| t[y * w + x];
        for y in [10, 40, 70] {
            assert!(at(20, y) < 0.5, "flat: {}", at(20, y));
            assert!(at(100, y) > 0.99, "textured: {}", at(100, y));
        }
        // Off: all ones; odd sizes and a one-pixel image work.
        assert!(texture_weight(&g, w, h, 4, 0.0).iter().all(|&v| v == 1.0));
        assert_eq!(texture_weight(&[5.0], 1, 1, 4, 2.0), vec![0.0]);
        let odd = texture_weight(&g[..7 * 13], 7, 13, 4, 2.0);
        assert_eq!(odd.len(), 91);
        assert!(odd.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    }

    /// Beside a bright textured square on a noisy black backdrop, the backdrop's texture ratio stays at the noise
    /// (about 1) although the square's edge is in its window, where the plain window deviation is many times the
    /// noise; the square keeps its texture, and so does a textured pixel right at the edge.
    #[test]
    fn the_texture_ratio_of_a_backdrop_pixel_ignores_the_object_beside_it() {
        let (w, h) = (80, 60);
        let inside = |x: usize, y: usize| (30..60).contains(&x) && (15..45).contains(&y);
        let g = noisy(w, h, 1.0, 5, |x, y| {
            if !inside(x, y) {
                4.0
            } else if (x / 3 + y / 3) % 2 == 0 {
                150.0
            } else {
                190.0
            }
        });
        let ratio = texture_ratio(&g, w, h, 4);
        let plain = texture_weight(&g, w, h, 4, 1.0);
        let at = |v: &[f32], x: usize, y: usize| v[y * w + x];
        for (x, y) in [(27, 30), (28, 20), (45, 12), (10, 30)] {
            assert!(
                at(&ratio, x, y) < 1.6,
                "backdrop ({x}, {y}): {}",
                at(&ratio, x, y)
            );
        }
        // The plain deviation at the same pixels beside the edge: far above the noise.
        assert!(at(&plain, 27, 30) > 0.99 && at(&plain, 45, 12) > 0.99);
        for (x, y) in [(31, 30), (45, 30), (58, 43)] {
            assert!(
                at(&ratio, x, y) > 10.0,
                "square ({x}, {y}): {}",
                at(&ratio, x, y)
            );
        }
        assert!(texture_ratio(&[], 0, 0, 4).is_empty());
        // The row-wise kernel gives the bits of a plain loop over each pixel's window, at odd sizes and at a
        // radius wider than the image.
        for (w, h, radius) in [(80, 60, 4), (37, 23, 2), (5, 3, 4)] {
            let g = noisy(w, h, 2.0, 9, |x, y| {
                if (x * 7 + y * 3) % 11 < 5 {
                    30.0
                } else {
                    90.0
                }
            });
            let sigma = noise_sigma(&g, w, h).max(NOISE_FLOOR) / 3.0;
            let smooth: Vec<f32> = box_moments(&g, w, h, 1)
                .0
                .iter()
                .map(|&v| v as f32)
                .collect();
            let plain: Vec<f32> = (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w, i / w);
                    let c = smooth[i];
                    let (mut n, mut s1, mut s2) = (0u32, 0f64, 0f64);
                    for yy in y.saturating_sub(radius)..(y + radius + 1).min(h) {
                        for xx in x.saturating_sub(radius)..(x + radius + 1).min(w) {
                            let v = smooth[yy * w + xx];
                            if (v - c).abs() <= SIMILAR_NOISE * sigma + SIMILAR_SHARE * v.max(c) {
                                let d = (v - c) as f64;
                                n += 1;
                                s1 += d;
                                s2 += d * d;
                            }
                        }
                    }
                    let mean = s1 / n as f64;
                    ((s2 / n as f64 - mean * mean).max(0.0).sqrt() / sigma as f64) as f32
                })
                .collect();
            let fast = texture_ratio(&g, w, h, radius);
            assert!(
                plain
                    .iter()
                    .zip(&fast)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{w}x{h} radius {radius}"
            );
        }
        assert_eq!(texture_ratio(&[3.0], 1, 1, 4), vec![0.0]);
    }
}
