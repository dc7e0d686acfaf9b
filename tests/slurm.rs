//! `msder reconstruct --slurm` against a real Slurm (`bash scripts/slurm-local.sh start`, which `.ci/run` does;
//! skipped with a message when no Slurm answers): a 4-task array fuses the same bytes as one process, a cancelled
//! task is redone alone, a failing task names its view and file and fusion does not run; and split fusion merged
//! equals unsplit fusion (no Slurm needed).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn msder() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_msder"));
    if let Some(conf) = slurm_conf() {
        c.env("SLURM_CONF", conf);
    }
    c
}

/// The Slurm config clients use: SLURM_CONF, else the private cluster's.
fn slurm_conf() -> Option<PathBuf> {
    std::env::var_os("SLURM_CONF")
        .map(PathBuf::from)
        .or_else(|| Some(PathBuf::from("/tmp/msder-slurm/slurm.conf")).filter(|p| p.is_file()))
}

/// Whether a Slurm answers with a usable node; says why not otherwise.
fn slurm_up() -> bool {
    let mut c = Command::new("sinfo");
    c.args(["-h", "-o", "%T"]);
    if let Some(conf) = slurm_conf() {
        c.env("SLURM_CONF", conf);
    }
    let up = c.output().is_ok_and(|o| {
        o.status.success()
            && String::from_utf8_lossy(&o.stdout)
                .lines()
                .any(|l| ["idle", "mixed", "allocated"].contains(&l.trim()))
    });
    if !up {
        eprintln!("skipped: no Slurm answers (start one with `bash scripts/slurm-local.sh start`)");
    }
    up
}

fn single_process(root: &Path, out: &Path) -> Vec<u8> {
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg(root)
            .arg("-o")
            .arg(out)
            .arg("--quiet"),
    );
    std::fs::read(out.join("fused.ply")).unwrap()
}

fn slurm_cmd(root: &Path, out: &Path, tasks: usize, wait: bool) -> Command {
    let mut c = msder();
    c.arg("reconstruct").arg(root).arg("-o").arg(out).args([
        "--slurm",
        "--tasks",
        &tasks.to_string(),
        "--quiet",
    ]);
    if wait {
        c.arg("--wait");
    }
    c
}

fn jobs(out: &Path) -> serde_json::Value {
    common::read_json(&out.join("slurm/jobs.json"))
}

/// Job states Slurm still lists for these ids.
fn squeue(ids: &str) -> Vec<(String, String)> {
    let mut c = Command::new("squeue");
    c.args(["-h", "-o", "%i|%T", "-j", ids]);
    if let Some(conf) = slurm_conf() {
        c.env("SLURM_CONF", conf);
    }
    let o = c.output().unwrap();
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter_map(|l| {
            l.split_once('|')
                .map(|(a, b)| (a.to_string(), b.to_string()))
        })
        .collect()
}

