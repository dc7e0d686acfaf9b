//! Pinhole camera (OpenCV / MVSNet convention): `x_cam = R * X_world + t`, pixel = `K * x_cam / z`,
//! integer pixel coordinates are pixel centres.

mod warp;

pub use warp::ViewWarp;

use nalgebra::{Matrix3, Matrix4, Point3, Vector2, Vector3};

/// A calibrated, undistorted pinhole camera with its image size.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Intrinsics (fx, skew, cx / 0, fy, cy / 0 0 1).
    pub k: Matrix3<f64>,
    /// World-to-camera rotation.
    pub r: Matrix3<f64>,
    /// World-to-camera translation.
    pub t: Vector3<f64>,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    pub fn new(k: Matrix3<f64>, r: Matrix3<f64>, t: Vector3<f64>, width: u32, height: u32) -> Self {
        Camera {
            k,
            r,
            t,
            width,
            height,
        }
    }

    /// Builds a camera at `eye` looking at `target`, with image `y` pointing along the world direction closest to
    /// `-up` (image rows go down), and a focal length of `f` pixels with the principal point at the image centre.
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        up: Vector3<f64>,
        f: f64,
        width: u32,
        height: u32,
    ) -> Self {
        let z = (target - eye).normalize();
        let mut x = z.cross(&up);
        if x.norm() < 1e-9 {
            x = z.cross(&Vector3::new(1.0, 0.0, 0.0));
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let t = -r * eye;
        let k = Matrix3::new(
            f,
            0.0,
            (width as f64 - 1.0) / 2.0,
            0.0,
            f,
            (height as f64 - 1.0) / 2.0,
            0.0,
            0.0,
            1.0,
        );
        Camera::new(k, r, t, width, height)
    }

    /// Camera centre in world coordinates.
    pub fn center(&self) -> Vector3<f64> {
        -self.r.transpose() * self.t
    }

    /// Unit optical axis (camera +z) in world coordinates.
    pub fn axis(&self) -> Vector3<f64> {
        self.r.row(2).transpose()
    }

    /// 4x4 world-to-camera matrix.
    pub fn extrinsic(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        m
    }

    /// World point to camera coordinates.
    pub fn to_camera(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// World point to (u, v, depth); depth is the camera-space z. Points at or behind the camera give `None`.
    pub fn project(&self, x: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.to_camera(x);
        if c.z <= 0.0 {
            return None;
        }
        let p = self.k * c;
        Some((p.x / p.z, p.y / p.z, c.z))
    }

    /// Pixel (u, v) at camera-space depth `d` to a world point.
    pub fn back_project(&self, u: f64, v: f64, d: f64) -> Vector3<f64> {
        let c = self.ray_camera(u, v) * d;
        self.r.transpose() * (c - self.t)
    }

    /// Direction in camera space through pixel (u, v), scaled so that its z is 1.
    pub fn ray_camera(&self, u: f64, v: f64) -> Vector3<f64> {
        let fx = self.k[(0, 0)];
        let fy = self.k[(1, 1)];
        let s = self.k[(0, 1)];
        let cx = self.k[(0, 2)];
        let cy = self.k[(1, 2)];
        let y = (v - cy) / fy;
        let x = (u - cx - s * y) / fx;
        Vector3::new(x, y, 1.0)
    }

    /// Unit ray direction in world space through pixel (u, v).
    pub fn ray_world(&self, u: f64, v: f64) -> Vector3<f64> {
        (self.r.transpose() * self.ray_camera(u, v)).normalize()
    }

    /// Whether (u, v) lies inside the image (pixel centres 0..W-1, with half a pixel of border).
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && v >= -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5
    }

    /// The camera for the image resized to `new_width` x `new_height`. Pixel centres map as
    /// `u' = (u + 0.5) * s - 0.5`, so the principal point moves accordingly.
    pub fn scaled(&self, new_width: u32, new_height: u32) -> Camera {
        let sx = new_width as f64 / self.width as f64;
        let sy = new_height as f64 / self.height as f64;
        let mut k = self.k;
        k[(0, 0)] *= sx;
        k[(0, 1)] *= sx;
        k[(0, 2)] = (k[(0, 2)] + 0.5) * sx - 0.5;
        k[(1, 1)] *= sy;
        k[(1, 2)] = (k[(1, 2)] + 0.5) * sy - 0.5;
        Camera {
            k,
            width: new_width,
            height: new_height,
            ..self.clone()
        }
    }

    /// The camera for the window of `width` x `height` pixels whose top-left pixel is (x0, y0) here.
    /// Negative offsets describe padding.
    pub fn cropped(&self, x0: i64, y0: i64, width: u32, height: u32) -> Camera {
        let mut k = self.k;
        k[(0, 2)] -= x0 as f64;
        k[(1, 2)] -= y0 as f64;
        Camera {
            k,
            width,
            height,
            ..self.clone()
        }
    }

    /// Projection matrix P = K [R | t] (3x4) as a 4x4 with last row (0 0 0 1).
    pub fn projection4(&self) -> Matrix4<f64> {
        let mut k4 = Matrix4::identity();
        k4.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.k);
        k4 * self.extrinsic()
    }

    /// Pixel of a world point as a vector, if in front.
    pub fn project_point(&self, p: &Point3<f64>) -> Option<Vector2<f64>> {
        self.project(&p.coords).map(|(u, v, _)| Vector2::new(u, v))
    }
}

