//! Real scenes without ground truth for semi-supervised training (`msder train --unlabeled DIR`).
//!
//! Their labels are pseudo-labels: the full pipeline's depth (network, census costs and aggregation, at
//! `max_dim`) for every view, kept only where at least `min_agree` sources agree geometrically (the round trip
//! through the source's own depth map lands within `pix_threshold` pixels and `depth_threshold` relative depth: the
//! fusion's check), weighted by the map's confidence. They are made with the weights current at the start of each
//! self-training round and cached in a run folder per round, so a resumed run reuses them.
//! Samples are a reference and its best sources, one random window of all of them (cameras cropped and scaled
//! with it) resized to the training size.

use super::data::Sample;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::filter::{check_view, ViewMaps};
use crate::fusion::FusionConfig;
use crate::io::{read_pfm, write_pfm, FloatImage};
use crate::mvs::infer::{infer_view, run_paths, write_view};
use crate::mvs::net::{image_tensor, MsderNet, ViewBatch};
use crate::mvs::DepthConfig;
use crate::scene::{best_sources, Scene, ViewPairs};
use candle_core::{Device, Tensor};
use rand::Rng;
use std::path::{Path, PathBuf};

/// How pseudo-labels are made (`msder train --pseudo-*`, `[adapt.pseudo]`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PseudoLabelConfig {
    /// Longer image side the pipeline runs at (the labels' resolution; crops are taken from it).
    pub max_dim: u32,
    /// Sources that must agree for a pixel to be kept.
    pub min_agree: usize,
    /// Round trip below this many pixels ...
    pub pix_threshold: f64,
    /// ... and this relative depth error.
    pub depth_threshold: f64,
    /// Sources checked per view (the best of its pair list).
    pub num_sources: usize,
}

impl Default for PseudoLabelConfig {
    fn default() -> Self {
        PseudoLabelConfig {
            max_dim: 640,
            min_agree: 2,
            pix_threshold: 1.0,
            depth_threshold: 0.01,
            num_sources: 10,
        }
    }
}

impl PseudoLabelConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.max_dim < 32 || self.min_agree == 0 || self.num_sources == 0 {
            return Err(
                "pseudo-labels: need max_dim >= 32, min_agree >= 1 and num_sources >= 1".into(),
            );
        }
        if !(self.pix_threshold > 0.0 && self.depth_threshold > 0.0) {
            return Err("pseudo-labels: pix_threshold and depth_threshold must be positive".into());
        }
        Ok(())
    }
}

/// One view of an unlabeled scene at the labels' resolution.
pub struct PseudoView {
    pub image: image::RgbImage,
    pub camera: Camera,
    /// The pseudo-label (0 = none) and its weight (the confidence where kept, else 0).
    pub depth: Vec<f32>,
    pub weight: Vec<f32>,
    pub range: (f64, f64),
}

impl PseudoView {
    /// The share of the view's pixels that carry a label.
    pub fn labelled_share(&self) -> f64 {
        self.depth.iter().filter(|&&d| d > 0.0).count() as f64 / self.depth.len().max(1) as f64
    }
}

/// An unlabeled scene with its pseudo-labels.
pub struct PseudoScene {
    pub root: PathBuf,
    pub views: Vec<PseudoView>,
    pub pairs: Vec<ViewPairs>,
}

/// Opens an unlabeled scene folder and checks that it can be trained on: every view has a depth range and some view
/// has a source. Errors name the folder.
pub fn open_unlabeled(root: &Path) -> Result<(Scene, Vec<ViewPairs>)> {
    let scene = Scene::load(root)?;
    if scene.len() < 2 {
        return Err(Error::format(
            root,
            "an unlabeled training scene needs at least two views",
        ));
    }
    if let Some(v) = scene.views.iter().find(|v| v.depth_range.is_none()) {
        return Err(Error::format(
            root,
            format!(
                "view {} has no depth range (its cam file has no depth line and the scene no sparse points)",
                v.name
            ),
        ));
    }
    let pairs = match &scene.pairs {
        Some(p) => p.clone(),
        None => crate::select::select_views(&scene, &crate::select::SelectConfig::default())?.pairs,
    };
    let usable = pairs.iter().any(|p| {
        p.sources
            .iter()
            .any(|s| s.0 != p.reference && s.0 < scene.len())
    });
    if !usable {
        return Err(Error::format(
            root,
            "no view has a usable source view (pair.txt lists none, or view selection found no pair of cameras \
             that see the same scene with enough disparity)",
        ));
    }
    Ok((scene, pairs))
}

