//! Procedural scenes with exact ground truth (`msder synth`): analytic objects on a tabletop, solid procedural
//! textures, Lambertian shading with a little per-view lighting change, rendered by ray casting (rayon) with
//! 2x2 supersampling for colour and one exact ray through each pixel centre for depth. Units are millimetres,
//! like DTU.

pub mod geometry;
pub mod texture;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::io::{save_png, write_json, write_pfm, write_ply, FloatImage, PointCloud};
use crate::scene::mvsnet::write_cam;
use crate::scene::{DepthRange, RangeSource};
use geometry::{Hit, Shape, SurfacePoint};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;
pub use texture::PhotoBank;
use texture::Texture;

type V3 = Vector3<f64>;

/// Camera arrangements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Cameras on a sphere cap looking at the object, in rows (like DTU's 49).
    Dtu,
    /// A circle of cameras around the object.
    Ring,
    /// A rectified pair (same intrinsics and rotation, baseline along the image x axis).
    Stereo,
    /// A circle of cameras around objects in front of a black, textureless backdrop with no table, and sensor
    /// noise in every image: like Middlebury's temple and dino rings, where a textureless background can pass
    /// fusion. Every point off the objects is off every surface.
    #[value(name = "dark-ring")]
    #[serde(rename = "dark-ring")]
    DarkRing,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct SynthOptions {
    pub preset: Preset,
    pub views: usize,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
    /// Spacing of `gt_points.ply` surface samples (mm): one point per spacing^2 of visible area.
    pub gt_spacing: f64,
    /// Scale of the per-view lighting change (1 = the default jitter, 0 = identical lighting in every view).
    pub lighting_jitter: f64,
    /// Photographs to texture surfaces with (`--texture-dir`): each surface but the always-weak object takes a
    /// random crop of one with probability `photo_share`.
    #[serde(skip)]
    pub photos: Option<Arc<PhotoBank>>,
    pub photo_share: f64,
    /// Exposure: the rendered radiance is multiplied by this before the 8-bit clip, so that above 1 bright
    /// surfaces saturate as in an over-exposed photograph (`msder calibrate` renders some scenes so).
    pub exposure: f64,
    /// Standard deviation in grey levels of Gaussian sensor noise in every image (one sample per pixel, the same
    /// in the three channels); 0 = the preset's own (the dark ring's 1 grey level, none otherwise). Training
    /// draws it per sample (`msder train --sensor-noise`), since photographs have noise and renders do not.
    pub sensor_noise: f64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            preset: Preset::Dtu,
            views: 10,
            width: 640,
            height: 512,
            seed: 0,
            gt_spacing: 1.0,
            lighting_jitter: 1.0,
            photos: None,
            photo_share: 0.5,
            exposure: 1.0,
            sensor_noise: 0.0,
        }
    }
}

/// A textured object of the scene.
pub struct Object {
    pub shape: Shape,
    pub texture: Texture,
    pub is_table: bool,
}

/// A generated scene: objects, cameras and per-view lights.
pub struct SynthScene {
    pub options: SynthOptions,
    pub objects: Vec<Object>,
    pub cameras: Vec<Camera>,
    /// Per view: unit light direction (towards the light) and intensity.
    pub lights: Vec<(V3, f64)>,
}

/// One rendered view.
pub struct Rendered {
    pub rgb: image::RgbImage,
    /// Camera-space z at each pixel centre, 0 where the ray misses everything.
    pub depth: FloatImage,
    /// 1 + object index * 8 + face at each pixel centre, 0 for background.
    pub surface: Vec<u32>,
}

const BACKGROUND: [f64; 3] = [0.05, 0.05, 0.06];
/// The dark ring's backdrop (4 grey levels) and its sensor noise (standard deviation, grey levels).
const DARK_BACKDROP: [f64; 3] = [0.016, 0.016, 0.016];
const DARK_NOISE: f64 = 1.0;
const TARGET: [f64; 3] = [0.0, 0.0, 30.0];

