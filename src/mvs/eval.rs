//! `msder eval-depth`: depth quality of a model on real stereo pairs with dense ground truth (Middlebury: the share
//! of pixels whose disparity error exceeds 2 px, missing pixels counting as bad, and the share within 1% relative
//! depth) and on generated held-out scenes (median relative depth error, share within 1%).

use super::infer::infer_view;
use super::net::MsderNet;
use super::DepthConfig;
use crate::depthmap::complete::{complete_map, DepthView};
use crate::error::{Error, Result};
use crate::io::read_pfm;
use crate::scene::Scene;
use crate::select::{select_views, SelectConfig};
use serde::Serialize;
use std::path::Path;

#[derive(Clone, Debug, Serialize)]
pub struct StereoRow {
    pub scene: String,
    pub gt_pixels: usize,
    /// Share of GT pixels with |disparity error| > 2 px or no prediction, after dense completion
    /// (`[depth.complete]`: left-right check against the right view's depth map, filling, median).
    pub bad2: f64,
    /// Share of GT pixels within 1% relative depth error, after completion.
    pub within_1pct: f64,
    /// The same two for the network's own depth map.
    pub bad2_network: f64,
    pub within_1pct_network: f64,
    pub seconds: f64,
    /// Seconds the model took to adapt to the pair first (`eval-depth --adapt-steps`).
    pub adapt_seconds: Option<f64>,
    /// The network map's GT pixels as fusion's calibration sees them (confidence, texture ratio of the left image,
    /// within 1%): its reliability on real photographs.
    #[serde(skip)]
    pub outcomes: Vec<PixelOutcome>,
}

#[derive(Clone, Debug, Serialize)]
pub struct SyntheticRow {
    pub seed: u64,
    pub pixels: usize,
    pub median_rel_error: f64,
    pub within_1pct: f64,
}

/// GT pixels, and the bad-2px and within-1% shares of a depth map against GT depth (0 = unknown), `fb` =
/// focal x baseline.
pub fn stereo_errors(depth: &[f32], gt: &[f32], fb: f64) -> (usize, f64, f64) {
    let (mut n, mut bad, mut within) = (0usize, 0usize, 0usize);
    for (p, g) in depth.iter().zip(gt) {
        let g = *g as f64;
        if !(g > 0.0) {
            continue;
        }
        n += 1;
        let p = *p as f64;
        if !(p > 0.0) || (fb / p - fb / g).abs() > 2.0 {
            bad += 1;
        }
        if p > 0.0 && (p - g).abs() < 0.01 * g {
            within += 1;
        }
    }
    let d = n.max(1) as f64;
    (n, bad as f64 / d, within as f64 / d)
}

/// Evaluates a two-view scene folder (reference = view 0) against `gt_depth/00000000.pfm`: the network's depth
/// map, and that map completed with the help of the right view's (inferred with the left as its source).
/// `texture_radius` is fusion's, for the pixels' texture ratios (`StereoRow::outcomes`).
pub fn eval_stereo(
    root: &Path,
    net: &MsderNet,
    cfg: &DepthConfig,
    texture_radius: usize,
) -> Result<StereoRow> {
    let start = std::time::Instant::now();
    let scene = Scene::load(root)?;
    if scene.len() < 2 {
        return Err(Error::format(root, "a stereo scene needs two views"));
    }
    let gt_path = root.join("gt_depth/00000000.pfm");
    let gt = read_pfm(&gt_path)?;
    let cfg2 = DepthConfig {
        num_views: 2,
        max_dim: 0,
        ..cfg.clone()
    };
    let dev = candle_core::Device::Cpu;
    let left = infer_view(&scene, net, &cfg2, 0, &[1], &dev)?;
    if (left.width, left.height) != (gt.width, gt.height) {
        return Err(Error::format(
            &gt_path,
            "ground truth size differs from the image size",
        ));
    }
    let right = infer_view(&scene, net, &cfg2, 1, &[0], &dev)?;
    let (c0, c1) = (&scene.views[0].camera, &scene.views[1].camera);
    let dense = complete_map(
        &DepthView {
            camera: c0,
            depth: &left.depth,
        },
        &left.confidence,
        &[DepthView {
            camera: c1,
            depth: &right.depth,
        }],
        &cfg.complete,
    );
    let fb = c0.k[(0, 0)] * (c0.center() - c1.center()).norm();
    let (n, bad2_network, within_1pct_network) = stereo_errors(&left.depth, &gt.data, fb);
    let (_, bad2, within_1pct) = stereo_errors(&dense, &gt.data, fb);
    let image = crate::fusion::image_at_size(scene.load_image(0)?, left.width, left.height);
    let (ratio, saturated) = crate::fusion::texture::calibration_inputs(&image, texture_radius);
    let outcomes = (0..gt.data.len())
        .filter(|&i| gt.data[i] > 0.0 && left.depth[i] > 0.0)
        .map(|i| PixelOutcome {
            confidence: left.confidence[i],
            texture_ratio: ratio[i],
            saturated: saturated[i],
            right: ((left.depth[i] - gt.data[i]) / gt.data[i]).abs() < 0.01,
        })
        .collect();
    Ok(StereoRow {
        scene: root
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        gt_pixels: n,
        bad2,
        within_1pct,
        bad2_network,
        within_1pct_network,
        seconds: start.elapsed().as_secs_f64(),
        adapt_seconds: None,
        outcomes,
    })
}