/// Runs the pipeline over every view of `scene` into the run folder `cache` (views whose maps are there already are
/// read back) and keeps the geometrically consistent pixels as pseudo-labels.
pub fn pseudo_label_scene(
    scene: &Scene,
    pairs: &[ViewPairs],
    net: &MsderNet,
    depth: &DepthConfig,
    pl: &PseudoLabelConfig,
    cache: &Path,
    mut on_view: impl FnMut(usize, usize),
) -> Result<PseudoScene> {
    let cfg = DepthConfig {
        max_dim: pl.max_dim,
        ..depth.clone()
    };
    let dev = Device::Cpu;
    let n = scene.len();
    let mut maps = Vec::with_capacity(n);
    let mut confidences = Vec::with_capacity(n);
    for v in 0..n {
        let paths = run_paths(cache, v);
        let sources = best_sources(pairs, v, n, cfg.num_views - 1);
        let cached = paths.depth.is_file() && paths.confidence.is_file();
        if !cached && !sources.is_empty() {
            let r = infer_view(scene, net, &cfg, v, &sources, &dev)?;
            write_view(cache, scene, &r)?;
        }
        on_view(v + 1, n);
        // A view without sources has no map: it gets no labels and serves only as a source.
        let (d, c) = if paths.depth.is_file() {
            (read_pfm(&paths.depth)?, read_pfm(&paths.confidence)?)
        } else {
            let (w, h) = crate::mvs::infer::working_size(
                scene.views[v].camera.width,
                scene.views[v].camera.height,
                cfg.max_dim,
            );
            let z = FloatImage::from_vec(w as usize, h as usize, vec![0.0; (w * h) as usize]);
            (z.clone(), z)
        };
        let img = scene.load_image(v)?;
        let img = image::imageops::resize(
            &img,
            d.width as u32,
            d.height as u32,
            image::imageops::FilterType::Triangle,
        );
        let camera = scene.views[v]
            .camera
            .scaled(d.width as u32, d.height as u32);
        maps.push(std::sync::Arc::new(ViewMaps {
            depth: d,
            image: img,
            camera,
        }));
        confidences.push(c);
    }
    let fcfg = FusionConfig {
        conf_threshold: 0.0,
        pix_threshold: pl.pix_threshold,
        depth_threshold: pl.depth_threshold,
        min_views: pl.min_agree,
        num_sources: pl.num_sources,
        ..Default::default()
    };
    let mut views = Vec::with_capacity(n);
    for r in 0..n {
        let srcs: Vec<std::sync::Arc<ViewMaps>> = best_sources(pairs, r, n, pl.num_sources)
            .into_iter()
            .map(|s| maps[s].clone())
            .collect();
        let m = &maps[r];
        // A view with fewer sources than min_agree (a stereo pair has one) needs all of them to agree.
        let kept = if srcs.is_empty() {
            vec![false; m.depth.data.len()]
        } else {
            let fcfg = FusionConfig {
                min_views: fcfg.min_views.min(srcs.len()),
                ..fcfg.clone()
            };
            check_view(r, m, None, &srcs, &fcfg).2
        };
        let range = scene.views[r]
            .depth_range
            .as_ref()
            .map(|d| (d.min, d.max))
            .unwrap_or((0.0, 0.0));
        let (depth, weight): (Vec<f32>, Vec<f32>) = kept
            .iter()
            .zip(&m.depth.data)
            .zip(&confidences[r].data)
            .map(|((&k, &d), &c)| {
                if k {
                    (d, c.clamp(0.0, 1.0))
                } else {
                    (0.0, 0.0)
                }
            })
            .unzip();
        let label = FloatImage::from_vec(m.depth.width, m.depth.height, depth.clone());
        write_pfm(&cache.join("pseudo").join(format!("{r:08}.pfm")), &label)?;
        views.push(PseudoView {
            image: m.image.clone(),
            camera: m.camera.clone(),
            depth,
            weight,
            range,
        });
    }
    Ok(PseudoScene {
        root: scene.root.clone(),
        views,
        pairs: pairs.to_vec(),
    })
}

