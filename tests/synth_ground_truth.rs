//! The generated scenes' ground truth is exact: depth maps agree across views and gt_points.ply lies on the
//! surfaces the depth maps see.

mod common;

use msder::io::{read_pfm, read_ply};
use msder::nn::PointIndex;
use msder::scene::Scene;
use msder::synth::{Preset, SynthScene};

#[test]
fn depth_maps_agree_across_views() {
    let (_dir, root, opts) = common::generated_scene(Preset::Dtu, 6, 3);
    let scene = Scene::load(&root).unwrap();
    let synth = SynthScene::build(&opts).unwrap();
    let depths: Vec<_> = (0..scene.len())
        .map(|i| read_pfm(&root.join(format!("gt_depth/{i:08}.pfm"))).unwrap())
        .collect();
    let inv_depths: Vec<_> = depths
        .iter()
        .map(|d| {
            let mut inv = d.clone();
            inv.data
                .iter_mut()
                .filter(|v| **v > 0.0)
                .for_each(|v| *v = 1.0 / *v);
            inv
        })
        .collect();
    let surfaces: Vec<Vec<u32>> = (0..scene.len()).map(|i| synth.render(i).surface).collect();
    let (mut checked, mut curved, mut worst) = (0usize, 0usize, 0f64);
    for i in 0..scene.len() {
        let ci = &scene.views[i].camera;
        let w = ci.width as usize;
        for j in 0..scene.len() {
            if i == j {
                continue;
            }
            let cj = &scene.views[j].camera;
            let wj = cj.width as usize;
            for y in (0..ci.height as usize).step_by(3) {
                for x in (0..w).step_by(3) {
                    let d = depths[i].get(x, y) as f64;
                    if d <= 0.0 {
                        continue;
                    }
                    let p = ci.back_project(x as f64, y as f64, d);
                    let Some((u, v, z)) = cj.project(&p) else {
                        continue;
                    };
                    if !(u >= 0.0
                        && v >= 0.0
                        && u < cj.width as f64 - 1.0
                        && v < cj.height as f64 - 1.0)
                    {
                        continue;
                    }
                    // "Sees the same surface": all four neighbours of (u, v) in j show the surface of (x, y) in i.
                    let sid = surfaces[i][y * w + x];
                    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
                    let same = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)]
                        .iter()
                        .all(|&(a, b)| surfaces[j][b * wj + a] == sid);
                    if !same {
                        continue;
                    }
                    // Occluded in j (e.g. the far side of a sphere behind its near side): the exact ray from j's
                    // centre stops before the point.
                    let cj_centre = cj.center();
                    let to = p - cj_centre;
                    let dist = to.norm();
                    match synth.trace(&cj_centre, &(to / dist)) {
                        Some((h, _)) if h.t > dist * (1.0 - 1e-5) => {}
                        _ => continue,
                    }
                    // Inverse depth is affine in pixel coordinates on a plane, so interpolate that: exact on
                    // planes, and within 1e-4 on the curved surfaces wherever their curvature in the image is low.
                    // Where j's inverse depth bends within the 2x2 cell (a sphere seen near its limb), bilinear
                    // interpolation itself is off: those cells say nothing about the maps.
                    let g = |a: usize, b: usize| inv_depths[j].get(a, b) as f64;
                    let in_block = x0 >= 1 && y0 >= 1 && x0 + 2 < wj && y0 + 2 < cj.height as usize;
                    if !in_block
                        || !(x0 - 1..x0 + 3)
                            .all(|a| (y0 - 1..y0 + 3).all(|b| surfaces[j][b * wj + a] == sid))
                    {
                        continue;
                    }
                    let mut bend =
                        (g(x0, y0) - g(x0 + 1, y0) - g(x0, y0 + 1) + g(x0 + 1, y0 + 1)).abs();
                    for k in 0..2 {
                        bend = bend.max(
                            (g(x0 - 1 + k, y0) - 2.0 * g(x0 + k, y0) + g(x0 + 1 + k, y0)).abs(),
                        );
                        bend = bend.max(
                            (g(x0, y0 - 1 + k) - 2.0 * g(x0, y0 + k) + g(x0, y0 + 1 + k)).abs(),
                        );
                    }
                    let bend = bend / g(x0, y0);
                    if bend > 1e-4 {
                        curved += 1;
                        continue;
                    }
                    let dj = 1.0 / inv_depths[j].bilinear(u, v, true).unwrap();
                    let rel = (dj - z).abs() / z;
                    worst = worst.max(rel);
                    checked += 1;
                }
            }
        }
    }
    println!("checked {checked} reprojections ({curved} skipped in strongly curved cells), worst relative depth error {worst:.2e}");
    assert!(curved * 20 < checked, "too many curved cells: {curved}");
    assert!(checked > 20_000, "too few reprojections checked: {checked}");
    assert!(worst < 1e-3, "worst relative depth error {worst}");
}

