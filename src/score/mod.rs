//! Scoring point clouds the way the benchmarks do (`msder score`): DTU accuracy / completeness / overall and
//! Tanks-and-Temples precision / recall / F-score, with colour-coded error clouds and a curve plot.

pub mod dtu;
pub mod mat;
pub mod report;
pub mod tnt;

use crate::error::{Error, Result};
use crate::io::PointCloud;
use std::path::Path;

/// Rejects clouds the metrics are undefined on: empty, or with non-finite coordinates.
pub fn check_cloud(cloud: &PointCloud, path: &Path, what: &str) -> Result<()> {
    if cloud.is_empty() {
        return Err(Error::format(
            path,
            format!("the {what} cloud is empty: nothing to score"),
        ));
    }
    if let Some(i) = cloud
        .positions
        .iter()
        .position(|p| p.iter().any(|v| !v.is_finite()))
    {
        return Err(Error::format(
            path,
            format!("{what} point {i} has a non-finite coordinate"),
        ));
    }
    Ok(())
}

/// Mean of the values below `max` (f64 accumulation) and their count; NaN when none.
pub fn mean_below(values: &[f64], max: f64) -> (f64, usize) {
    let (mut s, mut n) = (0.0f64, 0usize);
    for &v in values {
        if v < max {
            s += v;
            n += 1;
        }
    }
    (if n > 0 { s / n as f64 } else { f64::NAN }, n)
}

/// Median of the values below `max`; NaN when none.
pub fn median_below(values: &[f64], max: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|&x| x < max).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}
