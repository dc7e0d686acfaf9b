//! Where inference time goes: wall time per part of `infer_view` (decoding, each part of the forward pass,
//! writing), summed over every call since the last `reset`. `msder bench infer` prints it and `run.json` records
//! it. The forward pass runs its parts one after another (each part spreads its own work over the threads), so
//! the parts' sum is the inference time.

use serde::Serialize;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// A part of inference, in the order it runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Reading the images, resizing, normalising and padding them.
    Decode,
    /// Both FPN levels of every view.
    Features,
    /// The fused warp + variance cost of stage 1 (the learned features).
    Stage1Cost,
    /// Census codes of every view.
    CensusCodes,
    /// The stage-1 census cost.
    CensusStage1,
    /// Stage-1 cost regularisation (both branches).
    Regularize1,
    /// Semi-global aggregation of the stage-1 logits.
    Aggregation,
    /// Edge-aware (or bilinear) upsampling of the stage-1 depth into stage 2's plane centres.
    Upsampling,
    /// The stage-2 census cost.
    CensusStage2,
    /// The fused warp + variance cost of stage 2.
    Stage2Cost,
    /// Stage-2 cost regularisation.
    Regularize2,
    /// Softmax, soft-argmin depth and the confidence of both stages.
    Regression,
    /// Gauss-Newton refinement.
    Refinement,
    /// The windowed Gauss-Newton refinement on the images (`[depth] subpixel_steps`).
    Subpixel,
    /// Writing the maps and previews.
    Write,
}

impl Part {
    pub const ALL: [Part; 15] = [
        Part::Decode,
        Part::Features,
        Part::Stage1Cost,
        Part::CensusCodes,
        Part::CensusStage1,
        Part::Regularize1,
        Part::Aggregation,
        Part::Upsampling,
        Part::CensusStage2,
        Part::Stage2Cost,
        Part::Regularize2,
        Part::Regression,
        Part::Refinement,
        Part::Subpixel,
        Part::Write,
    ];

    /// The name in `run.json` and in `msder bench infer`'s table.
    pub fn name(self) -> &'static str {
        match self {
            Part::Decode => "decode",
            Part::Features => "features",
            Part::Stage1Cost => "stage1_learned_cost",
            Part::CensusCodes => "census_codes",
            Part::CensusStage1 => "census_stage1",
            Part::Regularize1 => "regularize_stage1",
            Part::Aggregation => "aggregation",
            Part::Upsampling => "edge_aware_upsampling",
            Part::CensusStage2 => "census_stage2",
            Part::Stage2Cost => "stage2_learned_cost",
            Part::Regularize2 => "regularize_stage2",
            Part::Regression => "regression_confidence",
            Part::Refinement => "gauss_newton",
            Part::Subpixel => "subpixel_refinement",
            Part::Write => "write_maps_previews",
        }
    }
}

static NANOS: [AtomicU64; Part::ALL.len()] = [const { AtomicU64::new(0) }; Part::ALL.len()];
/// Convolution arithmetic (floating-point operations, a multiply-add counted as two) per part.
static FLOPS: [AtomicU64; Part::ALL.len()] = [const { AtomicU64::new(0) }; Part::ALL.len()];
/// The part `timed` is running now (Part::ALL.len() = none); a nested `timed` restores the outer one on return.
static CURRENT: AtomicUsize = AtomicUsize::new(Part::ALL.len());

/// Runs `f`, adding its wall time to `part`.
#[inline]
pub fn timed<R>(part: Part, f: impl FnOnce() -> R) -> R {
    let start = Instant::now();
    let outer = CURRENT.swap(part as usize, Ordering::Relaxed);
    let r = f();
    CURRENT.store(outer, Ordering::Relaxed);
    NANOS[part as usize].fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
    r
}

/// Adds `flops` of convolution arithmetic to the part running now (none outside `timed`).
pub fn add_flops(flops: u64) {
    if let Some(f) = FLOPS.get(CURRENT.load(Ordering::Relaxed)) {
        f.fetch_add(flops, Ordering::Relaxed);
    }
}

/// Sets every part's time and arithmetic to zero.
pub fn reset() {
    for n in NANOS.iter().chain(&FLOPS) {
        n.store(0, Ordering::Relaxed);
    }
}

/// Convolution GFLOP per part since the last reset (parts without convolutions left out).
pub fn conv_gflop() -> Vec<(String, f64)> {
    Part::ALL
        .iter()
        .map(|&p| {
            (
                p.name().to_string(),
                FLOPS[p as usize].load(Ordering::Relaxed) as f64 * 1e-9,
            )
        })
        .filter(|(_, g)| *g > 0.0)
        .collect()
}

/// Seconds per part since the last reset, in the order the parts run.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PartTimes(pub Vec<(String, f64)>);

impl PartTimes {
    pub fn now() -> Self {
        PartTimes(
            Part::ALL
                .iter()
                .map(|&p| {
                    (
                        p.name().to_string(),
                        NANOS[p as usize].load(Ordering::Relaxed) as f64 * 1e-9,
                    )
                })
                .collect(),
        )
    }

    pub fn total(&self) -> f64 {
        self.0.iter().map(|(_, s)| s).sum()
    }

    /// As a JSON object, part name -> seconds.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::Value::Object(
            self.0
                .iter()
                .map(|(n, s)| (n.clone(), serde_json::json!(s)))
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timed_parts_add_up_and_reset() {
        reset();
        timed(Part::Write, || {
            std::thread::sleep(std::time::Duration::from_millis(20))
        });
        timed(Part::Write, || {
            std::thread::sleep(std::time::Duration::from_millis(10))
        });
        let t = PartTimes::now();
        let write =
            t.0.iter()
                .find(|(n, _)| n == "write_maps_previews")
                .unwrap()
                .1;
        assert!((0.03..1.0).contains(&write), "{write}");
        assert!(
            (t.total() - write).abs() < 0.5,
            "other parts ran meanwhile: {t:?}"
        );
        reset();
        let write = PartTimes::now()
            .0
            .iter()
            .find(|(n, _)| n == "write_maps_previews")
            .unwrap()
            .1;
        assert!(write < 0.03, "{write}");
    }
}
