//! The per-view filters: photometric (confidence) and geometric (reprojection) consistency, as the MVSNet-family
//! evaluation scripts do it, and the fused points of one reference view.

use super::normals::normal_from;
use super::{FusionConfig, ViewStats};
use crate::camera::{Camera, ViewWarp};
use crate::io::{FloatImage, PointCloud};
use nalgebra::Vector3;

/// A view's depth map, its image resized to the map, and the camera at the map's resolution.
pub struct ViewMaps {
    pub depth: FloatImage,
    pub image: image::RgbImage,
    pub camera: Camera,
}

/// Bilinear sample of a depth map like cv2.remap(INTER_LINEAR, BORDER_CONSTANT = 0), taps outside counting as 0,
/// and the colour of the pixel nearest to (u, v) (only meaningful where the depth is not 0). Written for the hot
/// loop: no `floor` call (truncation of a positive number), no data-dependent branch (taps are clamped into the map
/// and weighted 0 when outside), no saturating float-to-integer conversions and no bounds checks, so the loads of
/// successive samples overlap. Nearest, not bilinear: the colour is averaged over the consistent views anyway, and
/// this is a third of the loads. Needs `data.len() >= w * h` and `rgb.len() >= 3 * w * h`.
#[inline(always)]
fn remap_with_colour(
    data: &[f32],
    rgb: &[u8],
    w: usize,
    h: usize,
    u: f64,
    v: f64,
) -> (f64, [u8; 3]) {
    debug_assert!(data.len() >= w * h && rgb.len() >= 3 * w * h);
    let inside = u > -1.0 && v > -1.0 && u < w as f64 && v < h as f64;
    let (u1, v1) = if inside {
        (u + 1.0, v + 1.0)
    } else {
        (0.5, 0.5)
    };
    // u1 > 0, so truncation is floor(u) + 1: the taps are columns xi - 1 and xi.
    // SAFETY: u1 and v1 lie in (0, w + 1) and (0, h + 1) (0.5 outside), finite and within u32.
    let (xi, yi) = unsafe {
        (
            u1.to_int_unchecked::<u32>() as usize,
            v1.to_int_unchecked::<u32>() as usize,
        )
    };
    let (fx64, fy64) = (u1 - xi as f64, v1 - yi as f64);
    let (fx, fy) = (fx64 as f32, fy64 as f32);
    let ok = |c: bool| if c { 1.0f32 } else { 0.0 };
    let (wx0, wx1) = ((1.0 - fx) * ok(xi >= 1), fx * ok(xi < w));
    let (wy0, wy1) = ((1.0 - fy) * ok(yi >= 1), fy * ok(yi < h));
    let (x0, x1) = (xi.saturating_sub(1), xi.min(w - 1));
    let (y0, y1) = (yi.saturating_sub(1) * w, yi.min(h - 1) * w);
    // The nearest pixel: floor(u + 1/2), clamped into the map.
    let xn = (xi + (fx64 >= 0.5) as usize).saturating_sub(1).min(w - 1);
    let yn = (yi + (fy64 >= 0.5) as usize).saturating_sub(1).min(h - 1);
    let c = 3 * (yn * w + xn);
    // SAFETY: x0, x1, xn < w and y0, y1, yn < h (clamped above), and the buffers hold w * h pixels (asserted by
    // `ViewCheck::new` for every source): every index is in bounds. Unchecked, the hot loop loses seven
    // compare-and-branch pairs.
    let (s, colour) = unsafe {
        let t = |i: usize| *data.get_unchecked(i);
        (
            (t(y0 + x0) * wx0 + t(y0 + x1) * wx1) * wy0
                + (t(y1 + x0) * wx0 + t(y1 + x1) * wx1) * wy1,
            [
                *rgb.get_unchecked(c),
                *rgb.get_unchecked(c + 1),
                *rgb.get_unchecked(c + 2),
            ],
        )
    };
    (if inside { s as f64 } else { 0.0 }, colour)
}

/// The round trips of a tile through each source, one array per quantity (so the back projection vectorises).
struct TileTrips {
    /// Squared pixel error of the round trip (infinite where the trip failed).
    pix2: Vec<f32>,
    rel: Vec<f32>,
    depth: Vec<f32>,
    /// The source's colour at the projected pixel (nearest; red, green, blue), read while that part of the source
    /// is in cache.
    rgb: [Vec<u8>; 3],
}

/// One row segment's slice of a `TileTrips`.
struct TripsOut<'a> {
    pix2: &'a mut [f32],
    rel: &'a mut [f32],
    depth: &'a mut [f32],
    rgb: [&'a mut [u8]; 3],
}

/// The round trips of one row segment of a tile (at most 64 reference pixels) through one source.
struct RowTrips<'a> {
    depth: &'a [f32],
    x0: usize,
    y: f64,
    active: &'a [bool],
    to_src: &'a ViewWarp,
    to_ref: &'a ViewWarp,
    sdata: &'a [f32],
    srgb: &'a [u8],
    sw: usize,
    sh: usize,
}

