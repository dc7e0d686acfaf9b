//! View selection on generated scenes (exact geometry) and, with MSDER_DATA, on the real ones.

mod common;

use msder::camera::Camera;
use msder::io::read_pfm;
use msder::scene::colmap::{model_from_cameras, write_model_txt};
use msder::scene::{Scene, SparsePoint};
use msder::select::{select_views, SelectConfig, SelectMethod};
use msder::synth::Preset;

#[test]
fn ring_views_pair_with_their_ring_neighbours() {
    let (_d, root, _) = common::generated_scene(Preset::Ring, 12, 11);
    let scene = Scene::load(&root).unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    assert_eq!(sel.method, SelectMethod::Geometric);
    let n = scene.len();
    for p in &sel.pairs {
        let i = p.reference;
        let top2: Vec<usize> = p.sources.iter().take(2).map(|s| s.0).collect();
        let mut expect = vec![(i + 1) % n, (i + n - 1) % n];
        expect.sort();
        let mut got = top2.clone();
        got.sort();
        assert_eq!(got, expect, "view {i}: top sources {:?}", p.sources);
        assert!(
            p.sources.iter().all(|s| s.0 != i && s.0 != (i + n / 2) % n),
            "view {i}: {:?}",
            p.sources
        );
    }
}

/// Share of the reference's GT surface samples that source `j` sees (in the image, not occluded).
fn overlap(scene: &Scene, depths: &[msder::io::FloatImage], i: usize, j: usize) -> f64 {
    let (ci, cj) = (&scene.views[i].camera, &scene.views[j].camera);
    let (mut seen, mut total) = (0, 0);
    for y in (0..depths[i].height).step_by(4) {
        for x in (0..depths[i].width).step_by(4) {
            let d = depths[i].get(x, y) as f64;
            if d <= 0.0 {
                continue;
            }
            total += 1;
            let p = ci.back_project(x as f64, y as f64, d);
            if let Some((u, v, z)) = cj.project(&p) {
                let (ur, vr) = (u.round(), v.round());
                if ur >= 0.0
                    && vr >= 0.0
                    && (ur as usize) < depths[j].width
                    && (vr as usize) < depths[j].height
                {
                    let dj = depths[j].get(ur as usize, vr as usize) as f64;
                    if dj > 0.0 && (dj - z).abs() < 0.01 * z {
                        seen += 1;
                    }
                }
            }
        }
    }
    seen as f64 / total as f64
}

#[test]
fn dtu_top_sources_overlap_the_reference() {
    let (_d, root, _) = common::generated_scene(Preset::Dtu, 10, 12);
    let scene = Scene::load(&root).unwrap();
    let depths: Vec<_> = (0..scene.len())
        .map(|i| read_pfm(&root.join(format!("gt_depth/{i:08}.pfm"))).unwrap())
        .collect();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let mut worst = 1.0f64;
    for p in &sel.pairs {
        assert_eq!(p.sources.len(), 9);
        for &(j, _) in p.sources.iter().take(4) {
            worst = worst.min(overlap(&scene, &depths, p.reference, j));
        }
    }
    println!("worst overlap of a top-4 source: {worst:.3}");
    assert!(worst > 0.5, "worst overlap {worst}");
}

