//! Faults: a full disk (a file-size limit, which the kernel reports as EFBIG where a full disk is ENOSPC: the same
//! path through our writers), leftovers of a crash (a truncated map, a stamp without its map, a temporary file of a
//! killed run), and Ctrl-C / SIGTERM. Each asserts the message, that earlier output is untouched, and that the
//! finished result is byte-identical to an uninterrupted run.

mod common;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;

fn msder() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msder"))
}

fn reconstruct(root: &Path, out: &Path) -> Command {
    let mut c = msder();
    c.arg("reconstruct")
        .arg(root)
        .arg("-o")
        .arg(out)
        .arg("--quiet");
    c
}

/// `msder fuse ROOT --depths RUN -o OUT`.
fn fuse_command(root: &Path, run: &Path, out: &Path) -> Command {
    let mut c = msder();
    c.arg("fuse")
        .arg(root)
        .arg("--depths")
        .arg(run)
        .arg("-o")
        .arg(out);
    c
}

/// Every file under `dir` (relative path, bytes).
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

fn temporaries(dir: &Path) -> Vec<PathBuf> {
    snapshot(dir)
        .into_iter()
        .map(|(p, _)| p)
        .filter(|p| p.file_name().unwrap().to_string_lossy().contains(".tmp"))
        .collect()
}

/// Runs `cmd` as if its disk were full past `bytes` per file: RLIMIT_FSIZE makes a write past it fail with EFBIG
/// (SIGXFSZ ignored), which our writers treat like ENOSPC.
fn limit_file_size(cmd: &mut Command, bytes: usize) {
    let limit = bytes as libc::rlim_t;
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let rl = libc::rlimit {
                rlim_cur: limit,
                rlim_max: limit,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &rl) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// The limited command fails, without a panic, saying the disk is full and naming `file`.
fn assert_disk_full(cmd: &mut Command, file: &str) -> String {
    let o = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the run must fail: {err}");
    assert!(
        err.contains(file) && err.contains("the disk is full"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    err.into_owned()
}

/// A file whose bytes are those of the JSON `path` without its run-dependent timing fields.
fn json_without_times(path: &Path) -> serde_json::Value {
    let mut v = common::read_json(path);
    for key in ["seconds", "timings", "started", "finished"] {
        v.as_object_mut().unwrap().remove(key);
    }
    v
}

#[test]
fn a_full_disk_stops_with_a_clear_error_and_the_same_command_finishes_later() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 5, (160, 128), 71, 4.0);
    let uninterrupted = d.path().join("uninterrupted");
    common::run_ok(&mut reconstruct(&root, &uninterrupted));
    let expected = std::fs::read(uninterrupted.join("fused.ply")).unwrap();
    // A limit between the largest other file (a map, 82 KB) and the fused cloud (200 KB): the disk "fills up"
    // while the cloud is written, after every view's maps.
    let largest_other = snapshot(&uninterrupted)
        .iter()
        .filter(|(p, _)| p != Path::new("fused.ply"))
        .map(|(_, b)| b.len())
        .max()
        .unwrap();
    assert!(
        largest_other < expected.len(),
        "{largest_other} vs {}",
        expected.len()
    );
    let limit = (largest_other + expected.len()) / 2;
    let out = d.path().join("run");
    let mut limited = reconstruct(&root, &out);
    limit_file_size(&mut limited, limit);
    assert_disk_full(&mut limited, "fused.ply");
    assert!(!out.join("fused.ply").exists(), "no half-written cloud");
    assert!(temporaries(&out).is_empty(), "{:?}", temporaries(&out));
    // What was finished before is whole: every view's maps are kept, and the rerun infers none again.
    let before = snapshot(&out.join("depth"));
    common::run_ok(&mut reconstruct(&root, &out));
    let report = common::read_json(&out.join("run.json"));
    assert_eq!(
        report["views_inferred"].as_array().unwrap().len(),
        0,
        "{report}"
    );
    assert_eq!(snapshot(&out.join("depth")), before);
    assert!(std::fs::read(out.join("fused.ply")).unwrap() == expected);
}

#[test]
fn leftovers_of_a_crash_are_detected_and_redone_never_used() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 5, (160, 128), 72, 4.0);
    let out = d.path().join("run");
    common::run_ok(&mut reconstruct(&root, &out));
    let expected = std::fs::read(out.join("fused.ply")).unwrap();
    // A depth map cut short, a stamp whose map is gone, a confidence map cut short, and a killed run's temporary.
    let depth = |v: usize| out.join(format!("depth/{v:08}.pfm"));
    let bytes = std::fs::read(depth(1)).unwrap();
    std::fs::write(depth(1), &bytes[..bytes.len() - 100]).unwrap();
    std::fs::remove_file(depth(3)).unwrap();
    let conf = out.join("confidence/00000004.pfm");
    let bytes = std::fs::read(&conf).unwrap();
    std::fs::write(&conf, &bytes[..20]).unwrap();
    // pid 4194304 is above Linux's largest pid: certainly no live process.
    let stale = out.join("depth/.00000002.pfm.tmp4194304");
    std::fs::write(&stale, b"half a map").unwrap();
    common::run_ok(&mut reconstruct(&root, &out));
    let report = common::read_json(&out.join("run.json"));
    let inferred: Vec<u64> = report["views_inferred"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(
        inferred,
        vec![1, 3, 4],
        "exactly the damaged views are redone"
    );
    assert!(!stale.exists(), "the stale temporary is removed");
    assert!(std::fs::read(out.join("fused.ply")).unwrap() == expected);
}

