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
        objects.push(Object {
            shape: Shape::Box {
                center: V3::new(0.0, 0.0, -10.0),
                half: V3::new(220.0, 220.0, 10.0),
                yaw: 0.0,
            },
            texture: Texture::noise(s, 12.0, random_colour(&mut rng), random_colour(&mut rng)),
            is_table: true,
        });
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
            return BACKGROUND;
        };
        let p = o + d * hit.t;
        let mut n = hit.normal;
        if n.dot(d) > 0.0 {
            n = -n;
        }
        let (l, intensity) = self.lights[view];
        let a = self.objects[i].texture.albedo(&p);
        let k = intensity * (0.35 + 0.65 * n.dot(&l).max(0.0));
        [a[0] * k, a[1] * k, a[2] * k]
    }

    /// Renders view `i`: colour with 2x2 supersampling, exact depth and surface ids at pixel centres.
    pub fn render(&self, i: usize) -> Rendered {
        let cam = &self.cameras[i];
        let (w, h) = (cam.width as usize, cam.height as usize);
        let centre = cam.center();
        let axis = cam.axis();
        type Row = (Vec<[u8; 3]>, Vec<f32>, Vec<u32>);
        let rows: Vec<Row> = (0..h)
            .into_par_iter()
            .map(|y| {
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
                    rgb.push(c.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8));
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
                            .albedo(&s.p)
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
        Preset::Ring => (0..o.views)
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