impl RowTrips<'_> {
    fn run(&self, avx2: bool, out: TripsOut) {
        // The unchecked loads rely on this (asserted for every source once per view by `ViewCheck::new`).
        debug_assert!(
            self.sdata.len() >= self.sw * self.sh && self.srgb.len() >= 3 * self.sw * self.sh
        );
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the caller checked that this CPU has AVX2.
            return unsafe { self.run_avx2(out) };
        }
        let _ = avx2;
        self.run_generic(out)
    }

    /// The same code compiled for AVX2 (4 f64 lanes instead of SSE2's 2). Rust never fuses a multiply and an add
    /// on its own, so the results are the same bits as the generic version's.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, out: TripsOut) {
        self.run_generic(out)
    }

    /// Three passes, so that the two projections vectorise and only the gathers stay scalar: project every pixel
    /// into the source; sample the source's depth (bilinear) and colour (nearest) for the active pixels in front of
    /// it; project the sampled points back and measure the errors. Inactive pixels get values nobody reads.
    /// (A fourth pass that worked out the taps' indices and weights vectorised, leaving only the loads scalar, was
    /// 2-11% slower: the loads, not the arithmetic, are what this waits on.)
    #[inline(always)]
    fn run_generic(&self, out: TripsOut) {
        const N: usize = 64;
        let n = self.depth.len().min(N).min(out.pix2.len());
        let (to_src, to_ref) = (self.to_src, self.to_ref);
        let (mut u, mut v, mut ds) = ([0f64; N], [0f64; N], [0f64; N]);
        let mut front = [false; N];
        for j in 0..n {
            let xf = (self.x0 + j) as i32 as f64;
            let d = self.depth[j] as f64;
            let a = to_src.ray(xf, self.y);
            let x2 = a[2] * d + to_src.b[2];
            front[j] = x2 > 1e-9;
            u[j] = (a[0] * d + to_src.b[0]) / x2;
            v[j] = (a[1] * d + to_src.b[1]) / x2;
        }
        let [red, green, blue] = out.rgb;
        let (red, green, blue) = (&mut red[..n], &mut green[..n], &mut blue[..n]);
        for j in 0..n {
            if self.active[j] && front[j] {
                let colour;
                (ds[j], colour) =
                    remap_with_colour(self.sdata, self.srgb, self.sw, self.sh, u[j], v[j]);
                [red[j], green[j], blue[j]] = colour;
            }
        }
        let (pix2, rel, depth) = (&mut out.pix2[..n], &mut out.rel[..n], &mut out.depth[..n]);
        for j in 0..n {
            let xf = (self.x0 + j) as i32 as f64;
            let d = self.depth[j] as f64;
            // Branch-free: a branch on the sampled depth would mispredict often (holes, edges).
            let hit = ds[j] > 0.0;
            let dsj = if hit { ds[j] } else { 1.0 };
            let a2 = to_ref.ray(u[j], v[j]);
            // The third homogeneous coordinate of K x is the camera-space depth.
            let z2 = a2[2] * dsj + to_ref.b[2];
            let ok = front[j] && hit && z2 > 1e-9;
            let inv = 1.0 / if ok { z2 } else { 1.0 };
            let u2 = (a2[0] * dsj + to_ref.b[0]) * inv;
            let v2 = (a2[1] * dsj + to_ref.b[1]) * inv;
            let e2 = (u2 - xf) * (u2 - xf) + (v2 - self.y) * (v2 - self.y);
            pix2[j] = if ok { e2 as f32 } else { f32::INFINITY };
            rel[j] = ((z2 - d).abs() / d) as f32;
            depth[j] = z2 as f32;
        }
    }
}

/// One source's round trips of a tile, read back to count and sum the consistent ones.
struct SourceTrips<'a> {
    pix2: &'a [f32],
    rel: &'a [f32],
    depth: &'a [f32],
    rgb: [&'a [u8]; 3],
}

