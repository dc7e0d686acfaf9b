//! Analytic shapes for the synthetic scenes: ray intersection (for rendering exact depth) and
//! area-uniform surface sampling (for `gt_points.ply`).

use nalgebra::Vector3;
use rand::Rng;

type V3 = Vector3<f64>;

/// A solid primitive. Boxes rotate about the world z axis; cylinders stand upright along z.
#[derive(Clone, Debug)]
pub enum Shape {
    Sphere { center: V3, radius: f64 },
    Box { center: V3, half: V3, yaw: f64 },
    Cylinder { base: V3, radius: f64, height: f64 },
}

/// A ray hit: distance along the unit ray, outward normal, and which face (for "same surface" tests).
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub normal: V3,
    pub face: u8,
}

/// A surface sample with its outward normal.
#[derive(Clone, Copy, Debug)]
pub struct SurfacePoint {
    pub p: V3,
    pub n: V3,
}

fn rot_z(v: &V3, a: f64) -> V3 {
    let (s, c) = a.sin_cos();
    V3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
}

impl Shape {
    /// The nearest intersection with `t > t_min` of the ray `o + t d` (`d` unit length).
    pub fn intersect(&self, o: &V3, d: &V3, t_min: f64) -> Option<Hit> {
        match *self {
            Shape::Sphere { center, radius } => {
                let oc = o - center;
                let b = oc.dot(d);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                // Numerically stable pair of roots.
                let q = -b - sq.copysign(b);
                let (mut t0, mut t1) = (q, if q != 0.0 { c / q } else { -b });
                if t0 > t1 {
                    std::mem::swap(&mut t0, &mut t1);
                }
                let t = if t0 > t_min {
                    t0
                } else if t1 > t_min {
                    t1
                } else {
                    return None;
                };
                Some(Hit {
                    t,
                    normal: (o + d * t - center) / radius,
                    face: 0,
                })
            }
            Shape::Box { center, half, yaw } => {
                let lo = rot_z(&(o - center), -yaw);
                let ld = rot_z(d, -yaw);
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut near_axis = 0usize;
                let mut far_axis = 0usize;
                for a in 0..3 {
                    if ld[a].abs() < 1e-15 {
                        if lo[a].abs() > half[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let mut t0 = (-half[a] - lo[a]) * inv;
                    let mut t1 = (half[a] - lo[a]) * inv;
                    if t0 > t1 {
                        std::mem::swap(&mut t0, &mut t1);
                    }
                    if t0 > t_near {
                        t_near = t0;
                        near_axis = a;
                    }
                    if t1 < t_far {
                        t_far = t1;
                        far_axis = a;
                    }
                }
                if t_near > t_far {
                    return None;
                }
                let (t, axis) = if t_near > t_min {
                    (t_near, near_axis)
                } else if t_far > t_min {
                    (t_far, far_axis)
                } else {
                    return None;
                };
                let lp = lo + ld * t;
                let sign = lp[axis].signum();
                let mut n = V3::zeros();
                n[axis] = sign;
                Some(Hit {
                    t,
                    normal: rot_z(&n, yaw),
                    face: (axis * 2 + (sign > 0.0) as usize) as u8,
                })
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let lo = o - base;
                let mut best: Option<Hit> = None;
                let mut consider = |h: Hit| {
                    if h.t > t_min && best.is_none_or(|b| h.t < b.t) {
                        best = Some(h);
                    }
                };
                // Side: x^2 + y^2 = r^2, 0 <= z <= h.
                let a = d.x * d.x + d.y * d.y;
                if a > 1e-18 {
                    let b = lo.x * d.x + lo.y * d.y;
                    let c = lo.x * lo.x + lo.y * lo.y - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        for t in [(-b - sq) / a, (-b + sq) / a] {
                            let z = lo.z + t * d.z;
                            if (0.0..=height).contains(&z) {
                                let p = lo + d * t;
                                consider(Hit {
                                    t,
                                    normal: V3::new(p.x, p.y, 0.0) / radius,
                                    face: 0,
                                });
                            }
                        }
                    }
                }
                // Caps.
                if d.z.abs() > 1e-15 {
                    for (zc, nz, face) in [(0.0, -1.0, 1u8), (height, 1.0, 2u8)] {
                        let t = (zc - lo.z) / d.z;
                        let p = lo + d * t;
                        if p.x * p.x + p.y * p.y <= radius * radius {
                            consider(Hit {
                                t,
                                normal: V3::new(0.0, 0.0, nz),
                                face,
                            });
                        }
                    }
                }
                best
            }
        }
    }

    /// Surface samples at roughly one per `spacing`^2 of area, jittered within their cells.
    pub fn sample_surface(&self, spacing: f64, rng: &mut impl Rng) -> Vec<SurfacePoint> {
        let mut out = Vec::new();
        match *self {
            Shape::Sphere { center, radius } => {
                // Fibonacci lattice: area-uniform and deterministic.
                let n = ((4.0 * std::f64::consts::PI * radius * radius) / (spacing * spacing))
                    .ceil()
                    .max(8.0) as usize;
                let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
                for i in 0..n {
                    let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                    let r = (1.0 - z * z).sqrt();
                    let phi = golden * i as f64;
                    let nrm = V3::new(r * phi.cos(), r * phi.sin(), z);
                    out.push(SurfacePoint {
                        p: center + nrm * radius,
                        n: nrm,
                    });
                }
            }
            Shape::Box { center, half, yaw } => {
                for axis in 0..3 {
                    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                    for sign in [-1.0, 1.0] {
                        let nu = (2.0 * half[u] / spacing).ceil().max(1.0) as usize;
                        let nv = (2.0 * half[v] / spacing).ceil().max(1.0) as usize;
                        for i in 0..nu {
                            for j in 0..nv {
                                let mut lp = V3::zeros();
                                lp[axis] = sign * half[axis];
                                lp[u] = -half[u]
                                    + 2.0 * half[u] * (i as f64 + rng.random::<f64>()) / nu as f64;
                                lp[v] = -half[v]
                                    + 2.0 * half[v] * (j as f64 + rng.random::<f64>()) / nv as f64;
                                let mut n = V3::zeros();
                                n[axis] = sign;
                                out.push(SurfacePoint {
                                    p: center + rot_z(&lp, yaw),
                                    n: rot_z(&n, yaw),
                                });
                            }
                        }
                    }
                }
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let na = (2.0 * std::f64::consts::PI * radius / spacing)
                    .ceil()
                    .max(8.0) as usize;
                let nh = (height / spacing).ceil().max(1.0) as usize;
                for i in 0..na {
                    for j in 0..nh {
                        let a = 2.0 * std::f64::consts::PI * (i as f64 + rng.random::<f64>())
                            / na as f64;
                        let z = height * (j as f64 + rng.random::<f64>()) / nh as f64;
                        let n = V3::new(a.cos(), a.sin(), 0.0);
                        out.push(SurfacePoint {
                            p: base + n * radius + V3::new(0.0, 0.0, z),
                            n,
                        });
                    }
                }
                let ng = (2.0 * radius / spacing).ceil().max(1.0) as usize;
                for (zc, nz) in [(0.0, -1.0), (height, 1.0)] {
                    for i in 0..ng {
                        for j in 0..ng {
                            let x = -radius
                                + 2.0 * radius * (i as f64 + rng.random::<f64>()) / ng as f64;
                            let y = -radius
                                + 2.0 * radius * (j as f64 + rng.random::<f64>()) / ng as f64;
                            if x * x + y * y <= radius * radius {
                                out.push(SurfacePoint {
                                    p: base + V3::new(x, y, zc),
                                    n: V3::new(0.0, 0.0, nz),
                                });
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// Distance from `p` to the surface (exact for spheres and boxes, exact for cylinders too).
    pub fn surface_distance(&self, p: &V3) -> f64 {
        match *self {
            Shape::Sphere { center, radius } => ((p - center).norm() - radius).abs(),
            Shape::Box { center, half, yaw } => {
                let lp = rot_z(&(p - center), -yaw);
                let q = lp.abs() - half;
                let outside = V3::new(q.x.max(0.0), q.y.max(0.0), q.z.max(0.0)).norm();
                let inside = q.x.max(q.y).max(q.z).min(0.0);
                (outside + inside).abs()
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let lp = p - base;
                let dr = (lp.x * lp.x + lp.y * lp.y).sqrt() - radius;
                let dz = (lp.z - height / 2.0).abs() - height / 2.0;
                let outside = (dr.max(0.0).powi(2) + dz.max(0.0).powi(2)).sqrt();
                let inside = dr.max(dz).min(0.0);
                (outside + inside).abs()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn shapes() -> Vec<Shape> {
        vec![
            Shape::Sphere {
                center: V3::new(1.0, 2.0, 3.0),
                radius: 2.0,
            },
            Shape::Box {
                center: V3::new(0.5, -1.0, 2.0),
                half: V3::new(1.0, 2.0, 0.5),
                yaw: 0.4,
            },
            Shape::Cylinder {
                base: V3::new(-1.0, 0.0, 0.0),
                radius: 1.5,
                height: 3.0,
            },
        ]
    }

    #[test]
    fn hits_lie_on_surfaces_and_samples_too() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for s in shapes() {
            for sp in s.sample_surface(0.3, &mut rng) {
                assert!(s.surface_distance(&sp.p) < 1e-9);
                // A ray from outside along -n hits the sample point itself.
                let o = sp.p + sp.n * 50.0;
                let h = s.intersect(&o, &(-sp.n), 1e-9).expect("hit");
                assert!((h.t - 50.0).abs() < 1e-7, "{s:?} {}", h.t);
                assert!((h.normal - sp.n).norm() < 1e-6);
            }
        }
    }
}
