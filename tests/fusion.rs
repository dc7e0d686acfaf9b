//! Fusion on the exact ground truth of generated scenes: kept surface and accuracy, the geometric filter
//! against noise and outliers, and bad input.

mod common;

use msder::fusion::{fuse, fuse_to_ply, FusionConfig};
use msder::io::{read_pfm, read_ply, write_pfm, FloatImage};
use msder::nn::PointIndex;
use msder::scene::Scene;
use msder::select::{select_views, SelectConfig};
use msder::synth::{Preset, SynthScene};
use rand::{Rng, SeedableRng};
use std::path::Path;

/// Writes GT depth (optionally perturbed) and confidence 1 as a run folder; returns per view which pixels are outliers.
fn write_run(
    root: &Path,
    run: &Path,
    n: usize,
    perturb: Option<(f64, f64, u64)>,
) -> Vec<Vec<bool>> {
    let mut outliers = Vec::new();
    for v in 0..n {
        let mut d = read_pfm(&root.join(format!("gt_depth/{v:08}.pfm"))).unwrap();
        let mut out = vec![false; d.data.len()];
        if let Some((sigma_rel, share, seed)) = perturb {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + v as u64);
            let valid: Vec<f32> = d.data.iter().copied().filter(|&x| x > 0.0).collect();
            let (lo, hi) = (
                valid.iter().copied().fold(f32::INFINITY, f32::min),
                valid.iter().copied().fold(0.0f32, f32::max),
            );
            for (i, x) in d.data.iter_mut().enumerate() {
                if *x <= 0.0 {
                    continue;
                }
                if rng.random_bool(share) {
                    *x = rng.random_range(lo..hi);
                    out[i] = true;
                } else {
                    // Box-Muller normal noise.
                    let (a, b): (f64, f64) =
                        (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
                    let g = (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos();
                    *x = (*x as f64 * (1.0 + sigma_rel * g)) as f32;
                }
            }
        }
        write_pfm(&run.join(format!("depth/{v:08}.pfm")), &d).unwrap();
        write_pfm(
            &run.join(format!("confidence/{v:08}.pfm")),
            &FloatImage::from_vec(d.width, d.height, vec![1.0; d.data.len()]),
        )
        .unwrap();
        outliers.push(out);
    }
    outliers
}

/// A generated scene with its exact depth written as a run folder (`write_run`), loaded, and its view pairs.
struct GtRun {
    dir: tempfile::TempDir,
    root: std::path::PathBuf,
    opts: msder::synth::SynthOptions,
    scene: Scene,
    run: std::path::PathBuf,
    pairs: Vec<msder::scene::ViewPairs>,
}

fn gt_run(preset: Preset, views: usize, seed: u64) -> GtRun {
    let (dir, root, opts) = common::generated_scene(preset, views, seed);
    let scene = Scene::load(&root).unwrap();
    let run = dir.path().join("run");
    write_run(&root, &run, scene.len(), None);
    let pairs = select_views(&scene, &SelectConfig::default())
        .unwrap()
        .pairs;
    GtRun {
        dir,
        root,
        opts,
        scene,
        run,
        pairs,
    }
}

#[test]
fn fusing_ground_truth_keeps_the_surface_accurately() {
    let GtRun {
        dir,
        root,
        opts,
        scene,
        run,
        pairs,
        ..
    } = gt_run(Preset::Dtu, 8, 31);
    let fused = fuse(&scene, &pairs, &run, &FusionConfig::default(), None, &|| {}).unwrap();
    let cloud = &fused.cloud();
    assert!(cloud.len() > 50_000, "{} points", cloud.len());
    // Streamed to the PLY view by view (what `msder fuse` does): the same bytes as the collected cloud's.
    let (collected, streamed) = (
        dir.path().join("collected.ply"),
        dir.path().join("streamed.ply"),
    );
    fused.write_ply(&collected).unwrap();
    let written = fuse_to_ply(
        &scene,
        &pairs,
        &run,
        &FusionConfig::default(),
        None,
        &|| {},
        None,
        &streamed,
    )
    .unwrap();
    assert_eq!(written.points, cloud.len());
    assert!(
        std::fs::read(&collected).unwrap() == std::fs::read(&streamed).unwrap(),
        "streamed and collected PLYs differ"
    );
    let synth = SynthScene::build(&opts).unwrap();
    let gt = read_ply(&root.join("gt_points.ply")).unwrap();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &gt.positions {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let scale =
        ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt();
    let worst = cloud
        .positions
        .iter()
        .map(|p| synth.surface_distance(&nalgebra::Vector3::new(p[0], p[1], p[2])))
        .fold(0.0, f64::max);
    // Completeness over the surface fusion can keep: GT samples seen by at least min_views + 1 views (the reference
    // and min_views consistent sources), each with a fused point within 2 GT spacings.
    let normals = gt.normals.as_ref().unwrap();
    let seen: Vec<[f64; 3]> = gt
        .positions
        .iter()
        .zip(normals)
        .filter(|(p, n)| {
            let sp = msder::synth::geometry::SurfacePoint {
                p: nalgebra::Vector3::new(p[0], p[1], p[2]),
                n: nalgebra::Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64),
            };
            (0..scene.len()).filter(|&v| synth.visible(v, &sp)).count()
                > FusionConfig::default().min_views
        })
        .map(|(p, _)| *p)
        .collect();
    let index = PointIndex::new(&cloud.positions);
    let covered = index
        .distances(&seen)
        .iter()
        .filter(|&&d| d < 2.0 * opts.gt_spacing)
        .count();
    let share = covered as f64 / seen.len() as f64;
    println!(
        "{} of {} GT samples are seen by more than min_views views",
        seen.len(),
        gt.len()
    );
    println!(
        "{} fused points; worst distance to the surface {worst:.4} mm = {:.4}% of the scene scale {scale:.0} mm; {:.2}% of the GT surface kept",
        cloud.len(),
        100.0 * worst / scale,
        100.0 * share
    );
    assert!(worst < 1e-3 * scale, "worst {worst} vs scale {scale}");
    assert!(share > 0.95, "kept {share}");
    let views = &cloud.extras[0].1;
    assert!(
        views.iter().all(|&v| v >= 4.0),
        "every point has the reference plus >= 3 sources"
    );
}

/// Pixels of view `v` that fusion keeps (each fused point projects back onto its pixel).
fn kept_pixels(
    scene: &Scene,
    pairs: &[msder::scene::ViewPairs],
    run: &Path,
    v: usize,
) -> Vec<bool> {
    let fused = fuse(
        scene,
        pairs,
        run,
        &FusionConfig::default(),
        Some(&[v]),
        &|| {},
    )
    .unwrap();
    let cam = &scene.views[v].camera;
    let mut kept = vec![false; (cam.width * cam.height) as usize];
    for p in &fused.cloud().positions {
        let (u, vv, _) = cam
            .project(&nalgebra::Vector3::new(p[0], p[1], p[2]))
            .unwrap();
        kept[vv.round() as usize * cam.width as usize + u.round() as usize] = true;
    }
    kept
}

#[test]
fn geometric_filter_removes_outliers_and_keeps_inliers() {
    let (dir, root, _) = common::generated_scene(Preset::Dtu, 8, 32);
    let scene = Scene::load(&root).unwrap();
    let run = dir.path().join("run");
    let pairs = select_views(&scene, &SelectConfig::default())
        .unwrap()
        .pairs;
    // Which pixels fusion keeps from exact depth: an inlier can only be kept where enough views see its surface.
    write_run(&root, &run, scene.len(), None);
    let keepable: Vec<Vec<bool>> = (0..scene.len())
        .map(|v| kept_pixels(&scene, &pairs, &run, v))
        .collect();
    let outliers = write_run(&root, &run, scene.len(), Some((0.001, 0.05, 9)));
    // Fuse each view alone so that kept pixels can be traced back to inliers and outliers.
    let (mut out_total, mut out_kept, mut in_total, mut in_kept) = (0usize, 0usize, 0usize, 0usize);
    for v in 0..scene.len() {
        let kept = kept_pixels(&scene, &pairs, &run, v);
        let d = read_pfm(&run.join(format!("depth/{v:08}.pfm"))).unwrap();
        for (i, &x) in d.data.iter().enumerate() {
            if x <= 0.0 || !keepable[v][i] {
                continue;
            }
            if outliers[v][i] {
                out_total += 1;
                out_kept += kept[i] as usize;
            } else {
                in_total += 1;
                in_kept += kept[i] as usize;
            }
        }
    }
    let removed = 1.0 - out_kept as f64 / out_total as f64;
    let kept = in_kept as f64 / in_total as f64;
    println!(
        "over the pixels exact depth keeps: outliers removed {:.2}% ({out_kept} of {out_total} kept); inliers kept {:.2}% ({in_kept} of {in_total})",
        100.0 * removed,
        100.0 * kept
    );
    assert!(removed > 0.95 && kept > 0.8);
}

/// `confident_threshold`: a pixel whose confidence reaches it needs only `confident_min_views` consistent sources.
/// On exact depth with confidence 1 everywhere, that is the cloud of min_views = 2; with the confidence below the
/// threshold it is the strict one.
#[test]
fn confident_pixels_need_fewer_consistent_views() {
    let GtRun {
        dir: _dir,
        scene,
        run,
        pairs,
        ..
    } = gt_run(Preset::Dtu, 8, 33);
    let cloud = |cfg: &FusionConfig| {
        fuse(&scene, &pairs, &run, cfg, None, &|| {})
            .unwrap()
            .cloud()
            .positions
    };
    let strict = FusionConfig {
        calibrated: false,
        conf_threshold: 0.5,
        min_views: 5,
        ..Default::default()
    };
    let confident = FusionConfig {
        confident_threshold: 0.9,
        confident_min_views: 2,
        ..strict.clone()
    };
    let (strict_cloud, confident_cloud) = (cloud(&strict), cloud(&confident));
    let two_views = cloud(&FusionConfig {
        min_views: 2,
        ..strict.clone()
    });
    println!(
        "points: min_views 5 {}, confident pixels 2 {}, min_views 2 {}",
        strict_cloud.len(),
        confident_cloud.len(),
        two_views.len()
    );
    assert!(strict_cloud.len() * 11 < confident_cloud.len() * 10);
    assert_eq!(confident_cloud, two_views);
    // Confidence 0.8 everywhere: nothing is confident, the strict cloud.
    for v in 0..scene.len() {
        let p = run.join(format!("confidence/{v:08}.pfm"));
        let mut c = read_pfm(&p).unwrap();
        c.data.iter_mut().for_each(|x| *x = 0.8);
        write_pfm(&p, &c).unwrap();
    }
    assert_eq!(cloud(&confident), cloud(&strict));
    for bad in [
        FusionConfig {
            confident_threshold: 1.5,
            ..Default::default()
        },
        FusionConfig {
            confident_threshold: 0.9,
            dynamic: true,
            ..Default::default()
        },
    ] {
        assert!(bad.validate().is_err(), "{bad:?}");
    }
}

#[test]
fn bad_input_and_empty_results() {
    let GtRun {
        dir,
        root,
        scene,
        run,
        pairs,
        ..
    } = gt_run(Preset::Ring, 5, 33);
    // Missing map.
    std::fs::remove_file(run.join("depth/00000003.pfm")).unwrap();
    let e = fuse(&scene, &pairs, &run, &FusionConfig::default(), None, &|| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("00000003.pfm") && e.contains("missing"), "{e}");
    // Streamed: the same error, the existing output untouched and no temporary file left.
    let out = dir.path().join("out.ply");
    std::fs::write(&out, b"an earlier result").unwrap();
    let e = fuse_to_ply(
        &scene,
        &pairs,
        &run,
        &FusionConfig::default(),
        None,
        &|| {},
        None,
        &out,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("00000003.pfm") && e.contains("missing"), "{e}");
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier result");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
    // A map of another aspect ratio.
    write_pfm(
        &run.join("depth/00000003.pfm"),
        &FloatImage::new(100, 20, 1),
    )
    .unwrap();
    let e = fuse(&scene, &pairs, &run, &FusionConfig::default(), None, &|| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("00000003.pfm") && e.contains("aspect"), "{e}");
    // Nothing passes: an empty cloud, still a valid PLY.
    write_run(&root, &run, scene.len(), None);
    let cfg = FusionConfig {
        conf_threshold: 2.0,
        ..Default::default()
    };
    let fused = fuse(&scene, &pairs, &run, &cfg, None, &|| {}).unwrap();
    assert!(fused.is_empty());
    let ply = run.join("empty.ply");
    fused.write_ply(&ply).unwrap();
    assert_eq!(read_ply(&ply).unwrap().len(), 0);
    let streamed = run.join("empty-streamed.ply");
    let written = fuse_to_ply(&scene, &pairs, &run, &cfg, None, &|| {}, None, &streamed).unwrap();
    assert_eq!(written.points, 0);
    let back = read_ply(&streamed).unwrap();
    assert!(back.is_empty() && back.normals.is_some() && back.colors.is_some());
    assert_eq!(
        std::fs::read(&ply).unwrap(),
        std::fs::read(&streamed).unwrap()
    );
}

/// A dark ring whose black backdrop got a depth that every view agrees on (what the aggregation does on
/// textureless black: here the exact depth of a floor plane z = -5 that is not in the scene), and whose objects'
/// depth spreads 2 pixels over the backdrop at their silhouettes (the halo every view repeats), the objects their
/// exact depth. The texture filter drops the backdrop, the halo filter some of the halo, and both keep the
/// objects; both are off by default.
#[test]
fn the_texture_and_halo_filters_drop_a_carried_in_backdrop_and_keep_the_objects() {
    // The folder lives as long as `_dir`.
    let GtRun {
        dir: _dir,
        opts,
        scene,
        run,
        pairs,
        ..
    } = gt_run(Preset::DarkRing, 12, 34);
    let synth = SynthScene::build(&opts).unwrap();
    let (mut backdrop_pixels, mut halo_pixels) = (0, 0);
    for v in 0..scene.len() {
        let p = run.join(format!("depth/{v:08}.pfm"));
        let mut d = read_pfm(&p).unwrap();
        let cam = &scene.views[v].camera;
        let (c, axis) = (cam.center(), cam.axis());
        let (w, h) = (d.width, d.height);
        let objects = d.data.clone();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if objects[i] > 0.0 {
                    continue;
                }
                // The nearest object depth within 2 pixels, else the floor plane.
                let near = (y.saturating_sub(2)..(y + 3).min(h))
                    .flat_map(|yy| (x.saturating_sub(2)..(x + 3).min(w)).map(move |xx| yy * w + xx))
                    .map(|j| objects[j])
                    .filter(|&o| o > 0.0)
                    .fold(f32::INFINITY, f32::min);
                let ray = cam.ray_world(x as f64, y as f64);
                let t = (-5.0 - c.z) / ray.z;
                if near.is_finite() {
                    d.data[i] = near;
                    halo_pixels += 1;
                } else if t > 0.0 {
                    d.data[i] = (t * ray.dot(&axis)) as f32;
                    backdrop_pixels += 1;
                }
            }
        }
        write_pfm(&p, &d).unwrap();
    }
    assert!(
        backdrop_pixels > 10_000 && halo_pixels > 1_000,
        "{backdrop_pixels} {halo_pixels}"
    );
    let shares = |cfg: &FusionConfig| {
        let cloud = fuse(&scene, &pairs, &run, cfg, None, &|| {})
            .unwrap()
            .cloud();
        let off = cloud
            .positions
            .iter()
            .filter(|p| synth.surface_distance(&nalgebra::Vector3::new(p[0], p[1], p[2])) > 1.0)
            .count();
        (off, cloud.len() - off)
    };
    let defaults = FusionConfig::default();
    assert!(
        defaults.texture_multiple == 0.0 && defaults.halo_radius == 0,
        "off by default"
    );
    let (off_before, on_before) = shares(&defaults);
    let texture = FusionConfig {
        texture_multiple: 2.0,
        ..Default::default()
    };
    let (off_texture, on_texture) = shares(&texture);
    let (off_both, on_both) = shares(&FusionConfig {
        halo_radius: 3,
        ..texture
    });
    println!(
        "off-surface points {off_before} -> {off_texture} (texture) -> {off_both} (and halo); on the objects \
         {on_before} -> {on_texture} -> {on_both}"
    );
    assert!(
        off_before as f64 > 0.2 * (off_before + on_before) as f64,
        "the backdrop passes the geometric check"
    );
    assert!(
        off_texture * 5 < off_before,
        "the texture filter drops the backdrop"
    );
    // Only part of the halo goes: where it touches the floor (at the objects' feet) floor and halo are one surface.
    assert!(
        off_both * 10 < off_texture * 9,
        "the halo filter drops halo"
    );
    assert!(
        on_both as f64 > 0.95 * on_before as f64,
        "and both keep the objects"
    );
}