impl SourceTrips<'_> {
    /// Adds the consistent round trips into each pixel's count, depth sum and colour sums (fixed thresholds).
    #[allow(clippy::too_many_arguments)]
    fn accumulate(
        &self,
        avx2: bool,
        pix_thr: f32,
        rel_thr: f32,
        count: &mut [u32],
        depth_sum: &mut [f64],
        colour_sum: &mut [Vec<u32>; 3],
    ) {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the caller checked that this CPU has AVX2.
            return unsafe { self.accumulate_avx2(pix_thr, rel_thr, count, depth_sum, colour_sum) };
        }
        let _ = avx2;
        self.accumulate_generic(pix_thr, rel_thr, count, depth_sum, colour_sum)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn accumulate_avx2(
        &self,
        pix_thr: f32,
        rel_thr: f32,
        count: &mut [u32],
        depth_sum: &mut [f64],
        colour_sum: &mut [Vec<u32>; 3],
    ) {
        self.accumulate_generic(pix_thr, rel_thr, count, depth_sum, colour_sum)
    }

    /// Branch-free (a branch on consistency mispredicts on every outlier), so it vectorises. The depth sums get the
    /// same additions in the same order as one pixel at a time would (the reference depth, then the consistent
    /// sources in order); an inconsistent source adds +0.0 (its bits masked off: its depth may be NaN), which
    /// leaves a positive sum as it is.
    #[inline(always)]
    fn accumulate_generic(
        &self,
        pix_thr: f32,
        rel_thr: f32,
        count: &mut [u32],
        depth_sum: &mut [f64],
        colour_sum: &mut [Vec<u32>; 3],
    ) {
        let n = count.len();
        let (p2, rl, dp) = (&self.pix2[..n], &self.rel[..n], &self.depth[..n]);
        let depth_sum = &mut depth_sum[..n];
        let [cr, cg, cb] = colour_sum;
        let (cr, cg, cb) = (&mut cr[..n], &mut cg[..n], &mut cb[..n]);
        let (r, g, b) = (&self.rgb[0][..n], &self.rgb[1][..n], &self.rgb[2][..n]);
        for t in 0..n {
            let m = (p2[t] < pix_thr) & (rl[t] < rel_thr);
            let mask = 0u64.wrapping_sub(m as u64);
            count[t] += m as u32;
            depth_sum[t] += f64::from_bits((dp[t] as f64).to_bits() & mask);
            let mu = m as u32;
            cr[t] += r[t] as u32 * mu;
            cg[t] += g[t] as u32 * mu;
            cb[t] += b[t] as u32 * mu;
        }
    }
}

/// The mean of `n` colour values summing to `sum`, rounded half up (as f64 `round` of sum / n): floor((2 sum + n) /
/// 2n), with a multiplication by `half_inverse` = 1 / 2n instead of an integer division. The quotient is an integer or at least 1 / 2n away
/// from one, and the product is within 1e-12 of it, so the 1e-9 nudge gives the exact floor.
#[inline(always)]
fn mean_colour(sum: u32, n: u32, half_inverse: f64) -> u8 {
    ((((2 * sum + n) as f64) * half_inverse + 1e-9) as u32).min(255) as u8
}

/// A cloud with fusion's properties (normals, colours, the supporting view count) and no points.
pub fn empty_fused_cloud() -> PointCloud {
    PointCloud {
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
        extras: vec![("views".into(), Vec::new())],
        ..Default::default()
    }
}

/// Filters reference view `r` against its sources and returns its fused points, statistics and kept-pixel mask.
///
/// Tile by tile and, within a tile, source by source (a tile samples a compact patch of each source map, which stays
/// in cache), the round trips go into a tile buffer; then each pixel counts its consistent sources.
pub fn check_view(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
) -> (PointCloud, ViewStats, Vec<bool>) {
    let mut cloud = empty_fused_cloud();
    let mut kept = Vec::new();
    let stats = check_view_into(
        r,
        reference,
        conf,
        sources,
        cfg,
        &mut cloud,
        Some(&mut kept),
    );
    (cloud, stats, kept)
}

/// As `check_view`, filling `cloud` (emptied first; it must have fusion's properties) and, when given, the kept-pixel
/// mask, so that their buffers can be reused from view to view: fresh ones fault in (and have the kernel zero)
/// 57 MB per 1600x1200 view.
pub fn check_view_into(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
    cloud: &mut PointCloud,
    kept: Option<&mut Vec<bool>>,
) -> ViewStats {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: this CPU has AVX2.
        return unsafe { check_view_avx2(r, reference, conf, sources, cfg, cloud, kept) };
    }
    check_view_generic(r, reference, conf, sources, cfg, cloud, kept)
}

/// `check_view_generic` compiled for AVX2 (the loops it inlines use 256-bit vectors). Rust never fuses a multiply
/// and an add on its own, so the results are the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn check_view_avx2(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
    cloud: &mut PointCloud,
    kept: Option<&mut Vec<bool>>,
) -> ViewStats {
    check_view_generic(r, reference, conf, sources, cfg, cloud, kept)
}

/// Tiles of the reference: a tile's round trips land in a compact patch of each source map (a whole row would
/// sweep a long slanted band of it, missing cache and TLB on every sample).
const TILE_W: usize = 64;
const TILE_H: usize = 16;
const TILE: usize = TILE_W * TILE_H;

/// One tile of the reference map: its corner and its size (smaller at the right and bottom borders).
#[derive(Clone, Copy)]
struct Tile {
    x0: usize,
    y0: usize,
    tw: usize,
    th: usize,
}

impl Tile {
    /// Index into the tile buffers and into the reference map of tile pixel (tx, ty).
    #[inline(always)]
    fn index(&self, tx: usize, ty: usize, w: usize) -> (usize, usize) {
        (ty * TILE_W + tx, (self.y0 + ty) * w + self.x0 + tx)
    }
}

/// The buffers one tile is worked in, reused from tile to tile.
struct TileScratch {
    trips: TileTrips,
    /// Per tile pixel: whether it passed the photometric filter, its consistent sources, and the sums of the fused
    /// depth and colour.
    active: Vec<bool>,
    count: Vec<u32>,
    depth_sum: Vec<f64>,
    colour_sum: [Vec<u32>; 3],
}

