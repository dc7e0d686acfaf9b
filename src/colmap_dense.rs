//! COLMAP's dense workspace out of an msder run (`--colmap-out`, `msder colmap-export`), and its `patch-match.cfg`
//! read back as source views. COLMAP's maps come in through `depthmap` (a `stereo/` folder as the run).
//!
//! What COLMAP 3.8 needs, checked with its `stereo_fusion` and read in its source (`mvs/fusion.cc`, `mvs/model.cc`):
//! - `stereo_fusion` lists the images of `fusion.cfg` (one name per line) but takes each image's overlapping images
//!   from the sparse model's shared 3D points, not from a config: with no points every pixel is fused alone and
//!   nothing survives `min_num_pixels`. So the exported `points3D` encodes our source views: points back-projected
//!   from each reference map with the track (reference, source), more of them for better-ranked sources. A scene
//!   that came from COLMAP keeps its own sparse points.
//! - Its MVS takes a map's integer pixel index as the image coordinate with the sparse camera's principal point
//!   (which counts the top-left pixel's centre as 0.5), so its map pixel (x, y) lies half a pixel up and left of
//!   ours. The cameras keep the 0.5 added back, as COLMAP's SfM writes them (the round trip gives our cameras to
//!   1e-9), and `depthmap::read_depth_map` reads COLMAP's maps with its convention.
//! - Maps smaller than the images are fine (it scales the camera to the map), normal maps are needed too
//!   (camera-frame unit normals, 3 planes), and `.geometric.bin` is its default input.
//!
//! So we write two maps per view. `.photometric.bin` is our map, unfiltered and bit for bit, on our pixel grid:
//! `stereo/msder-maps.json` lists these files with a fingerprint of their bytes, and msder reads a listed file
//! with our convention (a file COLMAP has rewritten no longer matches and is read with COLMAP's). `.geometric.bin`
//! is what our fusion filters keep, moved onto COLMAP's grid: each of its pixels is the corner of four of ours, and
//! its depth is the inverse of their mean inverse depth (exact on planes, where inverse depth is affine in the
//! pixel coordinates), where all four are kept and agree within fusion's depth threshold; 0 elsewhere. Fusing
//! the photometric maps with COLMAP (`--input_type photometric`) is half a pixel off; the geometric ones are exact.

use crate::depthmap::{depth_path, has_depth_map};
use crate::error::{write_atomic, Error, Result};
use crate::fusion::filter::{check_view, ViewMaps};
use crate::fusion::normals::normal_at;
use crate::fusion::{fusion_sources, load_confidence, FusionConfig, MapCache};
use crate::io::colmap_array::encode_colmap_array;
use crate::io::{write_colmap_array, FloatImage};
use crate::scene::colmap::{model_from_cameras, write_model_bin};
use crate::scene::{Scene, SceneFormat, SparsePoint, ViewPairs};
use crate::select::fingerprint;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What an export wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ColmapExport {
    pub workspace: PathBuf,
    /// Views with maps (listed in fusion.cfg and patch-match.cfg).
    pub views: usize,
    /// Images in the sparse model (every view of the scene).
    pub images: usize,
    pub points3d: usize,
    /// Whether the sparse points are the scene's own (COLMAP scenes) or made from our maps along our pairs.
    pub points_from_scene: bool,
}

/// How many sparse points encode the best-ranked source of a reference view (the next gets 2 fewer, and so on).
const POINTS_PER_BEST_SOURCE: usize = 2 * 8;

