//! Training data from folders: MVSNet-layout scenes with `gt_depth/` (one scene or a folder of them), and the
//! MVSNet DTU training layout (`Cameras/train/%08d_cam.txt`, `Cameras/pair.txt`, `Depths/scanN_train/
//! depth_map_%04d.pfm`, `Rectified/scanN_train/rect_%03d_%d_r5000.png` with the light index). Samples are resized
//! to the training size with their cameras.

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::{read_pfm, FloatImage};
use crate::mvs::net::{image_tensor, ViewBatch};
use crate::scene::mvsnet::{read_cam, read_pairs};
use crate::scene::{load_rgb, Scene, ViewPairs};
use crate::synth::{PhotoBank, Preset, SynthOptions, SynthScene};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One training example.
pub struct Sample {
    pub batch: ViewBatch,
    /// Reference ground-truth depth, H*W, 0 = unknown.
    pub gt: Vec<f32>,
    /// Per-pixel loss weights (pseudo-labels: their confidence); None = 1 wherever `gt` is known.
    pub weight: Option<Vec<f32>>,
    /// The images in [0, 1] (V, 3, H, W) for the photometric loss; only unlabeled samples carry them.
    pub raw: Option<Tensor>,
}

/// Builds a sample from a generated scene: a random preset and reference view, its nearest views as sources.
pub fn synthetic_sample(
    seed: u64,
    width: u32,
    height: u32,
    views: usize,
    device: &Device,
) -> Result<Sample> {
    synthetic_sample_with(seed, width, height, views, None, 0.0, 0.0, device)
}

/// `synthetic_sample` whose surfaces may also be textured with crops of `photos` (`--texture-dir`), and whose
/// images have sensor noise of a standard deviation drawn uniformly from 0 to `sensor_noise_max` grey levels
/// (`--sensor-noise`; 0 = none, and then the sample is the same as without the option).
#[allow(clippy::too_many_arguments)]
pub fn synthetic_sample_with(
    seed: u64,
    width: u32,
    height: u32,
    views: usize,
    photos: Option<&Arc<PhotoBank>>,
    photo_share: f64,
    sensor_noise_max: f64,
    device: &Device,
) -> Result<Sample> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5151_7a7a);
    // Mostly DTU-like caps, some rings, and some rectified pairs (stereo: always 2 views, like Middlebury).
    let u: f64 = rng.random();
    let preset = if u < 0.55 {
        Preset::Dtu
    } else if u < 0.75 {
        Preset::Ring
    } else {
        Preset::Stereo
    };
    let n_cams = match preset {
        Preset::Dtu => rng.random_range(8..=14),
        Preset::Ring | Preset::DarkRing => rng.random_range(10..=18),
        Preset::Stereo => 2,
    };
    // 2 to `views` views, the full count most of the time.
    let views = if preset == Preset::Stereo || views <= 2 {
        2
    } else if rng.random_bool(0.25) {
        rng.random_range(2..views)
    } else {
        views
    };
    if !(sensor_noise_max >= 0.0 && sensor_noise_max.is_finite()) {
        return Err(Error::Other(format!(
            "sensor noise {sensor_noise_max}: need a finite standard deviation >= 0"
        )));
    }
    // Drawn from its own stream, so that the rest of the sample is the same at any noise level.
    let sensor_noise = if sensor_noise_max > 0.0 {
        let mut noise_rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6e6f_6973_7973_6d70);
        noise_rng.random_range(0.0..sensor_noise_max)
    } else {
        0.0
    };
    let opts = SynthOptions {
        preset,
        views: n_cams,
        width,
        height,
        seed,
        gt_spacing: 10.0,
        lighting_jitter: rng.random_range(0.0..2.0),
        photos: photos.cloned(),
        photo_share,
        exposure: 1.0,
        sensor_noise,
    };
    let mut scene = SynthScene::build(&opts)?;
    if preset == Preset::Stereo {
        // Baselines from a third to twice the preset's: disparity ranges vary like real stereo rigs'.
        let b = rng.random_range(20.0..120.0);
        let left = scene.cameras[0].clone();
        scene.cameras[1].t = left.t - nalgebra::Vector3::new(b, 0.0, 0.0);
    }
    let r = rng.random_range(0..scene.cameras.len());
    let c0 = scene.cameras[r].center();
    let mut order: Vec<usize> = (0..scene.cameras.len()).filter(|&i| i != r).collect();
    order.sort_by(|&a, &b| {
        (scene.cameras[a].center() - c0)
            .norm()
            .total_cmp(&(scene.cameras[b].center() - c0).norm())
    });
    // Mostly the nearest views, sometimes a farther one: baselines vary.
    let mut chosen = vec![r];
    for k in 0..views - 1 {
        let pick = if rng.random_bool(0.2) {
            (k + rng.random_range(0..3)).min(order.len() - 1)
        } else {
            k
        };
        let v = order[pick.min(order.len() - 1)];
        if !chosen.contains(&v) {
            chosen.push(v);
        } else if let Some(&alt) = order.iter().find(|o| !chosen.contains(o)) {
            chosen.push(alt);
        }
    }
    let mut imgs = Vec::new();
    let mut gt = Vec::new();
    for (k, &v) in chosen.iter().enumerate() {
        let rendered = scene.render(v);
        if k == 0 {
            gt = rendered.depth.data.clone();
        }
        imgs.push(image_tensor(&rendered.rgb, device).map_err(|e| Error::Other(e.to_string()))?);
    }
    let valid: Vec<f32> = gt.iter().copied().filter(|&d| d > 0.0).collect();
    if valid.len() < gt.len() / 10 {
        return Err(Error::Other(format!(
            "sample {seed}: the reference sees too little"
        )));
    }
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    let hi = valid.iter().copied().fold(0.0f32, f32::max) as f64;
    let images = Tensor::stack(&imgs, 0).map_err(|e| Error::Other(e.to_string()))?;
    let cameras = chosen.iter().map(|&v| scene.cameras[v].clone()).collect();
    Ok(Sample {
        batch: ViewBatch {
            images,
            cameras,
            depth_min: lo * rng.random_range(0.9..0.98),
            depth_max: hi * rng.random_range(1.02..1.1),
        },
        gt,
        weight: None,
        raw: None,
    })
}