impl TileScratch {
    fn new(sources: usize) -> Self {
        TileScratch {
            trips: TileTrips {
                pix2: vec![f32::INFINITY; sources * TILE],
                rel: vec![0.0; sources * TILE],
                depth: vec![0.0; sources * TILE],
                rgb: std::array::from_fn(|_| vec![0; sources * TILE]),
            },
            active: vec![false; TILE],
            count: vec![0u32; TILE],
            depth_sum: vec![0f64; TILE],
            colour_sum: std::array::from_fn(|_| vec![0u32; TILE]),
        }
    }
}

/// The reference view's fused maps: depth (0 where nothing was fused), mean colour and supporting views.
struct FusedMaps {
    depth: FloatImage,
    colour: Vec<[u8; 3]>,
    support: Vec<u32>,
}

/// What the reference and its sources are: the maps, the warps both ways, the thresholds, the colour-mean table.
struct ViewCheck<'a> {
    reference: &'a ViewMaps,
    conf: Option<&'a FloatImage>,
    sources: &'a [std::sync::Arc<ViewMaps>],
    cfg: &'a FusionConfig,
    /// Reference to source and back, per source.
    warps: Vec<(ViewWarp, ViewWarp)>,
    /// (squared pixel threshold, relative threshold, views needed): one level, or the dynamic levels.
    levels: Vec<(f32, f32, usize)>,
    /// 1 / (2 n) for the colour means of n views.
    half_inverse: Vec<f64>,
    /// The reference image's texture weight per pixel (`texture::texture_weight`), when the filter uses it.
    texture: Option<Vec<f32>>,
    /// Pixels on the wrong side of a depth edge (`texture::wrong_side_of_edge`), when the filter uses it.
    halo: Option<Vec<bool>>,
    /// The calibrated probability per pixel (`calibration`), in place of the confidence when fusion uses it.
    calibrated: Option<Vec<f32>>,
    avx2: bool,
}

#[inline(always)]
fn check_view_generic(
    r: usize,
    reference: &ViewMaps,
    conf: Option<&FloatImage>,
    sources: &[std::sync::Arc<ViewMaps>],
    cfg: &FusionConfig,
    cloud: &mut PointCloud,
    kept: Option<&mut Vec<bool>>,
) -> ViewStats {
    let (w, h) = (reference.depth.width, reference.depth.height);
    let mut stats = ViewStats {
        view: r,
        ..Default::default()
    };
    clear_fused_cloud(cloud);
    let check = ViewCheck::new(reference, conf, sources, cfg);
    // The fused depth map, then points from it (normals need the neighbours' fused depths).
    let mut fused = take_fused_maps(w, h);
    let mut scratch = TileScratch::new(sources.len());
    for y0 in (0..h).step_by(TILE_H) {
        for x0 in (0..w).step_by(TILE_W) {
            let tile = Tile {
                x0,
                y0,
                tw: TILE_W.min(w - x0),
                th: TILE_H.min(h - y0),
            };
            if !check.photometric_filter(tile, &mut scratch.active, &mut stats) {
                continue;
            }
            check.round_trips(tile, &scratch.active, &mut scratch.trips);
            check.colour_agreement(tile, &scratch.active, &mut scratch.trips);
            if let [level] = check.levels[..] {
                check.fuse_tile_fixed(tile, level, &mut scratch, &mut fused, &mut stats);
            } else {
                check.fuse_tile_dynamic(tile, &scratch, &mut fused, &mut stats);
            }
        }
    }
    emit_points(&fused, &reference.camera, cloud, &mut stats);
    if let Some(kept) = kept {
        kept.clear();
        kept.extend(fused.depth.data.iter().map(|&d| d > 0.0));
    }
    VIEW_SCRATCH.with(|c| *c.borrow_mut() = (fused.depth.data, fused.colour, fused.support));
    stats
}

/// Empties fusion's cloud, keeping its buffers and checking it has fusion's properties.
#[inline(always)]
fn clear_fused_cloud(cloud: &mut PointCloud) {
    cloud.positions.clear();
    cloud
        .normals
        .as_mut()
        .expect("fusion's cloud has normals")
        .clear();
    cloud
        .colors
        .as_mut()
        .expect("fusion's cloud has colours")
        .clear();
    assert!(
        cloud.extras.len() == 1 && cloud.faces.is_empty(),
        "fusion's cloud has one extra (views)"
    );
    cloud.extras[0].1.clear();
}

/// This thread's fused maps from its previous view, sized for this one: fresh ones would fault in (and have the
/// kernel zero) 21 MB per 1600x1200 view, since fusion returns freed memory at once. Only the depth needs
/// clearing: colour and support are read where the depth is set, and set there.
#[inline(always)]
fn take_fused_maps(w: usize, h: usize) -> FusedMaps {
    let (mut fused_data, mut colour, mut support) =
        VIEW_SCRATCH.with(|c| std::mem::take(&mut *c.borrow_mut()));
    fused_data.clear();
    fused_data.resize(w * h, 0.0);
    colour.resize(w * h, [0; 3]);
    support.resize(w * h, 0);
    FusedMaps {
        depth: FloatImage::from_vec(w, h, fused_data),
        colour,
        support,
    }
}

