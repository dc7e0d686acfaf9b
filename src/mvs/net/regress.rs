//! Soft-argmin depth regression and MVSNet-style confidence.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

/// Probabilities over planes (softmax over dim 0 of the logits (D, h, w)); `candle_nn::ops::softmax` is used
/// because `softmax_last_dim` has no gradient.
pub fn probabilities(logits: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax(logits, 0)
}

/// Expected depth: sum over planes of probability x hypothesis -> (h, w).
pub fn expected_depth(prob: &Tensor, hypotheses: &Tensor) -> Result<Tensor> {
    prob.mul(hypotheses)?.sum(0)
}

/// `probabilities` and `expected_depth` on the host for inference (no gradient), spread over threads in blocks
/// of pixels: logits and hypotheses (D, n) -> probabilities (D, n) and depth (n). candle's ops run on one thread;
/// this does their arithmetic in their order (max over the planes, exp of the difference, a sum from 0 in plane
/// order, a division; then the products summed from 0 in plane order), so the results are the same bits.
///
/// With `window` > 0 the depth is instead taken over the planes within `window` of each pixel's most probable plane
/// (the first of equal maxima): their probability-weighted depths summed in plane order, over their probability.
/// Over all planes the soft-argmin of a two-peaked distribution lies between the peaks, where stage 2's narrow
/// search then finds neither; the mode's window keeps the stronger peak (Tulyakov et al. 2018's sub-pixel MAP).
/// The probabilities are the same either way.
pub fn probabilities_and_depth_host(
    logits: &[f32],
    hyps: &[f32],
    d: usize,
    window: usize,
) -> (Vec<f32>, Vec<f32>) {
    assert!(
        d > 0 && logits.len().is_multiple_of(d) && hyps.len() == logits.len(),
        "regression: shapes"
    );
    let n = logits.len() / d;
    const BLOCK: usize = 2048;
    let mut prob = vec![0f32; d * n];
    let mut depth = vec![0f32; n];
    let prob_ptr = super::conv::SharedMut(prob.as_mut_ptr());
    depth
        .par_chunks_mut(BLOCK)
        .enumerate()
        .for_each(|(b, out)| {
            let p0 = b * BLOCK;
            let m = out.len();
            // SAFETY: block b alone writes columns p0..p0 + m of every plane.
            let plane = |k: usize| unsafe {
                std::slice::from_raw_parts_mut(prob_ptr.get().add(k * n + p0), m)
            };
            let mut max = logits[p0..p0 + m].to_vec();
            for k in 1..d {
                for (mx, &l) in max.iter_mut().zip(&logits[k * n + p0..k * n + p0 + m]) {
                    if l > *mx {
                        *mx = l;
                    }
                }
            }
            let mut sum = vec![0f32; m];
            for k in 0..d {
                let row = plane(k);
                for (((o, &l), &mx), s) in row
                    .iter_mut()
                    .zip(&logits[k * n + p0..])
                    .zip(&max)
                    .zip(sum.iter_mut())
                {
                    *o = (l - mx).exp();
                    *s += *o;
                }
            }
            out.iter_mut().for_each(|v| *v = 0.0);
            for k in 0..d {
                let row = plane(k);
                if window > 0 {
                    row.iter_mut().zip(&sum).for_each(|(o, &s)| *o /= s);
                    continue;
                }
                for (((o, &s), &hy), dep) in row
                    .iter_mut()
                    .zip(&sum)
                    .zip(&hyps[k * n + p0..])
                    .zip(out.iter_mut())
                {
                    *o /= s;
                    *dep += *o * hy;
                }
            }
            if window > 0 {
                // The modes, plane by plane (contiguous rows, so the comparisons vectorise), then each window.
                let mut best = plane(0).to_vec();
                let mut mode = vec![0u32; m];
                for k in 1..d {
                    for ((bv, md), &v) in best.iter_mut().zip(mode.iter_mut()).zip(plane(k).iter())
                    {
                        let higher = v > *bv;
                        *bv = if higher { v } else { *bv };
                        *md = if higher { k as u32 } else { *md };
                    }
                }
                for (i, (o, &md)) in out.iter_mut().zip(&mode).enumerate() {
                    let md = md as usize;
                    let (mut mass, mut weighted) = (0f32, 0f32);
                    for k in md.saturating_sub(window)..=(md + window).min(d - 1) {
                        let pk = plane(k)[i];
                        mass += pk;
                        weighted += pk * hyps[k * n + p0 + i];
                    }
                    *o = weighted / mass;
                }
            }
        });
    (prob, depth)
}

