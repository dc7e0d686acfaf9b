//! Plain photos in: `msder reconstruct PHOTOS` calibrates them with the real COLMAP (skipped with a message without
//! it or without MSDER_DATA), the recovered cameras agree with the known ones, the cloud scores against the
//! calibrated run's, a rerun reuses the calibration; and the photo folders that cannot work fail clearly.

mod common;

use msder::scene::Scene;
use msder::sfm::compare_cameras;
use std::path::Path;
use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

fn have_colmap() -> bool {
    let ok = Command::new(msder::sfm::SfmConfig::default().binary())
        .arg("help")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: no `colmap` binary (install it with `bash scripts/install-colmap.sh`)");
    }
    ok
}

fn reconstruct(scene: &Path, out: &Path) -> serde_json::Value {
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(scene)
            .arg("-o")
            .arg(out)
            .args(["--max-dim", "320", "--quiet"]),
    );
    common::read_json(&out.join("run.json"))
}

#[test]
fn temple_photos_alone_are_calibrated_by_colmap_and_reconstructed() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    if !have_colmap() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let known = data.join("templeSparseRing");
    let photos = d.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    for e in std::fs::read_dir(known.join("images")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, photos.join(p.file_name().unwrap())).unwrap();
    }
    let out = d.path().join("run");
    let run = reconstruct(&photos, &out);
    let sfm = &run["sfm"];
    let (registered, error) = (
        sfm["registered"].as_u64().unwrap(),
        sfm["mean_reprojection_error_px"].as_f64().unwrap(),
    );
    println!("COLMAP registered {registered} of 16, mean reprojection error {error:.3} px; {sfm}");
    assert!(registered >= 10 && error < 1.0);
    assert!(run["points"].as_u64().unwrap() > 5_000, "{run}");
    // The recovered cameras, after a similarity, against the known ones.
    let recovered = Scene::load(&out.join("sfm/dense")).unwrap();
    let c = compare_cameras(&Scene::load(&known).unwrap(), &recovered).unwrap();
    println!(
        "{} cameras: rotation error median {:.3} deg, max {:.3} deg; centre error median {:.4}, max {:.4} of the \
         ring's radius",
        c.views, c.rotation_median_deg, c.rotation_max_deg, c.center_median_rel, c.center_max_rel
    );
    assert!(
        c.rotation_median_deg < 1.0 && c.center_median_rel < 0.02,
        "{c:?}"
    );
    // A rerun reuses the calibration and the maps, and writes the same cloud.
    let first = std::fs::read(out.join("fused.ply")).unwrap();
    let again = reconstruct(&photos, &out);
    assert_eq!(again["sfm"]["reused"], true);
    assert_eq!(again["views_inferred"].as_array().unwrap().len(), 0);
    assert!(std::fs::read(out.join("fused.ply")).unwrap() == first);
    // Aligned the same way, the cloud scores against the calibrated run's cloud.
    let calibrated = d.path().join("calibrated");
    reconstruct(&known, &calibrated);
    let m = d.path().join("similarity.txt");
    let rows: Vec<String> = (0..4)
        .map(|i| {
            (0..4)
                .map(|j| format!("{:.17e}", c.similarity[(i, j)]))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(&m, rows.join("\n")).unwrap();
    let gt = msder::io::read_ply(&calibrated.join("fused.ply")).unwrap();
    let tau = 0.005 * common::diagonal(&gt.positions);
    let score = d.path().join("score");
    common::run_ok(
        msder()
            .args(["score", "tnt", "--pred"])
            .arg(out.join("fused.ply"))
            .arg("--gt")
            .arg(calibrated.join("fused.ply"))
            .arg("--trans")
            .arg(&m)
            .arg("--tau")
            .arg(tau.to_string())
            .arg("-o")
            .arg(&score),
    );
    let s = common::read_json(&score.join("scores.json"));
    println!(
        "against the calibrated run's cloud at tau {tau:.5} (0.5% of its size): precision {}, recall {}, F {}",
        s["precision"], s["recall"], s["fscore"]
    );
    assert!(s["fscore"].as_f64().unwrap() > 0.5, "{s}");
}

fn reconstruct_err(scene: &Path, out: &Path, colmap: Option<&str>) -> String {
    let mut cmd = msder();
    cmd.arg("reconstruct")
        .arg(scene)
        .arg("-o")
        .arg(out)
        .arg("--quiet");
    if let Some(c) = colmap {
        cmd.env("MSDER_COLMAP", c);
    }
    let o = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "must fail: {err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// `n` photos of random noise, `size` pixels square.
fn noise_photos(dir: &Path, n: usize) {
    use rand::{Rng, SeedableRng};
    std::fs::create_dir_all(dir).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for i in 0..n {
        let img = image::RgbImage::from_fn(160, 120, |_, _| {
            image::Rgb([rng.random(), rng.random(), rng.random()])
        });
        img.save(dir.join(format!("noise{i}.png"))).unwrap();
    }
}

#[test]
fn photo_folders_that_cannot_be_calibrated_fail_clearly() {
    let d = tempfile::tempdir().unwrap();
    // Too few photos (no COLMAP needed to say so).
    let two = d.path().join("two");
    noise_photos(&two, 2);
    let err = reconstruct_err(&two, &d.path().join("o1"), None);
    assert!(
        err.contains("2 photo(s)") && err.contains("at least 3"),
        "{err}"
    );
    // No COLMAP: says how to install it.
    let five = d.path().join("five");
    noise_photos(&five, 5);
    let err = reconstruct_err(&five, &d.path().join("o2"), Some("/nonexistent/colmap"));
    assert!(
        err.contains("install-colmap.sh") && err.contains("/nonexistent/colmap"),
        "{err}"
    );
    // The other commands say that photos need `msder reconstruct` first.
    let o = msder()
        .arg("infer")
        .arg(&five)
        .arg("-o")
        .arg(d.path().join("o3"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("msder reconstruct"),
        "{err}"
    );
    // Unrelated photos: COLMAP registers none of them.
    if have_colmap() {
        let err = reconstruct_err(&five, &d.path().join("o4"), None);
        assert!(err.contains("registered none of the 5 photos"), "{err}");
        assert!(d.path().join("o4/sfm/logs/mapper.log").is_file());
    }
}
