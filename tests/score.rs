//! Scoring on clouds with known answers, the CLI outputs, and bad input.

mod common;

use msder::io::{write_ply, PointCloud};
use msder::score::{dtu, tnt};
use std::process::Command;

fn plane(n: usize, step: f64, z: f64) -> Vec<[f64; 3]> {
    (0..n * n)
        .map(|i| [(i % n) as f64 * step, (i / n) as f64 * step, z])
        .collect()
}

/// DTU scores without masks, box or downsampling.
fn unmasked_dtu(pred: &[[f64; 3]], gt: &[[f64; 3]]) -> dtu::DtuScores {
    let masks = dtu::DtuMasks {
        obs: None,
        bbox: None,
        plane: None,
    };
    let params = dtu::DtuParams {
        downsample: 0.0,
        ..Default::default()
    };
    dtu::score(pred, gt, &masks, &params).scores
}

#[test]
fn shifted_plane_has_the_shift_as_error() {
    let gt = plane(100, 0.5, 0.0);
    let pred = plane(100, 0.5, 0.3);
    let s = unmasked_dtu(&pred, &gt);
    assert!(
        (s.accuracy - 0.3).abs() < 1e-12
            && (s.completeness - 0.3).abs() < 1e-12
            && (s.overall - 0.3).abs() < 1e-12
    );
    let t = tnt::score(&pred, &gt, 0.5, None, false).scores;
    assert_eq!((t.precision, t.recall, t.fscore), (1.0, 1.0, 1.0));
    let t = tnt::score(&pred, &gt, 0.2, None, false).scores;
    assert_eq!((t.precision, t.recall, t.fscore), (0.0, 0.0, 0.0));
    // Half the prediction missing: recall about one half, precision 1.
    let half: Vec<[f64; 3]> = pred.iter().filter(|p| p[0] < 25.0).copied().collect();
    let t = tnt::score(&half, &gt, 0.5, None, false).scores;
    assert_eq!(t.precision, 1.0);
    assert!((t.recall - 0.5).abs() < 0.02, "{}", t.recall);
    assert!((t.fscore - 2.0 * t.recall / (1.0 + t.recall)).abs() < 1e-12);
}

#[test]
fn distances_beyond_max_dist_are_dropped_and_box_cuts() {
    let gt = plane(50, 1.0, 0.0);
    let mut pred = plane(50, 1.0, 0.1);
    pred.push([25.0, 25.0, 100.0]);
    let s = unmasked_dtu(&pred, &gt);
    assert!((s.accuracy - 0.1).abs() < 1e-9, "{}", s.accuracy);
    assert_eq!(s.accuracy_points, 2500);
    let boxed = dtu::DtuMasks {
        obs: None,
        bbox: Some([[0.0, 0.0, -1.0], [10.0, 10.0, 1.0]]),
        plane: Some([0.0, 0.0, 1.0, 0.5]),
    };
    let s = dtu::score(
        &pred,
        &gt,
        &boxed,
        &dtu::DtuParams {
            downsample: 0.0,
            patch: 0.0,
            ..Default::default()
        },
    )
    .scores;
    assert_eq!(s.pred_in_box, 100);
    assert_eq!(s.gt_above_plane, 2500);
}

#[test]
fn cli_writes_scores_clouds_and_plot_and_rejects_bad_clouds() {
    let d = tempfile::tempdir().unwrap();
    let gp = d.path().join("gt.ply");
    let pp = d.path().join("pred.ply");
    write_ply(&gp, &PointCloud::from_positions(plane(60, 0.5, 0.0))).unwrap();
    write_ply(&pp, &PointCloud::from_positions(plane(60, 0.5, 0.2))).unwrap();
    let bin = env!("CARGO_BIN_EXE_msder");
    let out = d.path().join("tnt");
    common::run_ok(
        Command::new(bin)
            .args(["score", "tnt", "--tau", "0.5", "--pred"])
            .arg(&pp)
            .arg("--gt")
            .arg(&gp)
            .arg("-o")
            .arg(&out),
    );
    let json = common::read_json(&out.join("scores.json"));
    assert_eq!(json["fscore"].as_f64(), Some(1.0));
    for f in ["precision_errors.ply", "recall_errors.ply", "curves.png"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let out = d.path().join("dtu");
    common::run_ok(
        Command::new(bin)
            .args(["score", "dtu", "--pred"])
            .arg(&pp)
            .arg("--gt")
            .arg(&gp)
            .arg("-o")
            .arg(&out),
    );
    let json = common::read_json(&out.join("scores.json"));
    assert!((json["accuracy"].as_f64().unwrap() - 0.2).abs() < 1e-6);
    assert!(
        out.join("accuracy_errors.ply").is_file() && out.join("completeness_errors.ply").is_file()
    );
    // Empty and NaN clouds: clear errors naming the file.
    let empty = d.path().join("empty.ply");
    write_ply(&empty, &PointCloud::default()).unwrap();
    let st = Command::new(bin)
        .args(["score", "tnt", "--tau", "1", "--pred"])
        .arg(&empty)
        .arg("--gt")
        .arg(&gp)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("empty.ply") && err.contains("empty"),
        "{err}"
    );
    let nan = d.path().join("nan.ply");
    write_ply(
        &nan,
        &PointCloud::from_positions(vec![[0.0, 0.0, 0.0], [f64::NAN, 1.0, 1.0]]),
    )
    .unwrap();
    let st = Command::new(bin)
        .args(["score", "dtu", "--pred"])
        .arg(&nan)
        .arg("--gt")
        .arg(&gp)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("nan.ply") && err.contains("non-finite"),
        "{err}"
    );
    // A box that holds no prediction: defined result (NaN accuracy) and a warning, not a crash.
    let st = common::run_ok(
        Command::new(bin)
            .args([
                "score",
                "dtu",
                "--bbox",
                "1000,1000,1000,1001,1001,1001",
                "--pred",
            ])
            .arg(&pp)
            .arg("--gt")
            .arg(&gp)
            .arg("-o")
            .arg(&out),
    );
    assert!(String::from_utf8_lossy(&st.stderr).contains("undefined"));
}
