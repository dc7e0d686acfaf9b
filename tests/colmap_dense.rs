//! COLMAP's dense workspace both ways: msder's maps exported and read back bit for bit, fused and meshed by the real
//! COLMAP (skipped with a message when `colmap` is not installed: `bash scripts/install-colmap.sh`), COLMAP's
//! fused cloud scored by msder, and bad workspaces.

mod common;

use msder::colmap_dense::{export_workspace, read_patch_match_cfg};
use msder::depthmap::read_depth_map;
use msder::fusion::FusionConfig;
use msder::io::{read_colmap_array, read_pfm, read_ply, write_colmap_array, write_pfm, FloatImage};
use msder::scene::Scene;
use msder::select::{select_views, SelectConfig};
use msder::synth::{Preset, SynthScene};
use std::path::{Path, PathBuf};
use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

/// The `colmap` binary (MSDER_COLMAP or `colmap` on PATH), or None with the reason printed.
fn colmap() -> Option<PathBuf> {
    let bin = std::env::var_os("MSDER_COLMAP")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("colmap"));
    match Command::new(&bin).arg("help").output() {
        Ok(o) if o.status.success() => Some(bin),
        _ => {
            eprintln!(
                "skipped: no `{}` binary (install it with `bash scripts/install-colmap.sh`)",
                bin.display()
            );
            None
        }
    }
}

/// A generated scene and a run of its exact depth (confidence 1), exported as a COLMAP workspace.
struct Exported {
    dir: tempfile::TempDir,
    root: PathBuf,
    run: PathBuf,
    ws: PathBuf,
    opts: msder::synth::SynthOptions,
    pairs: Vec<msder::scene::ViewPairs>,
}

fn exported(views: usize, seed: u64) -> Exported {
    let (dir, root, opts) = common::generated_scene(Preset::Dtu, views, seed);
    let scene = Scene::load(&root).unwrap();
    let run = dir.path().join("run");
    for v in 0..scene.len() {
        let d = read_pfm(&root.join(format!("gt_depth/{v:08}.pfm"))).unwrap();
        write_pfm(&run.join(format!("depth/{v:08}.pfm")), &d).unwrap();
        let one = FloatImage::from_vec(d.width, d.height, vec![1.0; d.data.len()]);
        write_pfm(&run.join(format!("confidence/{v:08}.pfm")), &one).unwrap();
    }
    let pairs = select_views(&scene, &SelectConfig::default())
        .unwrap()
        .pairs;
    let ws = dir.path().join("ws");
    let e = export_workspace(&scene, &pairs, &run, &FusionConfig::default(), &ws).unwrap();
    assert_eq!((e.views, e.images), (views, views));
    assert!(!e.points_from_scene && e.points3d > 0);
    Exported {
        dir,
        root,
        run,
        ws,
        opts,
        pairs,
    }
}

