//! A hand-crafted matching cost for stage 1: census transforms (Zabih & Woodfill) of the full-resolution grey
//! images, compared by Hamming distance at every stage-1 plane and averaged over each 4x4 block of a stage-1
//! pixel. Added to the learned costs before the semi-global aggregation (`census_weight`), it gives the
//! aggregation a second, texture-driven opinion where the small network is confidently wrong; it has no
//! parameters, so training only learns around it.

use super::warp::ViewWarp;
use rayon::prelude::*;

/// Half width of the census window (7x7: 48 comparison bits; 5x5 was 0.4 points worse on Middlebury bad-2px).
const RADIUS: i64 = 3;
const BITS: f32 = ((2 * RADIUS + 1) * (2 * RADIUS + 1) - 1) as f32;

/// Census bits of an h x w image plane: bit i is set when the i-th window neighbour is darker than the centre
/// (neighbours outside the image repeat the border).
pub fn census_transform(gray: &[f32], h: usize, w: usize) -> Vec<u64> {
    assert_eq!(gray.len(), h * w, "census: image size");
    let mut out = vec![0u64; h * w];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let c = gray[y * w + x];
            let mut bits = 0u64;
            let mut i = 0;
            for dy in -RADIUS..=RADIUS {
                let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
                for dx in -RADIUS..=RADIUS {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                    if gray[yy * w + xx] < c {
                        bits |= 1 << i;
                    }
                    i += 1;
                }
            }
            *o = bits;
        }
    });
    out
}

/// The channel planes of view `i` of a normalised (V, C, H, W) batch, host side.
pub fn view_channels(images: &[f32], i: usize, c: usize, n: usize) -> Vec<&[f32]> {
    (0..c)
        .map(|k| &images[(i * c + k) * n..(i * c + k + 1) * n])
        .collect()
}