impl PseudoScene {
    /// A random training sample: a labelled reference view, its best `views - 1` sources, one random window of all of
    /// them between the training size and the largest that fits (upscaled where the maps are smaller), resized to
    /// width x height.
    pub fn sample(
        &self,
        rng: &mut impl Rng,
        width: u32,
        height: u32,
        views: usize,
        device: &Device,
    ) -> Result<Sample> {
        let n = self.views.len();
        let r = rng.random_range(0..n);
        let mut chosen = vec![r];
        chosen.extend(best_sources(&self.pairs, r, n, views - 1));
        if chosen.len() < 2 {
            return Err(Error::format(&self.root, format!("view {r} has no source")));
        }
        let rv = &self.views[r];
        let (mw, mh) = (rv.camera.width, rv.camera.height);
        // The window: the training size times s, s from 1 (native resolution) to the largest that fits.
        let fit = (mw as f64 / width as f64).min(mh as f64 / height as f64);
        let s = if fit > 1.0 {
            rng.random_range(1.0..=fit)
        } else {
            fit
        };
        let cw = ((width as f64 * s).round() as u32).clamp(1, mw);
        let ch = ((height as f64 * s).round() as u32).clamp(1, mh);
        let x0 = rng.random_range(0..=mw - cw);
        let y0 = rng.random_range(0..=mh - ch);
        let mut imgs = Vec::with_capacity(chosen.len());
        let mut raws = Vec::with_capacity(chosen.len());
        let mut cameras = Vec::with_capacity(chosen.len());
        for &v in &chosen {
            let pv = &self.views[v];
            if (pv.camera.width, pv.camera.height) != (mw, mh) {
                return Err(Error::format(
                    &self.root,
                    format!("views {r} and {v} differ in size: a sample's windows must match"),
                ));
            }
            let crop = image::imageops::crop_imm(&pv.image, x0, y0, cw, ch).to_image();
            let img = image::imageops::resize(
                &crop,
                width,
                height,
                image::imageops::FilterType::Triangle,
            );
            imgs.push(image_tensor(&img, device).map_err(|e| Error::Other(e.to_string()))?);
            raws.push(img);
            cameras.push(
                pv.camera
                    .cropped(x0 as i64, y0 as i64, cw, ch)
                    .scaled(width, height),
            );
        }
        // Nearest samples of the label and its weight (interpolating depth across edges would invent surfaces).
        let (w, h) = (width as usize, height as usize);
        let mut gt = vec![0f32; w * h];
        let mut weight = vec![0f32; w * h];
        for y in 0..h {
            let sy = y0 as usize
                + (((y as f64 + 0.5) * ch as f64 / h as f64) as usize).min(ch as usize - 1);
            for x in 0..w {
                let sx = x0 as usize
                    + (((x as f64 + 0.5) * cw as f64 / w as f64) as usize).min(cw as usize - 1);
                let i = sy * mw as usize + sx;
                gt[y * w + x] = rv.depth[i];
                weight[y * w + x] = rv.weight[i];
            }
        }
        if gt.iter().filter(|&&d| d > 0.0).count() < gt.len() / 20 {
            return Err(Error::format(
                &self.root,
                format!("view {r}: too few pseudo-labels in this window"),
            ));
        }
        let images = Tensor::stack(&imgs, 0).map_err(|e| Error::Other(e.to_string()))?;
        Ok(Sample {
            batch: ViewBatch {
                images,
                cameras,
                depth_min: rv.range.0,
                depth_max: rv.range.1,
            },
            gt,
            weight: Some(weight),
            raw: Some(
                super::photometric::raw_images(&raws, device)
                    .map_err(|e| Error::Other(e.to_string()))?,
            ),
        })
    }
}