#[test]
fn gt_points_lie_on_the_surfaces_the_depth_maps_see() {
    let (_dir, root, opts) = common::generated_scene(Preset::Dtu, 5, 4);
    let scene = Scene::load(&root).unwrap();
    let synth = SynthScene::build(&opts).unwrap();
    let gt = read_ply(&root.join("gt_points.ply")).unwrap();
    assert!(gt.normals.is_some() && gt.colors.is_some());
    assert!(gt.len() > 10_000, "{} points", gt.len());
    // Every GT point is on an analytic surface (to f32 storage precision).
    let worst = gt
        .positions
        .iter()
        .map(|p| synth.surface_distance(&nalgebra::Vector3::new(p[0], p[1], p[2])))
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-3,
        "worst distance of a GT point to the surfaces: {worst} mm"
    );
    // And the depth maps see those surfaces: back-projected depth pixels have a GT point within 2 spacings.
    let index = PointIndex::new(&gt.positions);
    let (mut near, mut total) = (0usize, 0usize);
    for (i, v) in scene.views.iter().enumerate() {
        let d = read_pfm(&root.join(format!("gt_depth/{i:08}.pfm"))).unwrap();
        for y in (0..d.height).step_by(4) {
            for x in (0..d.width).step_by(4) {
                let z = d.get(x, y) as f64;
                if z <= 0.0 {
                    continue;
                }
                let p = v.camera.back_project(x as f64, y as f64, z);
                total += 1;
                if index.nearest(&[p.x, p.y, p.z]).0 < 2.0 * opts.gt_spacing {
                    near += 1;
                }
            }
        }
    }
    let share = near as f64 / total as f64;
    println!("{near} of {total} depth samples have a GT point within 2 spacings ({share:.4})");
    assert!(share > 0.99, "share {share}");
}

#[test]
fn generation_is_deterministic() {
    let (_a, ra, _) = common::generated_scene(Preset::Ring, 3, 9);
    let (_b, rb, _) = common::generated_scene(Preset::Ring, 3, 9);
    for f in [
        "images/00000001.png",
        "gt_depth/00000002.pfm",
        "cams/00000000_cam.txt",
        "gt_points.ply",
    ] {
        assert_eq!(
            std::fs::read(ra.join(f)).unwrap(),
            std::fs::read(rb.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let (_c, rc, _) = common::generated_scene(Preset::Ring, 3, 10);
    assert_ne!(
        std::fs::read(ra.join("images/00000001.png")).unwrap(),
        std::fs::read(rc.join("images/00000001.png")).unwrap()
    );
}

#[test]
fn stereo_preset_is_a_rectified_pair() {
    let (_dir, root, _) = common::generated_scene(Preset::Stereo, 2, 1);
    let scene = Scene::load(&root).unwrap();
    assert_eq!(scene.len(), 2);
    let (a, b) = (&scene.views[0].camera, &scene.views[1].camera);
    assert!((a.r - b.r).abs().max() < 1e-12 && a.k == b.k);
    // The baseline is along the camera x axis: a point projects to the same row in both images.
    let p = a.back_project(100.0, 80.0, 500.0);
    let (_, v, _) = b.project(&p).unwrap();
    assert!((v - 80.0).abs() < 1e-9);
}
