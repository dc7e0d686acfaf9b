//! `msder infer`: runs the network over a scene's views and writes depth, confidence, the stage-1 depth and PNG
//! previews. Images are optionally downsized (`max_dim`), padded to the multiple of 8 the network needs, and
//! the outputs cropped back; cameras follow every resize.

use super::net::{normalized_image_into, MsderNet, ViewBatch, ViewFeatures};
use super::DepthConfig;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::preview::{write_preview, ColorMap};
use crate::io::{write_pfm, FloatImage};
use crate::profile::{timed, Part};
use crate::scene::Scene;
use candle_core::{Device, Tensor};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    let (batch, size, _) =
        prepare_batch_with(scene, views, max_dim, device, &mut ViewCache::none())?;
    Ok((batch, size))
}

/// One view of a batch as `prepare_batch_with` leaves it: its decoded (and resized) pixels, which a cache keeps
/// instead of the normalised image (a quarter of the bytes, and the batch's stacked images are the only f32 copy),
/// its cache key, and its features when the cache had them.
struct PreparedView {
    key: ((u32, u32), (u32, u32)),
    pixels: Arc<image::RgbImage>,
    cached: Option<Arc<ViewFeatures>>,
}

/// `prepare_batch` taking the views `cache` holds from it (not decoded again).
fn prepare_batch_with(
    scene: &Scene,
    views: &[usize],
    max_dim: u32,
    device: &Device,
    cache: &mut ViewCache,
) -> Result<(ViewBatch, (u32, u32), Vec<PreparedView>)> {
    let reference = &scene.views[views[0]];
    let range = reference
        .depth_range
        .as_ref()
        .ok_or_else(|| Error::format(&reference.image_path, "no depth range for this view (run select-views with sparse points, or add a depth line to its cam file)"))?;
    // Sizes from the cameras (a cached view is not decoded again); a decoded image must agree.
    let sizes: Vec<(u32, u32)> = views
        .iter()
        .map(|&v| {
            let c = &scene.views[v].camera;
            working_size(c.width, c.height, max_dim)
        })
        .collect();
    let pw = sizes.iter().map(|s| s.0).max().unwrap_or(8).div_ceil(8) * 8;
    let ph = sizes.iter().map(|s| s.1).max().unwrap_or(8).div_ceil(8) * 8;
    let mut cached = Vec::with_capacity(views.len());
    let mut cams: Vec<Camera> = Vec::with_capacity(views.len());
    let mut pixels: Vec<Option<Arc<image::RgbImage>>> = Vec::with_capacity(views.len());
    for (&v, &(w, h)) in views.iter().zip(&sizes) {
        let mut cam = scene.views[v].camera.scaled(w, h);
        cam.width = pw;
        cam.height = ph;
        cams.push(cam);
        let hit = cache.get(v, ((w, h), (pw, ph)));
        pixels.push(hit.as_ref().map(|(p, _)| p.clone()));
        cached.push(hit.map(|(_, f)| f));
    }
    // The views not kept are decoded side by side (one image's decoding is serial), and every view normalised
    // straight into its place in the batch.
    let per_view = 3 * ph as usize * pw as usize;
    let mut all: Vec<f32> = Vec::with_capacity(views.len() * per_view);
    #[allow(clippy::uninit_vec)]
    // SAFETY: `normalized_image_into` writes every element of each view's part.
    unsafe {
        all.set_len(views.len() * per_view)
    };
    let pixels: Vec<Arc<image::RgbImage>> = all
        .par_chunks_mut(per_view.max(1))
        .enumerate()
        .map(|(i, out)| {
            let pixels = match &pixels[i] {
                Some(p) => p.clone(),
                None => {
                    let (v, (w, h)) = (views[i], sizes[i]);
                    let view = &scene.views[v];
                    let img = scene.load_image(v)?;
                    if (img.width(), img.height()) != (view.camera.width, view.camera.height) {
                        return Err(Error::format(
                            &view.image_path,
                            "image size changed since the scene was loaded",
                        ));
                    }
                    Arc::new(if (w, h) != (img.width(), img.height()) {
                        image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
                    } else {
                        img
                    })
                }
            };
            normalized_image_into(&pixels, (pw as usize, ph as usize), out);
            Ok(pixels)
        })
        .collect::<Result<_>>()?;
    let images = Tensor::from_vec(all, (views.len(), 3, ph as usize, pw as usize), device)
        .map_err(|e| Error::Other(e.to_string()))?;
    Ok((
        ViewBatch {
            images,
            cameras: cams,
            depth_min: range.min,
            depth_max: range.max,
        },
        sizes[0],
        pixels
            .into_iter()
            .zip(cached)
            .zip(&sizes)
            .map(|((pixels, cached), &size)| PreparedView {
                key: (size, (pw, ph)),
                pixels,
                cached,
            })
            .collect(),
    ))
}

