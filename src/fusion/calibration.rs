//! The photometric filter as a probability. The network's confidence (probability mass around the chosen plane)
//! is high wherever the cost volume is smooth, which on a textureless backdrop means "carried in", not
//! "measured"; the reference image's texture against its noise says whether there was anything to match. A
//! logistic model of the two, fitted by `msder calibrate` on generated scenes with exact ground truth, gives
//! p(the depth is within 1% of the truth), so that `fusion.conf_threshold` reads as that probability.

use serde::{Deserialize, Serialize};

/// Confidences are clamped into [CONF_EPS, 1 - CONF_EPS] before the logit (many are exactly 1).
const CONF_EPS: f64 = 1e-3;
/// Texture ratios are clamped into [RATIO_MIN, RATIO_MAX] before the log (0 on a clipped black backdrop).
const RATIO_MIN: f64 = 0.05;
const RATIO_MAX: f64 = 100.0;

/// p = sigmoid(confidence_logit x logit(confidence) + texture_log x ln(texture ratio) + texture_log_sq x
/// ln(texture ratio)^2 + saturated x [the pixel is saturated] + bias), the texture ratio being
/// `texture::texture_ratio` (local deviation of the smoothed reference image over its noise). The square lets the
/// probability fall again at the strongest contrasts, which are depth edges more often than texture. Saturation
/// (`texture::SATURATED_GREY`) hides texture the way darkness does, but a saturated pixel saw a lit surface: its own
/// term lets the fit tell the two apart.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Calibration {
    pub confidence_logit: f64,
    pub texture_log: f64,
    pub texture_log_sq: f64,
    pub saturated: f64,
    pub bias: f64,
}

impl Default for Calibration {
    /// `msder calibrate` with the shipped model and the default [depth] settings (see pipeline.toml).
    fn default() -> Self {
        Calibration {
            confidence_logit: 0.5289204972560896,
            texture_log: 2.865423703849847,
            texture_log_sq: -0.5456976687395538,
            saturated: 3.693076632160818,
            bias: -5.244868082033586,
        }
    }
}

/// The model's inputs for one pixel: (logit of the confidence, log of the texture ratio, its square, 1 if
/// saturated), the first two clamped. A saturated pixel's texture is unknown, not absent: its texture terms are 0
/// and its own term stands for them.
#[inline]
pub fn features(confidence: f32, texture_ratio: f32, saturated: bool) -> [f64; 4] {
    let c = (confidence as f64).clamp(CONF_EPS, 1.0 - CONF_EPS);
    let r = if saturated {
        0.0
    } else {
        (texture_ratio as f64).clamp(RATIO_MIN, RATIO_MAX).ln()
    };
    [(c / (1.0 - c)).ln(), r, r * r, saturated as u8 as f64]
}

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

impl Calibration {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if [
            self.confidence_logit,
            self.texture_log,
            self.texture_log_sq,
            self.saturated,
            self.bias,
        ]
        .iter()
        .all(|v| v.is_finite())
        {
            Ok(())
        } else {
            Err("fusion.calibration: confidence_logit, texture_log, texture_log_sq, saturated and bias must be finite numbers".into())
        }
    }

    /// p(within 1%) of a pixel with this confidence, texture ratio and saturation.
    #[inline]
    pub fn probability(&self, confidence: f32, texture_ratio: f32, saturated: bool) -> f32 {
        let x = features(confidence, texture_ratio, saturated);
        sigmoid(
            self.weights()
                .dot(&nalgebra::Vector5::new(x[0], x[1], x[2], x[3], 1.0)),
        ) as f32
    }

    fn weights(&self) -> nalgebra::Vector5<f64> {
        nalgebra::Vector5::new(
            self.confidence_logit,
            self.texture_log,
            self.texture_log_sq,
            self.saturated,
            self.bias,
        )
    }

    /// Maximum-likelihood logistic fit (Newton's method, i.e. iteratively reweighted least squares, with a tiny
    /// ridge so that separable data stays finite). `samples` are (features, within 1%). Written here because the
    /// model has five parameters; a machine-learning crate would be most of the binary for it.
    pub fn fit(samples: &[([f64; 4], bool)]) -> std::result::Result<Calibration, String> {
        let positives = samples.iter().filter(|s| s.1).count();
        if positives == 0 || positives == samples.len() {
            return Err(format!(
                "calibration needs both right and wrong pixels ({positives} of {} within 1%)",
                samples.len()
            ));
        }
        let ridge = 1e-6 * samples.len() as f64;
        let mut beta = nalgebra::Vector5::<f64>::zeros();
        for _ in 0..50 {
            let mut hess = nalgebra::Matrix5::<f64>::identity() * ridge;
            let mut grad = -beta * ridge;
            for (x, y) in samples {
                let v = nalgebra::Vector5::new(x[0], x[1], x[2], x[3], 1.0);
                let p = sigmoid(beta.dot(&v));
                grad += v * ((*y as u8 as f64) - p);
                hess += v * v.transpose() * (p * (1.0 - p)).max(1e-12);
            }
            let step = hess
                .lu()
                .solve(&grad)
                .ok_or("calibration: singular system (the features do not vary)")?;
            beta += step;
            if step.amax() < 1e-9 {
                break;
            }
        }
        let c = Calibration {
            confidence_logit: beta[0],
            texture_log: beta[1],
            texture_log_sq: beta[2],
            saturated: beta[3],
            bias: beta[4],
        };
        c.validate().map(|_| c)
    }
}