/// Checks that `r` is a proper rotation (orthonormal, det +1) within `tol`.
pub fn is_rotation(r: &Matrix3<f64>, tol: f64) -> bool {
    let should_be_identity = r.transpose() * r;
    (should_be_identity - Matrix3::identity()).abs().max() < tol
        && (r.determinant() - 1.0).abs() < tol
}

/// Rotation matrix from a unit quaternion given as (w, x, y, z) (COLMAP's order).
pub fn quat_to_rotation(w: f64, x: f64, y: f64, z: f64) -> Matrix3<f64> {
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    q.to_rotation_matrix().into_inner()
}

/// Unit quaternion (w, x, y, z) from a rotation matrix.
pub fn rotation_to_quat(r: &Matrix3<f64>) -> [f64; 4] {
    let rot = nalgebra::Rotation3::from_matrix_unchecked(*r);
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
    [q.w, q.i, q.j, q.k]
}

/// Angle in degrees between the rays from `a` and `b` to `x`.
pub fn triangulation_angle_deg(a: &Vector3<f64>, b: &Vector3<f64>, x: &Vector3<f64>) -> f64 {
    let da = a - x;
    let db = b - x;
    let c = da.dot(&db) / (da.norm() * db.norm()).max(1e-300);
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::look_at(
            Vector3::new(1.0, 2.0, -5.0),
            Vector3::zeros(),
            Vector3::new(0.0, -1.0, 0.0),
            500.0,
            640,
            480,
        )
    }

    #[test]
    fn project_back_project_round_trip() {
        let c = cam();
        let x = Vector3::new(0.3, -0.2, 0.5);
        let (u, v, d) = c.project(&x).unwrap();
        let y = c.back_project(u, v, d);
        assert!((x - y).norm() < 1e-12);
        assert!(is_rotation(&c.r, 1e-12));
    }

    #[test]
    fn look_at_puts_target_at_principal_point() {
        let c = cam();
        let (u, v, _) = c.project(&Vector3::zeros()).unwrap();
        assert!((u - 319.5).abs() < 1e-9 && (v - 239.5).abs() < 1e-9);
    }

    #[test]
    fn scaling_keeps_pixel_centre_convention() {
        let c = cam();
        let half = c.scaled(320, 240);
        let x = Vector3::new(0.1, 0.4, -0.3);
        let (u, v, _) = c.project(&x).unwrap();
        let (u2, v2, _) = half.project(&x).unwrap();
        assert!(((u + 0.5) * 0.5 - 0.5 - u2).abs() < 1e-9);
        assert!(((v + 0.5) * 0.5 - 0.5 - v2).abs() < 1e-9);
    }

    #[test]
    fn cropping_shifts_pixels() {
        let c = cam();
        let crop = c.cropped(10, -4, 100, 100);
        let x = Vector3::new(0.1, 0.4, -0.3);
        let (u, v, _) = c.project(&x).unwrap();
        let (u2, v2, _) = crop.project(&x).unwrap();
        assert!((u - 10.0 - u2).abs() < 1e-9 && (v + 4.0 - v2).abs() < 1e-9);
    }

    #[test]
    fn quaternion_round_trip() {
        let c = cam();
        let q = rotation_to_quat(&c.r);
        let r = quat_to_rotation(q[0], q[1], q[2], q[3]);
        assert!((r - c.r).abs().max() < 1e-12);
    }
}
