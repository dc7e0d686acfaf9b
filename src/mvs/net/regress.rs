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
