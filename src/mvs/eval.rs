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
    /// Where the bad pixels are: out of the right view, occluded in it, untextured, or textured.
    pub bad_by_kind: BadPixelBreakdown,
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
        if judge_2px(p, g, fb).0 {
            bad += 1;
        }
        if p > 0.0 && (p - g).abs() < 0.01 * g {
            within += 1;
        }
    }
    let d = n.max(1) as f64;
    (n, bad as f64 / d, within as f64 / d)
}

/// Whether a prediction `p` of GT depth `g` is bad at 2 px of disparity (missing counts as bad), and whether it
/// is more than 2 px too near; `fb` = focal x baseline.
fn judge_2px(p: f64, g: f64, fb: f64) -> (bool, bool) {
    if !(p > 0.0) {
        return (true, false);
    }
    let e = fb / p - fb / g;
    (e.abs() > 2.0, e > 2.0)
}

/// What a left-view GT pixel is to two-view matching (`pixel_kinds`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelKind {
    /// Its GT point projects outside the right image: nothing there to match.
    OutOfView,
    /// Its GT point projects into the right image behind a nearer surface (the right view's GT depth there is
    /// more than `OCCLUSION_PX` of disparity nearer).
    Occluded,
    /// Seen by the right view, but its window holds no texture above the noise (texture ratio below
    /// `UNTEXTURED_RATIO`) or it is saturated: any depth matches about as well.
    Untextured,
    /// The rest: pixels matching can decide.
    Textured,
}

/// Disparity, in pixels, by which the right view's GT surface must be nearer for a pixel to count as occluded.
pub const OCCLUSION_PX: f64 = 1.0;

/// Texture ratio (fusion's: the window's grey deviation in units of the noise left after a 3x3 mean, about 1 where
/// there is only noise) under which a pixel counts as untextured: texture less than twice the noise. A reporting
/// line, not a tuned setting.
pub const UNTEXTURED_RATIO: f32 = 2.0;

/// Shares of a pair's GT pixels, one per `PixelKind`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct KindShares {
    pub out_of_view: f64,
    pub occluded: f64,
    pub untextured: f64,
    pub textured: f64,
}

impl KindShares {
    fn add(&mut self, kind: PixelKind, v: f64) {
        match kind {
            PixelKind::OutOfView => self.out_of_view += v,
            PixelKind::Occluded => self.occluded += v,
            PixelKind::Untextured => self.untextured += v,
            PixelKind::Textured => self.textured += v,
        }
    }

    /// The four in `PixelKind` order.
    pub fn values(&self) -> [f64; 4] {
        [
            self.out_of_view,
            self.occluded,
            self.untextured,
            self.textured,
        ]
    }
}

/// Where a pair's bad pixels (bad 2 px, missing counted) are. Every figure is a share of all the pair's GT
/// pixels, so that a map's four kinds sum to its bad-2px share.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BadPixelBreakdown {
    /// The GT pixels of each kind.
    pub pixels: KindShares,
    /// The network's own map's bad pixels of each kind.
    pub network: KindShares,
    /// The completed map's.
    pub completed: KindShares,
    /// Bad pixels whose depth is too near (disparity more than 2 px too large), of the two maps.
    pub network_too_near: f64,
    pub completed_too_near: f64,
}

/// The kind of each left-view pixel with GT depth (None elsewhere), from both views' GT depth maps (0 = unknown;
/// a right pixel without GT hides nothing), the left image's texture ratios and saturated pixels; `fb` = focal x
/// baseline.
pub fn pixel_kinds(
    (left, right): (&crate::camera::Camera, &crate::camera::Camera),
    (gt_left, gt_right): (&[f32], &[f32]),
    (ratio, saturated): (&[f32], &[bool]),
    fb: f64,
) -> Vec<Option<PixelKind>> {
    let (w, h) = (left.width as usize, left.height as usize);
    let (rw, rh) = (right.width as usize, right.height as usize);
    (0..w * h)
        .map(|i| {
            let g = gt_left[i] as f64;
            if !(g > 0.0) {
                return None;
            }
            let x = left.back_project((i % w) as f64, (i / w) as f64, g);
            let Some((u, v, z)) = right.project(&x).filter(|&(u, v, _)| right.contains(u, v))
            else {
                return Some(PixelKind::OutOfView);
            };
            let (ru, rv) = (
                (u.round() as usize).min(rw - 1),
                (v.round() as usize).min(rh - 1),
            );
            let g1 = gt_right[rv * rw + ru] as f64;
            if g1 > 0.0 && fb / g1 - fb / z > OCCLUSION_PX {
                return Some(PixelKind::Occluded);
            }
            if ratio[i] < UNTEXTURED_RATIO || saturated[i] {
                Some(PixelKind::Untextured)
            } else {
                Some(PixelKind::Textured)
            }
        })
        .collect()
}

