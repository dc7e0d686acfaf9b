//! Consistency filtering and fusion (`msder fuse`): per reference view, a photometric filter (confidence) and the
//! geometric filter of the reference MVS implementations (project into each source, sample its depth, back-project,
//! reproject; consistent below a pixel and a relative depth error), then fused points with colours averaged over the
//! consistent views, normals from the depth map's local surface, and the count of supporting views.

pub mod calibration;
pub mod filter;
pub mod normals;
pub mod texture;

use crate::camera::Camera;
use crate::depthmap::{confidence_path, read_depth_map};
use crate::error::{Error, Result};
use crate::io::{read_pfm, FloatImage, PointCloud};
use crate::scene::Scene;
use filter::{check_view_into, ViewMaps};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// `[fusion]` in pipeline.toml.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// Photometric filter: keep pixels whose confidence is above this; with `calibrated`, the calibrated
    /// probability of being within 1% (0.8 is the usual DTU setting for a raw MVSNet confidence).
    pub conf_threshold: f32,
    /// Geometric filter: reprojection error below this many pixels ...
    pub pix_threshold: f64,
    /// ... and relative depth error below this ...
    pub depth_threshold: f64,
    /// ... in at least this many source views.
    pub min_views: usize,
    /// Pixels whose photometric value (the calibrated probability or confidence, times the texture weight when
    /// that is on) reaches confident_threshold need only confident_min_views consistent sources (fixed
    /// thresholds only): a sparse ring sees much of its surface in two sources only. 0 = off.
    pub confident_threshold: f32,
    pub confident_min_views: usize,
    /// Use the "dynamic" consistency instead: levels i = 2..10, error < i/4 px and < i/1300 relative, kept when
    /// some level has at least i views agreeing.
    pub dynamic: bool,
    /// Source views checked per reference view (the best of pair.txt).
    pub num_sources: usize,
    /// Average the output points in voxels of this size (0 = keep every point).
    pub voxel_size: f64,
    /// Depth maps (with their images) kept in memory at once.
    pub cache_views: usize,
    /// Photometric agreement: a geometrically consistent source counts only where its colour at the projected
    /// pixel is within colour_tolerance + colour_ratio x the brighter of the two grey levels (0-255) of the
    /// reference pixel's. A black backdrop pixel fattened onto a bright object's depth fails it in every source
    /// that sees the object there. Both 0 = off.
    pub colour_tolerance: f32,
    pub colour_ratio: f32,
    /// Texture (`texture::texture_weight`): the photometric filter compares confidence times the reference
    /// image's texture weight, 1 - exp(-(s / (texture_multiple x noise / 3))^2), with conf_threshold; 0 = off.
    pub texture_multiple: f32,
    pub texture_radius: usize,
    /// Silhouette halos (`texture::wrong_side_of_edge`): in a (2 halo_radius + 1)^2 window, a pixel whose colour is
    /// nearer the pixels on other surfaces (depth more than halo_depth_ratio away) than those on its own is
    /// dropped; 0 = off.
    pub halo_radius: usize,
    pub halo_depth_ratio: f32,
    /// The photometric filter compares p(within 1%) of the confidence, the reference image's texture ratio (over
    /// the texture_radius window) and its saturation, from `[fusion.calibration]`, with conf_threshold instead of
    /// the raw confidence. `msder calibrate` fits the calibration.
    pub calibrated: bool,
    pub calibration: calibration::Calibration,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            conf_threshold: 0.1,
            pix_threshold: 1.0,
            depth_threshold: 0.01,
            min_views: 3,
            confident_threshold: 0.0,
            confident_min_views: 2,
            dynamic: false,
            num_sources: 10,
            voxel_size: 0.0,
            cache_views: 64,
            colour_tolerance: 0.0,
            colour_ratio: 0.0,
            texture_multiple: 0.0,
            texture_radius: 4,
            halo_radius: 0,
            halo_depth_ratio: 0.02,
            calibrated: true,
            calibration: calibration::Calibration::default(),
        }
    }
}