impl<'a> ViewCheck<'a> {
    #[inline(always)]
    fn new(
        reference: &'a ViewMaps,
        conf: Option<&'a FloatImage>,
        sources: &'a [std::sync::Arc<ViewMaps>],
        cfg: &'a FusionConfig,
    ) -> Self {
        for s in sources {
            let (sw, sh) = (s.depth.width, s.depth.height);
            assert!(
                s.depth.data.len() >= sw * sh && s.image.as_raw().len() >= 3 * sw * sh,
                "a source's depth map and image hold its pixels"
            );
        }
        let rc = &reference.camera;
        let warps = sources
            .iter()
            .map(|s| (ViewWarp::new(rc, &s.camera), ViewWarp::new(&s.camera, rc)))
            .collect();
        let ns = sources.len();
        // Dynamic levels i = 2..10: (squared pixel threshold, relative threshold, views needed).
        // Compared in f32: the round trip is computed in f64 and stored as f32 (half the buffer, which shares the
        // cache with the source patches).
        let levels = if cfg.dynamic {
            (2..=10)
                .map(|i| {
                    (
                        (i as f64 / 4.0).powi(2) as f32,
                        (i as f64 / 1300.0) as f32,
                        i,
                    )
                })
                .collect()
        } else {
            vec![(
                cfg.pix_threshold.powi(2) as f32,
                cfg.depth_threshold as f32,
                cfg.min_views,
            )]
        };
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::arch::is_x86_feature_detected!("avx2");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        let (w, h) = (reference.depth.width, reference.depth.height);
        let texture = (cfg.texture_multiple > 0.0).then(|| {
            super::texture::texture_weight(
                &super::texture::grey(&reference.image),
                w,
                h,
                cfg.texture_radius,
                cfg.texture_multiple,
            )
        });
        // The calibration is of the network's confidence: maps without one (COLMAP's) are not filtered by it.
        let calibrated = conf.filter(|_| cfg.calibrated).map(|c| {
            let (ratio, saturated) =
                super::texture::calibration_inputs(&reference.image, cfg.texture_radius);
            c.data
                .iter()
                .zip(&ratio)
                .zip(&saturated)
                .map(|((&c, &r), &sat)| cfg.calibration.probability(c, r, sat))
                .collect()
        });
        let halo = (cfg.halo_radius > 0).then(|| {
            super::texture::wrong_side_of_edge(
                &reference.depth.data,
                reference.image.as_raw(),
                texture.as_deref(),
                (w, h),
                cfg.halo_radius,
                cfg.halo_depth_ratio,
            )
        });
        ViewCheck {
            reference,
            conf,
            sources,
            cfg,
            warps,
            levels,
            half_inverse: (0..=ns + 1).map(|n| 0.5 / n.max(1) as f64).collect(),
            texture,
            halo,
            calibrated,
            avx2,
        }
    }

    /// What the photometric filter compares with its threshold at pixel i: the calibrated probability (or the
    /// confidence) times the texture weight; None for maps with neither a confidence nor the texture filter.
    #[inline(always)]
    fn photometric_value(&self, i: usize) -> Option<f32> {
        if self.conf.is_none() && self.texture.is_none() {
            return None;
        }
        let c = match &self.calibrated {
            Some(p) => p[i],
            None => self.conf.map_or(1.0, |c| c.data[i]),
        };
        Some(c * self.texture.as_ref().map_or(1.0, |t| t[i]))
    }

    /// Consistent sources pixel i needs: confident_min_views where its photometric value reaches
    /// confident_threshold (when that is on), else `min_views`.
    #[inline(always)]
    fn views_needed(&self, i: usize, min_views: usize) -> usize {
        let confident = self.cfg.confident_threshold;
        if confident > 0.0 && self.photometric_value(i).is_some_and(|v| v >= confident) {
            self.cfg.confident_min_views
        } else {
            min_views
        }
    }

    /// Marks the tile's pixels with a valid depth and enough confidence; false when there is none.
    #[inline(always)]
    fn photometric_filter(&self, tile: Tile, active: &mut [bool], stats: &mut ViewStats) -> bool {
        let w = self.reference.depth.width;
        let depth = &self.reference.depth.data;
        let mut any = false;
        for ty in 0..tile.th {
            for tx in 0..tile.tw {
                let (t, i) = tile.index(tx, ty, w);
                let d = depth[i];
                let mut ok = d > 0.0 && d.is_finite();
                if ok {
                    stats.valid += 1;
                    if let Some(value) = self.photometric_value(i) {
                        ok = value > self.cfg.conf_threshold;
                    }
                    ok &= !self.halo.as_ref().is_some_and(|h| h[i]);
                }
                if ok {
                    stats.photometric += 1;
                }
                active[t] = ok;
                any |= ok;
            }
        }
        any
    }