/// One bin of a reliability curve: the pixels whose predicted probability is in [lo, hi).
#[derive(Clone, Debug, Serialize)]
pub struct ReliabilityBin {
    pub lo: f64,
    pub hi: f64,
    pub pixels: usize,
    /// Mean predicted probability in the bin (NaN when empty).
    pub predicted: f64,
    /// Share of the bin's pixels that are within 1% (NaN when empty).
    pub observed: f64,
}

/// The reliability curve of `predicted` against `right` in `bins` equal bins over [0, 1] (1 goes in the last).
pub fn reliability(predicted: &[f32], right: &[bool], bins: usize) -> Vec<ReliabilityBin> {
    let mut acc = vec![(0usize, 0f64, 0usize); bins];
    for (&p, &r) in predicted.iter().zip(right) {
        let k = ((p.clamp(0.0, 1.0) as f64 * bins as f64) as usize).min(bins - 1);
        acc[k].0 += 1;
        acc[k].1 += p as f64;
        acc[k].2 += r as usize;
    }
    acc.into_iter()
        .enumerate()
        .map(|(k, (n, sum, hits))| ReliabilityBin {
            lo: k as f64 / bins as f64,
            hi: (k + 1) as f64 / bins as f64,
            pixels: n,
            predicted: sum / n as f64,
            observed: hits as f64 / n as f64,
        })
        .collect()
}

/// Expected calibration error: the pixel-weighted mean of |observed - predicted| over the bins.
pub fn calibration_error(bins: &[ReliabilityBin]) -> f64 {
    let n: usize = bins.iter().map(|b| b.pixels).sum();
    bins.iter()
        .filter(|b| b.pixels > 0)
        .map(|b| b.pixels as f64 * (b.observed - b.predicted).abs())
        .sum::<f64>()
        / n.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples drawn from a known logistic model are fitted back to it, and the fitted probabilities are
    /// calibrated on them (the reliability curve lies on the diagonal).
    #[test]
    fn the_fit_recovers_a_known_model_and_is_calibrated() {
        let truth = Calibration {
            confidence_logit: 0.8,
            texture_log: 1.5,
            texture_log_sq: -0.2,
            saturated: 2.0,
            bias: -1.0,
        };
        // A deterministic generator (splitmix64) for the inputs and the Bernoulli draws.
        let mut state = 7u64;
        let mut uniform = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut samples = Vec::new();
        let mut conf_ratio = Vec::new();
        for _ in 0..40_000 {
            let c = (0.02 + 0.96 * uniform()) as f32;
            let r = (0.1 * 300f64.powf(uniform())) as f32;
            let sat = uniform() < 0.2;
            let p = truth.probability(c, r, sat) as f64;
            samples.push((features(c, r, sat), uniform() < p));
            conf_ratio.push((c, r, sat));
        }
        let fit = Calibration::fit(&samples).unwrap();
        assert!(
            (fit.confidence_logit - 0.8).abs() < 0.08
                && (fit.texture_log - 1.5).abs() < 0.1
                && (fit.texture_log_sq + 0.2).abs() < 0.05
                && (fit.saturated - 2.0).abs() < 0.2
                && (fit.bias + 1.0).abs() < 0.1,
            "{fit:?}"
        );
        let predicted: Vec<f32> = conf_ratio
            .iter()
            .map(|&(c, r, sat)| fit.probability(c, r, sat))
            .collect();
        let right: Vec<bool> = samples.iter().map(|s| s.1).collect();
        let bins = reliability(&predicted, &right, 10);
        assert_eq!(bins.iter().map(|b| b.pixels).sum::<usize>(), 40_000);
        assert!(calibration_error(&bins) < 0.02, "{bins:?}");
        // The raw confidence is not calibrated against the same outcomes.
        let raw: Vec<f32> = conf_ratio.iter().map(|&(c, _, _)| c).collect();
        assert!(calibration_error(&reliability(&raw, &right, 10)) > 0.05);
    }

    #[test]
    fn a_fit_needs_both_outcomes_and_varying_features() {
        let all_right = vec![([0.0, 1.0, 1.0, 0.0], true); 10];
        assert!(Calibration::fit(&all_right).unwrap_err().contains("both"));
        let constant: Vec<_> = (0..10)
            .map(|i| ([0.5, 0.5, 0.25, 0.0], i % 2 == 0))
            .collect();
        // Constant features: only the bias is determined; the ridge keeps the others finite.
        let c = Calibration::fit(&constant).unwrap();
        assert!(c.probability(0.9, 5.0, false).is_finite());
    }

    #[test]
    fn reliability_bins_count_every_pixel_once() {
        let p = [0.0, 0.05, 0.95, 1.0, 0.5];
        let r = [false, true, true, true, false];
        let bins = reliability(&p, &r, 10);
        assert_eq!(bins[0].pixels, 2);
        assert_eq!(bins[9].pixels, 2);
        assert_eq!(bins[5].pixels, 1);
        assert!((bins[0].observed - 0.5).abs() < 1e-12 && bins[9].observed == 1.0);
        assert!(bins[3].predicted.is_nan());
    }
}