fn random_colour(rng: &mut impl Rng) -> [f64; 3] {
    [
        rng.random_range(0.15..0.95),
        rng.random_range(0.15..0.95),
        rng.random_range(0.15..0.95),
    ]
}

impl SynthScene {
    /// Builds the scene for `options`, deterministically from the seed.
    pub fn build(options: &SynthOptions) -> Result<SynthScene> {
        let mut options = options.clone();
        if options.width < 16 || options.height < 16 {
            return Err(Error::Config(format!(
                "image size {}x{} is too small (16x16 at least)",
                options.width, options.height
            )));
        }
        if options.gt_spacing.is_nan() || options.gt_spacing <= 0.0 {
            return Err(Error::Config("gt spacing must be positive".into()));
        }
        if options.preset == Preset::Stereo {
            if options.views != 2 {
                log::info!(
                    "stereo preset: rendering a rectified pair (2 views), not {}",
                    options.views
                );
            }
            options.views = 2;
        }
        if options.views < 2 {
            return Err(Error::Config(format!(
                "{} views: at least 2 are needed",
                options.views
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        let seed32 = |rng: &mut ChaCha8Rng| rng.random::<u32>();
        let mut objects = Vec::new();
        // The tabletop: noise texture with a weakly textured region.
        let s = seed32(&mut rng);
        let table = Object {
            shape: Shape::Box {
                center: V3::new(0.0, 0.0, -10.0),
                half: V3::new(220.0, 220.0, 10.0),
                yaw: 0.0,
            },
            texture: Texture::noise(s, 12.0, random_colour(&mut rng), random_colour(&mut rng)),
            is_table: true,
        };
        // The dark ring has no table: the objects stand in front of the black backdrop.
        if options.preset != Preset::DarkRing {
            objects.push(table);
        }
        let n_objects = rng.random_range(4..=6);
        for k in 0..n_objects {
            let ang = rng.random_range(0.0..std::f64::consts::TAU);
            let rad = rng.random_range(0.0..110.0f64).sqrt() * 110f64.sqrt();
            let (x, y) = (rad * ang.cos(), rad * ang.sin());
            let kind = (k + rng.random_range(0..3)) % 3;
            let shape = match kind {
                0 => {
                    let r = rng.random_range(25.0..55.0);
                    Shape::Sphere {
                        center: V3::new(x, y, 0.8 * r),
                        radius: r,
                    }
                }
                1 => {
                    let half = V3::new(
                        rng.random_range(20.0..50.0),
                        rng.random_range(20.0..50.0),
                        rng.random_range(15.0..60.0),
                    );
                    Shape::Box {
                        center: V3::new(x, y, half.z),
                        half,
                        yaw: rng.random_range(0.0..std::f64::consts::PI),
                    }
                }
                _ => Shape::Cylinder {
                    base: V3::new(x, y, 0.0),
                    radius: rng.random_range(15.0..35.0),
                    height: rng.random_range(40.0..120.0),
                },
            };
            let s = seed32(&mut rng);
            // Object 1 is always weakly textured so every scene has such an area; the rest vary.
            let tex_kind = if k == 0 { 3 } else { rng.random_range(0..3) };
            let texture = match tex_kind {
                0 => Texture::noise(
                    s,
                    rng.random_range(6.0..20.0),
                    random_colour(&mut rng),
                    random_colour(&mut rng),
                ),
                1 => Texture::patches(
                    s,
                    rng.random_range(8.0..20.0),
                    (0..5).map(|_| random_colour(&mut rng)).collect(),
                ),
                2 => {
                    let dir = V3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    );
                    Texture::stripes(
                        s,
                        rng.random_range(5.0..14.0),
                        dir + V3::new(0.0, 0.0, 1e-3),
                        random_colour(&mut rng),
                        random_colour(&mut rng),
                    )
                }
                _ => Texture::weak(s, 30.0, random_colour(&mut rng)),
            };
            objects.push(Object {
                shape,
                texture,
                is_table: false,
            });
        }
        // Photo textures come from their own random stream, so scenes without photos are unchanged by the option.
        if let Some(bank) = options.photos.as_ref().filter(|b| !b.photos.is_empty()) {
            let mut photo_rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x7068_6f74_6f73);
            for (i, obj) in objects.iter_mut().enumerate() {
                // Object 1 (index 1) stays weakly textured.
                if i == 1 || !photo_rng.random_bool(options.photo_share.clamp(0.0, 1.0)) {
                    continue;
                }
                let photo = bank.photos[photo_rng.random_range(0..bank.photos.len())].clone();
                let offset = [
                    photo_rng.random_range(0.0..photo.width as f64),
                    photo_rng.random_range(0.0..photo.height as f64),
                ];
                obj.texture = Texture::photo(
                    photo,
                    photo_rng.random_range(0.15..0.8),
                    photo_rng.random_range(0.0..std::f64::consts::TAU),
                    offset,
                );
            }
        }
        let cameras = make_cameras(&options);
        let base_light = V3::new(0.3, -0.4, 1.0).normalize();
        let lights = (0..options.views)
            .map(|_| {
                let jitter = V3::new(
                    rng.random_range(-0.15..0.15),
                    rng.random_range(-0.15..0.15),
                    rng.random_range(-0.1..0.1),
                );
                (
                    (base_light + jitter * options.lighting_jitter).normalize(),
                    1.0 + rng.random_range(-0.05..0.05) * options.lighting_jitter,
                )
            })
            .collect();
        Ok(SynthScene {
            options,
            objects,
            cameras,
            lights,
        })
    }

    /// Nearest hit of a unit ray among all objects, with the object's index.
    pub fn trace(&self, o: &V3, d: &V3) -> Option<(Hit, usize)> {
        let mut best: Option<(Hit, usize)> = None;
        for (i, obj) in self.objects.iter().enumerate() {
            if let Some(h) = obj.shape.intersect(o, d, 1e-6) {
                if best.is_none_or(|(b, _)| h.t < b.t) {
                    best = Some((h, i));
                }
            }
        }
        best
    }

    fn shade(&self, view: usize, o: &V3, d: &V3) -> [f64; 3] {
        let Some((hit, i)) = self.trace(o, d) else {
            return if self.options.preset == Preset::DarkRing {
                DARK_BACKDROP
            } else {
                BACKGROUND
            };
        };
        let p = o + d * hit.t;
        let mut n = hit.normal;
        if n.dot(d) > 0.0 {
            n = -n;
        }
        let (l, intensity) = self.lights[view];
        let a = self.objects[i].texture.albedo(&p, &n);
        let k = intensity * (0.35 + 0.65 * n.dot(&l).max(0.0));
        [a[0] * k, a[1] * k, a[2] * k]
    }

    /// Renders view `i`: colour with 2x2 supersampling, exact depth and surface ids at pixel centres.
    pub fn render(&self, i: usize) -> Rendered {
        let cam = &self.cameras[i];
        let (w, h) = (cam.width as usize, cam.height as usize);
        let centre = cam.center();
        let axis = cam.axis();
        let sigma = match (self.options.sensor_noise, self.options.preset) {
            (s, _) if s > 0.0 => s,
            (_, Preset::DarkRing) => DARK_NOISE,
            _ => 0.0,
        };
        type Row = (Vec<[u8; 3]>, Vec<f32>, Vec<u32>);
        let rows: Vec<Row> = (0..h)
            .into_par_iter()
            .map(|y| {
                // Sensor noise, from a stream per view and row: the same at any thread count.
                let mut noise = (sigma > 0.0).then(|| {
                    ChaCha8Rng::seed_from_u64(
                        self.options.seed ^ 0x6e6f_6973_6500_0000 ^ ((i as u64) << 24) ^ y as u64,
                    )
                });
                let mut rgb = Vec::with_capacity(w);
                let mut depth = Vec::with_capacity(w);
                let mut surf = Vec::with_capacity(w);
                for x in 0..w {
                    let d = cam.ray_world(x as f64, y as f64);
                    match self.trace(&centre, &d) {
                        Some((hit, obj)) => {
                            depth.push((hit.t * d.dot(&axis)) as f32);
                            surf.push(1 + obj as u32 * 8 + hit.face as u32);
                        }
                        None => {
                            depth.push(0.0);
                            surf.push(0);
                        }
                    }
                    let mut c = [0.0; 3];
                    for (dx, dy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                        let s =
                            self.shade(i, &centre, &cam.ray_world(x as f64 + dx, y as f64 + dy));
                        for k in 0..3 {
                            c[k] += s[k] * 0.25;
                        }
                    }
                    let noise = match noise.as_mut() {
                        // Box-Muller: one Gaussian sample per pixel, the same in the three channels.
                        Some(rng) => {
                            let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
                            sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                        }
                        None => 0.0,
                    };
                    let gain = 255.0 * self.options.exposure;
                    rgb.push(c.map(|v| (v * gain + noise).round().clamp(0.0, 255.0) as u8));
                }
                (rgb, depth, surf)
            })
            .collect();
        let mut img = image::RgbImage::new(w as u32, h as u32);
        let mut depth = FloatImage::new(w, h, 1);
        let mut surface = vec![0u32; w * h];
        for (y, (rgb, d, s)) in rows.into_iter().enumerate() {
            for x in 0..w {
                img.put_pixel(x as u32, y as u32, image::Rgb(rgb[x]));
                depth.set(x, y, d[x]);
                surface[y * w + x] = s[x];
            }
        }
        Rendered {
            rgb: img,
            depth,
            surface,
        }
    }

    /// Whether camera `view` sees the surface point (in the image, facing it, not occluded).
    pub fn visible(&self, view: usize, sp: &SurfacePoint) -> bool {
        let cam = &self.cameras[view];
        let Some((u, v, _)) = cam.project(&sp.p) else {
            return false;
        };
        if !cam.contains(u, v) {
            return false;
        }
        let c = cam.center();
        let to = sp.p - c;
        let dist = to.norm();
        if sp.n.dot(&(-to)) <= 0.0 {
            return false;
        }
        match self.trace(&c, &(to / dist)) {
            Some((h, _)) => h.t > dist * (1.0 - 1e-6) - 1e-6,
            None => false,
        }
    }

    /// Surface samples of every object that at least one camera sees, with albedo colours.
    pub fn gt_points(&self) -> PointCloud {
        let mut rng = ChaCha8Rng::seed_from_u64(self.options.seed ^ 0x9e37_79b9_7f4a_7c15);
        let samples: Vec<(SurfacePoint, usize)> = self
            .objects
            .iter()
            .enumerate()
            .flat_map(|(i, o)| {
                o.shape
                    .sample_surface(self.options.gt_spacing, &mut rng)
                    .into_iter()
                    .map(move |s| (s, i))
            })
            .collect();
        let kept: Vec<(SurfacePoint, usize)> = samples
            .into_par_iter()
            .filter(|(s, _)| (0..self.cameras.len()).any(|v| self.visible(v, s)))
            .collect();
        PointCloud {
            positions: kept.iter().map(|(s, _)| [s.p.x, s.p.y, s.p.z]).collect(),
            normals: Some(
                kept.iter()
                    .map(|(s, _)| [s.n.x as f32, s.n.y as f32, s.n.z as f32])
                    .collect(),
            ),
            colors: Some(
                kept.iter()
                    .map(|(s, i)| {
                        self.objects[*i]
                            .texture
                            .albedo(&s.p, &s.n)
                            .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
                    })
                    .collect(),
            ),
            extras: vec![],
            faces: vec![],
        }
    }

    /// Distance from `p` to the nearest object surface.
    pub fn surface_distance(&self, p: &V3) -> f64 {
        self.objects
            .iter()
            .map(|o| o.shape.surface_distance(p))
            .fold(f64::INFINITY, f64::min)
    }
}

fn make_cameras(o: &SynthOptions) -> Vec<Camera> {
    let target = V3::from(TARGET);
    let up = V3::z();
    let f = 1.6 * o.width as f64;
    let at = |azimuth_deg: f64, elevation_deg: f64, dist: f64| {
        let (a, e) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        target + V3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin()) * dist
    };
    match o.preset {
        Preset::Dtu => {
            // Rows of cameras on a sphere cap; lower rows are wider, like DTU's arrangement.
            let rows = ((o.views as f64).sqrt() / 1.6).round().max(1.0) as usize;
            let weights: Vec<f64> = (0..rows)
                .map(|r| 1.0 + 0.25 * (rows - 1 - r) as f64)
                .collect();
            let total: f64 = weights.iter().sum();
            let mut counts: Vec<usize> = weights
                .iter()
                .map(|w| ((w / total) * o.views as f64).floor() as usize)
                .collect();
            let mut k = 0;
            while counts.iter().sum::<usize>() < o.views {
                counts[k % rows] += 1;
                k += 1;
            }
            let mut cams = Vec::new();
            for (r, &n) in counts.iter().enumerate() {
                let elev = if rows == 1 {
                    40.0
                } else {
                    25.0 + 35.0 * r as f64 / (rows - 1) as f64
                };
                let spread = 70.0 - 20.0 * r as f64 / rows as f64;
                for j in 0..n {
                    let az = if n == 1 {
                        -90.0
                    } else {
                        -90.0 - spread + 2.0 * spread * j as f64 / (n - 1) as f64
                    };
                    cams.push(Camera::look_at(
                        at(az, elev, 550.0),
                        target,
                        up,
                        f,
                        o.width,
                        o.height,
                    ));
                }
            }
            cams
        }
        Preset::Ring | Preset::DarkRing => (0..o.views)
            .map(|i| {
                Camera::look_at(
                    at(360.0 * i as f64 / o.views as f64, 30.0, 520.0),
                    target,
                    up,
                    f,
                    o.width,
                    o.height,
                )
            })
            .collect(),
        Preset::Stereo => {
            let left = Camera::look_at(at(-90.0, 35.0, 550.0), target, up, f, o.width, o.height);
            let baseline = 60.0;
            let mut right = left.clone();
            // Same rotation, centre moved by the baseline along the camera x axis: t' = t - R (b x).
            right.t = left.t - left.r * (left.r.transpose() * V3::new(baseline, 0.0, 0.0));
            vec![left, right]
        }
    }
}

/// What `write_scene` produced.
#[derive(Debug, serde::Serialize)]
pub struct SynthSummary {
    pub views: usize,
    pub gt_points: usize,
    pub gt_spacing: f64,
    pub seconds: f64,
}

/// Renders every view and writes the MVSNet layout plus `gt_depth/`, `masks/`, `gt_points.ply` and `scene.json`.
pub fn write_scene(options: &SynthOptions, out: &Path) -> Result<SynthSummary> {
    let start = std::time::Instant::now();
    let scene = SynthScene::build(options)?;
    for sub in ["images", "cams", "gt_depth", "masks"] {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    for i in 0..scene.cameras.len() {
        let r = scene.render(i);
        let valid: Vec<f32> = r.depth.data.iter().copied().filter(|&d| d > 0.0).collect();
        if valid.is_empty() {
            return Err(Error::Other(format!(
                "view {i} sees nothing: the scene is empty"
            )));
        }
        let lo = valid.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        let hi = valid.iter().copied().fold(0.0f32, f32::max) as f64;
        let range = DepthRange {
            min: lo * 0.97,
            max: hi * 1.03,
            num: Some(192),
            source: RangeSource::CamMinInterval,
        };
        let img_path = out.join("images").join(format!("{i:08}.png"));
        save_png(&img_path, &image::DynamicImage::ImageRgb8(r.rgb))?;
        write_cam(
            &out.join("cams").join(format!("{i:08}_cam.txt")),
            &scene.cameras[i],
            Some(&range),
        )?;
        write_pfm(&out.join("gt_depth").join(format!("{i:08}.pfm")), &r.depth)?;
        let mut mask = image::GrayImage::new(scene.cameras[i].width, scene.cameras[i].height);
        for (k, px) in mask.pixels_mut().enumerate() {
            let s = r.surface[k];
            let is_object = s > 0 && !scene.objects[((s - 1) / 8) as usize].is_table;
            px.0 = [if is_object { 255 } else { 0 }];
        }
        save_png(
            &out.join("masks").join(format!("{i:08}.png")),
            &image::DynamicImage::ImageLuma8(mask),
        )?;
    }
    let gt = scene.gt_points();
    write_ply(&out.join("gt_points.ply"), &gt)?;
    let summary = SynthSummary {
        views: scene.cameras.len(),
        gt_points: gt.len(),
        gt_spacing: scene.options.gt_spacing,
        seconds: start.elapsed().as_secs_f64(),
    };
    let info = serde_json::json!({
        "generator": "msder synth",
        "options": scene.options,
        "units": "mm",
        "gt_points": { "file": "gt_points.ply", "count": gt.len(), "spacing": scene.options.gt_spacing,
                       "meaning": "area-uniform surface samples (one per spacing^2) seen by at least one view" },
        "objects": scene.objects.len(),
    });
    write_json(&out.join("scene.json"), &info)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A folder with one photo: a pure red / pure green checkerboard (no blue at all).
    fn checker_dir() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        let img = image::RgbImage::from_fn(64, 48, |x, y| {
            if (x / 8 + y / 8) % 2 == 0 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([0, 255, 0])
            }
        });
        img.save(d.path().join("checker.png")).unwrap();
        std::fs::write(d.path().join("notes.txt"), "not an image").unwrap();
        d
    }