    /// The round trips of the tile's active pixels through every source, source by source (a tile samples a
    /// compact patch of each source map, which stays in cache).
    #[inline(always)]
    fn round_trips(&self, tile: Tile, active: &[bool], trips: &mut TileTrips) {
        let Tile { x0, y0, tw, th } = tile;
        let w = self.reference.depth.width;
        let depth = &self.reference.depth.data;
        for (k, s) in self.sources.iter().enumerate() {
            let (to_src, to_ref) = (&self.warps[k].0, &self.warps[k].1);
            let (sw, sh) = (s.depth.width, s.depth.height);
            let sdata = &s.depth.data[..];
            let srgb = s.image.as_raw();
            let range = k * TILE..(k + 1) * TILE;
            let (pix2, rel) = (
                &mut trips.pix2[range.clone()],
                &mut trips.rel[range.clone()],
            );
            let tdepth = &mut trips.depth[range.clone()];
            let [tr, tg, tb] = &mut trips.rgb;
            let (tr, tg, tb) = (
                &mut tr[range.clone()],
                &mut tg[range.clone()],
                &mut tb[range],
            );
            for ty in 0..th {
                let row = RowTrips {
                    depth: &depth[(y0 + ty) * w + x0..(y0 + ty) * w + x0 + tw],
                    x0,
                    y: (y0 + ty) as f64,
                    active: &active[ty * TILE_W..ty * TILE_W + tw],
                    to_src,
                    to_ref,
                    sdata,
                    srgb,
                    sw,
                    sh,
                };
                let seg = ty * TILE_W..ty * TILE_W + tw;
                row.run(
                    self.avx2,
                    TripsOut {
                        pix2: &mut pix2[seg.clone()],
                        rel: &mut rel[seg.clone()],
                        depth: &mut tdepth[seg.clone()],
                        rgb: [&mut tr[seg.clone()], &mut tg[seg.clone()], &mut tb[seg]],
                    },
                );
            }
        }
    }

    /// Photometric agreement (`FusionConfig::colour_tolerance`): a source whose colour at the projected pixel
    /// differs too much from the reference pixel's gets a failed round trip.
    #[inline(always)]
    fn colour_agreement(&self, tile: Tile, active: &[bool], trips: &mut TileTrips) {
        let (tol, ratio) = (self.cfg.colour_tolerance, self.cfg.colour_ratio);
        if tol <= 0.0 && ratio <= 0.0 {
            return;
        }
        let w = self.reference.depth.width;
        let rgb = self.reference.image.as_raw();
        for ty in 0..tile.th {
            for tx in 0..tile.tw {
                let (t, i) = tile.index(tx, ty, w);
                if !active[t] {
                    continue;
                }
                let a = super::texture::grey_level(rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]);
                for k in 0..self.sources.len() {
                    let j = k * TILE + t;
                    let b = super::texture::grey_level(
                        trips.rgb[0][j],
                        trips.rgb[1][j],
                        trips.rgb[2][j],
                    );
                    if (a - b).abs() > tol + ratio * a.max(b) {
                        trips.pix2[j] = f32::INFINITY;
                    }
                }
            }
        }
    }

    /// Fixed thresholds: counts and sums source by source over the whole tile, branch-free (a branch on
    /// consistency mispredicts on every outlier); entries of inactive pixels and of columns beyond the tile's
    /// width are computed and never read. Then the pixels with enough consistent sources are fused.
    #[inline(always)]
    fn fuse_tile_fixed(
        &self,
        tile: Tile,
        (pix_thr, rel_thr, min_views): (f32, f32, usize),
        scratch: &mut TileScratch,
        fused: &mut FusedMaps,
        stats: &mut ViewStats,
    ) {
        let w = self.reference.depth.width;
        let depth = &self.reference.depth.data;
        let ref_rgb = self.reference.image.as_raw();
        let TileScratch {
            trips,
            active,
            count,
            depth_sum,
            colour_sum,
        } = scratch;
        for ty in 0..tile.th {
            for tx in 0..tile.tw {
                let (t, i) = tile.index(tx, ty, w);
                depth_sum[t] = depth[i] as f64;
                let px = &ref_rgb[3 * i..3 * i + 3];
                for a in 0..3 {
                    colour_sum[a][t] = px[a] as u32;
                }
            }
        }
        count.fill(0);
        for k in 0..self.sources.len() {
            let row = k * TILE..(k + 1) * TILE;
            let source = SourceTrips {
                pix2: &trips.pix2[row.clone()],
                rel: &trips.rel[row.clone()],
                depth: &trips.depth[row.clone()],
                rgb: [
                    &trips.rgb[0][row.clone()],
                    &trips.rgb[1][row.clone()],
                    &trips.rgb[2][row],
                ],
            };
            source.accumulate(self.avx2, pix_thr, rel_thr, count, depth_sum, colour_sum);
        }
        for ty in 0..tile.th {
            for tx in 0..tile.tw {
                let (t, i) = tile.index(tx, ty, w);
                if !active[t] || (count[t] as usize) < self.views_needed(i, min_views) {
                    continue;
                }
                stats.geometric += 1;
                let n = count[t] + 1;
                fused.depth.data[i] = (depth_sum[t] / n as f64) as f32;
                let inverse = self.half_inverse[n as usize];
                fused.colour[i] = [
                    mean_colour(colour_sum[0][t], n, inverse),
                    mean_colour(colour_sum[1][t], n, inverse),
                    mean_colour(colour_sum[2][t], n, inverse),
                ];
                fused.support[i] = n;
            }
        }
    }

    /// Dynamic levels: each pixel takes the tightest level that has its count, and fuses the sources consistent
    /// at that level.
    #[inline(always)]
    fn fuse_tile_dynamic(
        &self,
        tile: Tile,
        scratch: &TileScratch,
        fused: &mut FusedMaps,
        stats: &mut ViewStats,
    ) {
        let w = self.reference.depth.width;
        let depth = &self.reference.depth.data;
        let ref_rgb = self.reference.image.as_raw();
        let ns = self.sources.len();
        let trips = &scratch.trips;
        for ty in 0..tile.th {
            for tx in 0..tile.tw {
                let (t, i) = tile.index(tx, ty, w);
                if !scratch.active[t] {
                    continue;
                }
                let count = |pix2: f32, rel: f32| {
                    (0..ns)
                        .filter(|&k| {
                            trips.pix2[k * TILE + t] < pix2 && trips.rel[k * TILE + t] < rel
                        })
                        .count()
                };
                let Some(&(pix_thr, rel_thr, _)) =
                    self.levels.iter().find(|&&(p, r, n)| count(p, r) >= n)
                else {
                    continue;
                };
                stats.geometric += 1;
                let d = depth[i] as f64;
                let px = &ref_rgb[3 * i..3 * i + 3];
                let mut c = [px[0] as u32, px[1] as u32, px[2] as u32];
                let mut sum = d;
                let mut n = 1u32;
                for k in 0..ns {
                    let j = k * TILE + t;
                    if trips.pix2[j] < pix_thr && trips.rel[j] < rel_thr {
                        sum += trips.depth[j] as f64;
                        n += 1;
                        for a in 0..3 {
                            c[a] += trips.rgb[a][j] as u32;
                        }
                    }
                }
                fused.depth.data[i] = (sum / n as f64) as f32;
                fused.colour[i] = c.map(|c| mean_colour(c, n, self.half_inverse[n as usize]));
                fused.support[i] = n;
            }
        }
    }
}