#[test]
fn the_round_trip_keeps_depth_bit_for_bit_and_cameras_to_1e9() {
    let x = exported(5, 61);
    let ours = Scene::load(&x.root).unwrap();
    let back = Scene::load(&x.ws).unwrap();
    assert_eq!(back.len(), ours.len());
    for (a, b) in ours.views.iter().zip(&back.views) {
        assert_eq!(a.name, b.name);
        let (ca, cb) = (&a.camera, &b.camera);
        assert_eq!((ca.width, ca.height), (cb.width, cb.height));
        assert!((ca.k - cb.k).abs().max() < 1e-9, "{} vs {}", ca.k, cb.k);
        assert!((ca.r - cb.r).abs().max() < 1e-9);
        assert!((ca.t - cb.t).abs().max() < 1e-9);
        assert_eq!(
            std::fs::read(&a.image_path).unwrap(),
            std::fs::read(&b.image_path).unwrap()
        );
    }
    let stereo = x.ws.join("stereo");
    let synth = SynthScene::build(&x.opts).unwrap();
    let scale = common::diagonal(&read_ply(&x.root.join("gt_points.ply")).unwrap().positions);
    for v in 0..ours.len() {
        let name = &ours.views[v].name;
        let ours_map = read_pfm(&x.run.join(format!("depth/{v:08}.pfm"))).unwrap();
        let photometric =
            read_colmap_array(&stereo.join(format!("depth_maps/{name}.photometric.bin"))).unwrap();
        assert_eq!(
            photometric, ours_map,
            "view {v}: the photometric map is our map"
        );
        // Read back through fusion's reader: bit for bit and on our grid (msder-maps.json lists the file).
        std::fs::rename(
            stereo.join(format!("depth_maps/{name}.geometric.bin")),
            x.dir.path().join("g.bin"),
        )
        .unwrap();
        let (back_map, back_cam) = read_depth_map(&back, &stereo, v).unwrap();
        assert_eq!(back_map, ours_map);
        let ours_cam = ours.views[v]
            .camera
            .scaled(ours_map.width as u32, ours_map.height as u32);
        assert!((back_cam.k - ours_cam.k).abs().max() < 1e-9);
        std::fs::rename(
            x.dir.path().join("g.bin"),
            stereo.join(format!("depth_maps/{name}.geometric.bin")),
        )
        .unwrap();
        // The geometric map (what COLMAP fuses by default): our kept pixels on COLMAP's grid, read with its
        // convention (the map's pixel index is the coordinate: half a pixel off ours), on the exact surface.
        let (geometric, cam) = read_depth_map(&back, &stereo, v).unwrap();
        let ck = ours_cam.k;
        assert!((cam.k[(0, 2)] - (ck[(0, 2)] + 0.5)).abs() < 1e-9);
        let mut dist = Vec::new();
        for (i, &d) in geometric.data.iter().enumerate() {
            if d > 0.0 {
                let (px, py) = ((i % geometric.width) as f64, (i / geometric.width) as f64);
                dist.push(synth.surface_distance(&cam.back_project(px, py, d as f64)));
            }
        }
        assert!(
            dist.len() > ours_map.data.len() / 5,
            "view {v}: {} kept",
            dist.len()
        );
        dist.sort_by(f64::total_cmp);
        let (median, p99) = (dist[dist.len() / 2], dist[dist.len() * 99 / 100]);
        assert!(
            median < 1e-5 * scale && p99 < 2e-4 * scale,
            "view {v}: median {median}, p99 {p99}"
        );
        let normals =
            read_colmap_array(&stereo.join(format!("normal_maps/{name}.geometric.bin"))).unwrap();
        assert_eq!(
            (normals.width, normals.height, normals.channels),
            (geometric.width, geometric.height, 3)
        );
        for (i, n) in normals.data.chunks_exact(3).enumerate() {
            if geometric.data[i] > 0.0 {
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                assert!(
                    (len - 1.0).abs() < 1e-4,
                    "unit normals where there is depth"
                );
                // Towards the camera: against the viewing ray in the camera frame.
                let (px, py) = ((i % geometric.width) as f64, (i / geometric.width) as f64);
                let ray = cam.ray_camera(px, py);
                assert!(ray.x * n[0] as f64 + ray.y * n[1] as f64 + ray.z * n[2] as f64 <= 1e-6);
            }
        }
    }
    // A photometric map rewritten since (as COLMAP's patch_match_stereo would) is read with COLMAP's convention.
    let name = &ours.views[0].name;
    let file = stereo.join(format!("depth_maps/{name}.photometric.bin"));
    let mut map = read_colmap_array(&file).unwrap();
    map.data[0] += 1.0;
    write_colmap_array(&file, &map).unwrap();
    std::fs::remove_file(stereo.join(format!("depth_maps/{name}.geometric.bin"))).unwrap();
    let (_, cam) = read_depth_map(&back, &stereo, 0).unwrap();
    let k0 = ours.views[0]
        .camera
        .scaled(map.width as u32, map.height as u32)
        .k;
    assert!((cam.k[(1, 2)] - (k0[(1, 2)] + 0.5)).abs() < 1e-9);
    // patch-match.cfg names each view's sources in our order, and `msder fuse` reads them back from it.
    let cfg_pairs = read_patch_match_cfg(&stereo.join("patch-match.cfg"), &back)
        .unwrap()
        .unwrap();
    for p in &cfg_pairs {
        let ours: Vec<usize> = x
            .pairs
            .iter()
            .find(|q| q.reference == p.reference)
            .unwrap()
            .sources
            .iter()
            .map(|s| s.0)
            .collect();
        let theirs: Vec<usize> = p.sources.iter().map(|s| s.0).collect();
        assert_eq!(theirs, ours);
    }
    let fusion_cfg = std::fs::read_to_string(stereo.join("fusion.cfg")).unwrap();
    assert_eq!(fusion_cfg.lines().count(), ours.len());
    // msder fuses COLMAP's stereo folder.
    let out = x.dir.path().join("from_colmap.ply");
    common::run_ok(
        msder()
            .arg("fuse")
            .arg(&x.ws)
            .arg("--depths")
            .arg(&stereo)
            .arg("-o")
            .arg(&out),
    );
    let cloud = read_ply(&out).unwrap();
    assert!(cloud.len() > 10_000, "{} points", cloud.len());
}