/// Census cost (d, H/4, W/4) in [0, 1], row-major, from `views[i][channel]` planes (reference first): the Hamming
/// distance between the reference's census codes (one per colour channel, so that colour texture of even
/// brightness counts too) and the source's at the nearest pixel of each full-resolution pixel's projection at
/// each plane depth, as a share of the bits, averaged over the block's 16 pixels and the sources that see it. A plane no source sees at a
/// pixel takes that pixel's mean over the planes that are seen (neutral), or 0.5 when none is.
pub fn census_cost(
    views: &[Vec<&[f32]>],
    (hh, ww): (usize, usize),
    warps: &[ViewWarp],
    planes: &[f32],
) -> Vec<f32> {
    assert_eq!(views.len(), warps.len() + 1, "census: one warp per source");
    let channels = views[0].len();
    // codes[view][pixel * channels + channel]
    let codes: Vec<Vec<u64>> = views
        .iter()
        .map(|planes| {
            assert_eq!(planes.len(), channels, "census: channels per view");
            let per: Vec<Vec<u64>> = planes.iter().map(|p| census_transform(p, hh, ww)).collect();
            (0..hh * ww)
                .flat_map(|p| per.iter().map(move |c| c[p]))
                .collect()
        })
        .collect();
    let bits = BITS * channels as f32;
    let (h, w, d) = (hh / 4, ww / 4, planes.len());
    let mut per_pixel = vec![0f32; h * w * d];
    per_pixel
        .par_chunks_mut(w * d)
        .enumerate()
        .for_each(|(y, row)| {
            let mut sum = vec![0f32; d];
            let mut count = vec![0u32; d];
            for x in 0..w {
                sum.iter_mut().for_each(|s| *s = 0.0);
                count.iter_mut().for_each(|c| *c = 0);
                for by in 0..4 {
                    let v = 4 * y + by;
                    for bx in 0..4 {
                        let u = 4 * x + bx;
                        let px = (v * ww + u) * channels;
                        let code = &codes[0][px..px + channels];
                        for (s, warp) in warps.iter().enumerate() {
                            let a = warp.ray(u as f64, v as f64);
                            for (k, &z) in planes.iter().enumerate() {
                                let Some((su, sv)) = warp.project(&a, z as f64) else {
                                    continue;
                                };
                                let (su, sv) = (su.round(), sv.round());
                                if su < 0.0 || sv < 0.0 || su >= ww as f64 || sv >= hh as f64 {
                                    continue;
                                }
                                let q = (sv as usize * ww + su as usize) * channels;
                                let other = &codes[s + 1][q..q + channels];
                                let diff: u32 = code
                                    .iter()
                                    .zip(other)
                                    .map(|(a, b)| (a ^ b).count_ones())
                                    .sum();
                                sum[k] += diff as f32;
                                count[k] += 1;
                            }
                        }
                    }
                }
                let seen: Vec<f32> = (0..d)
                    .filter(|&k| count[k] > 0)
                    .map(|k| sum[k] / (count[k] as f32 * bits))
                    .collect();
                let neutral = if seen.is_empty() {
                    0.5
                } else {
                    seen.iter().sum::<f32>() / seen.len() as f32
                };
                let out = &mut row[x * d..(x + 1) * d];
                for k in 0..d {
                    out[k] = if count[k] > 0 {
                        sum[k] / (count[k] as f32 * bits)
                    } else {
                        neutral
                    };
                }
            }
        });
    // (h, w, d) -> (d, h, w).
    let mut cost = vec![0f32; d * h * w];
    for p in 0..h * w {
        for k in 0..d {
            cost[k * h * w + p] = per_pixel[p * d + k];
        }
    }
    cost
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use nalgebra::{Matrix3, Vector3};

    fn camera(tx: f64, w: u32, h: u32) -> Camera {
        Camera::new(
            Matrix3::new(
                40.0,
                0.0,
                w as f64 / 2.0,
                0.0,
                40.0,
                h as f64 / 2.0,
                0.0,
                0.0,
                1.0,
            ),
            Matrix3::identity(),
            Vector3::new(tx, 0.0, 0.0),
            w,
            h,
        )
    }

    /// A random-dot texture: census distinguishes every position.
    fn texture(h: usize, w: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..h * w)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32
            })
            .collect()
    }

    #[test]
    fn census_bits_follow_the_neighbours() {
        // A horizontal ramp: the left neighbours (dx < 0) are darker, the others not.
        let (h, w) = (7, 7);
        let g: Vec<f32> = (0..h * w).map(|i| (i % w) as f32).collect();
        let c = census_transform(&g, h, w);
        let mut want = 0u64;
        let mut i = 0;
        for dy in -RADIUS..=RADIUS {
            for dx in -RADIUS..=RADIUS {
                if dx == 0 && dy == 0 {
                    continue;
                }
                if dx < 0 {
                    want |= 1 << i;
                }
                i += 1;
            }
        }
        assert_eq!(c[3 * w + 3], want);
        assert_eq!(c[3 * w + 3].count_ones() as i64, RADIUS * (2 * RADIUS + 1));
    }

    #[test]
    fn cost_is_lowest_at_the_true_plane() {
        // A fronto-parallel plane at depth 2 seen by a camera shifted along x: the source image is the reference
        // shifted right by f * B / Z = 40 * 0.4 / 2 = 8 px.
        let (hh, ww) = (32usize, 64usize);
        let reference = texture(hh, ww, 7);
        let shift = 8usize;
        let source: Vec<f32> = (0..hh * ww)
            .map(|i| {
                let (y, x) = (i / ww, i % ww);
                if x >= shift {
                    reference[y * ww + x - shift]
                } else {
                    0.0
                }
            })
            .collect();
        let c0 = camera(0.0, ww as u32, hh as u32);
        let c1 = camera(0.4, ww as u32, hh as u32);
        // At depth 2 the reference pixel x is the source pixel x + 8.
        let warps = [ViewWarp::new(&c0, &c1)];
        let planes: Vec<f32> = (0..9).map(|k| 1.2 + 0.2 * k as f32).collect();
        let cost = census_cost(
            &[vec![&reference[..]], vec![&source[..]]],
            (hh, ww),
            &warps,
            &planes,
        );
        let (h, w) = (hh / 4, ww / 4);
        assert_eq!(cost.len(), planes.len() * h * w);
        let true_k = 4; // depth 2.0
        let mut checked = 0;
        for y in 1..h - 1 {
            for x in 1..w - 3 {
                let p = y * w + x;
                let best = (0..planes.len())
                    .min_by(|&a, &b| cost[a * h * w + p].total_cmp(&cost[b * h * w + p]))
                    .unwrap();
                assert_eq!(best, true_k, "pixel ({x}, {y})");
                assert!(
                    cost[true_k * h * w + p] < 0.05,
                    "{}",
                    cost[true_k * h * w + p]
                );
                checked += 1;
            }
        }
        assert!(checked > 50);
    }
}
