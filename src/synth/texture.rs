//! Solid (3D) procedural textures, so a surface point has the same albedo from every view.

use nalgebra::Vector3;
use noise::{Fbm, MultiFractal, NoiseFn, Perlin};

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

    pub fn albedo(&self, p: &Vector3<f64>) -> [f64; 3] {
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