/// One view of a training scene: image file, camera (at the image's resolution), GT depth file.
#[derive(Clone, Debug)]
struct TrainView {
    image: PathBuf,
    camera: Camera,
    depth: PathBuf,
}

#[derive(Clone, Debug)]
struct TrainScene {
    views: Vec<TrainView>,
    pairs: Vec<ViewPairs>,
    /// DTU layout: the seven lighting conditions of one view are images `rect_%03d_{0..6}_r5000.png`.
    lights: Option<(PathBuf, usize)>,
}

/// Scenes to draw training samples from.
pub struct FolderData {
    scenes: Vec<TrainScene>,
}

fn pairs_or_select(scene: &Scene) -> Result<Vec<ViewPairs>> {
    match &scene.pairs {
        Some(p) => Ok(p.clone()),
        None => {
            Ok(crate::select::select_views(scene, &crate::select::SelectConfig::default())?.pairs)
        }
    }
}

impl FolderData {
    pub fn open(dir: &Path) -> Result<FolderData> {
        if dir.join("Cameras").join("train").is_dir() {
            return Self::open_dtu(dir);
        }
        let mut roots = Vec::new();
        if dir.join("gt_depth").is_dir() {
            roots.push(dir.to_path_buf());
        } else {
            let mut subs: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| Error::io(dir, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("gt_depth").is_dir())
                .collect();
            subs.sort();
            roots = subs;
        }
        if roots.is_empty() {
            return Err(Error::format(dir, "no training data: neither the DTU training layout (Cameras/train) nor MVSNet scenes with gt_depth/"));
        }
        let mut scenes = Vec::new();
        for root in roots {
            let scene = Scene::load(&root)?;
            let pairs = pairs_or_select(&scene)?;
            let views = scene
                .views
                .iter()
                .enumerate()
                .map(|(i, v)| TrainView {
                    image: v.image_path.clone(),
                    camera: v.camera.clone(),
                    depth: root.join("gt_depth").join(format!("{i:08}.pfm")),
                })
                .collect();
            scenes.push(TrainScene {
                views,
                pairs,
                lights: None,
            });
        }
        Ok(FolderData { scenes })
    }