impl FusionConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.pix_threshold > 0.0 && self.depth_threshold > 0.0) {
            return Err("fusion.pix_threshold and fusion.depth_threshold must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.confident_threshold) {
            return Err("fusion.confident_threshold must be in 0..=1 (0 = off)".into());
        }
        if self.confident_threshold > 0.0 && self.dynamic {
            return Err(
                "fusion.confident_threshold works with the fixed thresholds only (dynamic = false)"
                    .into(),
            );
        }
        if self.num_sources == 0 || self.cache_views < 2 {
            return Err("fusion.num_sources must be >= 1 and fusion.cache_views >= 2".into());
        }
        if self.voxel_size < 0.0 {
            return Err("fusion.voxel_size must be >= 0".into());
        }
        if !(self.colour_tolerance >= 0.0 && self.colour_ratio >= 0.0) {
            return Err("fusion.colour_tolerance and fusion.colour_ratio must be >= 0".into());
        }
        if !(self.texture_multiple >= 0.0 && self.texture_multiple.is_finite())
            || self.texture_radius > 64
        {
            return Err("fusion: need texture_multiple >= 0 and texture_radius <= 64".into());
        }
        if self.halo_radius > 64 || !(self.halo_depth_ratio > 0.0) {
            return Err("fusion: need halo_radius <= 64 and halo_depth_ratio > 0".into());
        }
        self.calibration.validate()?;
        Ok(())
    }
}

/// A bounded cache of per-view depth maps, images (at depth-map resolution) and cameras, loaded on demand.
pub struct MapCache<'a> {
    scene: &'a Scene,
    run: PathBuf,
    cap: usize,
    inner: Mutex<(HashMap<usize, Arc<ViewMaps>>, VecDeque<usize>)>,
    /// How many maps were read from disk (a view evicted and needed again counts twice).
    loads: std::sync::atomic::AtomicUsize,
}

impl<'a> MapCache<'a> {
    pub fn new(scene: &'a Scene, run: &Path, cap: usize) -> Self {
        MapCache {
            scene,
            run: run.to_path_buf(),
            cap,
            inner: Mutex::new((HashMap::new(), VecDeque::new())),
            loads: Default::default(),
        }
    }

    pub fn get(&self, v: usize) -> Result<Arc<ViewMaps>> {
        {
            // Least recently used first out: a hit moves the view to the back.
            let mut guard = self.inner.lock().expect("cache lock");
            let (map, order) = &mut *guard;
            if let Some(m) = map.get(&v) {
                let m = m.clone();
                if let Some(pos) = order.iter().position(|&o| o == v) {
                    order.remove(pos);
                    order.push_back(v);
                }
                return Ok(m);
            }
        }
        let maps = Arc::new(self.load(v)?);
        let mut guard = self.inner.lock().expect("cache lock");
        let (map, order) = &mut *guard;
        if let std::collections::hash_map::Entry::Vacant(e) = map.entry(v) {
            e.insert(maps.clone());
            order.push_back(v);
            while order.len() > self.cap {
                if let Some(old) = order.pop_front() {
                    map.remove(&old);
                }
            }
        }
        Ok(maps)
    }

    fn load(&self, v: usize) -> Result<ViewMaps> {
        self.loads
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (depth, camera) = read_depth_map(self.scene, &self.run, v)?;
        let image = image_at_size(self.scene.load_image(v)?, depth.width, depth.height);
        Ok(ViewMaps {
            depth,
            image,
            camera,
        })
    }
}

/// A view's image at its depth map's size, as fusion sees it (the texture and the colours come from it).
pub fn image_at_size(img: image::RgbImage, w: usize, h: usize) -> image::RgbImage {
    if (img.width(), img.height()) != (w as u32, h as u32) {
        image::imageops::resize(
            &img,
            w as u32,
            h as u32,
            image::imageops::FilterType::Triangle,
        )
    } else {
        img
    }
}

/// Per-view fusion statistics.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ViewStats {
    pub view: usize,
    pub valid: usize,
    pub photometric: usize,
    pub geometric: usize,
    pub kept: usize,
}

/// The fused cloud and what each view contributed.
pub struct Fused {
    /// The fused points, one part per reference view in order (or one part after a voxel downsample): written as
    /// one PLY without concatenating them (that copy was 2.7 GB of fresh memory on a 49-view 1600x1200 scene).
    pub parts: Vec<PointCloud>,
    pub stats: Vec<ViewStats>,
}