/// The colour check (off by default): on the true images, exact depth keeps nearly every point; where every
/// view's image is one flat grey, 30 levels from every other view's, no source agrees and nothing is kept. The
/// calibrated confidence is off here (the raw one at its old threshold), since it reads texture from the images.
#[test]
fn the_colour_check_counts_only_sources_that_agree_in_colour() {
    let GtRun {
        dir,
        root,
        scene,
        run,
        pairs,
        ..
    } = gt_run(Preset::Ring, 8, 35);
    let raw = FusionConfig {
        calibrated: false,
        conf_threshold: 0.5,
        ..Default::default()
    };
    let colour = FusionConfig {
        colour_tolerance: 20.0,
        colour_ratio: 0.0,
        ..raw.clone()
    };
    let count = |scene: &Scene, cfg: &FusionConfig| {
        fuse(scene, &pairs, &run, cfg, None, &|| {})
            .unwrap()
            .cloud()
            .len()
    };
    let plain = count(&scene, &raw);
    let checked = count(&scene, &colour);
    // Flat images in a copy of the scene (same cameras).
    let noisy_root = dir.path().join("noisy");
    for sub in ["cams", "images"] {
        std::fs::create_dir_all(noisy_root.join(sub)).unwrap();
        for e in std::fs::read_dir(root.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), noisy_root.join(sub).join(e.file_name())).unwrap();
        }
    }
    for v in 0..scene.len() {
        let cam = &scene.views[v].camera;
        let grey = 30 * v as u8;
        let img = image::RgbImage::from_pixel(cam.width, cam.height, image::Rgb([grey; 3]));
        img.save(noisy_root.join(format!("images/{v:08}.png")))
            .unwrap();
    }
    let noisy = Scene::load(&noisy_root).unwrap();
    let noisy_plain = count(&noisy, &raw);
    // With the calibration (the default), flat images have no texture: nothing is measured, nothing kept.
    assert_eq!(count(&noisy, &FusionConfig::default()), 0);
    let noisy_checked = count(&noisy, &colour);
    println!("points: true images {plain} -> {checked} with the check; flat images {noisy_plain} -> {noisy_checked}");
    assert_eq!(
        noisy_plain, plain,
        "without the check colours do not matter"
    );
    assert!(checked as f64 > 0.9 * plain as f64);
    assert_eq!(noisy_checked, 0);
}