/// The views a batch for reference `v` uses: the reference, then its first `num_views - 1` sources.
pub fn batch_views(v: usize, sources: &[usize], num_views: usize) -> Vec<usize> {
    let mut views = vec![v];
    views.extend(sources.iter().copied().take(num_views.saturating_sub(1)));
    views
}

/// One view as inference needs it: the normalised image padded to the batch size, its features and census codes.
struct CachedView {
    /// Working size and padded size.
    key: ((u32, u32), (u32, u32)),
    pixels: Arc<image::RgbImage>,
    features: Arc<ViewFeatures>,
}

impl CachedView {
    fn bytes(&self) -> usize {
        self.pixels.as_raw().len() + self.features.bytes()
    }
}

/// What a run that infers several views keeps of each view between batches: a view is a source of several
/// reference views (and a reference itself), and its decoding, features and census codes do not depend on the
/// batch. Within a budget of bytes; when it is full, the view whose next use in the run's `schedule` (the
/// batches' views, in the order they run) is furthest goes first (Belady's rule: the schedule is known).
/// Reuse changes no number: a view's maps are the same whichever batch computes them.
pub struct ViewCache {
    budget: usize,
    schedule: Vec<Vec<usize>>,
    /// Batches of the schedule done so far.
    done: usize,
    entries: std::collections::HashMap<usize, CachedView>,
    /// Views found in the cache and views computed.
    pub hits: usize,
    pub misses: usize,
}

impl ViewCache {
    /// A cache of `budget_mb` MiB for a run whose batches use `schedule`'s views in this order (0: none kept).
    pub fn new(budget_mb: usize, schedule: Vec<Vec<usize>>) -> Self {
        ViewCache {
            budget: budget_mb << 20,
            schedule,
            done: 0,
            entries: Default::default(),
            hits: 0,
            misses: 0,
        }
    }

    /// No reuse (a single view, or tests).
    pub fn none() -> Self {
        Self::new(0, Vec::new())
    }

    fn get(
        &mut self,
        view: usize,
        key: ((u32, u32), (u32, u32)),
    ) -> Option<(Arc<image::RgbImage>, Arc<ViewFeatures>)> {
        let found = self
            .entries
            .get(&view)
            .filter(|e| e.key == key)
            .map(|e| (e.pixels.clone(), e.features.clone()));
        if found.is_some() {
            self.hits += 1;
        } else {
            self.misses += 1;
        }
        found
    }

    /// The batch of the schedule a view is next used in, from the current one on (`usize::MAX`: none).
    fn next_use(&self, v: usize) -> usize {
        self.schedule[self.done.min(self.schedule.len())..]
            .iter()
            .position(|b| b.contains(&v))
            .unwrap_or(usize::MAX)
    }

    fn held(&self) -> usize {
        self.entries.values().map(CachedView::bytes).sum()
    }

    /// Evicts the views `pinned` does not hold, those needed furthest ahead first, until the cache is within its
    /// budget (or only `pinned` views are left), and every view no later batch needs.
    fn evict(&mut self, pinned: &[usize]) {
        let mut order: Vec<(usize, usize)> = self
            .entries
            .keys()
            .filter(|v| !pinned.contains(v))
            .map(|&v| (self.next_use(v), v))
            .collect();
        order.sort_unstable_by(|a, b| b.cmp(a));
        let mut held = self.held();
        for (next, v) in order {
            if held <= self.budget && next != usize::MAX {
                break;
            }
            if let Some(e) = self.entries.remove(&v) {
                held -= e.bytes();
            }
        }
    }