impl Fused {
    pub fn len(&self) -> usize {
        self.parts.iter().map(|p| p.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All parts as one cloud (a copy).
    pub fn cloud(&self) -> PointCloud {
        PointCloud::concat(&self.parts)
    }

    /// Writes the points as one binary PLY (atomically).
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        crate::io::write_ply_parts(path, &self.parts)
    }
}

/// Fuses the depth maps of `views` (default all) of a run.
pub fn fuse(
    scene: &Scene,
    pairs: &[crate::scene::ViewPairs],
    run: &Path,
    cfg: &FusionConfig,
    views: Option<&[usize]>,
    on_view: &(dyn Fn() + Sync),
) -> Result<Fused> {
    fuse_with_masks(scene, pairs, run, cfg, views, on_view, None)
}

/// As `fuse`, also writing each view's kept pixels as `masks_dir/%08d.png` (255 = kept) when asked.
#[allow(clippy::too_many_arguments)]
pub fn fuse_with_masks(
    scene: &Scene,
    pairs: &[crate::scene::ViewPairs],
    run: &Path,
    cfg: &FusionConfig,
    views: Option<&[usize]>,
    on_view: &(dyn Fn() + Sync),
    masks_dir: Option<&Path>,
) -> Result<Fused> {
    let n = views.map_or(scene.len(), |v| v.len());
    let collected: Mutex<Vec<Option<PointCloud>>> = Mutex::new(vec![None; n]);
    let stats = fuse_views(
        scene,
        pairs,
        run,
        cfg,
        views,
        on_view,
        masks_dir,
        &|index, cloud| {
            if let Some(cloud) = cloud {
                collected.lock().expect("fusion results")[index] =
                    Some(std::mem::replace(cloud, filter::empty_fused_cloud()));
            }
        },
    )?;
    let mut parts: Vec<PointCloud> = collected
        .into_inner()
        .expect("fusion results")
        .into_iter()
        .map(|p| p.expect("every view succeeded"))
        .collect();
    if parts.is_empty() {
        // No views: one empty part, so the written PLY still has fusion's properties.
        parts.push(filter::empty_fused_cloud());
    }
    if cfg.voxel_size > 0.0 {
        parts = vec![voxel_average(&PointCloud::concat(&parts), cfg.voxel_size)];
    }
    Ok(Fused { parts, stats })
}

/// What `fuse_to_ply` wrote.
pub struct FusedPly {
    pub points: usize,
    pub stats: Vec<ViewStats>,
}

/// Fuses as `fuse_with_masks` and writes the points to `path` as one binary PLY (atomically). Without a voxel
/// downsample each view's points are written as soon as they and the views before them are done, so the cloud is
/// never held whole (2.7 GB on a 49-view 1600x1200 scene) and the writing runs beside the filtering.
#[allow(clippy::too_many_arguments)]
pub fn fuse_to_ply(
    scene: &Scene,
    pairs: &[crate::scene::ViewPairs],
    run: &Path,
    cfg: &FusionConfig,
    views: Option<&[usize]>,
    on_view: &(dyn Fn() + Sync),
    masks_dir: Option<&Path>,
    path: &Path,
) -> Result<FusedPly> {
    // Before the output file is created.
    cfg.validate().map_err(Error::Config)?;
    if cfg.voxel_size > 0.0 {
        let fused = fuse_with_masks(scene, pairs, run, cfg, views, on_view, masks_dir)?;
        fused.write_ply(path)?;
        return Ok(FusedPly {
            points: fused.len(),
            stats: fused.stats,
        });
    }
    // The writes run on a thread of their own: under a lock shared with the workers, a worker that finished a view
    // waited for the other's 40 MB write (about 70 ms into the page cache here) before it could hand its view over.
    let layout = crate::io::PlyLayout::of(&filter::empty_fused_cloud());
    let mut stream = crate::io::PlyStream::create(path, layout.clone())?;
    let spare: Mutex<Vec<Vec<u8>>> = Mutex::new(Vec::new());
    // Encoded records and their count by view index; None for a view that failed (its error is returned at the end).
    type Encoded = Option<(Vec<u8>, usize)>;
    let (send, receive) = std::sync::mpsc::sync_channel::<(usize, Encoded)>(4);
    let (stats, written) = std::thread::scope(|scope| {
        let spare = &spare;
        let writer = scope.spawn(move || -> Result<crate::io::PlyStream> {
            // Views done out of order wait here for the ones before them.
            let mut pending = std::collections::BTreeMap::new();
            let (mut next, mut error) = (0usize, None);
            for (index, encoded) in receive {
                pending.insert(index, encoded);
                while let Some(ready) = pending.remove(&next) {
                    if let Some((buf, n)) = ready {
                        if error.is_none() {
                            if let Err(e) = stream.write_records(&buf, n) {
                                error = Some(e);
                            }
                        }
                        spare.lock().expect("spare buffers").push(buf);
                    }
                    next += 1;
                }
            }
            match error {
                Some(e) => Err(e),
                None => Ok(stream),
            }
        });
        let stats = fuse_views(
            scene,
            pairs,
            run,
            cfg,
            views,
            on_view,
            masks_dir,
            &|index, cloud| {
                // Encoded by the thread that fused the view, into a buffer the writer has finished with.
                let encoded = cloud.map(|cloud| {
                    let mut buf = spare
                        .lock()
                        .expect("spare buffers")
                        .pop()
                        .unwrap_or_default();
                    buf.clear();
                    layout.encode(cloud, 0..cloud.len(), &mut buf);
                    (buf, cloud.len())
                });
                // The writer only stops early by panicking, which the join below reports.
                let _ = send.send((index, encoded));
            },
        );
        drop(send);
        let written = writer.join().expect("the PLY writer thread panicked");
        (stats, written)
    });
    let stats = stats?;
    let points = written?.finish()?;
    Ok(FusedPly { points, stats })
}

/// The sources fusion checks view `r` against: the best `cfg.num_sources` of its pair list that are other views of
/// the scene.
pub fn fusion_sources(
    scene: &Scene,
    pairs: &[crate::scene::ViewPairs],
    r: usize,
    cfg: &FusionConfig,
) -> Vec<usize> {
    crate::scene::best_sources(pairs, r, scene.len(), cfg.num_sources)
}

/// View `r`'s confidence map, which must match its depth map; missing only where the photometric filter is off
/// (or the maps are COLMAP's, which have none).
pub fn load_confidence(
    run: &Path,
    r: usize,
    reference: &ViewMaps,
    cfg: &FusionConfig,
) -> Result<Option<FloatImage>> {
    if crate::depthmap::is_colmap_stereo(run) {
        // COLMAP's maps have no confidence: its geometric maps are filtered already.
        return Ok(None);
    }
    let conf_path = confidence_path(run, r);
    if !conf_path.is_file() {
        if cfg.conf_threshold > 0.0 {
            return Err(Error::format(
                &conf_path,
                "confidence map is missing (set fusion.conf_threshold = 0 to fuse without it)",
            ));
        }
        return Ok(None);
    }
    let c = read_pfm(&conf_path)?;
    if (c.width, c.height) != (reference.depth.width, reference.depth.height) {
        return Err(Error::format(
            &conf_path,
            "confidence map size differs from the depth map's",
        ));
    }
    Ok(Some(c))
}

/// Runs the filters over `views` (default all), handing each view's points to `deliver` with the view's index in
/// `views` (None where the view failed; the first error in view order is returned after all have run).
#[allow(clippy::too_many_arguments)]
fn fuse_views(
    scene: &Scene,
    pairs: &[crate::scene::ViewPairs],
    run: &Path,
    cfg: &FusionConfig,
    views: Option<&[usize]>,
    on_view: &(dyn Fn() + Sync),
    masks_dir: Option<&Path>,
    deliver: &(dyn Fn(usize, Option<&mut PointCloud>) + Sync),
) -> Result<Vec<ViewStats>> {
    cfg.validate().map_err(Error::Config)?;
    crate::alloc::purge_freed_memory_at_once();
    let all: Vec<usize> = (0..scene.len()).collect();
    let views = views.unwrap_or(&all);
    let cache = MapCache::new(scene, run, cfg.cache_views.max(cfg.num_sources + 2));
    let fuse_one = |r: usize, cloud: &mut PointCloud| -> Result<ViewStats> {
        let sources = fusion_sources(scene, pairs, r, cfg);
        let reference = cache.get(r)?;
        let conf = load_confidence(run, r, &reference, cfg)?;
        let src: Vec<Arc<ViewMaps>> = sources
            .iter()
            .map(|&s| cache.get(s))
            .collect::<Result<_>>()?;
        let mut kept = masks_dir.map(|_| KEPT_MASK.with(|k| std::mem::take(&mut *k.borrow_mut())));
        let stats = check_view_into(
            r,
            &reference,
            conf.as_ref(),
            &src,
            cfg,
            cloud,
            kept.as_mut(),
        );
        if let (Some(dir), Some(kept)) = (masks_dir, kept) {
            let (w, h) = (reference.depth.width as u32, reference.depth.height as u32);
            let img = image::GrayImage::from_vec(
                w,
                h,
                kept.iter().map(|&k| if k { 255 } else { 0 }).collect(),
            )
            .expect("mask size matches the map");
            KEPT_MASK.with(|k| *k.borrow_mut() = kept);
            crate::io::save_png(
                &dir.join(format!("{r:08}.png")),
                &image::DynamicImage::ImageLuma8(img),
            )?;
        }
        on_view();
        Ok(stats)
    };
    // Reference views are handed out in order (par_bridge), so the threads work on neighbouring views whose
    // sources overlap in the cache (split halves thrashed it: 187 map loads for 49 views, 3.8 per view).
    let mut results: Vec<(usize, Result<ViewStats>)> = views
        .iter()
        .copied()
        .enumerate()
        .par_bridge()
        .map(|(index, r)| {
            // Each thread fills the same cloud view after view (a consumer that keeps it takes it out).
            let mut cloud = FUSED_CLOUD
                .with(|c| c.borrow_mut().take())
                .unwrap_or_else(filter::empty_fused_cloud);
            let result = fuse_one(r, &mut cloud);
            deliver(index, result.is_ok().then_some(&mut cloud));
            FUSED_CLOUD.with(|c| *c.borrow_mut() = Some(cloud));
            (index, result)
        })
        .collect();
    results.sort_by_key(|(index, _)| *index);
    let stats: Vec<ViewStats> = results.into_iter().map(|(_, r)| r).collect::<Result<_>>()?;
    log::debug!(
        "fusion: {} views, {} map loads",
        views.len(),
        cache.loads.load(std::sync::atomic::Ordering::Relaxed)
    );
    Ok(stats)
}

thread_local! {
    /// The kept-pixel mask `fuse_views` fills on this thread when masks are written, kept between views.
    static KEPT_MASK: std::cell::RefCell<Vec<bool>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The cloud `fuse_views` fills on this thread, kept between views.
    static FUSED_CLOUD: std::cell::RefCell<Option<PointCloud>> = const { std::cell::RefCell::new(None) };
}

/// Averages points (positions, normals renormalised, colours, extras) that fall into the same voxel.
pub fn voxel_average(cloud: &PointCloud, size: f64) -> PointCloud {
    let mut cells: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in cloud.positions.iter().enumerate() {
        let key = (
            (p[0] / size).floor() as i64,
            (p[1] / size).floor() as i64,
            (p[2] / size).floor() as i64,
        );
        cells.entry(key).or_default().push(i);
    }
    let mut keys: Vec<_> = cells.keys().copied().collect();
    keys.sort_unstable();
    let mut out = PointCloud {
        normals: cloud.normals.as_ref().map(|_| Vec::new()),
        colors: cloud.colors.as_ref().map(|_| Vec::new()),
        extras: cloud
            .extras
            .iter()
            .map(|(n, _)| (n.clone(), Vec::new()))
            .collect(),
        ..Default::default()
    };
    for k in keys {
        let idx = &cells[&k];
        let n = idx.len() as f64;
        let mut p = [0.0; 3];
        for &i in idx {
            for a in 0..3 {
                p[a] += cloud.positions[i][a] / n;
            }
        }
        out.positions.push(p);
        if let (Some(src), Some(dst)) = (&cloud.normals, out.normals.as_mut()) {
            let mut s = [0f32; 3];
            for &i in idx {
                for a in 0..3 {
                    s[a] += src[i][a];
                }
            }
            let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt().max(1e-12);
            dst.push([s[0] / len, s[1] / len, s[2] / len]);
        }
        if let (Some(src), Some(dst)) = (&cloud.colors, out.colors.as_mut()) {
            let mut s = [0f64; 3];
            for &i in idx {
                for a in 0..3 {
                    s[a] += src[i][a] as f64 / n;
                }
            }
            dst.push(s.map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
        for (e, (_, src)) in out.extras.iter_mut().zip(&cloud.extras) {
            e.1.push(idx.iter().map(|&i| src[i]).sum::<f32>() / n as f32);
        }
    }
    out
}

/// Cameras of the maps (for tests and tools).
pub fn map_camera(scene: &Scene, v: usize, map: &FloatImage) -> Camera {
    scene.views[v]
        .camera
        .scaled(map.width as u32, map.height as u32)
}
