//! Scene formats: MVSNet and COLMAP (text and binary) loading, and one test per class of bad input,
//! each asserting that the error names the file at fault.

mod common;

use msder::camera::Camera;
use msder::io::{read_pfm, read_ply, write_pfm, write_ply, FloatImage, PointCloud};
use msder::scene::colmap::{model_from_cameras, read_model, write_model_bin, write_model_txt};
use msder::scene::{Scene, SceneFormat, SparsePoint};
use msder::synth::Preset;
use nalgebra::Vector3;
use std::path::Path;

fn err_of(r: msder::Result<Scene>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn generated_mvsnet_scene_loads() {
    let (_d, root, opts) = common::generated_scene(Preset::Dtu, 4, 2);
    let scene = Scene::load(&root).unwrap();
    assert_eq!(scene.format, SceneFormat::MvsNet);
    assert_eq!(scene.len(), 4);
    for v in &scene.views {
        assert_eq!((v.camera.width, v.camera.height), (opts.width, opts.height));
        let r = v.depth_range.as_ref().unwrap();
        assert!(r.min > 0.0 && r.max > r.min && r.num == Some(192));
    }
    assert!(scene.pairs.is_none());
    let img = scene.load_image(3).unwrap();
    assert_eq!(img.width(), opts.width);
}

/// Writes a COLMAP workspace (images/ + sparse/) from a generated scene, with non-contiguous image ids.
fn colmap_workspace(binary: bool) -> (tempfile::TempDir, std::path::PathBuf, Scene) {
    let (d, root, _) = common::generated_scene(Preset::Ring, 5, 6);
    let scene = Scene::load(&root).unwrap();
    let ws = d.path().join(if binary { "ws_bin" } else { "ws_txt" });
    std::fs::create_dir_all(ws.join("images")).unwrap();
    std::fs::create_dir_all(ws.join("sparse")).unwrap();
    let mut cams: Vec<(String, Camera)> = Vec::new();
    for (i, v) in scene.views.iter().enumerate() {
        let name = format!("photo_{}.png", 100 - i);
        std::fs::copy(&v.image_path, ws.join("images").join(&name)).unwrap();
        cams.push((name, v.camera.clone()));
    }
    // Sparse points: back-projected GT depth samples seen by views 0 and 1 (and more for range estimation).
    let mut points = Vec::new();
    for i in 0..scene.len() {
        let depth = read_pfm(&root.join(format!("gt_depth/{i:08}.pfm"))).unwrap();
        for y in (10..depth.height).step_by(23) {
            for x in (10..depth.width).step_by(29) {
                let z = depth.get(x, y) as f64;
                if z > 0.0 {
                    let p = scene.views[i].camera.back_project(x as f64, y as f64, z);
                    points.push(SparsePoint {
                        xyz: p,
                        rgb: [10, 20, 30],
                        error: 0.5,
                        track: vec![i, (i + 1) % scene.len()],
                    });
                }
            }
        }
    }
    let model = model_from_cameras(&cams, &points, 7, 3);
    if binary {
        write_model_bin(&model, &ws.join("sparse")).unwrap();
    } else {
        write_model_txt(&model, &ws.join("sparse")).unwrap();
    }
    (d, ws, scene)
}

#[test]
fn colmap_text_and_binary_load_identically() {
    let (_a, txt, reference) = colmap_workspace(false);
    let (_b, bin, _) = colmap_workspace(true);
    let mt = read_model(&txt.join("sparse")).unwrap();
    let mb = read_model(&bin.join("sparse")).unwrap();
    assert_eq!(mt, mb, "text and binary models differ");
    let st = Scene::load(&txt).unwrap();
    let sb = Scene::load(&bin).unwrap();
    assert_eq!(st.format, SceneFormat::Colmap);
    assert_eq!(st.len(), reference.len());
    // Image ids 7, 10, 13, ... map to view indices in id order, with their names kept.
    assert_eq!(st.views[0].name, "photo_100.png");
    assert_eq!(st.views[4].name, "photo_96.png");
    for ((a, b), r) in st.views.iter().zip(&sb.views).zip(&reference.views) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.camera, b.camera);
        assert!(
            (a.camera.k - r.camera.k).abs().max() < 1e-9,
            "principal point shift lost"
        );
        assert!(
            (a.camera.r - r.camera.r).abs().max() < 1e-9
                && (a.camera.t - r.camera.t).abs().max() < 1e-9
        );
        let range = a.depth_range.as_ref().unwrap();
        let cam_range = r.depth_range.as_ref().unwrap();
        assert!(range.min < cam_range.max && range.max > cam_range.min);
    }
    let sparse = st.sparse.as_ref().unwrap();
    assert_eq!(sparse, sb.sparse.as_ref().unwrap());
    assert!(sparse.len() > 100 && sparse.iter().all(|p| p.track.len() == 2));
    assert_eq!(sparse[0].track, vec![0, 1]);
}