#[test]
fn colmap_fuses_and_meshes_msders_workspace() {
    let Some(colmap) = colmap() else { return };
    let x = exported(8, 62);
    let fused = x.ws.join("fused.ply");
    let log = common::run_ok(
        Command::new(&colmap)
            .arg("stereo_fusion")
            .arg("--workspace_path")
            .arg(&x.ws)
            .arg("--output_path")
            .arg(&fused),
    );
    let cloud = read_ply(&fused)
        .unwrap_or_else(|e| panic!("{e}\n{}", String::from_utf8_lossy(&log.stdout)));
    assert!(cloud.len() > 5_000, "COLMAP fused {} points", cloud.len());
    assert!(cloud.normals.is_some() && cloud.colors.is_some());
    // Its points lie on the exact surface (our fusion test's bar: 0.1% of the scene's size), which also shows that
    // COLMAP reads our maps the right way round: a flipped or transposed map would put them off the surface.
    let synth = SynthScene::build(&x.opts).unwrap();
    let gt = read_ply(&x.root.join("gt_points.ply")).unwrap();
    let scale = common::diagonal(&gt.positions);
    let mut dist: Vec<f64> = cloud
        .positions
        .iter()
        .map(|p| synth.surface_distance(&nalgebra::Vector3::new(p[0], p[1], p[2])))
        .collect();
    dist.sort_by(f64::total_cmp);
    let (median, worst) = (dist[dist.len() / 2], dist[dist.len() - 1]);
    println!(
        "COLMAP fused {} points: median {median:.4}, worst {worst:.4} mm from the surface (scene {scale:.0} mm)",
        cloud.len()
    );
    assert!(worst < 1e-3 * scale, "worst {worst} vs scale {scale}");
    // Its mesher takes the cloud.
    let mesh = x.ws.join("meshed-poisson.ply");
    common::run_ok(
        Command::new(&colmap)
            .arg("poisson_mesher")
            .arg("--input_path")
            .arg(&fused)
            .arg("--output_path")
            .arg(&mesh)
            .args(["--PoissonMeshing.depth", "9", "--PoissonMeshing.trim", "5"]),
    );
    let header = std::fs::read(&mesh).unwrap();
    let header = String::from_utf8_lossy(&header[..header.len().min(2000)]).to_string();
    let faces: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element face "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or(0);
    assert!(faces > 1000, "poisson mesh has {faces} faces");
    // msder scores COLMAP's cloud (its PLY: float xyz and normals, uchar colours).
    let report = x.dir.path().join("score");
    common::run_ok(
        msder()
            .args(["score", "dtu", "--pred"])
            .arg(&fused)
            .arg("--gt")
            .arg(x.root.join("gt_points.ply"))
            .arg("--out")
            .arg(&report),
    );
    assert!(
        report.join("scores.json").is_file() || std::fs::read_dir(&report).unwrap().count() > 0
    );
}

fn fuse_err(ws: &Path) -> String {
    let out = msder()
        .arg("fuse")
        .arg(ws)
        .arg("--depths")
        .arg(ws.join("stereo"))
        .arg("-o")
        .arg(ws.join("x.ply"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "a bad workspace must fail");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!err.contains("panicked"), "{err}");
    err
}

