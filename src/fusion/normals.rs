//! Normals from a depth map's local surface: the cross product of the back-projected horizontal and vertical
//! neighbour differences (central where both neighbours have depth), oriented towards the camera.

use crate::camera::Camera;
use crate::io::FloatImage;
use nalgebra::Vector3;

/// Unit normal at pixel (x, y), or None where the neighbourhood has no depth.
pub fn normal_at(depth: &FloatImage, cam: &Camera, x: usize, y: usize) -> Option<Vector3<f64>> {
    let point = |x: usize, y: usize| -> Option<Vector3<f64>> {
        let d = depth.get(x, y) as f64;
        (d > 0.0).then(|| cam.back_project(x as f64, y as f64, d))
    };
    let c = point(x, y)?;
    let (w, h) = (depth.width, depth.height);
    let left = (x > 0).then(|| point(x - 1, y)).flatten();
    let right = (x + 1 < w).then(|| point(x + 1, y)).flatten();
    let up = (y > 0).then(|| point(x, y - 1)).flatten();
    let down = (y + 1 < h).then(|| point(x, y + 1)).flatten();
    normal_from(c, [left, right, up, down], &cam.center())
}

/// The normal at point `c` from its back-projected neighbours (left, right, up, down; None where they have no
/// depth or are outside the map), oriented towards the camera centre: what `normal_at` computes, for callers that
/// back-project each pixel once.
#[inline]
pub fn normal_from(
    c: Vector3<f64>,
    [left, right, up, down]: [Option<Vector3<f64>>; 4],
    camera_center: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    let along = |a: Option<Vector3<f64>>, b: Option<Vector3<f64>>| -> Option<Vector3<f64>> {
        match (a, b) {
            (Some(a), Some(b)) => Some(b - a),
            (None, Some(b)) => Some(b - c),
            (Some(a), None) => Some(c - a),
            (None, None) => None,
        }
    };
    let du = along(left, right)?;
    let dv = along(up, down)?;
    let n = du.cross(&dv);
    let len = n.norm();
    if !(len > 0.0) {
        return None;
    }
    let n = n / len;
    // Towards the camera.
    Some(if n.dot(&(camera_center - c)) < 0.0 {
        -n
    } else {
        n
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normal_faces_the_camera() {
        let cam = Camera::look_at(
            Vector3::new(0.0, 0.0, -5.0),
            Vector3::zeros(),
            Vector3::y(),
            100.0,
            32,
            24,
        );
        // The plane z = 0 seen head-on: depth 5 everywhere.
        let depth = FloatImage::from_vec(32, 24, vec![5.0; 32 * 24]);
        let n = normal_at(&depth, &cam, 10, 10).unwrap();
        assert!((n - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-6, "{n}");
    }
}