#[test]
fn ctrl_c_and_sigterm_end_cleanly_and_resume_like_kill_9() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 6, (320, 256), 73, 4.0);
    let expected = {
        let out = d.path().join("uninterrupted");
        common::run_ok(&mut reconstruct(&root, &out));
        std::fs::read(out.join("fused.ply")).unwrap()
    };
    for (signal, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM")] {
        let out = d.path().join(name);
        let child = reconstruct(&root, &out)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        while !out.join("depth/00000001.stamp").is_file() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        // SAFETY: a plain kill(2) of our own child.
        assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name}: the run must stop");
        assert!(err.contains("interrupted"), "{name}: {err}");
        assert!(
            !out.join("fused.ply").exists(),
            "{name}: stopped before fusing"
        );
        assert!(
            temporaries(&out).is_empty(),
            "{name}: {:?}",
            temporaries(&out)
        );
        common::run_ok(&mut reconstruct(&root, &out));
        let report = common::read_json(&out.join("run.json"));
        assert!(
            !report["views_reused"].as_array().unwrap().is_empty(),
            "{name}: finished views are kept"
        );
        assert!(
            std::fs::read(out.join("fused.ply")).unwrap() == expected,
            "{name}"
        );
    }
}

#[test]
fn a_full_disk_stops_infer_fuse_and_score_keeping_earlier_output() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 4, (160, 128), 74, 4.0);
    let infer = |out: &Path, views: Option<&str>| {
        let mut c = msder();
        c.arg("infer").arg(&root).arg("-o").arg(out);
        if let Some(v) = views {
            c.args(["--views", v]);
        }
        c
    };
    let maps = |out: &Path| {
        let mut s = snapshot(&out.join("depth"));
        s.extend(snapshot(&out.join("confidence")));
        s
    };
    let full = d.path().join("uninterrupted");
    common::run_ok(&mut infer(&full, None));

    // infer (which recomputes every view it is given): views 0 and 1 were inferred earlier; the disk fills at the
    // first map it writes (a map is 82 KB). Every map there afterwards is whole: the earlier ones kept, none cut.
    let run = d.path().join("run");
    common::run_ok(&mut infer(&run, Some("0..2")));
    let earlier = maps(&run);
    let mut limited = infer(&run, None);
    limit_file_size(&mut limited, 40_000);
    assert_disk_full(&mut limited, ".pfm");
    assert!(temporaries(&run).is_empty(), "{:?}", temporaries(&run));
    let (after, whole) = (maps(&run), maps(&full));
    for (p, _) in &earlier {
        assert!(after.iter().any(|(q, _)| q == p), "{p:?} lost");
    }
    for (p, b) in &after {
        assert!(
            whole.iter().any(|(q, c)| q == p && c == b),
            "{p:?} is not whole"
        );
    }
    common::run_ok(&mut infer(&run, None));
    assert!(
        maps(&run) == maps(&full),
        "the finished maps equal an uninterrupted run's"
    );

    // fuse: an earlier cloud at the output path (of two views) stays whole when the new one does not fit.
    let fuse = |out: &Path, views: Option<&str>| {
        let mut c = fuse_command(&root, &run, out);
        if let Some(v) = views {
            c.args(["--views", v]);
        }
        c
    };
    let expected_cloud = d.path().join("expected.ply");
    common::run_ok(&mut fuse(&expected_cloud, None));
    let expected_cloud = std::fs::read(&expected_cloud).unwrap();
    let cloud = d.path().join("clouds/fused.ply");
    common::run_ok(&mut fuse(&cloud, Some("0..1")));
    let earlier_cloud = std::fs::read(&cloud).unwrap();
    assert!(earlier_cloud != expected_cloud && earlier_cloud.len() < expected_cloud.len());
    let mut limited = fuse(&cloud, None);
    limit_file_size(
        &mut limited,
        (earlier_cloud.len() + expected_cloud.len()) / 2,
    );
    assert_disk_full(&mut limited, "fused.ply");
    assert!(
        std::fs::read(&cloud).unwrap() == earlier_cloud,
        "the earlier cloud is untouched"
    );
    assert!(temporaries(&d.path().join("clouds")).is_empty());
    common::run_ok(&mut fuse(&cloud, None));
    assert!(std::fs::read(&cloud).unwrap() == expected_cloud);

    // score: an earlier score of the two-view cloud stays whole, every file of it, when the new one does not fit.
    let gt = root.join("gt_points.ply");
    let score = |pred: &Path, out: &Path| {
        let mut c = msder();
        c.args(["score", "dtu", "--pred"])
            .arg(pred)
            .arg("--gt")
            .arg(&gt)
            .arg("-o")
            .arg(out);
        c
    };
    let uninterrupted_score = d.path().join("score_uninterrupted");
    common::run_ok(&mut score(
        &d.path().join("expected.ply"),
        &uninterrupted_score,
    ));
    let scores = d.path().join("score");
    let two_views = d.path().join("two_views.ply");
    std::fs::write(&two_views, &earlier_cloud).unwrap();
    common::run_ok(&mut score(&two_views, &scores));
    let earlier_score = snapshot(&scores);
    let largest = snapshot(&uninterrupted_score)
        .iter()
        .map(|(_, b)| b.len())
        .max()
        .unwrap();
    let mut limited = score(&cloud, &scores);
    limit_file_size(&mut limited, largest / 2);
    let err = assert_disk_full(&mut limited, "_errors.ply");
    assert!(
        err.contains(&format!("{}/", scores.display())) && !err.contains(".staging"),
        "names the file the user asked for: {err}"
    );
    assert!(
        snapshot(&scores) == earlier_score,
        "the earlier scores are untouched, all of them"
    );
    common::run_ok(&mut score(&cloud, &scores));
    for (p, b) in snapshot(&uninterrupted_score) {
        if p == Path::new("scores.json") {
            let mut expected = json_without_times(&uninterrupted_score.join(&p));
            let mut got = json_without_times(&scores.join(&p));
            expected.as_object_mut().unwrap().remove("pred");
            got.as_object_mut().unwrap().remove("pred");
            assert_eq!(got, expected);
        } else {
            assert!(std::fs::read(scores.join(&p)).unwrap() == b, "{p:?}");
        }
    }
}