fn wait_until_gone(ids: &str) {
    for _ in 0..600 {
        if squeue(ids).is_empty() {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    panic!("jobs {ids} still queued after 2 minutes");
}

#[test]
fn a_four_task_array_fuses_the_same_bytes_as_one_process() {
    if !slurm_up() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 12, (160, 128), 81, 4.0);
    let expected = single_process(&root, &d.path().join("single"));
    let out = d.path().join("cluster");
    // --dry-run writes the scripts and submits nothing.
    let o = common::run_ok(slurm_cmd(&root, &out, 4, false).arg("--dry-run"));
    assert!(String::from_utf8_lossy(&o.stdout).contains("nothing submitted"));
    let script = std::fs::read_to_string(out.join("slurm/depth.sbatch")).unwrap();
    assert!(
        script.contains("#SBATCH --array=0-3") && script.contains("--views 9..12 --stage depth")
    );
    assert!(!out.join("slurm/jobs.json").exists());
    common::run_ok(&mut slurm_cmd(&root, &out, 4, true));
    assert!(
        std::fs::read(out.join("fused.ply")).unwrap() == expected,
        "fused.ply differs from one process's"
    );
    let run = common::read_json(&out.join("run.json"));
    assert_eq!(run["stage"], "fuse");
    let tasks = run["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 4);
    let mut inferred: Vec<u64> = tasks
        .iter()
        .flat_map(|t| {
            t["views_inferred"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
        })
        .collect();
    inferred.sort();
    assert_eq!(inferred, (0..12).collect::<Vec<_>>());
    assert!(tasks
        .iter()
        .all(|t| t["slurm_job"].as_str().is_some_and(|j| j.contains('_'))
            && t["host"].as_str().is_some_and(|h| !h.is_empty())
            && t["peak_rss_mb"].as_f64().is_some()));
    // Once everything is done, the same command has nothing to submit.
    let o = common::run_ok(&mut slurm_cmd(&root, &out, 4, true));
    assert!(String::from_utf8_lossy(&o.stdout).contains("nothing to submit"));
}

#[test]
fn a_cancelled_task_is_redone_alone_and_the_result_is_the_same() {
    if !slurm_up() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    // Four views of 640x512 per task, and task 1 is cancelled once its first view is stamped done: the cancel then
    // lands with three views left, however fast inference is. (Cancelling once squeue said RUNNING raced the work:
    // a loaded CI machine reported the task running only as it finished its last view, at 320x256, on 2026-12-21 at
    // 480x384 once inference had become several times faster, and on 2026-12-23 at 640x512, in the first CI run after
    // census stage 2 became faster; nothing was then left to resubmit.)
    let root = common::dtu_scene(d.path(), 12, (640, 512), 82, 4.0);
    let expected = single_process(&root, &d.path().join("single"));
    let out = d.path().join("cluster");
    common::run_ok(&mut slurm_cmd(&root, &out, 3, false));
    let j = jobs(&out);
    let array = j["array_job"].as_str().unwrap().to_string();
    let fusion = j["fusion_jobs"][0].as_str().unwrap().to_string();
    let task1: Vec<u64> = j["tasks"][1]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s["start"].as_u64().unwrap()..s["end"].as_u64().unwrap())
        .collect();
    assert!(task1.len() >= 2, "task 1 has views {task1:?}");
    let one_done = || {
        task1
            .iter()
            .any(|v| out.join("depth").join(format!("{v:08}.stamp")).exists())
    };
    // Cancel task 1 once one of its views is done.
    let task = format!("{array}_1");
    let mut cancelled = false;
    for _ in 0..2400 {
        if one_done() {
            let mut c = Command::new("scancel");
            c.arg(&task);
            if let Some(conf) = slurm_conf() {
                c.env("SLURM_CONF", conf);
            }
            assert!(c.status().unwrap().success());
            cancelled = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert!(cancelled, "no view of task 1 was done within 2 minutes");
    wait_until_gone(&format!("{array},{fusion}"));
    assert!(
        !out.join("fused.ply").exists(),
        "fusion must not run on an incomplete scene"
    );
    // The same command again: only task 1's unfinished views are submitted, and the cloud is the same.
    common::run_ok(&mut slurm_cmd(&root, &out, 4, true));
    let again: Vec<u64> = jobs(&out)["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|t| t.as_array().unwrap().clone())
        .flat_map(|s| s["start"].as_u64().unwrap()..s["end"].as_u64().unwrap())
        .collect();
    println!("task 1 had views {task1:?}; resubmitted {again:?}");
    assert!(
        !again.is_empty() && again.iter().all(|v| task1.contains(v)),
        "{again:?} vs {task1:?}"
    );
    assert!(std::fs::read(out.join("fused.ply")).unwrap() == expected);
}

#[test]
fn a_failing_task_names_its_view_and_file_and_fusion_does_not_run() {
    if !slurm_up() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 8, (160, 128), 83, 4.0);
    // Cut short: its header (and size) still reads, so the scene loads and the task fails on decoding it.
    let bad = root.join("images/00000005.png");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let out = d.path().join("cluster");
    let o = slurm_cmd(&root, &out, 4, true).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("00000005.png") && err.contains("depth task"),
        "{err}"
    );
    assert!(
        err.contains("did not run") && err.contains("without depth"),
        "{err}"
    );
    // The tasks that failed say which view they were inferring.
    assert!(err.contains("error: view "), "{err}");
    assert!(!out.join("fused.ply").exists());
}

#[test]
fn split_fusion_merged_is_unsplit_fusion_byte_for_byte() {
    let d = tempfile::tempdir().unwrap();
    let root = common::dtu_scene(d.path(), 6, (160, 128), 84, 4.0);
    let run = d.path().join("run");
    let unsplit = single_process(&root, &run);
    let mut parts = Vec::new();
    for (k, views) in ["0..2", "2..3", "3..6"].iter().enumerate() {
        let part = d.path().join(format!("part{k}.ply"));
        common::run_ok(
            msder()
                .arg("fuse")
                .arg(&root)
                .arg("--depths")
                .arg(&run)
                .args(["--views", views, "-o"])
                .arg(&part),
        );
        parts.push(part);
    }
    let merged = d.path().join("merged.ply");
    common::run_ok(
        msder()
            .arg("fuse")
            .arg("--merge")
            .args(&parts)
            .arg("-o")
            .arg(&merged),
    );
    assert!(
        std::fs::read(&merged).unwrap() == unsplit,
        "merged parts differ from the unsplit fusion"
    );
    // A part cut short is refused, naming it.
    let bytes = std::fs::read(&parts[1]).unwrap();
    std::fs::write(&parts[1], &bytes[..bytes.len() - 7]).unwrap();
    let o = msder()
        .arg("fuse")
        .arg("--merge")
        .args(&parts)
        .arg("-o")
        .arg(&merged)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("part1.ply") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn several_scenes_share_one_array_and_fuse_each() {
    if !slurm_up() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let scenes = d.path().join("scenes");
    let mut expected = Vec::new();
    for (k, name) in ["a", "b"].iter().enumerate() {
        let dir = d.path().join(format!("tmp-{name}"));
        let root = common::dtu_scene(&dir, 4, (160, 128), 90 + k as u64, 4.0);
        let dest = scenes.join(name);
        std::fs::create_dir_all(&scenes).unwrap();
        std::fs::rename(&root, &dest).unwrap();
        expected.push(single_process(
            &dest,
            &d.path().join(format!("single-{name}")),
        ));
    }
    let out = d.path().join("cluster");
    common::run_ok(
        msder()
            .arg("reconstruct")
            .arg("--scenes")
            .arg(&scenes)
            .arg("-o")
            .arg(&out)
            .args(["--slurm", "--tasks", "3", "--wait", "--quiet"]),
    );
    let j = jobs(&out.join("a"));
    assert_eq!(
        j["fusion_jobs"].as_array().unwrap().len(),
        2,
        "one fusion job per scene"
    );
    assert_eq!(
        j["tasks"].as_array().unwrap().len(),
        3,
        "one array over both scenes' 8 views"
    );
    for (name, bytes) in ["a", "b"].iter().zip(&expected) {
        assert!(
            std::fs::read(out.join(name).join("fused.ply")).unwrap() == *bytes,
            "scene {name}"
        );
    }
}
