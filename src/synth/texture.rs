//! Surface textures that depend only on the surface point (and its normal), so a point has the same albedo from
//! every view: solid procedural noise, and crops of real photographs projected triplanarly (`--texture-dir`), which
//! give training scenes the statistics of real images.

use crate::error::{Error, Result};
use nalgebra::Vector3;
use noise::{Fbm, MultiFractal, NoiseFn, Perlin};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One photograph as linear-in-file RGB in 0..1 (the renderer's albedo scale), row-major.
pub struct Photo {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<[f32; 3]>,
}

impl Photo {
    /// Bilinear sample at pixel coordinates, mirrored outside the image (no seams when the plane is larger).
    fn sample(&self, u: f64, v: f64) -> [f64; 3] {
        let mirror = |t: f64, n: usize| {
            let period = 2.0 * n as f64;
            let m = t.rem_euclid(period);
            if m < n as f64 {
                m
            } else {
                period - m
            }
        };
        let (w, h) = (self.width, self.height);
        let (x, y) = (
            (mirror(u, w) - 0.5).clamp(0.0, (w - 1) as f64),
            (mirror(v, h) - 0.5).clamp(0.0, (h - 1) as f64),
        );
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |xx: usize, yy: usize| self.rgb[yy * w + xx];
        let (a, b, c, d) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
        [0, 1, 2].map(|k| {
            let top = a[k] as f64 * (1.0 - fx) + b[k] as f64 * fx;
            let bottom = c[k] as f64 * (1.0 - fx) + d[k] as f64 * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }
}

/// The photographs found in the `--texture-dir` folders, downscaled to at most `max_dim` pixels.
pub struct PhotoBank {
    pub photos: Vec<Arc<Photo>>,
    /// Where they came from, for the log and the model metadata.
    pub dirs: Vec<PathBuf>,
}

impl std::fmt::Debug for PhotoBank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "PhotoBank({} photos from {:?})",
            self.photos.len(),
            self.dirs
        )
    }
}

/// Photos are downscaled to at most this many pixels on their long side when loaded.
pub const PHOTO_MAX_DIM: u32 = 512;

impl PhotoBank {
    /// The bank for `--texture-dir` folders, shared between scenes; `None` when no folder is given.
    pub fn load_dirs(dirs: &[PathBuf]) -> Result<Option<Arc<PhotoBank>>> {
        if dirs.is_empty() {
            return Ok(None);
        }
        Ok(Some(Arc::new(PhotoBank::load(dirs, PHOTO_MAX_DIM)?)))
    }

    /// Every .png / .jpg / .jpeg directly in each folder (sorted by name, so scenes are reproducible).
    pub fn load(dirs: &[PathBuf], max_dim: u32) -> Result<PhotoBank> {
        let mut photos = Vec::new();
        for dir in dirs {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| Error::io(dir, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_image(p))
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(Error::format(
                    dir,
                    "texture folder holds no .png or .jpg images",
                ));
            }
            for f in files {
                let img = image::open(&f)
                    .map_err(|e| Error::format(&f, format!("not a readable image: {e}")))?;
                let img = if img.width().max(img.height()) > max_dim {
                    img.resize(max_dim, max_dim, image::imageops::FilterType::Triangle)
                } else {
                    img
                };
                let rgb = img.to_rgb8();
                if rgb.width() < 8 || rgb.height() < 8 {
                    return Err(Error::format(
                        &f,
                        "image is too small to texture with (8x8 at least)",
                    ));
                }
                photos.push(Arc::new(Photo {
                    width: rgb.width() as usize,
                    height: rgb.height() as usize,
                    rgb: rgb
                        .pixels()
                        .map(|p| p.0.map(|c| c as f32 / 255.0))
                        .collect(),
                }));
            }
        }
        Ok(PhotoBank {
            photos,
            dirs: dirs.to_vec(),
        })
    }
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

/// Albedo as a function of world position.
pub enum Texture {
    /// Multi-octave noise between two colours.
    Noise {
        fbm: Fbm<Perlin>,
        a: [f64; 3],
        b: [f64; 3],
    },
    /// Cells of random colour (a noise-warped lattice, each cell hashed to a palette entry), lightly noised.
    Patches {
        seed: u32,
        scale: f64,
        warp: Fbm<Perlin>,
        fbm: Fbm<Perlin>,
        palette: Vec<[f64; 3]>,
    },
    /// Stripes along a direction, with noise on the edges.
    Stripes {
        dir: Vector3<f64>,
        period: f64,
        fbm: Fbm<Perlin>,
        a: [f64; 3],
        b: [f64; 3],
    },
    /// Almost uniform colour: the weakly textured areas MVS struggles with.
    Weak { fbm: Fbm<Perlin>, a: [f64; 3] },
    /// A photograph projected along the three axes and blended by the normal (triplanar mapping): `scale` scene
    /// units per photo pixel, the projection rotated by `angle` and shifted by `offset` (pixels).
    Photo {
        photo: Arc<Photo>,
        scale: f64,
        angle: f64,
        offset: [f64; 2],
    },
}