/// Evaluates a generated scene (never used in training) at `size` with `views` views: every view is a reference.
pub fn eval_generated(
    seed: u64,
    size: (u32, u32),
    views: usize,
    net: &MsderNet,
    cfg: &DepthConfig,
    tmp: &Path,
) -> Result<SyntheticRow> {
    let root = tmp.join(format!("heldout-{seed}"));
    let opts = crate::synth::SynthOptions {
        preset: crate::synth::Preset::Dtu,
        views: 8,
        width: size.0,
        height: size.1,
        seed,
        gt_spacing: 10.0,
        lighting_jitter: 1.0,
        ..Default::default()
    };
    crate::synth::write_scene(&opts, &root)?;
    let scene = Scene::load(&root)?;
    let pairs = select_views(&scene, &SelectConfig::default())?.pairs;
    let cfg = DepthConfig {
        num_views: views,
        ..cfg.clone()
    };
    let mut rel = Vec::new();
    for v in [0usize, 3, 6] {
        let sources: Vec<usize> = pairs[v].sources.iter().map(|s| s.0).collect();
        let r = infer_view(&scene, net, &cfg, v, &sources, &candle_core::Device::Cpu)?;
        let gt = read_pfm(&root.join(format!("gt_depth/{v:08}.pfm")))?;
        let range = scene.views[v]
            .depth_range
            .clone()
            .expect("synth writes ranges");
        for (p, g) in r.depth.iter().zip(&gt.data) {
            let g = *g as f64;
            if g >= range.min && g <= range.max {
                rel.push((*p as f64 - g).abs() / g);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&root);
    let n = rel.len();
    let within = rel.iter().filter(|&&e| e < 0.01).count();
    rel.sort_by(f64::total_cmp);
    Ok(SyntheticRow {
        seed,
        pixels: n,
        median_rel_error: if n > 0 { rel[n / 2] } else { f64::NAN },
        within_1pct: within as f64 / n.max(1) as f64,
    })
}

/// One pixel of a generated scene's depth map, for `msder calibrate`: the network's confidence, the texture ratio
/// of the reference image as fusion computes it, and whether the depth is within 1% of the truth (never where no
/// surface is: every depth on the empty backdrop is wrong).
#[derive(Clone, Copy, Debug)]
pub struct PixelOutcome {
    pub confidence: f32,
    pub texture_ratio: f32,
    pub saturated: bool,
    pub right: bool,
}

/// Every view of the generated scene `opts` as a reference (sources from view selection), every `stride`-th pixel
/// of its depth map: the outcomes fusion's calibration is fitted and checked on.
pub fn generated_outcomes(
    opts: &crate::synth::SynthOptions,
    net: &MsderNet,
    cfg: &DepthConfig,
    texture_radius: usize,
    stride: usize,
    tmp: &Path,
) -> Result<Vec<PixelOutcome>> {
    let root = tmp.join(format!(
        "calibration-{:?}-{}-{}",
        opts.preset, opts.exposure, opts.seed
    ));
    crate::synth::write_scene(opts, &root)?;
    let scene = Scene::load(&root)?;
    let pairs = select_views(&scene, &SelectConfig::default())?.pairs;
    let mut out = Vec::new();
    for v in 0..scene.len() {
        let sources = crate::scene::best_sources(&pairs, v, scene.len(), cfg.num_views - 1);
        if sources.is_empty() {
            continue;
        }
        let r = infer_view(&scene, net, cfg, v, &sources, &candle_core::Device::Cpu)?;
        let gt_path = root.join(format!("gt_depth/{v:08}.pfm"));
        let gt = read_pfm(&gt_path)?;
        if (gt.width, gt.height) != (r.width, r.height) {
            return Err(Error::format(
                &gt_path,
                format!(
                    "ground truth is {}x{}, the depth map {}x{} (calibrate at the scene's own size)",
                    gt.width, gt.height, r.width, r.height
                ),
            ));
        }
        let image = crate::fusion::image_at_size(scene.load_image(v)?, r.width, r.height);
        let (ratio, saturated) = crate::fusion::texture::calibration_inputs(&image, texture_radius);
        for i in (0..r.depth.len()).step_by(stride.max(1)) {
            let (d, g) = (r.depth[i], gt.data[i]);
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            out.push(PixelOutcome {
                confidence: r.confidence[i],
                texture_ratio: ratio[i],
                saturated: saturated[i],
                right: g > 0.0 && ((d - g) / g).abs() < 0.01,
            });
        }
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(out)
}