/// Sends `signal` to `cmd` about `after` into its run; retries earlier (to a tenth) when the command finished
/// first. Returns the stderr of an interrupted run, or None when every try finished before the signal.
fn interrupt(
    mut cmd: impl FnMut() -> Command,
    signal: i32,
    after: std::time::Duration,
) -> Option<String> {
    let mut wait = after;
    for _ in 0..4 {
        let child = cmd()
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(wait);
        // SAFETY: a plain kill(2) of our own child (it may have exited: then ESRCH, or a zombie that ignores it).
        unsafe { libc::kill(child.id() as i32, signal) };
        let o = child.wait_with_output().unwrap();
        if o.status.code() == Some(130) {
            return Some(String::from_utf8_lossy(&o.stderr).into_owned());
        }
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        wait /= 2;
    }
    None
}

#[test]
fn a_signal_during_fusion_or_scoring_ends_cleanly_and_the_rerun_is_identical() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 8, (640, 512), 75, 1.0);
    let run = d.path().join("run");
    // The maps: exact depth (fusion's work does not depend on where they came from), confidence 1.
    for v in 0..8 {
        let gt = msder::io::read_pfm(&root.join(format!("gt_depth/{v:08}.pfm"))).unwrap();
        let ones = msder::io::FloatImage::from_vec(gt.width, gt.height, vec![1.0; gt.data.len()]);
        msder::io::write_pfm(&run.join(format!("depth/{v:08}.pfm")), &gt).unwrap();
        msder::io::write_pfm(&run.join(format!("confidence/{v:08}.pfm")), &ones).unwrap();
    }
    let out = d.path().join("out");
    let fuse = || fuse_command(&root, &run, &out.join("fused.ply"));
    let score = || {
        let mut c = msder();
        c.args(["score", "dtu", "--pred"])
            .arg(out.join("fused.ply"))
            .arg("--gt")
            .arg(root.join("gt_points.ply"))
            .arg("-o")
            .arg(out.join("score"));
        c
    };
    let timed = |mut c: Command| {
        let start = std::time::Instant::now();
        common::run_ok(&mut c);
        start.elapsed()
    };
    let fuse_time = timed(fuse());
    let expected_cloud = std::fs::read(out.join("fused.ply")).unwrap();
    let score_time = timed(score());
    let expected_score: Vec<_> = snapshot(&out.join("score"))
        .into_iter()
        .filter(|(p, _)| p != Path::new("scores.json"))
        .collect();
    std::fs::remove_dir_all(&out).unwrap();
    for (signal, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM")] {
        // Fusion: no temporary, and no cloud unless it is whole (the signal may land after its rename); the rerun
        // writes the same cloud.
        if let Some(err) = interrupt(fuse, signal, fuse_time / 2) {
            assert!(err.contains("interrupted"), "{name}: {err}");
            assert!(
                !out.join("fused.ply").exists()
                    || std::fs::read(out.join("fused.ply")).unwrap() == expected_cloud,
                "{name}: a stopped fusion leaves no cloud or a whole one"
            );
            assert!(
                !out.is_dir() || temporaries(&out).is_empty(),
                "{name}: {:?}",
                temporaries(&out)
            );
        } else {
            eprintln!("{name}: fusion finished before every signal ({fuse_time:?} uninterrupted)");
        }
        common::run_ok(&mut fuse());
        assert!(
            std::fs::read(out.join("fused.ply")).unwrap() == expected_cloud,
            "{name}"
        );
        // Scoring: an earlier score of the same cloud stays whole (its files all old, or, where the signal landed
        // after the commit, all new: the same clouds, and a scores.json that parses), and no staging folder is left.
        common::run_ok(&mut score());
        let clouds = |dir: &Path| -> Vec<_> {
            snapshot(dir)
                .into_iter()
                .filter(|(p, _)| p != Path::new("scores.json"))
                .collect()
        };
        let before = clouds(&out.join("score"));
        if let Some(err) = interrupt(score, signal, score_time / 2) {
            assert!(err.contains("interrupted"), "{name}: {err}");
            assert!(
                clouds(&out.join("score")) == before,
                "{name}: the earlier score is whole"
            );
            common::read_json(&out.join("score/scores.json"));
            let left: Vec<_> = std::fs::read_dir(out.join("score"))
                .map(|r| r.filter_map(|e| e.ok()).map(|e| e.file_name()).collect())
                .unwrap_or_default();
            assert!(
                left.iter().all(|n| !n.to_string_lossy().contains(".tmp")),
                "{name}: {left:?}"
            );
        } else {
            eprintln!(
                "{name}: scoring finished before every signal ({score_time:?} uninterrupted)"
            );
        }
        common::run_ok(&mut score());
        let got: Vec<_> = snapshot(&out.join("score"))
            .into_iter()
            .filter(|(p, _)| p != Path::new("scores.json"))
            .collect();
        assert!(got == expected_score, "{name}");
        std::fs::remove_dir_all(&out).unwrap();
    }
}