#[test]
fn colmap_distortion_and_unknown_models_are_refused() {
    let (_a, ws, _) = colmap_workspace(false);
    let cams = ws.join("sparse/cameras.txt");
    let text = std::fs::read_to_string(&cams).unwrap();
    let first = text
        .lines()
        .find(|l| !l.starts_with('#'))
        .unwrap()
        .to_string();
    let mut f: Vec<&str> = first.split_whitespace().collect();
    f[1] = "OPENCV";
    let params = format!("{} {} {} {} 0.1 0.01 0 0", f[4], f[5], f[6], f[7]);
    let distorted = format!("{} {} {} {} {params}", f[0], f[1], f[2], f[3]);
    std::fs::write(&cams, text.replace(&first, &distorted)).unwrap();
    let e = err_of(Scene::load(&ws));
    assert!(e.contains("cameras.txt") && e.contains("undistort"), "{e}");
    std::fs::write(
        &cams,
        text.replace(&first, &first.replace("PINHOLE", "WEIRD_MODEL")),
    )
    .unwrap();
    let e = err_of(Scene::load(&ws));
    assert!(
        e.contains("cameras.txt:") && e.contains("unknown COLMAP camera model"),
        "{e}"
    );
}

#[test]
fn colmap_missing_image_and_truncated_binary() {
    let (_a, ws, _) = colmap_workspace(true);
    let images = read_model(&ws.join("sparse")).unwrap().images;
    let name = &images.values().nth(2).unwrap().name;
    std::fs::remove_file(ws.join("images").join(name)).unwrap();
    let e = err_of(Scene::load(&ws));
    assert!(e.contains(name.as_str()) && e.contains("missing"), "{e}");
    let bin = ws.join("sparse/images.bin");
    let bytes = std::fs::read(&bin).unwrap();
    std::fs::write(&bin, &bytes[..bytes.len() / 2]).unwrap();
    let e = err_of(Scene::load(&ws));
    assert!(e.contains("images.bin") && e.contains("truncated"), "{e}");
}

fn mvsnet_copy() -> (tempfile::TempDir, std::path::PathBuf) {
    common::generated_scene(Preset::Dtu, 3, 5).let_root()
}

trait LetRoot {
    fn let_root(self) -> (tempfile::TempDir, std::path::PathBuf);
}
impl LetRoot
    for (
        tempfile::TempDir,
        std::path::PathBuf,
        msder::synth::SynthOptions,
    )
{
    fn let_root(self) -> (tempfile::TempDir, std::path::PathBuf) {
        (self.0, self.1)
    }
}

fn edit_cam(root: &Path, i: usize, f: impl Fn(&str) -> String) -> std::path::PathBuf {
    let p = root.join(format!("cams/{i:08}_cam.txt"));
    let t = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, f(&t)).unwrap();
    p
}