    fn options(photos: Option<Arc<PhotoBank>>, share: f64) -> SynthOptions {
        SynthOptions {
            views: 3,
            width: 96,
            height: 80,
            seed: 9,
            gt_spacing: 8.0,
            photos,
            photo_share: share,
            ..Default::default()
        }
    }

    #[test]
    fn photo_textures_colour_surfaces_and_leave_other_scenes_unchanged() {
        let dir = checker_dir();
        let bank = Arc::new(PhotoBank::load(&[dir.path().to_path_buf()], 512).unwrap());
        assert_eq!(bank.photos.len(), 1, "the .txt file is not a photo");
        let plain = SynthScene::build(&options(None, 0.5)).unwrap().render(0);
        // Share 0: the same scene, pixel for pixel, as without photos.
        let none = SynthScene::build(&options(Some(bank.clone()), 0.0))
            .unwrap()
            .render(0);
        assert_eq!(plain.rgb, none.rgb);
        // Share 1: every surface but the weak object shows the checker: red or green, never blue.
        let scene = SynthScene::build(&options(Some(bank), 1.0)).unwrap();
        let r = scene.render(0);
        assert_eq!(
            plain.depth.data, r.depth.data,
            "geometry does not depend on textures"
        );
        let (mut photo_px, mut blue_px) = (0, 0);
        let w = r.rgb.width() as usize;
        for (k, px) in r.rgb.pixels().enumerate() {
            let obj = r.surface[k].saturating_sub(1) / 8;
            // Interior pixels only: supersampled edges mix in the neighbouring surface or the background.
            let interior = [k.wrapping_sub(1), k + 1, k.wrapping_sub(w), k + w]
                .iter()
                .all(|&j| r.surface.get(j) == Some(&r.surface[k]));
            if r.surface[k] == 0 || obj == 1 || !interior {
                continue;
            }
            photo_px += 1;
            if px.0[2] > 2 {
                blue_px += 1;
            }
        }
        assert!(photo_px > 1000, "{photo_px} photo-textured pixels");
        assert_eq!(blue_px, 0, "photo-textured pixels with blue");
        let reds = r
            .rgb
            .pixels()
            .filter(|p| p.0[0] > 100 && p.0[1] < 30)
            .count();
        let greens = r
            .rgb
            .pixels()
            .filter(|p| p.0[1] > 100 && p.0[0] < 30)
            .count();
        assert!(
            reds > 200 && greens > 200,
            "{reds} red, {greens} green pixels"
        );
    }

