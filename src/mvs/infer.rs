//! `msder infer`: runs the network over a scene's views and writes depth, confidence, the stage-1 depth and PNG
//! previews. Images are optionally downsized (`max_dim`), padded to the multiple of 8 the network needs, and
//! the outputs cropped back; cameras follow every resize.

use super::net::{image_tensor, MsderNet, ViewBatch};
use super::DepthConfig;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::preview::{write_preview, ColorMap};
use crate::io::{write_pfm, FloatImage};
use crate::profile::{timed, Part};
use crate::scene::Scene;
use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};

/// Size a view is processed at: its own size, scaled down so the longer side is at most `max_dim` (0 = no limit).
pub fn working_size(width: u32, height: u32, max_dim: u32) -> (u32, u32) {
    let long = width.max(height);
    if max_dim == 0 || long <= max_dim {
        return (width, height);
    }
    let s = max_dim as f64 / long as f64;
    (
        ((width as f64 * s).round() as u32).max(8),
        ((height as f64 * s).round() as u32).max(8),
    )
}

/// One view's result, cropped to its working size.
pub struct ViewDepth {
    pub view: usize,
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
    /// Stage-1 depth at a quarter of the padded size (hq x wq).
    pub stage1: FloatImage,
    pub sources: Vec<usize>,
}

/// Loads the reference and source images at working size, pads them to a common multiple of 8 and builds the batch.
pub fn prepare_batch(
    scene: &Scene,
    views: &[usize],
    max_dim: u32,
    device: &Device,
) -> Result<(ViewBatch, (u32, u32))> {
    let reference = &scene.views[views[0]];
    let range = reference
        .depth_range
        .as_ref()
        .ok_or_else(|| Error::format(&reference.image_path, "no depth range for this view (run select-views with sparse points, or add a depth line to its cam file)"))?;
    let mut imgs = Vec::with_capacity(views.len());
    let mut cams: Vec<Camera> = Vec::with_capacity(views.len());
    for &v in views {
        let view = &scene.views[v];
        let img = scene.load_image(v)?;
        if (img.width(), img.height()) != (view.camera.width, view.camera.height) {
            return Err(Error::format(
                &view.image_path,
                "image size changed since the scene was loaded",
            ));
        }
        let (w, h) = working_size(img.width(), img.height(), max_dim);
        let img = if (w, h) != (img.width(), img.height()) {
            image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
        } else {
            img
        };
        cams.push(view.camera.scaled(w, h));
        imgs.push(img);
    }
    let pw = imgs
        .iter()
        .map(|i| i.width())
        .max()
        .unwrap_or(8)
        .div_ceil(8)
        * 8;
    let ph = imgs
        .iter()
        .map(|i| i.height())
        .max()
        .unwrap_or(8)
        .div_ceil(8)
        * 8;
    let mut tensors = Vec::with_capacity(imgs.len());
    for img in &imgs {
        let t = image_tensor(img, device).map_err(|e| Error::Other(e.to_string()))?;
        // Zero padding (the normalised mean) at the right and bottom keeps the intrinsics unchanged.
        let t = t
            .pad_with_zeros(2, 0, (pw - img.width()) as usize)
            .and_then(|t| t.pad_with_zeros(1, 0, (ph - img.height()) as usize))
            .map_err(|e| Error::Other(e.to_string()))?;
        tensors.push(t);
    }
    for c in cams.iter_mut() {
        c.width = pw;
        c.height = ph;
    }
    let images = Tensor::stack(&tensors, 0).map_err(|e| Error::Other(e.to_string()))?;
    let size = (imgs[0].width(), imgs[0].height());
    Ok((
        ViewBatch {
            images,
            cameras: cams,
            depth_min: range.min,
            depth_max: range.max,
        },
        size,
    ))
}

/// Runs the network for reference view `v` with the given sources.
pub fn infer_view(
    scene: &Scene,
    net: &MsderNet,
    cfg: &DepthConfig,
    v: usize,
    sources: &[usize],
    device: &Device,
) -> Result<ViewDepth> {
    let mut views = vec![v];
    views.extend(sources.iter().copied().take(cfg.num_views - 1));
    if views.len() < 2 {
        return Err(Error::format(
            &scene.views[v].image_path,
            "no source view to infer depth with (pair.txt lists none, or view selection found no camera \
             with at least select.min_disparity_px of disparity that sees the same scene)",
        ));
    }
    crate::alloc::keep_freed_memory();
    let (batch, (w, h)) = timed(Part::Decode, || {
        prepare_batch(scene, &views, cfg.max_dim, device)
    })?;
    let pw = batch.cameras[0].width as usize;
    let out = net
        .forward(&batch, cfg, false)
        .map_err(|e| Error::Other(format!("view {v}: {e}")))?;
    let full = out
        .refined
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| Error::Other(e.to_string()))?;
    let (w, h) = (w as usize, h as usize);
    let mut depth = Vec::with_capacity(w * h);
    let mut confidence = Vec::with_capacity(w * h);
    for y in 0..h {
        depth.extend_from_slice(&full[y * pw..y * pw + w]);
        confidence.extend_from_slice(&out.confidence[y * pw..y * pw + w]);
    }
    let (hq, wq) = out
        .depth1
        .dims2()
        .map_err(|e| Error::Other(e.to_string()))?;
    let s1 = out
        .depth1
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| Error::Other(e.to_string()))?;
    Ok(ViewDepth {
        view: v,
        width: w,
        height: h,
        depth,
        confidence,
        stage1: FloatImage::from_vec(wq, hq, s1),
        sources: views[1..].to_vec(),
    })
}

/// Output paths of one view under a run folder.
pub struct RunPaths {
    pub depth: PathBuf,
    pub confidence: PathBuf,
    pub stage1: PathBuf,
    pub depth_preview: PathBuf,
    pub confidence_preview: PathBuf,
}

pub fn run_paths(out: &Path, v: usize) -> RunPaths {
    RunPaths {
        depth: out.join("depth").join(format!("{v:08}.pfm")),
        confidence: out.join("confidence").join(format!("{v:08}.pfm")),
        stage1: out.join("depth_stage1").join(format!("{v:08}.pfm")),
        depth_preview: out.join("previews").join(format!("depth_{v:08}.png")),
        confidence_preview: out.join("previews").join(format!("confidence_{v:08}.png")),
    }
}

/// Writes one view's maps and previews (each file atomically).
pub fn write_view(out: &Path, scene: &Scene, r: &ViewDepth) -> Result<()> {
    timed(Part::Write, || write_view_files(out, scene, r))
}

fn write_view_files(out: &Path, scene: &Scene, r: &ViewDepth) -> Result<()> {
    let p = run_paths(out, r.view);
    let depth = FloatImage::from_vec(r.width, r.height, r.depth.clone());
    let conf = FloatImage::from_vec(r.width, r.height, r.confidence.clone());
    write_pfm(&p.stage1, &r.stage1)?;
    let (lo, hi) = scene.views[r.view]
        .depth_range
        .as_ref()
        .map(|d| (d.min, d.max))
        .unwrap_or((0.0, 1.0));
    write_preview(&p.depth_preview, &depth, lo, hi, ColorMap::Turbo)?;
    write_preview(&p.confidence_preview, &conf, 0.0, 1.0, ColorMap::Viridis)?;
    write_pfm(&p.confidence, &conf)?;
    // The depth map last: its presence marks the view as done.
    write_pfm(&p.depth, &depth)
}