#[test]
fn bad_mvsnet_inputs_name_the_file() {
    // Missing image for a cam.
    let (_d, root) = mvsnet_copy();
    std::fs::remove_file(root.join("images/00000001.png")).unwrap();
    let e = err_of(Scene::load(&root));
    assert!(
        e.contains("00000001_cam.txt") && e.contains("no image"),
        "{e}"
    );

    // Wrong number count in the extrinsic.
    let (_d, root) = mvsnet_copy();
    edit_cam(&root, 2, |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        lines[1] = lines[1]
            .split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ");
        lines.join("\n")
    });
    let e = err_of(Scene::load(&root));
    assert!(e.contains("00000002_cam.txt"), "{e}");

    // NaN.
    let (_d, root) = mvsnet_copy();
    edit_cam(&root, 0, |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        lines[7] = "nan 0 100".into();
        lines.join("\n")
    });
    let e = err_of(Scene::load(&root));
    assert!(
        e.contains("00000000_cam.txt:8") && e.contains("not finite"),
        "{e}"
    );

    // A rotation that is not invertible.
    let (_d, root) = mvsnet_copy();
    edit_cam(&root, 1, |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        lines[2] = lines[1].clone();
        lines.join("\n")
    });
    let e = err_of(Scene::load(&root));
    assert!(
        e.contains("00000001_cam.txt:2") && e.contains("rotation"),
        "{e}"
    );

    // Image size that disagrees with the intrinsics (cams for a 4x larger image).
    let (_d, root) = mvsnet_copy();
    edit_cam(&root, 2, |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        for l in [7, 8] {
            let v: Vec<f64> = lines[l]
                .split_whitespace()
                .map(|x| x.parse().unwrap())
                .collect();
            lines[l] = format!("{} {} {}", v[0] * 4.0, v[1], v[2] * 4.0);
        }
        lines.join("\n")
    });
    let e = err_of(Scene::load(&root));
    assert!(
        e.contains("00000002_cam.txt") && e.contains("disagrees"),
        "{e}"
    );

    // Neither layout.
    let d = tempfile::tempdir().unwrap();
    let e = err_of(Scene::load(d.path()));
    assert!(
        e.contains(&d.path().display().to_string()) && e.contains("neither"),
        "{e}"
    );
}

#[test]
fn truncated_pfm_and_ply_name_the_file() {
    let d = tempfile::tempdir().unwrap();
    let pfm = d.path().join("depth.pfm");
    write_pfm(
        &pfm,
        &FloatImage::from_vec(4, 3, (0..12).map(|v| v as f32).collect()),
    )
    .unwrap();
    let b = std::fs::read(&pfm).unwrap();
    std::fs::write(&pfm, &b[..b.len() - 4]).unwrap();
    let e = read_pfm(&pfm).unwrap_err().to_string();
    assert!(e.contains("depth.pfm") && e.contains("truncated"), "{e}");
    let ply = d.path().join("cloud.ply");
    let cloud = PointCloud::from_positions((0..50).map(|i| [i as f64, 0.0, 1.0]).collect());
    write_ply(&ply, &cloud).unwrap();
    let b = std::fs::read(&ply).unwrap();
    std::fs::write(&ply, &b[..b.len() - 30]).unwrap();
    let e = read_ply(&ply).unwrap_err().to_string();
    assert!(e.contains("cloud.ply"), "{e}");
    assert!(read_ply(&d.path().join("nope.ply"))
        .unwrap_err()
        .to_string()
        .contains("nope.ply"));
}

#[test]
fn pfm_written_by_us_matches_the_numpy_layout() {
    // The numpy readers take rows bottom-to-top after a 3-line header; check the bytes directly.
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("a.pfm");
    let img = FloatImage::from_vec(2, 2, vec![1.0, 2.0, 3.0, 4.0]);
    write_pfm(&p, &img).unwrap();
    let b = std::fs::read(&p).unwrap();
    let header = b"Pf\n2 2\n-1.000000\n";
    assert_eq!(&b[..header.len()], header);
    let vals: Vec<f32> = b[header.len()..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(vals, vec![3.0, 4.0, 1.0, 2.0]);
}

#[test]
fn real_scene_cams_load() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    let mut roots = vec![];
    for name in ["templeSparseRing", "dinoSparseRing", "dtu_scan65"] {
        roots.push(data.join(name));
    }
    let mb = data.join("middlebury_stereo");
    let mut stereo: Vec<_> = std::fs::read_dir(&mb)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    stereo.sort();
    assert_eq!(stereo.len(), 20);
    roots.extend(stereo);
    for root in roots {
        let scene = Scene::load(&root).unwrap_or_else(|e| panic!("{e}"));
        assert!(scene.len() >= 2, "{}", root.display());
        for v in &scene.views {
            let r = v
                .depth_range
                .as_ref()
                .unwrap_or_else(|| panic!("{}: no depth range", root.display()));
            assert!(r.min > 0.0 && r.max > r.min);
        }
        println!("{}: {} views", root.display(), scene.len());
    }
    // DTU cameras: centres about 400-900 mm from the object.
    let dtu = Scene::load(&data.join("dtu_scan65")).unwrap();
    assert_eq!(dtu.len(), 49);
    assert_eq!(
        (dtu.views[0].camera.width, dtu.views[0].camera.height),
        (1600, 1200)
    );
    let _ = Vector3::<f64>::zeros();
}