/// `BadPixelBreakdown` of the network's and the completed map against `gt` (the same bad-pixel test as
/// `stereo_errors`), `fb` = focal x baseline.
pub fn bad_pixel_breakdown(
    kinds: &[Option<PixelKind>],
    (network, completed): (&[f32], &[f32]),
    gt: &[f32],
    fb: f64,
) -> BadPixelBreakdown {
    let mut b = BadPixelBreakdown::default();
    let n = kinds.iter().flatten().count().max(1) as f64;
    for (i, kind) in kinds.iter().enumerate() {
        let Some(kind) = *kind else { continue };
        b.pixels.add(kind, 1.0 / n);
        let (bad, near) = judge_2px(network[i] as f64, gt[i] as f64, fb);
        if bad {
            b.network.add(kind, 1.0 / n);
        }
        if near {
            b.network_too_near += 1.0 / n;
        }
        let (bad, near) = judge_2px(completed[i] as f64, gt[i] as f64, fb);
        if bad {
            b.completed.add(kind, 1.0 / n);
        }
        if near {
            b.completed_too_near += 1.0 / n;
        }
    }
    b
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
    // The right view's GT, where the pair has one, for the occluded pixels (without it none count as occluded).
    let gt_right_path = root.join("gt_depth/00000001.pfm");
    let gt_right = if gt_right_path.exists() {
        let g = read_pfm(&gt_right_path)?;
        if (g.width, g.height) != (right.width, right.height) {
            return Err(Error::format(
                &gt_right_path,
                "ground truth size differs from the image size",
            ));
        }
        g.data
    } else {
        vec![0.0; right.depth.len()]
    };
    let kinds = pixel_kinds((c0, c1), (&gt.data, &gt_right), (&ratio, &saturated), fb);
    let bad_by_kind = bad_pixel_breakdown(&kinds, (&left.depth, &dense), &gt.data, fb);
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
        bad_by_kind,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use nalgebra::{Matrix3, Vector3};

    const W: usize = 40;
    const H: usize = 20;
    /// Focal x baseline of `scene`'s pair.
    const FB: f64 = 10.0;

    /// A rectified pair (f = 100, the right camera 0.1 to the right: focal x baseline 10) looking at a background
    /// plane at depth 2 (5 px of disparity) with a box at depth 1 (10 px) in left columns 20..26, right 10..16.
    fn scene() -> ((Camera, Camera), Vec<f32>, Vec<f32>) {
        let k = Matrix3::new(100.0, 0.0, 20.0, 0.0, 100.0, 10.0, 0.0, 0.0, 1.0);
        let left = Camera::new(k, Matrix3::identity(), Vector3::zeros(), W as u32, H as u32);
        let right = Camera::new(
            k,
            Matrix3::identity(),
            Vector3::new(-0.1, 0.0, 0.0),
            W as u32,
            H as u32,
        );
        let depth = |box_cols: std::ops::Range<usize>| -> Vec<f32> {
            (0..W * H)
                .map(|i| {
                    if box_cols.contains(&(i % W)) {
                        1.0
                    } else {
                        2.0
                    }
                })
                .collect()
        };
        ((left, right), depth(20..26), depth(10..16))
    }

    #[test]
    fn pixels_are_out_of_view_occluded_untextured_or_textured() {
        let ((l, r), mut gt_l, mut gt_r) = scene();
        gt_l[0] = 0.0;
        // A right pixel without GT hides nothing: left (17, 7) would be occluded by right (12, 7).
        gt_r[7 * W + 12] = 0.0;
        let mut ratio = vec![5.0f32; W * H];
        let mut saturated = vec![false; W * H];
        ratio[3 * W + 30] = 1.0;
        saturated[4 * W + 31] = true;
        let kinds = pixel_kinds((&l, &r), (&gt_l, &gt_r), (&ratio, &saturated), FB);
        for y in 0..H {
            for x in 0..W {
                let expect = if (x, y) == (0, 0) {
                    None
                } else if x < 5 {
                    // Background left of column 5 lands left of the right image.
                    Some(PixelKind::OutOfView)
                } else if (15..20).contains(&x) && (x, y) != (17, 7) {
                    // Background the box hides from the right view.
                    Some(PixelKind::Occluded)
                } else if (x, y) == (30, 3) || (x, y) == (31, 4) {
                    Some(PixelKind::Untextured)
                } else {
                    Some(PixelKind::Textured)
                };
                assert_eq!(kinds[y * W + x], expect, "pixel ({x}, {y})");
            }
        }
    }

    #[test]
    fn the_breakdown_splits_the_bad_pixels_by_kind_and_sums_to_the_bad_share() {
        let ((l, r), gt_l, gt_r) = scene();
        let (ratio, saturated) = (vec![5.0f32; W * H], vec![false; W * H]);
        let kinds = pixel_kinds((&l, &r), (&gt_l, &gt_r), (&ratio, &saturated), FB);
        let mut network = gt_l.clone();
        network[2 * W + 1] = 0.0; // out of view, missing: bad
        network[2 * W + 16] = 3.0; // occluded, 1.67 px too far: within 2 px
        network[3 * W + 16] = 5.0; // occluded, 3 px too far: bad
        network[5 * W + 30] = 1.2; // textured, 3.3 px too near: bad
        network[6 * W + 30] = 1.8; // textured, 0.56 px too near: within 2 px
        let completed = gt_l.clone();
        let b = bad_pixel_breakdown(&kinds, (&network, &completed), &gt_l, FB);
        let n = (W * H) as f64;
        assert_eq!(
            b.pixels.values().map(|v| (v * n).round()),
            [5.0 * 20.0, 5.0 * 20.0, 0.0, 30.0 * 20.0]
        );
        assert_eq!(
            b.network.values().map(|v| (v * n).round()),
            [1.0, 1.0, 0.0, 1.0]
        );
        assert_eq!((b.network_too_near * n).round(), 1.0);
        assert_eq!(b.completed, KindShares::default());
        let (_, bad2, _) = stereo_errors(&network, &gt_l, FB);
        assert!((b.network.values().iter().sum::<f64>() - bad2).abs() < 1e-12);
    }
}