    /// Keeps a view just computed for `batch`. The budget counts the batch's views, which are in memory anyway:
    /// the other views go first (furthest needed first) to make room, so that the views in memory take at most
    /// the budget or the batch, whichever is more. Counting only the views kept let a run of dtu_scan65 hold 512
    /// MiB of other views beside a batch of five new ones (115 MiB each at 1600x1200).
    fn insert(&mut self, view: usize, entry: CachedView, batch: &[usize]) {
        if self.budget == 0 {
            return;
        }
        self.entries.insert(view, entry);
        self.evict(batch);
    }

    /// After `batch`'s views are computed: advances the schedule when the batch is its next one, then keeps what
    /// fits in the budget, the views needed soonest (the batch's own included).
    fn finish(&mut self, batch: &[usize]) {
        if self.schedule.get(self.done).is_some_and(|b| b == batch) {
            self.done += 1;
        }
        self.evict(&[]);
        log::debug!(
            "view cache after batch {batch:?}: {} MiB in {} views; {} views reused, {} computed so far",
            self.held() >> 20,
            self.entries.len(),
            self.hits,
            self.misses
        );
    }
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
    infer_view_cached(scene, net, cfg, v, sources, device, &mut ViewCache::none())
}

/// `infer_view` reusing (and keeping) views in `cache`.
pub fn infer_view_cached(
    scene: &Scene,
    net: &MsderNet,
    cfg: &DepthConfig,
    v: usize,
    sources: &[usize],
    device: &Device,
    cache: &mut ViewCache,
) -> Result<ViewDepth> {
    let views = batch_views(v, sources, cfg.num_views);
    if views.len() < 2 {
        return Err(Error::format(
            &scene.views[v].image_path,
            "no source view to infer depth with (pair.txt lists none, or view selection found no camera \
             with at least select.min_disparity_px of disparity that sees the same scene)",
        ));
    }
    // What the last view freed stays for this one's features and stage 1: the hand-backs before stage 2 and the
    // sub-pixel step hold the peak, and one before each view did not lower it (DESIGN.md, the memory bullet).
    crate::alloc::keep_freed_memory();
    let (batch, (w, h), cached) = timed(Part::Decode, || {
        prepare_batch_with(scene, &views, cfg.max_dim, device, cache)
    })?;
    let pw = batch.cameras[0].width as usize;
    let err = |e: candle_core::Error| Error::Other(format!("view {v}: {e}"));
    let mut features = Vec::with_capacity(views.len());
    for (i, (&view, p)) in views.iter().zip(cached).enumerate() {
        features.push(match p.cached {
            Some(f) => f,
            None => {
                let image = batch.images.get(i).map_err(err)?;
                let f = Arc::new(net.view_features(&image, cfg).map_err(err)?);
                let entry = CachedView {
                    key: p.key,
                    pixels: p.pixels,
                    features: f.clone(),
                };
                cache.insert(view, entry, &views);
                f
            }
        });
    }
    cache.finish(&views);
    let out = net.forward_inference(&batch, cfg, features).map_err(err)?;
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
    let (lo, hi) = scene.views[r.view]
        .depth_range
        .as_ref()
        .map(|d| (d.min, d.max))
        .unwrap_or((0.0, 1.0));
    // Two at a time (a PNG's encoding is serial); each file is written atomically.
    let (a, b) = rayon::join(
        || {
            write_pfm(&p.stage1, &r.stage1)?;
            write_preview(&p.depth_preview, &depth, lo, hi, ColorMap::Turbo)
        },
        || {
            write_preview(&p.confidence_preview, &conf, 0.0, 1.0, ColorMap::Viridis)?;
            write_pfm(&p.confidence, &conf)
        },
    );
    a?;
    b?;
    // The depth map last: its presence marks the view as done.
    write_pfm(&p.depth, &depth)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference for `normalized_image_into`: `image_tensor` zero-padded (the normalised mean) at the right
    /// and bottom to `pw` x `ph` with candle's ops, as batches were made before.
    fn padded_image(
        pixels: &image::RgbImage,
        (pw, ph): (u32, u32),
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let (w, h) = pixels.dimensions();
        crate::mvs::net::image_tensor(pixels, device)?
            .pad_with_zeros(2, 0, (pw - w) as usize)?
            .pad_with_zeros(1, 0, (ph - h) as usize)
    }

    /// A view normalised in place in the batch is `image_tensor` then `pad_with_zeros`, bit for bit: padded on both
    /// sides, on one, and not at all.
    #[test]
    fn images_normalised_in_place_are_the_padded_tensors() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(31);
        for ((w, h), (pw, ph)) in [((13, 7), (16, 8)), ((16, 5), (16, 8)), ((8, 8), (8, 8))] {
            let img = image::RgbImage::from_fn(w, h, |_, _| image::Rgb(rng.random::<[u8; 3]>()));
            let want = padded_image(&img, (pw, ph), &Device::Cpu)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let mut got = vec![f32::NAN; 3 * (pw * ph) as usize];
            normalized_image_into(&img, (pw as usize, ph as usize), &mut got);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{w}x{h} into {pw}x{ph}");
        }
    }

    /// A cache entry of 1 MiB of level-2 features (and a few bytes besides).
    fn entry() -> CachedView {
        CachedView {
            key: ((8, 8), (8, 8)),
            pixels: Arc::new(image::RgbImage::new(8, 8)),
            features: Arc::new(ViewFeatures {
                size: (8, 8),
                channels: 3,
                level1: ((1, 2, 2), vec![0.0; 4]),
                level2: ((1, 512, 512), Arc::new(vec![0.0; 1 << 18])),
                codes: None,
            }),
        }
    }

    /// A batch as inference runs it: each of `computed` inserted, then the batch finished.
    fn run_batch(cache: &mut ViewCache, computed: &[usize], batch: &[usize]) {
        for &v in computed {
            cache.insert(v, entry(), batch);
        }
        cache.finish(batch);
    }

    fn held(cache: &ViewCache) -> Vec<usize> {
        let mut v: Vec<usize> = cache.entries.keys().copied().collect();
        v.sort_unstable();
        v
    }

    #[test]
    fn the_cache_drops_views_no_later_batch_uses_then_the_furthest_needed() {
        let schedule = vec![vec![0, 1, 2], vec![0, 3, 4], vec![1, 5, 6], vec![3, 0]];
        // Room for two entries, not three.
        let mut cache = ViewCache::new(3, schedule.clone());
        run_batch(&mut cache, &[0, 1, 2], &schedule[0]);
        // View 2 is never used again; 0 and 1 fit.
        assert_eq!(held(&cache), [0, 1]);
        assert!(cache.get(0, ((8, 8), (8, 8))).is_some());
        assert!(
            cache.get(0, ((8, 8), (16, 8))).is_none(),
            "another padded size"
        );
        // Batch [0, 3, 4] finds 0. The budget counts the batch's own views: 1 (needed next) goes to make room for 3,
        // though keeping it would have saved computing it again; nothing is left to go for 4, which is in memory
        // anyway. Then 4 (never used again) goes, and 0 and 3 (both needed by [3, 0]) fit.
        cache.insert(3, entry(), &schedule[1]);
        assert_eq!(held(&cache), [0, 3]);
        cache.insert(4, entry(), &schedule[1]);
        assert_eq!(
            held(&cache),
            [0, 3, 4],
            "over the budget with the batch's own views"
        );
        cache.finish(&schedule[1]);
        assert_eq!(held(&cache), [0, 3]);
        assert_eq!((cache.hits, cache.misses), (1, 1));
        // Batch [1, 5, 6]: 3 and 0 (needed last) make room for 1 and 5, then go; only [3, 0] is left, so nothing
        // stays, whatever the room.
        cache.insert(1, entry(), &schedule[2]);
        assert_eq!(held(&cache), [0, 1]);
        cache.insert(5, entry(), &schedule[2]);
        assert_eq!(held(&cache), [1, 5]);
        run_batch(&mut cache, &[6], &schedule[2]);
        assert!(held(&cache).is_empty());
    }

    #[test]
    fn a_cache_of_no_bytes_keeps_nothing() {
        let schedule = vec![vec![0, 1], vec![1, 0]];
        let mut cache = ViewCache::new(0, schedule.clone());
        run_batch(&mut cache, &[0, 1], &schedule[0]);
        assert!(cache.entries.is_empty());
    }
}
