//! The whole pipeline: reconstruct a generated scene with the shipped model and score it against the ground
//! truth; resume after a kill; real scenes (MSDER_DATA); bad input.

mod common;

use msder::io::read_ply;
use msder::score::dtu;
use msder::synth::Preset;
use std::path::Path;
use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

#[test]
fn reconstruct_and_score_a_generated_scene() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 6, (320, 256), 41, 1.0);
    let run = d.path().join("run");
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(&root)
            .arg("-o")
            .arg(&run)
            .arg("--quiet"),
    );
    for f in [
        "pair.txt",
        "fused.ply",
        "run.json",
        "depth/00000005.pfm",
        "confidence/00000000.pfm",
        "previews/depth_00000003.png",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let fused = read_ply(&run.join("fused.ply")).unwrap();
    let gt = read_ply(&root.join("gt_points.ply")).unwrap();
    let s = dtu::score(
        &fused.positions,
        &gt.positions,
        &dtu::DtuMasks {
            obs: None,
            bbox: None,
            plane: None,
        },
        &dtu::DtuParams::default(),
    )
    .scores;
    println!(
        "{} fused points; accuracy {:.3} mm, completeness {:.3} mm, overall {:.3} mm",
        fused.len(),
        s.accuracy,
        s.completeness,
        s.overall
    );
    // Measured with the shipped model (run 7, models/README.md), stage2_interval_ratio 0.075 and
    // gn_max_step_intervals 1: 54,685 points, accuracy 0.650 mm, completeness 6.179 mm (at 0.25 and 4: 47,105
    // points, 0.702 / 6.190 mm); a worse model or a broken stage fails this.
    assert!(fused.len() > 10_300, "{} points", fused.len());
    assert!(
        s.accuracy < 0.95 && s.completeness < 10.0,
        "accuracy {} completeness {}",
        s.accuracy,
        s.completeness
    );
    let report = common::read_json(&run.join("run.json"));
    assert_eq!(report["points"].as_u64(), Some(fused.len() as u64));
    assert_eq!(report["views_inferred"].as_array().unwrap().len(), 6);
    // Where inference spent its time, per part, summed over the six views: every part of the default pipeline
    // ran, and the parts add up to no more than the infer stage's wall time.
    let parts = report["inference_parts"].as_object().unwrap();
    for part in [
        "decode",
        "features",
        "census_stage1",
        "aggregation",
        "gauss_newton",
        "subpixel_refinement",
        "write_maps_previews",
    ] {
        assert!(parts[part].as_f64().unwrap() > 0.0, "{part}: {parts:?}");
    }
    let sum: f64 = parts.values().map(|v| v.as_f64().unwrap()).sum();
    let infer = report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "infer")
        .unwrap();
    assert!(
        sum <= infer["seconds"].as_f64().unwrap() * 1.01,
        "{sum} s of parts: {infer}"
    );
    // A second run reuses every view.
    let st = msder()
        .arg("reconstruct")
        .arg(&root)
        .arg("-o")
        .arg(&run)
        .arg("--quiet")
        .output()
        .unwrap();
    assert!(st.status.success());
    let report = common::read_json(&run.join("run.json"));
    assert_eq!(report["views_reused"].as_array().unwrap().len(), 6);
}