#[test]
fn bad_workspaces_are_clear_errors() {
    let x = exported(4, 63);
    let stereo = x.ws.join("stereo");
    let name = Scene::load(&x.ws).unwrap().views[2].name.clone();
    // A missing map.
    let geometric = stereo.join(format!("depth_maps/{name}.geometric.bin"));
    let photometric = stereo.join(format!("depth_maps/{name}.photometric.bin"));
    let saved = (
        std::fs::read(&geometric).unwrap(),
        std::fs::read(&photometric).unwrap(),
    );
    std::fs::remove_file(&geometric).unwrap();
    std::fs::remove_file(&photometric).unwrap();
    let err = fuse_err(&x.ws);
    assert!(
        err.contains(&format!("{name}.photometric.bin")) && err.contains("missing"),
        "{err}"
    );
    // A map whose size disagrees with the camera.
    write_colmap_array(&geometric, &FloatImage::from_vec(10, 40, vec![1.0; 400])).unwrap();
    let err = fuse_err(&x.ws);
    assert!(
        err.contains(&format!("{name}.geometric.bin")) && err.contains("aspect"),
        "{err}"
    );
    // A truncated map.
    std::fs::write(&geometric, &saved.0[..saved.0.len() / 2]).unwrap();
    let err = fuse_err(&x.ws);
    assert!(
        err.contains(&format!("{name}.geometric.bin")) && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&geometric, &saved.0).unwrap();
    std::fs::write(&photometric, &saved.1).unwrap();
    // A camera with lens distortion.
    let sparse = x.ws.join("sparse");
    let mut model = msder::scene::colmap::read_model(&sparse).unwrap();
    let cam = model.cameras.values_mut().next().unwrap();
    cam.model = "OPENCV".into();
    cam.params.extend([0.1, 0.0, 0.0, 0.0]);
    msder::scene::colmap::write_model_bin(&model, &sparse).unwrap();
    let err = fuse_err(&x.ws);
    assert!(
        err.contains("cameras.bin") && err.contains("OPENCV"),
        "{err}"
    );
    // Not a COLMAP export at all: no depth maps to export.
    let out = msder()
        .arg("colmap-export")
        .arg(&x.root)
        .arg("--depths")
        .arg(x.dir.path().join("nothing"))
        .arg("-o")
        .arg(x.dir.path().join("ws2"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no depth maps to export"), "{err}");
}

#[test]
fn infer_writes_a_colmap_workspace_of_an_mvsnet_scene() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("scene");
    let o = msder::synth::SynthOptions {
        width: 160,
        height: 128,
        ..common::small_options(Preset::Dtu, 3, 64)
    };
    msder::synth::write_scene(&o, &root).unwrap();
    let ws = d.path().join("ws");
    let out = common::run_ok(
        msder()
            .arg("infer")
            .arg(&root)
            .arg("-o")
            .arg(d.path().join("run"))
            .arg("--colmap-out")
            .arg(&ws),
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("COLMAP workspace"));
    let names: Vec<String> = Scene::load(&root)
        .unwrap()
        .views
        .iter()
        .map(|v| v.name.clone())
        .collect();
    let cfg = std::fs::read_to_string(ws.join("stereo/fusion.cfg")).unwrap();
    assert_eq!(cfg.lines().collect::<Vec<_>>(), names);
    for n in &names {
        for kind in ["depth_maps", "normal_maps"] {
            assert!(ws
                .join(format!("stereo/{kind}/{n}.geometric.bin"))
                .is_file());
        }
    }
}

#[test]
fn a_scene_from_colmap_goes_back_with_its_own_sparse_points_and_cameras() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    let scene_dir = data.join("templeSparseRing_colmap");
    let d = tempfile::tempdir().unwrap();
    let ws = d.path().join("ws");
    let out = common::run_ok(
        msder()
            .arg("infer")
            .arg(&scene_dir)
            .args(["--views", "0..4", "--max-dim", "200", "-o"])
            .arg(d.path().join("run"))
            .arg("--colmap-out")
            .arg(&ws),
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("the scene's own"));
    let (ours, back) = (Scene::load(&scene_dir).unwrap(), Scene::load(&ws).unwrap());
    assert_eq!(ours.len(), back.len());
    for (a, b) in ours.views.iter().zip(&back.views) {
        assert_eq!(
            a.name, b.name,
            "views keep COLMAP's id order and their names"
        );
        assert!((a.camera.k - b.camera.k).abs().max() < 1e-9);
        assert!((a.camera.r - b.camera.r).abs().max() < 1e-9);
        assert!((a.camera.t - b.camera.t).abs().max() < 1e-9);
    }
    let (p, q) = (ours.sparse.unwrap(), back.sparse.unwrap());
    assert_eq!(p.len(), q.len());
    assert!(p
        .iter()
        .zip(&q)
        .all(|(a, b)| a.track == b.track && (a.xyz - b.xyz).norm() < 1e-9));
    assert_eq!(
        std::fs::read_to_string(ws.join("stereo/fusion.cfg"))
            .unwrap()
            .lines()
            .count(),
        4
    );
}
