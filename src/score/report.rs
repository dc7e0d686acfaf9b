//! Score outputs: `scores.json`, colour-coded error clouds like the official tools, and a PNG of the
//! precision / recall curves (drawn here with the preview module's digit font: plotters needs system fonts for
//! any text, which a fresh machine does not have).

use super::dtu::DtuDetail;
use super::tnt::TntDetail;
use crate::error::Result;
use crate::io::preview::{draw_text, format_value};
use crate::io::{write_ply, PointCloud};
use image::{Rgb, RgbImage};
use std::path::Path;

fn lerp(a: [f64; 3], b: [f64; 3], t: f64) -> [u8; 3] {
    [0, 1, 2].map(|i| ((a[i] + (b[i] - a[i]) * t.clamp(0.0, 1.0)) * 255.0).round() as u8)
}

/// matplotlib's hot_r: white (0) through yellow and red to black (1).
pub fn hot_r(t: f64) -> [u8; 3] {
    let x = 1.0 - t.clamp(0.0, 1.0);
    let r = (x / 0.365).clamp(0.0, 1.0);
    let g = ((x - 0.365) / (0.746 - 0.365)).clamp(0.0, 1.0);
    let b = ((x - 0.746) / (1.0 - 0.746)).clamp(0.0, 1.0);
    [r, g, b].map(|v| (v * 255.0).round() as u8)
}

fn cloud(points: &[[f64; 3]], colors: Vec<[u8; 3]>, dist: Vec<f32>) -> PointCloud {
    PointCloud {
        positions: points.to_vec(),
        colors: Some(colors),
        extras: vec![("distance".into(), dist)],
        ..Default::default()
    }
}

/// DTU clouds: accuracy (prediction: blue = masked out, white to red up to `vis_dist`, green >= max_dist) and
/// completeness (GT above the plane, same colours). Their `distance` property saturates at max_dist (the searches
/// stop there: the protocol drops those points); -1 = masked out. Both files are written at once.
pub fn write_dtu_clouds(dir: &Path, d: &DtuDetail, vis_dist: f64, max_dist: f64) -> Result<()> {
    let colour = |x: f64| {
        if x >= max_dist {
            [0u8, 255, 0]
        } else {
            lerp([1.0, 1.0, 1.0], [1.0, 0.0, 0.0], x / vis_dist)
        }
    };
    let acc_colors = d
        .pred_dist
        .iter()
        .map(|x| x.map_or([0, 0, 255], colour))
        .collect();
    let acc_dist = d
        .pred_dist
        .iter()
        .map(|x| x.map_or(-1.0, |v| v.min(max_dist) as f32))
        .collect();
    let comp_colors = d.gt_dist.iter().map(|&x| colour(x)).collect();
    let (a, b) = rayon::join(
        || {
            write_ply(
                &dir.join("accuracy_errors.ply"),
                &cloud(&d.pred_down, acc_colors, acc_dist),
            )
        },
        || {
            write_ply(
                &dir.join("completeness_errors.ply"),
                &cloud(
                    &d.gt_above,
                    comp_colors,
                    d.gt_dist.iter().map(|&v| v.min(max_dist) as f32).collect(),
                ),
            )
        },
    );
    a.and(b)
}

/// T&T clouds: precision (prediction) and recall (GT) coloured by hot_r of min(d, 3 tau) / (3 tau); the `distance`
/// property saturates at 5 tau (where the searches stop). Both files are written at once.
pub fn write_tnt_clouds(dir: &Path, d: &TntDetail) -> Result<()> {
    let tau = d.scores.tau;
    let c = |x: &f64| hot_r(x.min(3.0 * tau) / (3.0 * tau));
    let write = |name: &str, pts: &[[f64; 3]], dist: &[f64]| {
        write_ply(
            &dir.join(name),
            &cloud(
                pts,
                dist.iter().map(c).collect(),
                dist.iter().map(|&v| v.min(5.0 * tau) as f32).collect(),
            ),
        )
    };
    let (a, b) = rayon::join(
        || write("precision_errors.ply", &d.pred, &d.pred_dist),
        || write("recall_errors.ply", &d.gt, &d.gt_dist),
    );
    a.and(b)
}

/// Cumulative curves: precision in red, recall in blue, x from 0 to the last threshold, y from 0 to 1, a grey
/// line at tau.
pub fn curve_plot(thresholds: &[f64], precision: &[f64], recall: &[f64], tau: f64) -> RgbImage {
    let (w, h) = (640u32, 420u32);
    let (x0, y0, x1, y1) = (60i64, 20i64, 620i64, 380i64);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let xmax = thresholds.last().copied().unwrap_or(1.0).max(1e-12);
    let px = |x: f64| x0 + ((x / xmax) * (x1 - x0) as f64).round() as i64;
    let py = |y: f64| y1 - (y.clamp(0.0, 1.0) * (y1 - y0) as f64).round() as i64;
    let put = |img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    };
    for x in x0..=x1 {
        put(&mut img, x, y1, [0, 0, 0]);
    }
    for y in y0..=y1 {
        put(&mut img, x0, y, [0, 0, 0]);
        put(&mut img, px(tau), y, [170, 170, 170]);
    }
    for (curve, c) in [(precision, [220u8, 30, 30]), (recall, [30, 60, 220])] {
        for k in 1..curve.len().min(thresholds.len()) {
            let (xa, ya, xb, yb) = (
                px(thresholds[k - 1]),
                py(curve[k - 1]),
                px(thresholds[k]),
                py(curve[k]),
            );
            let steps = (xb - xa).abs().max((yb - ya).abs()).max(1);
            for s in 0..=steps {
                let (x, y) = (xa + (xb - xa) * s / steps, ya + (yb - ya) * s / steps);
                for d in -1..=1 {
                    put(&mut img, x, y + d, c);
                }
            }
        }
    }
    for i in 0..=5 {
        let v = xmax * i as f64 / 5.0;
        draw_text(
            &mut img,
            (px(v) - 10).max(0) as u32,
            (y1 + 8) as u32,
            &format_value(v),
            2,
        );
        draw_text(
            &mut img,
            4,
            (py(i as f64 / 5.0) - 5).max(0) as u32,
            &format!("{:.1}", i as f64 / 5.0),
            2,
        );
    }
    img
}

pub fn write_plot(path: &Path, img: &RgbImage) -> Result<()> {
    crate::io::save_png(path, &image::DynamicImage::ImageRgb8(img.clone()))
}