/// Writes `out` as a COLMAP dense workspace of the run's maps: `images/`, `sparse/` (binary, PINHOLE),
/// `stereo/{depth_maps,normal_maps}/NAME.{photometric,geometric}.bin`, `stereo/fusion.cfg` and
/// `stereo/patch-match.cfg` (each view's sources from `pairs`). Views without a depth map are in the model only.
pub fn export_workspace(
    scene: &Scene,
    pairs: &[ViewPairs],
    run: &Path,
    fusion: &FusionConfig,
    out: &Path,
) -> Result<ColmapExport> {
    fusion.validate().map_err(Error::Config)?;
    let with_maps: Vec<usize> = (0..scene.len())
        .filter(|&v| has_depth_map(scene, run, v))
        .collect();
    if with_maps.is_empty() {
        return Err(Error::format(
            run,
            format!(
                "no depth maps to export (expected {}): run `msder infer` first",
                depth_path(run, 0).display()
            ),
        ));
    }
    for v in &scene.views {
        if v.name.contains("..") || Path::new(&v.name).is_absolute() {
            return Err(Error::format(
                &v.image_path,
                format!(
                    "image name '{}' cannot be a path inside a COLMAP workspace",
                    v.name
                ),
            ));
        }
    }
    let same_workspace = scene.format == SceneFormat::Colmap
        && out.canonicalize().ok() == scene.root.canonicalize().ok();
    // Images (skipped when exporting into the COLMAP workspace the scene is).
    if !same_workspace {
        // Every view: the sparse model lists them all, so COLMAP finds each one's image.
        (0..scene.len()).into_par_iter().try_for_each(|v| {
            copy_image(
                &scene.views[v].image_path,
                &out.join("images").join(&scene.views[v].name),
            )
        })?;
    }
    // Maps: per view, the kept-pixel mask of our fusion filters, then four arrays.
    let stereo = out.join("stereo");
    let cache = MapCache::new(scene, run, fusion.cache_views.max(fusion.num_sources + 2));
    let has_map: Vec<bool> = (0..scene.len()).map(|v| with_maps.contains(&v)).collect();
    let samples: Vec<((String, String), Vec<SparsePoint>)> = with_maps
        .par_iter()
        .map(|&r| -> Result<((String, String), Vec<SparsePoint>)> {
            let reference = cache.get(r)?;
            let sources: Vec<usize> = fusion_sources(scene, pairs, r, fusion)
                .into_iter()
                .filter(|&s| has_map[s])
                .collect();
            let src: Vec<Arc<ViewMaps>> = sources
                .iter()
                .map(|&s| cache.get(s))
                .collect::<Result<_>>()?;
            let conf = load_confidence(run, r, &reference, fusion)?;
            let (_, _, kept) = check_view(r, &reference, conf.as_ref(), &src, fusion);
            let (depth, normals) = (&reference.depth, normal_map(&reference));
            let (geometric, geometric_normals) =
                to_colmap_grid(depth, &normals, &kept, fusion.depth_threshold);
            let name = &scene.views[r].name;
            let file = |dir: &str, kind: &str| stereo.join(dir).join(format!("{name}.{kind}.bin"));
            let photometric = encode_colmap_array(depth);
            let listed = (
                format!("{name}.photometric.bin"),
                format!("{:016x}", fingerprint(&photometric)),
            );
            write_atomic(&file("depth_maps", "photometric"), |w| {
                w.write_all(&photometric)
            })?;
            write_colmap_array(&file("normal_maps", "photometric"), &normals)?;
            write_colmap_array(&file("normal_maps", "geometric"), &geometric_normals)?;
            write_colmap_array(&file("depth_maps", "geometric"), &geometric)?;
            Ok((
                listed,
                pair_points(scene, pairs, r, &reference, &kept, &has_map),
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let (listed, samples): (Vec<(String, String)>, Vec<Vec<SparsePoint>>) =
        samples.into_iter().unzip();
    let marker = MapsMarker {
        about: "written by msder: these photometric depth maps are on msder's pixel grid (pixel centres at \
                integer coordinates), not COLMAP's; the geometric ones are on COLMAP's"
            .into(),
        pixel_centred: listed.into_iter().collect(),
    };
    crate::io::write_json(&stereo.join(MARKER), &marker)?;
    // The sparse model: the scene's points where it has them, else the pair-encoding points.
    let scene_points = scene.sparse.as_ref().filter(|p| !p.is_empty());
    let points: Vec<SparsePoint> = match scene_points {
        Some(p) => p.clone(),
        None => samples.into_iter().flatten().collect(),
    };
    if !same_workspace {
        let cams: Vec<(String, crate::camera::Camera)> = scene
            .views
            .iter()
            .map(|v| (v.name.clone(), v.camera.clone()))
            .collect();
        let model = model_from_cameras(&cams, &points, 1, 1);
        let sparse = out.join("sparse");
        std::fs::create_dir_all(&sparse).map_err(|e| Error::io(&sparse, e))?;
        write_model_bin(&model, &sparse)?;
    }
    // The configs: fusion.cfg lists the views, patch-match.cfg also their sources.
    let mut fusion_cfg = String::new();
    let mut patch_match_cfg = String::new();
    for &r in &with_maps {
        let name = &scene.views[r].name;
        fusion_cfg += &format!("{name}\n");
        let sources: Vec<&str> = pairs
            .iter()
            .find(|p| p.reference == r)
            .map(|p| {
                p.sources
                    .iter()
                    .filter(|s| s.0 != r && s.0 < scene.len())
                    .map(|s| scene.views[s.0].name.as_str())
                    .collect()
            })
            .unwrap_or_default();
        patch_match_cfg += &format!(
            "{name}\n{}\n",
            if sources.is_empty() {
                "__auto__, 20".to_string()
            } else {
                sources.join(", ")
            }
        );
    }
    write_atomic(&stereo.join("fusion.cfg"), |w| {
        w.write_all(fusion_cfg.as_bytes())
    })?;
    write_atomic(&stereo.join("patch-match.cfg"), |w| {
        w.write_all(patch_match_cfg.as_bytes())
    })?;
    Ok(ColmapExport {
        workspace: out.to_path_buf(),
        views: with_maps.len(),
        images: scene.len(),
        points3d: points.len(),
        points_from_scene: scene_points.is_some(),
    })
}

/// The file in `stereo/` that lists the maps msder wrote on its own pixel grid.
pub const MARKER: &str = "msder-maps.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct MapsMarker {
    about: String,
    /// Map file name (in depth_maps/) to the fingerprint of its bytes.
    pixel_centred: BTreeMap<String, String>,
}

/// Whether the map `file` (in `stereo/depth_maps/`, with these bytes) is on msder's pixel grid: msder wrote it and
/// nothing has rewritten it since. Anything else is on COLMAP's.
pub fn is_msder_grid(stereo: &Path, file: &Path, bytes: &[u8]) -> bool {
    let Some(name) = file.file_name().and_then(|n| n.to_str()) else {
        return false;
    };
    let Ok(text) = std::fs::read_to_string(stereo.join(MARKER)) else {
        return false;
    };
    let Ok(marker) = serde_json::from_str::<MapsMarker>(&text) else {
        log::warn!(
            "{}: not an msder map list, ignored",
            stereo.join(MARKER).display()
        );
        return false;
    };
    marker
        .pixel_centred
        .get(name)
        .is_some_and(|f| *f == format!("{:016x}", fingerprint(bytes)))
}

/// Our map's kept pixels moved onto COLMAP's pixel grid (see the module doc): pixel (x, y) there is the corner of
/// our pixels x-1..x, y-1..y; its depth is the inverse of their mean inverse depth where all four are kept and their
/// depths agree within `depth_threshold` (relative), its normal their normalised sum.
fn to_colmap_grid(
    depth: &FloatImage,
    normals: &FloatImage,
    kept: &[bool],
    depth_threshold: f64,
) -> (FloatImage, FloatImage) {
    let (w, h) = (depth.width, depth.height);
    let mut out = FloatImage::new(w, h, 1);
    let mut out_normals = FloatImage::new(w, h, 3);
    for y in 1..h {
        for x in 1..w {
            let idx = [
                (y - 1) * w + x - 1,
                (y - 1) * w + x,
                y * w + x - 1,
                y * w + x,
            ];
            if !idx.iter().all(|&i| kept[i] && depth.data[i] > 0.0) {
                continue;
            }
            let d = idx.map(|i| depth.data[i] as f64);
            let (lo, hi) = (
                d.iter().copied().fold(f64::INFINITY, f64::min),
                d.iter().copied().fold(0.0, f64::max),
            );
            if hi > lo * (1.0 + depth_threshold) {
                continue;
            }
            let inverse_mean = d.iter().map(|v| 1.0 / v).sum::<f64>() / 4.0;
            let mut n = [0f64; 3];
            for &i in &idx {
                for (a, na) in n.iter_mut().enumerate() {
                    *na += normals.data[3 * i + a] as f64;
                }
            }
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if !(len > 0.0) {
                continue;
            }
            out.data[y * w + x] = (1.0 / inverse_mean) as f32;
            for a in 0..3 {
                out_normals.data[3 * (y * w + x) + a] = (n[a] / len) as f32;
            }
        }
    }
    (out, out_normals)
}

/// Copies an image unless the same file is there already (a hard link where the file system allows one).
fn copy_image(from: &Path, to: &Path) -> Result<()> {
    if let (Ok(a), Ok(b)) = (std::fs::metadata(from), std::fs::metadata(to)) {
        if a.len() == b.len() && std::fs::read(from).ok() == std::fs::read(to).ok() {
            return Ok(());
        }
    }
    if let Some(dir) = to.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let _ = std::fs::remove_file(to);
    if std::fs::hard_link(from, to).is_ok() {
        return Ok(());
    }
    let bytes = std::fs::read(from).map_err(|e| Error::io(from, e))?;
    write_atomic(to, |w| w.write_all(&bytes))
}

/// Camera-frame unit normals of a map (3 channels; 0 where the map has none), as fusion computes them.
fn normal_map(maps: &ViewMaps) -> FloatImage {
    let depth = &maps.depth;
    let (w, h) = (depth.width, depth.height);
    let mut out = FloatImage::new(w, h, 3);
    out.data
        .par_chunks_mut(3 * w)
        .enumerate()
        .for_each(|(y, row)| {
            for x in 0..w {
                if let Some(n) = normal_at(depth, &maps.camera, x, y) {
                    let n = maps.camera.r * n;
                    row[3 * x..3 * x + 3].copy_from_slice(&[n.x as f32, n.y as f32, n.z as f32]);
                }
            }
        });
    out
}

/// Sparse points that tell COLMAP's fusion our source views: for the source of rank k (of K) of reference `r`,
/// 2 (K - k) points back-projected from the kept pixels of `r`'s map (any pixel with depth where none is kept)
/// that the source sees in front of it, spread over the map, with the track (r, source).
fn pair_points(
    scene: &Scene,
    pairs: &[ViewPairs],
    r: usize,
    reference: &ViewMaps,
    kept: &[bool],
    has_map: &[bool],
) -> Vec<SparsePoint> {
    let Some(p) = pairs.iter().find(|p| p.reference == r) else {
        return Vec::new();
    };
    let sources: Vec<usize> = p
        .sources
        .iter()
        .map(|s| s.0)
        .filter(|&s| s != r && s < scene.len() && has_map[s])
        .take(POINTS_PER_BEST_SOURCE / 2)
        .collect();
    let depth = &reference.depth;
    let mut candidates: Vec<usize> = (0..depth.data.len())
        .filter(|&i| kept.get(i).copied().unwrap_or(false) && depth.data[i] > 0.0)
        .collect();
    if candidates.is_empty() {
        candidates = (0..depth.data.len())
            .filter(|&i| depth.data[i] > 0.0)
            .collect();
    }
    let rgb_of = |x: usize, y: usize| {
        let p = reference.image.get_pixel(x as u32, y as u32);
        [p[0], p[1], p[2]]
    };
    let mut out = Vec::new();
    for (k, &s) in sources.iter().enumerate() {
        let want = POINTS_PER_BEST_SOURCE - 2 * k;
        let cam_s = &scene.views[s].camera;
        let seen: Vec<(usize, nalgebra::Vector3<f64>)> = candidates
            .iter()
            .filter_map(|&i| {
                let (x, y) = (i % depth.width, i / depth.width);
                let xyz = reference
                    .camera
                    .back_project(x as f64, y as f64, depth.data[i] as f64);
                let (u, v, z) = cam_s.project(&xyz)?;
                (z > 0.0 && cam_s.contains(u, v)).then_some((i, xyz))
            })
            .collect();
        if seen.is_empty() {
            continue;
        }
        for j in 0..want {
            let (i, xyz) = seen[(j * seen.len()) / want];
            out.push(SparsePoint {
                xyz,
                rgb: rgb_of(i % depth.width, i / depth.width),
                error: 0.0,
                track: vec![r, s],
            });
        }
    }
    out
}

/// Source views from COLMAP's `patch-match.cfg` (reference name line, then its sources' names separated by commas),
/// or None where an entry lets COLMAP choose (`__auto__`, `__all__`) or the file is absent. Names the scene lacks
/// are an error naming the file.
pub fn read_patch_match_cfg(path: &Path, scene: &Scene) -> Result<Option<Vec<ViewPairs>>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let index = |name: &str, line: usize| {
        scene
            .views
            .iter()
            .position(|v| v.name == name)
            .ok_or_else(|| Error::Format {
                path: path.to_path_buf(),
                line: Some(line),
                msg: format!(
                    "image '{name}' is not in the scene {}",
                    scene.root.display()
                ),
            })
    };
    let mut pairs = Vec::new();
    let mut reference = None;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match reference.take() {
            None => reference = Some(index(line, n + 1)?),
            Some(r) => {
                if line.starts_with("__auto__") || line.starts_with("__all__") {
                    return Ok(None);
                }
                let sources = line
                    .split(',')
                    .map(str::trim)
                    .filter(|s| !s.is_empty())
                    .enumerate()
                    .map(|(k, s)| Ok((index(s, n + 1)?, 1.0 / (k + 1) as f64)))
                    .collect::<Result<Vec<_>>>()?;
                pairs.push(ViewPairs {
                    reference: r,
                    sources,
                });
            }
        }
    }
    if let Some(r) = reference {
        return Err(Error::format(
            path,
            format!(
                "the last reference image ('{}') has no line of source images",
                scene.views[r].name
            ),
        ));
    }
    Ok(Some(pairs))
}