/// Confidence = probability mass of the 4 planes around the expected plane index (as MVSNet), per pixel.
/// `prob` is (D, h*w) flattened on the host.
pub fn confidence(prob: &[f32], planes: usize, pixels: usize) -> Vec<f32> {
    (0..pixels)
        .into_par_iter()
        .map(|p| {
            let idx: f32 = (0..planes).map(|k| prob[k * pixels + p] * k as f32).sum();
            let i0 = idx.floor() as i64;
            (i0 - 1..=i0 + 2)
                .filter(|&k| k >= 0 && (k as usize) < planes)
                .map(|k| prob[k as usize * pixels + p])
                .sum::<f32>()
                .clamp(0.0, 1.0)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The host regression is candle's softmax and expected depth bit for bit (planes 8 and 48, a pixel count that
    /// is not a multiple of the block, logits far apart, equal maxima).
    #[test]
    fn host_regression_is_candles_bit_for_bit() {
        use candle_core::{Device, Tensor};
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (d, n) in [(8, 5000), (48, 2049), (1, 7)] {
            let mut logits: Vec<f32> = (0..d * n).map(|_| rng.random_range(-30.0..30.0)).collect();
            // Ties at the maximum.
            if d > 1 {
                logits[n + 3] = logits[3].max(logits[n + 3]);
                logits[3] = logits[n + 3];
            }
            let hyps: Vec<f32> = (0..d * n).map(|_| rng.random_range(400.0..900.0)).collect();
            let lt = Tensor::from_vec(logits.clone(), (d, 1, n), &Device::Cpu).unwrap();
            let ht = Tensor::from_vec(hyps.clone(), (d, 1, n), &Device::Cpu).unwrap();
            let prob = probabilities(&lt).unwrap();
            let depth = expected_depth(&prob, &ht).unwrap();
            let want_p = prob.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let want_d = depth.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (got_p, got_d) = probabilities_and_depth_host(&logits, &hyps, d, 0);
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same(&got_p, &want_p), "probabilities, d = {d}");
            assert!(same(&got_d, &want_d), "depth, d = {d}");
        }
    }

    /// The mode's window: a two-peaked pixel takes the stronger peak's depth (the full soft-argmin lies between
    /// the peaks), a one-peaked pixel whose mass lies inside the window keeps its expected depth, the window is cut
    /// at the first and last planes, and the first of equal maxima is the mode. The logits are the probabilities'
    /// logarithms (a plane without mass gets 1e-12), and the probabilities are those of the full regression.
    #[test]
    fn windowed_depth_keeps_the_stronger_peak() {
        let (d, n) = (10, 4);
        let hyps: Vec<f32> = (0..d * n).map(|i| 100.0 + 10.0 * (i / n) as f32).collect();
        let mut given = vec![1e-12f32; d * n];
        // (plane, pixel, probability). Pixel 0: 0.5 at plane 2 and 0.1 either side, 0.3 at plane 8. Pixel 1: all
        // of it within planes 4..=6. Pixel 2: the mode at plane 0, mass at planes 0 to 3. Pixel 3: equal maxima at
        // planes 1 and 7.
        for (k, p, v) in [
            (1, 0, 0.1),
            (2, 0, 0.5),
            (3, 0, 0.1),
            (8, 0, 0.3),
            (4, 1, 0.25),
            (5, 1, 0.5),
            (6, 1, 0.25),
            (0, 2, 0.4),
            (1, 2, 0.3),
            (2, 2, 0.2),
            (3, 2, 0.1),
            (1, 3, 0.5),
            (7, 3, 0.5),
        ] {
            given[k * n + p] = v;
        }
        let logits: Vec<f32> = given.iter().map(|p| p.ln()).collect();
        let (prob, z) = probabilities_and_depth_host(&logits, &hyps, d, 2);
        assert_eq!(prob, probabilities_and_depth_host(&logits, &hyps, d, 0).0);
        let full = |p: usize| {
            (0..d)
                .map(|k| prob[k * n + p] * hyps[k * n + p])
                .sum::<f32>()
        };
        assert!(
            (full(0) - 138.0).abs() < 1e-3,
            "the soft-argmin is between the peaks"
        );
        assert!((z[0] - 120.0).abs() < 1e-4, "{z:?}");
        assert!(
            (z[1] - full(1)).abs() < 1e-4 && (z[1] - 150.0).abs() < 1e-4,
            "{z:?}"
        );
        assert!(
            (z[2] - (0.4 * 100.0 + 0.3 * 110.0 + 0.2 * 120.0) / 0.9).abs() < 1e-3,
            "{z:?}"
        );
        assert!((z[3] - 110.0).abs() < 1e-4, "{z:?}");
        // More pixels than a block: the same per pixel.
        let big = 5000;
        let mut lb = vec![0f32; d * big];
        let mut hb = vec![0f32; d * big];
        for p in 0..big {
            for k in 0..d {
                lb[k * big + p] = logits[k * n + p % n];
                hb[k * big + p] = hyps[k * n + p % n];
            }
        }
        let (_, zb) = probabilities_and_depth_host(&lb, &hb, d, 2);
        assert!((0..big).all(|p| zb[p].to_bits() == z[p % n].to_bits()));
        // A window as wide as the planes is the expected depth normalised by the mass (here 1).
        let (_, all) = probabilities_and_depth_host(&logits, &hyps, d, d);
        for p in 0..n {
            assert!((all[p] - full(p)).abs() < 1e-3, "pixel {p}: {all:?}");
        }
    }

    #[test]
    fn confidence_of_a_peaked_distribution_is_high() {
        // 6 planes, 2 pixels: one peaked at plane 3, one uniform.
        let mut prob = vec![0f32; 12];
        prob[3 * 2] = 0.9;
        prob[2 * 2] = 0.1;
        for k in 0..6 {
            prob[k * 2 + 1] = 1.0 / 6.0;
        }
        let c = confidence(&prob, 6, 2);
        assert!((c[0] - 1.0).abs() < 1e-6, "{c:?}");
        assert!((c[1] - 4.0 / 6.0).abs() < 1e-6, "{c:?}");
    }
}