/// Issue 20: on a generated ring of 32 views in front of a black, noisy backdrop (where every depth off the objects
/// is wrong), the calibrated photometric filter (the default) keeps far fewer off-surface points than the raw
/// confidence at 0.5 (the previous default) and nearly as much of the surface. Measured with the calibration fitted
/// on noisy renders (2026-12-24): 139,351 -> 49,381 off-surface points, recall 0.8643 -> 0.8538 (tau 2); with the
/// noiseless fit before it, 87,593 and 0.8586.
#[test]
fn the_calibrated_filter_drops_backdrop_and_keeps_the_surface() {
    let d = tempfile::tempdir().unwrap();
    let (root, run) = (d.path().join("scene"), d.path().join("run"));
    common::run_ok(
        msder()
            .args([
                "synth",
                "--preset",
                "dark-ring",
                "--views",
                "32",
                "--size",
                "320x256",
            ])
            .args(["--seed", "5", "--out"])
            .arg(&root),
    );
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(&root)
            .arg("-o")
            .arg(&run)
            .arg("--quiet"),
    );
    let raw_config = d.path().join("raw.toml");
    std::fs::write(
        &raw_config,
        "[fusion]\ncalibrated = false\nconf_threshold = 0.5\n",
    )
    .unwrap();
    let scores = |config: Option<&Path>, tag: &str| {
        let ply = d.path().join(format!("{tag}.ply"));
        let mut fuse = msder();
        fuse.arg("fuse")
            .arg(&root)
            .arg("--depths")
            .arg(&run)
            .arg("-o")
            .arg(&ply);
        if let Some(c) = config {
            fuse.arg("--config").arg(c);
        }
        common::run_ok(&mut fuse);
        let out = d.path().join(format!("score-{tag}"));
        common::run_ok(
            msder()
                .args(["score", "tnt", "--tau", "2", "--no-downsample", "--pred"])
                .arg(&ply)
                .arg("--gt")
                .arg(root.join("gt_points.ply"))
                .arg("-o")
                .arg(&out),
        );
        let s = common::read_json(&out.join("scores.json"));
        let n = read_ply(&ply).unwrap().len() as f64;
        let (p, r) = (
            s["precision"].as_f64().unwrap(),
            s["recall"].as_f64().unwrap(),
        );
        (n * (1.0 - p), r)
    };
    let (off_raw, recall_raw) = scores(Some(&raw_config), "raw");
    let (off_calibrated, recall_calibrated) = scores(None, "calibrated");
    println!("off-surface points {off_raw:.0} -> {off_calibrated:.0}; recall {recall_raw:.4} -> {recall_calibrated:.4}");
    assert!(
        off_calibrated < 0.5 * off_raw,
        "off-surface points {off_raw} -> {off_calibrated}"
    );
    assert!(
        recall_calibrated > recall_raw - 0.015,
        "recall {recall_raw} -> {recall_calibrated}"
    );
}

#[test]
fn killed_run_resumes_to_the_same_cloud() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 6, (160, 128), 42, 1.0);
    let full = d.path().join("full");
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(&root)
            .arg("-o")
            .arg(&full)
            .arg("--quiet"),
    );
    let part = d.path().join("part");
    let mut child = msder()
        .arg("reconstruct")
        .arg(&root)
        .arg("-o")
        .arg(&part)
        .arg("--quiet")
        .spawn()
        .unwrap();
    // Kill -9 once two views are stamped done.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let done = (0..6)
            .filter(|v| part.join(format!("depth/{v:08}.stamp")).is_file())
            .count();
        if done >= 2 || std::time::Instant::now() > deadline {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // Stopped (SIGSTOP) while the refused runs below start, so that it cannot finish its last views meanwhile: at
    // 160x128 the whole test takes about 1.5 s, so the margin without it was small and shrank as inference sped up.
    // SAFETY: a plain kill(2) of our own child, which is still running (it has views left).
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGSTOP) }, 0);
    // While it runs, a second run on its folder is refused (a --views shard too), naming the one that holds it.
    for views in [None, Some("0..2")] {
        let mut second = msder();
        second
            .arg("reconstruct")
            .arg(&root)
            .arg("-o")
            .arg(&part)
            .arg("--quiet");
        if let Some(v) = views {
            second.args(["--views", v]);
        }
        let o = second.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "a second run must be refused");
        assert!(
            err.contains("being written by another msder run")
                && err.contains(&format!("pid {}", child.id())),
            "{err}"
        );
    }
    // And so is a fusion of the folder it is writing.
    let o = msder()
        .arg("fuse")
        .arg(&root)
        .arg("--depths")
        .arg(&part)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("being written by another msder run"),
        "{err}"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !part.join("fused.ply").exists(),
        "the run finished before it was killed"
    );
    // No temporary or half-written files are mistaken for outputs, and the killed run's lock is gone with it:
    // rerun finishes the job.
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(&root)
            .arg("-o")
            .arg(&part)
            .arg("--quiet"),
    );
    let report = common::read_json(&part.join("run.json"));
    assert!(!report["views_reused"].as_array().unwrap().is_empty());
    assert_eq!(
        std::fs::read(full.join("fused.ply")).unwrap(),
        std::fs::read(part.join("fused.ply")).unwrap()
    );
}