    #[test]
    fn texture_folders_without_images_are_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("a.txt"), "x").unwrap();
        let e = PhotoBank::load(&[d.path().to_path_buf()], 512)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&d.path().display().to_string()) && e.contains("no .png"),
            "{e}"
        );
        std::fs::write(d.path().join("broken.png"), "not a png").unwrap();
        let e = PhotoBank::load(&[d.path().to_path_buf()], 512)
            .unwrap_err()
            .to_string();
        assert!(e.contains("broken.png"), "{e}");
        let e = PhotoBank::load(&[d.path().join("missing")], 512)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing"), "{e}");
    }

    #[test]
    fn the_dark_ring_has_a_noisy_black_backdrop_and_no_table() {
        let o = SynthOptions {
            preset: Preset::DarkRing,
            views: 4,
            width: 96,
            height: 80,
            seed: 4,
            gt_spacing: 8.0,
            ..Default::default()
        };
        let scene = SynthScene::build(&o).unwrap();
        assert!(scene.objects.iter().all(|obj| !obj.is_table));
        let r = scene.render(1);
        let backdrop: Vec<f64> = r
            .surface
            .iter()
            .zip(r.rgb.pixels())
            .filter(|(s, _)| **s == 0)
            .map(|(_, p)| p[0] as f64)
            // Not the supersampled edges of objects.
            .filter(|&v| v < 20.0)
            .collect();
        assert!(backdrop.len() > 1000, "{} backdrop pixels", backdrop.len());
        let n = backdrop.len() as f64;
        let mean = backdrop.iter().sum::<f64>() / n;
        let sd = (backdrop.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!(
            (mean - 4.1).abs() < 0.3 && (sd - DARK_NOISE).abs() < 0.15,
            "{mean} {sd}"
        );
        // Deterministic: the same pixels again, and other presets have no noise.
        assert_eq!(scene.render(1).rgb, r.rgb);
        let ring = SynthScene::build(&SynthOptions {
            preset: Preset::Ring,
            ..o.clone()
        })
        .unwrap();
        assert!(ring.objects[0].is_table);
    }

    #[test]
    fn sensor_noise_adds_the_asked_deviation_to_any_preset() {
        let o = SynthOptions {
            preset: Preset::Dtu,
            views: 3,
            width: 96,
            height: 80,
            seed: 6,
            gt_spacing: 8.0,
            ..Default::default()
        };
        let clean = SynthScene::build(&o).unwrap().render(0);
        let noisy = SynthScene::build(&SynthOptions {
            sensor_noise: 3.0,
            ..o.clone()
        })
        .unwrap()
        .render(0);
        assert_eq!(clean.depth.data, noisy.depth.data);
        // Pixels away from the 8-bit clip, where the noise is not cut off: the change in each channel.
        let changes: Vec<[f64; 3]> = clean
            .rgb
            .pixels()
            .zip(noisy.rgb.pixels())
            .filter(|(c, _)| c.0.iter().all(|&v| (12..=243).contains(&v)))
            .map(|(c, n)| std::array::from_fn(|k| n[k] as f64 - c[k] as f64))
            .collect();
        let diff: Vec<f64> = changes.iter().map(|d| d[1]).collect();
        assert!(diff.len() > 3000, "{} pixels", diff.len());
        let n = diff.len() as f64;
        let mean = diff.iter().sum::<f64>() / n;
        let sd = (diff.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        // Rounding to 8 bits adds about 1/12 of a grey level squared.
        assert!(mean.abs() < 0.15 && (sd - 3.0).abs() < 0.2, "{mean} {sd}");
        // The same noise in the three channels (one sample per pixel), to the rounding.
        let same = changes
            .iter()
            .filter(|d| (d[0] - d[1]).abs() <= 1.0 && (d[1] - d[2]).abs() <= 1.0)
            .count();
        assert_eq!(same, diff.len());
    }
}