/// The fused pixels as points, with normals from the fused depth map's local surface (each pixel back-projected
/// once, a row ahead: normals need the rows above and below).
#[inline(always)]
fn emit_points(fused: &FusedMaps, rc: &Camera, cloud: &mut PointCloud, stats: &mut ViewStats) {
    let (w, h) = (fused.depth.width, fused.depth.height);
    // Exact capacities: growing by doubling would fault in (and copy) about twice the memory.
    let n = stats.geometric;
    cloud.positions.reserve_exact(n);
    cloud.normals.as_mut().expect("normals").reserve_exact(n);
    cloud.colors.as_mut().expect("colours").reserve_exact(n);
    cloud.extras[0].1.reserve_exact(n);
    let center = rc.center();
    let back_project_row = |y: usize, out: &mut Vec<Option<Vector3<f64>>>| {
        out.clear();
        out.extend((0..w).map(|x| {
            let d = fused.depth.get(x, y) as f64;
            (d > 0.0).then(|| rc.back_project(x as f64, y as f64, d))
        }));
    };
    let (mut above, mut row, mut below) = (Vec::new(), Vec::new(), Vec::new());
    if h > 0 {
        back_project_row(0, &mut row);
    }
    for y in 0..h {
        if y + 1 < h {
            back_project_row(y + 1, &mut below);
        } else {
            below.clear();
        }
        for x in 0..w {
            let Some(p) = row[x] else {
                continue;
            };
            let neighbours = [
                if x > 0 { row[x - 1] } else { None },
                row.get(x + 1).copied().flatten(),
                above.get(x).copied().flatten(),
                below.get(x).copied().flatten(),
            ];
            let nrm = normal_from(p, neighbours, &center).unwrap_or_else(|| -rc.axis());
            cloud.positions.push([p.x, p.y, p.z]);
            cloud.normals.as_mut().expect("normals").push([
                nrm.x as f32,
                nrm.y as f32,
                nrm.z as f32,
            ]);
            cloud
                .colors
                .as_mut()
                .expect("colours")
                .push(fused.colour[y * w + x]);
            cloud.extras[0].1.push(fused.support[y * w + x] as f32);
            stats.kept += 1;
        }
        // Rotate: this row becomes the one above, the one below this row.
        std::mem::swap(&mut above, &mut row);
        std::mem::swap(&mut row, &mut below);
    }
}