    fn open_dtu(dir: &Path) -> Result<FolderData> {
        let cams_dir = dir.join("Cameras").join("train");
        let pairs = read_pairs(&dir.join("Cameras").join("pair.txt"), None)?;
        let n = pairs.len();
        let cams: Vec<crate::scene::mvsnet::CamFile> = (0..n)
            .map(|v| read_cam(&cams_dir.join(format!("{v:08}_cam.txt"))))
            .collect::<Result<_>>()?;
        let rect = dir.join("Rectified");
        let mut scans: Vec<PathBuf> = std::fs::read_dir(&rect)
            .map_err(|e| Error::io(&rect, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        scans.sort();
        let mut scenes = Vec::new();
        for scan in scans {
            let name = scan
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let depth_dir = dir.join("Depths").join(&name);
            if !depth_dir.is_dir() {
                continue;
            }
            let mut views = Vec::with_capacity(n);
            for (v, cam) in cams.iter().enumerate() {
                let image = scan.join(format!("rect_{:03}_3_r5000.png", v + 1));
                let (w, h) = image::image_dimensions(&image)
                    .map_err(|e| Error::format(&image, format!("cannot read image: {e}")))?;
                // The training cams are often given for a quarter of the image size: scale them to the image.
                let s = (w as f64 / (2.0 * cam.k[(0, 2)])).round().max(1.0);
                let mut k = cam.k;
                for c in 0..3 {
                    k[(0, c)] *= s;
                    k[(1, c)] *= s;
                }
                let camera = Camera::new(k, cam.r, cam.t, w, h);
                views.push(TrainView {
                    image,
                    camera,
                    depth: depth_dir.join(format!("depth_map_{v:04}.pfm")),
                });
            }
            scenes.push(TrainScene {
                views,
                pairs: pairs.clone(),
                lights: Some((scan.clone(), 7)),
            });
        }
        if scenes.is_empty() {
            return Err(Error::format(
                dir,
                "DTU training layout without any Rectified/scan*_train that has Depths/",
            ));
        }
        Ok(FolderData { scenes })
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }

    /// A random sample: scene, reference view, its best `views - 1` sources, resized to width x height.
    pub fn sample(
        &self,
        rng: &mut impl Rng,
        width: u32,
        height: u32,
        views: usize,
        device: &Device,
    ) -> Result<Sample> {
        let sc = &self.scenes[rng.random_range(0..self.scenes.len())];
        let p = &sc.pairs[rng.random_range(0..sc.pairs.len())];
        let r = p.reference;
        let mut chosen = vec![r];
        chosen.extend(
            p.sources
                .iter()
                .map(|s| s.0)
                .filter(|&s| s != r)
                .take(views - 1),
        );
        if chosen.len() < 2 {
            return Err(Error::Other(format!("view {r} has no source")));
        }
        let light = sc.lights.as_ref().map(|(_, n)| rng.random_range(0..*n));
        let mut imgs = Vec::new();
        let mut cameras = Vec::new();
        for &v in &chosen {
            let tv = &sc.views[v];
            let path = match (&sc.lights, light) {
                (Some((scan, _)), Some(l)) => scan.join(format!("rect_{:03}_{l}_r5000.png", v + 1)),
                _ => tv.image.clone(),
            };
            let img = load_rgb(&path)?;
            let img =
                image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
            imgs.push(image_tensor(&img, device).map_err(|e| Error::Other(e.to_string()))?);
            cameras.push(tv.camera.scaled(width, height));
        }
        let depth = read_pfm(&sc.views[r].depth)?;
        let gt = resize_nearest(&depth, width as usize, height as usize);
        let valid: Vec<f32> = gt.iter().copied().filter(|&d| d > 0.0).collect();
        if valid.len() < gt.len() / 20 {
            return Err(Error::format(&sc.views[r].depth, "too little ground truth"));
        }
        let lo = valid.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        let hi = valid.iter().copied().fold(0.0f32, f32::max) as f64;
        let images = Tensor::stack(&imgs, 0).map_err(|e| Error::Other(e.to_string()))?;
        Ok(Sample {
            batch: ViewBatch {
                images,
                cameras,
                depth_min: lo * 0.95,
                depth_max: hi * 1.05,
            },
            gt,
            weight: None,
            raw: None,
        })
    }
}

/// Nearest-neighbour resize of a depth map (interpolating depth across edges would invent surfaces).
pub fn resize_nearest(d: &FloatImage, w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let sy = (((y as f64 + 0.5) * d.height as f64 / h as f64) as usize).min(d.height - 1);
        for x in 0..w {
            let sx = (((x as f64 + 0.5) * d.width as f64 / w as f64) as usize).min(d.width - 1);
            out[y * w + x] = d.get(sx, sy);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn images(s: &Sample) -> Vec<f32> {
        s.batch.images.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn sensor_noise_changes_the_images_and_nothing_else() {
        let dev = Device::Cpu;
        let plain = synthetic_sample(11, 64, 48, 3, &dev).unwrap();
        let zero = synthetic_sample_with(11, 64, 48, 3, None, 0.0, 0.0, &dev).unwrap();
        let noisy = synthetic_sample_with(11, 64, 48, 3, None, 0.0, 4.0, &dev).unwrap();
        assert_eq!(images(&plain), images(&zero));
        assert_eq!(plain.gt, noisy.gt);
        assert_eq!(plain.batch.depth_min, noisy.batch.depth_min);
        assert_eq!(plain.batch.cameras.len(), noisy.batch.cameras.len());
        let (a, b) = (images(&plain), images(&noisy));
        let changed = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        assert!(changed > a.len() / 4, "{changed} of {} values", a.len());
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            assert!(synthetic_sample_with(11, 64, 48, 3, None, 0.0, bad, &dev).is_err());
        }
    }
}