#[test]
fn sparse_points_agree_with_the_geometric_score() {
    let (d, root, opts) = common::generated_scene(Preset::Dtu, 10, 13);
    let scene = Scene::load(&root).unwrap();
    let geometric = select_views(&scene, &SelectConfig::default()).unwrap();
    // A COLMAP workspace whose points are GT samples with exact visibility tracks.
    let synth = msder::synth::SynthScene::build(&opts).unwrap();
    let gt = msder::io::read_ply(&root.join("gt_points.ply")).unwrap();
    let normals = gt.normals.as_ref().unwrap();
    let points: Vec<SparsePoint> = gt
        .positions
        .iter()
        .zip(normals)
        .step_by(7)
        .filter_map(|(p, n)| {
            let sp = msder::synth::geometry::SurfacePoint {
                p: nalgebra::Vector3::new(p[0], p[1], p[2]),
                n: nalgebra::Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64),
            };
            let track: Vec<usize> = (0..scene.len())
                .filter(|&v| synth.visible(v, &sp))
                .collect();
            (track.len() >= 2).then_some(SparsePoint {
                xyz: sp.p,
                rgb: [0; 3],
                error: 0.1,
                track,
            })
        })
        .collect();
    let ws = d.path().join("ws");
    std::fs::create_dir_all(ws.join("sparse")).unwrap();
    std::fs::create_dir_all(ws.join("images")).unwrap();
    let cams: Vec<(String, Camera)> = scene
        .views
        .iter()
        .map(|v| {
            std::fs::copy(&v.image_path, ws.join("images").join(&v.name)).unwrap();
            (v.name.clone(), v.camera.clone())
        })
        .collect();
    write_model_txt(
        &model_from_cameras(&cams, &points, 1, 1),
        &ws.join("sparse"),
    )
    .unwrap();
    let colmap = Scene::load(&ws).unwrap();
    let sparse = select_views(&colmap, &SelectConfig::default()).unwrap();
    assert_eq!(sparse.method, SelectMethod::SparsePoints);
    let mut agree = 0;
    for (a, b) in geometric.pairs.iter().zip(&sparse.pairs) {
        let ta: Vec<usize> = a.sources.iter().take(3).map(|s| s.0).collect();
        let tb: Vec<usize> = b.sources.iter().take(3).map(|s| s.0).collect();
        agree += ta.iter().filter(|v| tb.contains(v)).count();
    }
    let share = agree as f64 / (3 * scene.len()) as f64;
    println!(
        "top-3 agreement between sparse and geometric scores: {agree}/{} ({share:.2})",
        3 * scene.len()
    );
    assert!(share >= 0.6, "agreement {share}");
    // Export of the COLMAP scene in the MVSNet layout, with its pairs and ranges, loads back as the same scene.
    let mut exported = colmap.clone();
    for (v, r) in exported.views.iter_mut().zip(&sparse.ranges) {
        v.depth_range = r.clone();
    }
    exported.pairs = Some(sparse.pairs.clone());
    let mv = d.path().join("mvsnet");
    msder::scene::mvsnet::write_scene(&exported, &mv).unwrap();
    let back = Scene::load(&mv).unwrap();
    assert_eq!(back.len(), colmap.len());
    assert_eq!(back.pairs.as_ref().unwrap().len(), colmap.len());
    for (a, b) in back.views.iter().zip(&colmap.views) {
        assert!(
            (a.camera.k - b.camera.k).abs().max() < 1e-9
                && (a.camera.r - b.camera.r).abs().max() < 1e-9
        );
        assert!(a.depth_range.is_some());
    }
    // Ranges from the sparse points lie around the cams' ranges.
    for (v, r) in scene.views.iter().zip(&sparse.ranges) {
        let (a, b) = (v.depth_range.as_ref().unwrap(), r.as_ref().unwrap());
        assert!(
            b.min >= a.min * 0.8 && b.max <= a.max * 1.2,
            "{a:?} vs {b:?}"
        );
    }
}

#[test]
fn bad_inputs_give_clear_errors_or_warnings() {
    let (_d, root, _) = common::generated_scene(Preset::Ring, 3, 14);
    let mut scene = Scene::load(&root).unwrap();
    scene.sparse = Some(vec![]);
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    assert!(
        sel.warnings.iter().any(|w| w.contains("no points")),
        "{:?}",
        sel.warnings
    );
    let mut one = scene.clone();
    one.views.truncate(1);
    let e = select_views(&one, &SelectConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least 2"), "{e}");
    let mut nan = scene.clone();
    nan.views[1].camera.t.x = f64::NAN;
    let e = select_views(&nan, &SelectConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("00000001.png") && e.contains("non-finite"),
        "{e}"
    );
}

#[test]
fn pair_file_is_written_in_the_standard_format_and_protected() {
    let (_d, root, _) = common::generated_scene(Preset::Ring, 4, 15);
    let scene = Scene::load(&root).unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let path = root.join("pair.txt");
    msder::select::write_pair_file(&path, &sel.pairs, false).unwrap();
    // Ours: may be replaced. Reloading gives the same pairs.
    msder::select::write_pair_file(&path, &sel.pairs, false).unwrap();
    assert_eq!(
        Scene::load(&root).unwrap().pairs.unwrap(),
        sel.pairs
            .iter()
            .map(|p| msder::scene::ViewPairs {
                reference: p.reference,
                sources: p
                    .sources
                    .iter()
                    .map(|&(j, s)| (j, (s * 1e6).round() / 1e6))
                    .collect(),
            })
            .collect::<Vec<_>>()
    );
    // Someone else's: refused without force.
    std::fs::write(&path, "1\n0\n0\n").unwrap();
    let e = msder::select::write_pair_file(&path, &sel.pairs, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("pair.txt") && e.contains("--force"), "{e}");
    msder::select::write_pair_file(&path, &sel.pairs, true).unwrap();
}

#[test]
fn real_scenes_pair_sensibly() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    let temple = Scene::load(&data.join("templeSparseRing")).unwrap();
    let sel = select_views(&temple, &SelectConfig::default()).unwrap();
    for p in &sel.pairs {
        for &(j, _) in &p.sources {
            assert!(
                !((p.reference == 0 && j == 10) || (p.reference == 10 && j == 0)),
                "templeSparseRing paired 0 with 10"
            );
        }
    }
    let dtu = Scene::load(&data.join("dtu_scan65")).unwrap();
    let sel = select_views(&dtu, &SelectConfig::default()).unwrap();
    let mut worst = 0.0f64;
    for p in &sel.pairs {
        assert_eq!(p.sources.len(), 10, "view {}", p.reference);
        let a = dtu.views[p.reference].camera.axis();
        for &(j, _) in &p.sources {
            let b = dtu.views[j].camera.axis();
            worst = worst.max(a.dot(&b).clamp(-1.0, 1.0).acos().to_degrees());
        }
    }
    println!("dtu_scan65: widest optical-axis angle to a chosen source {worst:.1} deg");
    assert!(worst < 45.0);
}