fn fbm(seed: u32, frequency: f64, octaves: usize) -> Fbm<Perlin> {
    Fbm::<Perlin>::new(seed)
        .set_frequency(frequency)
        .set_octaves(octaves)
        .set_persistence(0.55)
}

fn mix(a: &[f64; 3], b: &[f64; 3], t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

impl Texture {
    /// `scale` is the scene's feature size: noise frequencies are relative to it.
    pub fn noise(seed: u32, scale: f64, a: [f64; 3], b: [f64; 3]) -> Self {
        Texture::Noise {
            fbm: fbm(seed, 1.0 / scale, 5),
            a,
            b,
        }
    }
    pub fn patches(seed: u32, scale: f64, palette: Vec<[f64; 3]>) -> Self {
        Texture::Patches {
            seed,
            scale,
            warp: fbm(seed.wrapping_add(3), 1.0 / scale, 2),
            fbm: fbm(seed.wrapping_add(7), 4.0 / scale, 3),
            palette,
        }
    }
    pub fn stripes(seed: u32, scale: f64, dir: Vector3<f64>, a: [f64; 3], b: [f64; 3]) -> Self {
        Texture::Stripes {
            dir: dir.normalize(),
            period: scale,
            fbm: fbm(seed, 2.0 / scale, 4),
            a,
            b,
        }
    }
    pub fn weak(seed: u32, scale: f64, a: [f64; 3]) -> Self {
        Texture::Weak {
            fbm: fbm(seed, 0.5 / scale, 2),
            a,
        }
    }

    pub fn photo(photo: Arc<Photo>, scale: f64, angle: f64, offset: [f64; 2]) -> Self {
        Texture::Photo {
            photo,
            scale,
            angle,
            offset,
        }
    }

    /// Albedo at surface point `p` with normal `n` (only the photo texture looks at the normal).
    pub fn albedo(&self, p: &Vector3<f64>, n: &Vector3<f64>) -> [f64; 3] {
        let q = [p.x, p.y, p.z];
        match self {
            Texture::Noise { fbm, a, b } => mix(a, b, 0.5 + 0.9 * fbm.get(q)),
            Texture::Patches {
                seed,
                scale,
                warp,
                fbm,
                palette,
            } => {
                let w = 0.6 * scale * warp.get(q);
                let cell = [(p.x + w) / scale, (p.y - w) / scale, (p.z + w) / scale]
                    .map(|v| v.floor() as i64);
                let c = palette[(cell_hash(*seed, cell) % palette.len() as u64) as usize];
                let k = 1.0 + 0.25 * fbm.get(q);
                [c[0] * k, c[1] * k, c[2] * k]
            }
            Texture::Stripes {
                dir,
                period,
                fbm,
                a,
                b,
            } => {
                let s = (p.dot(dir) / period * std::f64::consts::TAU + 2.0 * fbm.get(q)).sin();
                mix(a, b, 0.5 + 1.5 * s)
            }
            Texture::Weak { fbm, a } => {
                let k = 1.0 + 0.03 * fbm.get(q);
                [a[0] * k, a[1] * k, a[2] * k]
            }
            Texture::Photo {
                photo,
                scale,
                angle,
                offset,
            } => {
                // Weights |n_axis|^4: each face takes (almost only) the projection along its own axis.
                let w = [n.x, n.y, n.z].map(|c| c.abs().powi(4));
                let total: f64 = w.iter().sum::<f64>().max(1e-12);
                let (s, c) = angle.sin_cos();
                let mut out = [0.0; 3];
                for (axis, (a, b)) in [(1, 2), (0, 2), (0, 1)].into_iter().enumerate() {
                    if w[axis] / total < 1e-4 {
                        continue;
                    }
                    let (x, y) = (q[a], q[b]);
                    let u = (c * x - s * y) / scale + offset[0] + 97.0 * axis as f64;
                    let v = (s * x + c * y) / scale + offset[1] + 61.0 * axis as f64;
                    let rgb = photo.sample(u, v);
                    for k in 0..3 {
                        out[k] += rgb[k] * w[axis] / total;
                    }
                }
                out
            }
        }
    }
}

/// A well-mixed hash of a lattice cell (splitmix64 steps).
fn cell_hash(seed: u32, cell: [i64; 3]) -> u64 {
    let mut h = seed as u64 ^ 0x243f_6a88_85a3_08d3;
    for c in cell {
        h = h.wrapping_add(c as u64).wrapping_add(0x9e37_79b9_7f4a_7c15);
        h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^= h >> 31;
    }
    h
}