#[test]
fn bad_input_is_a_one_line_error() {
    let d = tempfile::tempdir().unwrap();
    // Neither layout.
    let st = msder()
        .arg("reconstruct")
        .arg(d.path())
        .arg("-o")
        .arg(d.path().join("o"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("neither"), "{err}");
    // Images missing for some cams.
    let root = common::dtu_scene(d.path(), 3, (96, 64), 43, 1.0);
    std::fs::remove_file(root.join("images/00000002.png")).unwrap();
    let st = msder()
        .arg("reconstruct")
        .arg(&root)
        .arg("-o")
        .arg(d.path().join("o"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("00000002"), "{err}");
    // A model file of another architecture.
    let root = common::dtu_scene(&d.path().join("b"), 3, (96, 64), 44, 1.0);
    let other = d.path().join("other.safetensors");
    let arch = msder::mvs::Architecture {
        stage1_planes: 16,
        ..Default::default()
    };
    msder::mvs::Weights::random(&arch, 1)
        .unwrap()
        .save(&other)
        .unwrap();
    let st = msder()
        .arg("reconstruct")
        .arg(&root)
        .arg("-o")
        .arg(d.path().join("o2"))
        .arg("--model")
        .arg(&other)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("other.safetensors") && err.contains("architecture"),
        "{err}"
    );
    assert!(!d.path().join("o2/fused.ply").exists());
    // An unwritable output folder (a file stands where the folder should be).
    let blocker = d.path().join("blocker");
    std::fs::write(&blocker, b"x").unwrap();
    let st = msder()
        .arg("reconstruct")
        .arg(&root)
        .arg("-o")
        .arg(blocker.join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("blocker"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn real_scenes_reconstruct() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    let d = tempfile::tempdir().unwrap();
    // Downsized so the suite stays within CI's time; dtu_scan65 uses a subset of its views.
    for (name, views, max_dim) in [
        ("templeSparseRing", None, 320),
        ("dinoSparseRing", None, 320),
        ("dtu_scan65", Some("20..26"), 400),
    ] {
        let out = d.path().join(name);
        let mut cmd = msder();
        cmd.arg("reconstruct")
            .arg(data.join(name))
            .arg("-o")
            .arg(&out)
            .arg("--quiet")
            .arg("--max-dim")
            .arg(max_dim.to_string());
        if let Some(v) = views {
            cmd.arg("--views").arg(v);
        }
        let st = cmd.output().unwrap();
        assert!(
            st.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&st.stderr)
        );
        println!(
            "{name}: done ({})",
            if out.join("fused.ply").is_file() {
                "fused"
            } else {
                "depth only"
            }
        );
    }
}

/// `infer --complete` on a generated rectified pair: the completed map is dense (every GT pixel has a depth,
/// including the left border whose matches lie outside the right image) and has fewer bad pixels than the
/// network's own map (2 px of disparity, as eval-depth counts them).
#[test]
fn stereo_pair_completes_to_a_dense_map() {
    let (_dir, root, _) = common::generated_scene(Preset::Stereo, 2, 77);
    let run = root.parent().unwrap().join("run");
    common::run_ok(
        msder()
            .arg("infer")
            .arg(&root)
            .arg("-o")
            .arg(&run)
            .arg("--complete")
            .arg("--model")
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/msder-synth.safetensors")),
    );
    let scene = msder::scene::Scene::load(&root).unwrap();
    let (c0, c1) = (&scene.views[0].camera, &scene.views[1].camera);
    let fb = c0.k[(0, 0)] * (c0.center() - c1.center()).norm();
    let gt = msder::io::read_pfm(&root.join("gt_depth/00000000.pfm")).unwrap();
    let raw = msder::io::read_pfm(&run.join("depth/00000000.pfm")).unwrap();
    let dense = msder::io::read_pfm(&run.join("depth_dense/00000000.pfm")).unwrap();
    let bad = |d: &[f32]| msder::mvs::eval::stereo_errors(d, &gt.data, fb).1;
    assert!(dense.data.iter().all(|d| *d > 0.0 && d.is_finite()));
    let (b_raw, b_dense) = (bad(&raw.data), bad(&dense.data));
    eprintln!(
        "bad 2px: network {:.2}%, completed {:.2}%",
        100.0 * b_raw,
        100.0 * b_dense
    );
    assert!(b_dense < b_raw, "completed {b_dense} vs network {b_raw}");
}
