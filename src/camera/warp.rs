//! Projection between two views: a reference pixel at a depth to its pixel in a source view. The network's
//! cost volumes, the census costs, the Gauss-Newton refinement and fusion's consistency check all use it.

use super::Camera;

/// Maps a reference pixel (u, v) at depth z to source pixel coordinates: `x = m [u v 1]^T z + b`,
/// `(u', v') = (x0 / x2, x1 / x2)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewWarp {
    pub m: [f64; 9],
    pub b: [f64; 3],
}

impl ViewWarp {
    /// The warp from `reference` pixels to `source` pixels (both cameras at the feature resolution).
    pub fn new(reference: &Camera, source: &Camera) -> Self {
        let rel_r = source.r * reference.r.transpose();
        let m = source.k
            * rel_r
            * reference
                .k
                .try_inverse()
                .expect("intrinsics are invertible");
        let b = source.k * (source.t - rel_r * reference.t);
        ViewWarp {
            m: m.transpose().as_slice().try_into().expect("3x3"),
            b: [b.x, b.y, b.z],
        }
    }

    /// `a = m [u v 1]^T`, the per-pixel direction part of the warp.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> [f64; 3] {
        let m = &self.m;
        [
            m[0] * u + m[1] * v + m[2],
            m[3] * u + m[4] * v + m[5],
            m[6] * u + m[7] * v + m[8],
        ]
    }

    /// Source pixel of reference pixel (u, v) at depth z, or None behind the source camera.
    #[inline]
    pub fn project(&self, a: &[f64; 3], z: f64) -> Option<(f64, f64)> {
        let x2 = a[2] * z + self.b[2];
        if x2 <= 1e-9 {
            return None;
        }
        Some(((a[0] * z + self.b[0]) / x2, (a[1] * z + self.b[1]) / x2))
    }

    /// Source pixel and its derivative with respect to z.
    #[inline]
    pub fn project_with_derivative(
        &self,
        a: &[f64; 3],
        z: f64,
    ) -> Option<((f64, f64), (f64, f64))> {
        let x = [
            a[0] * z + self.b[0],
            a[1] * z + self.b[1],
            a[2] * z + self.b[2],
        ];
        if x[2] <= 1e-9 {
            return None;
        }
        let inv = 1.0 / x[2];
        let du = (a[0] * x[2] - x[0] * a[2]) * inv * inv;
        let dv = (a[1] * x[2] - x[1] * a[2]) * inv * inv;
        Some(((x[0] * inv, x[1] * inv), (du, dv)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};

    #[test]
    fn fronto_parallel_plane_follows_the_closed_form_homography() {
        // Same K and R, source centre moved by b along x: a plane at depth z shifts by f b / z pixels.
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let r0 = Camera::new(k, Matrix3::identity(), Vector3::zeros(), 640, 480);
        let b = 0.2;
        let r1 = Camera::new(k, Matrix3::identity(), Vector3::new(-b, 0.0, 0.0), 640, 480);
        let wp = ViewWarp::new(&r0, &r1);
        for (u, v, z) in [(10.0, 20.0, 2.0), (400.0, 300.0, 5.0), (320.0, 240.0, 1.0)] {
            // H = K (R - t n^T / z) K^-1 with n = (0, 0, 1): a pure shift by -f b / z in u.
            let (u1, v1) = wp.project(&wp.ray(u, v), z).unwrap();
            assert!(
                (u1 - (u - 500.0 * b / z)).abs() < 1e-9 && (v1 - v).abs() < 1e-9,
                "{u1} {v1}"
            );
        }
    }
}