thread_local! {
    /// The fused depth, colour and support maps of `check_view`, kept between the views one thread fuses.
    static VIEW_SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<[u8; 3]>, Vec<u32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The straightforward version, through the warp module's taps: the reference for `remap_with_colour`.
    fn remap_linear(map: &FloatImage, u: f64, v: f64) -> f64 {
        let taps = crate::sampling::bilinear_taps(u, v, map.height, map.width);
        taps.iter()
            .map(|&(i, w)| map.data[i] as f64 * w as f64)
            .sum()
    }

    #[test]
    fn fast_remap_matches_the_tap_version_everywhere() {
        let (w, h) = (7usize, 5usize);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let data: Vec<f32> = (0..w * h).map(|_| rng.random_range(1.0..2.0)).collect();
        let rgb: Vec<u8> = (0..3 * w * h).map(|_| rng.random()).collect();
        let map = FloatImage::from_vec(w, h, data.clone());
        let fast = |u: f64, v: f64| remap_with_colour(&data, &rgb, w, h, u, v);
        let mut coloured = 0;
        for _ in 0..20_000 {
            let u = rng.random_range(-2.0..w as f64 + 1.0);
            let v = rng.random_range(-2.0..h as f64 + 1.0);
            let a = remap_linear(&map, u, v);
            let (b, colour) = fast(u, v);
            assert!((a - b).abs() < 1e-6, "({u}, {v}): {a} vs {b}");
            if b > 0.0 {
                // The nearest pixel, clamped into the map.
                let x = ((u + 0.5).floor().max(0.0) as usize).min(w - 1);
                let y = ((v + 0.5).floor().max(0.0) as usize).min(h - 1);
                let i = 3 * (y * w + x);
                assert_eq!(colour, [rgb[i], rgb[i + 1], rgb[i + 2]], "({u}, {v})");
                coloured += 1;
            }
        }
        assert!(coloured > 10_000, "{coloured} samples inside");
        for (u, v) in [(0.0, 0.0), (6.0, 4.0), (-1.0, 2.0), (6.5, 4.5)] {
            assert!((remap_linear(&map, u, v) - fast(u, v).0).abs() < 1e-6);
        }
        assert_eq!(fast(f64::NAN, 1.0).0, 0.0, "NaN samples nothing");
    }

    #[test]
    fn mean_colour_rounds_like_f64_round() {
        let half_inverse: Vec<f64> = (0..=12).map(|n| 0.5 / (n as f64).max(1.0)).collect();
        for n in 1..=12u32 {
            for sum in 0..=255 * n {
                let want = (sum as f64 / n as f64).round().clamp(0.0, 255.0) as u8;
                assert_eq!(
                    mean_colour(sum, n, half_inverse[n as usize]),
                    want,
                    "{sum} / {n}"
                );
            }
        }
    }

    /// The AVX2 build of the round trips gives the same bits as the generic one (no fused multiply-adds).
    #[test]
    fn round_trips_are_the_same_bits_with_and_without_avx2() {
        use nalgebra::Vector3;
        let (w, h) = (64usize, 48usize);
        let up = Vector3::new(0.0, 1.0, 0.0);
        let target = Vector3::new(0.0, 0.0, 500.0);
        let rc = Camera::look_at(Vector3::zeros(), target, up, 60.0, w as u32, h as u32);
        let sc = Camera::look_at(
            Vector3::new(40.0, 5.0, 0.0),
            target,
            up,
            62.0,
            w as u32,
            h as u32,
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let depth: Vec<f32> = (0..w).map(|_| rng.random_range(450.0..550.0)).collect();
        let sdata: Vec<f32> = (0..w * h).map(|_| rng.random_range(450.0..550.0)).collect();
        let srgb: Vec<u8> = (0..3 * w * h).map(|_| rng.random()).collect();
        let active: Vec<bool> = (0..w).map(|j| j % 7 != 3).collect();
        let (to_src, to_ref) = (ViewWarp::new(&rc, &sc), ViewWarp::new(&sc, &rc));
        let row = RowTrips {
            depth: &depth,
            x0: 0,
            y: 20.0,
            active: &active,
            to_src: &to_src,
            to_ref: &to_ref,
            sdata: &sdata,
            srgb: &srgb,
            sw: w,
            sh: h,
        };
        let run = |avx2: bool| {
            let mut t = TileTrips {
                pix2: vec![0.0; w],
                rel: vec![0.0; w],
                depth: vec![0.0; w],
                rgb: std::array::from_fn(|_| vec![0; w]),
            };
            row.run(
                avx2,
                TripsOut {
                    pix2: &mut t.pix2,
                    rel: &mut t.rel,
                    depth: &mut t.depth,
                    rgb: t.rgb.each_mut().map(|c| &mut c[..]),
                },
            );
            t
        };
        let a = run(false);
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::arch::is_x86_feature_detected!("avx2");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        let b = run(avx2);
        let mut consistent = 0;
        for j in (0..w).filter(|&j| active[j]) {
            let bits = |t: &TileTrips| {
                (
                    t.pix2[j].to_bits(),
                    t.rel[j].to_bits(),
                    t.depth[j].to_bits(),
                    [t.rgb[0][j], t.rgb[1][j], t.rgb[2][j]],
                )
            };
            assert_eq!(bits(&a), bits(&b), "pixel {j}");
            consistent += (a.pix2[j].is_finite()) as usize;
        }
        assert!(consistent > w / 2, "{consistent} finite round trips");
    }
}
