//! Past one machine: `msder reconstruct --slurm` writes batch scripts and submits them to Slurm (we use the batch
//! scheduler clusters have rather than writing one): a job array of depth tasks, each `msder reconstruct ... --views
//! a..b --stage depth` on its share of the views that lack depth (shares balanced by pixels), and per scene a fusion
//! job (`--stage fuse`) that depends on the array (`afterok`, and is dropped when a task fails). `--wait` follows
//! them. Finished views are stamped by the tasks themselves, so the same command after a failure, a time limit or
//! `scancel` submits only the views still missing. Everything is in `OUT/slurm/`: the scripts, the tasks' logs and
//! reports, and `jobs.json` (the submitted ids).

use crate::config::PipelineConfig;
use crate::error::{write_atomic, Error, Result};
use crate::pipeline::{view_done, view_stamp, ModelSource};
use crate::scene::Scene;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

/// What `--slurm` was asked for.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    /// Depth tasks in the array (at most one per missing view).
    pub tasks: usize,
    pub partition: Option<String>,
    /// Time limit of each job (Slurm's `--time`, for example `2:00:00`).
    pub time: Option<String>,
    /// More `#SBATCH` arguments for every job (for example `--cpus-per-task=8`).
    pub sbatch_args: Vec<String>,
    /// Write the scripts, submit nothing.
    pub dry_run: bool,
    /// Follow the jobs until every fusion job has ended; fail if one did not complete.
    pub wait: bool,
}

/// One scene of a cluster run and where its outputs go.
#[derive(Clone, Debug)]
pub struct SceneRun {
    pub scene: PathBuf,
    pub out: PathBuf,
}

/// What every task's command line carries over from the submitting command (the config fingerprint then agrees).
#[derive(Clone, Debug, Default)]
pub struct TaskArgs {
    pub config: Option<PathBuf>,
    pub model: Option<PathBuf>,
    pub max_dim: Option<u32>,
}

/// A share of one depth task: views `range` of scene `scene` (an index into the scenes).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Share {
    pub scene: usize,
    pub start: usize,
    pub end: usize,
}

/// The submitted jobs (`OUT/slurm/jobs.json`, in every scene's folder).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Submission {
    /// The depth array's job id (None where every view had depth already).
    pub array_job: Option<String>,
    /// One fusion job per scene, in scene order.
    pub fusion_jobs: Vec<String>,
    /// Per array task, its shares.
    pub tasks: Vec<Vec<Share>>,
    pub scenes: Vec<String>,
    pub outs: Vec<String>,
    pub scripts: Vec<String>,
}

impl Submission {
    /// The array's id (if any) and the fusion jobs' ids.
    pub fn job_ids(&self) -> Vec<String> {
        self.array_job
            .iter()
            .chain(&self.fusion_jobs)
            .cloned()
            .collect()
    }
}

/// Splits the views with `pixels` (in order) into at most `tasks` contiguous groups of about equal pixel counts.
pub fn balance(pixels: &[(usize, u64)], tasks: usize) -> Vec<Vec<usize>> {
    let tasks = tasks.clamp(1, pixels.len().max(1));
    let total: u64 = pixels.iter().map(|p| p.1).sum();
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); tasks];
    let mut acc = 0u64;
    for (k, &(v, px)) in pixels.iter().enumerate() {
        // The group whose pixel interval holds this view's middle; never leave a later group empty.
        let mid = acc as f64 + px as f64 / 2.0;
        let mut g = ((mid / total.max(1) as f64) * tasks as f64) as usize;
        let remaining_views = pixels.len() - k;
        let remaining_groups = tasks.saturating_sub(g);
        if remaining_groups > remaining_views {
            g = tasks - remaining_views;
        }
        groups[g.min(tasks - 1)].push(v);
        acc += px;
    }
    groups.retain(|g| !g.is_empty());
    groups
}

/// Consecutive views as `start..end` ranges.
pub fn ranges(views: &[usize]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for &v in views {
        match out.last_mut() {
            Some((_, end)) if *end == v => *end = v + 1,
            _ => out.push((v, v + 1)),
        }
    }
    out
}

/// A shell word that means exactly `s`.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn qp(p: &Path) -> String {
    quote(&p.display().to_string())
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).map_err(|e| Error::io(p, e))
}

/// The views of a scene that have no depth with this config and model.
pub fn missing_views(
    scene: &Scene,
    out: &Path,
    cfg: &PipelineConfig,
    model: &ModelSource,
) -> Result<Vec<usize>> {
    let (_, model_fp, _) = model.load()?;
    let stamp = view_stamp(cfg, model_fp);
    Ok((0..scene.len())
        .filter(|&v| !view_done(out, v, &stamp))
        .collect())
}

fn sbatch_header(name: &str, log: &Path, opts: &SlurmOptions) -> String {
    let mut s = format!("#!/bin/bash\n# Written by `msder reconstruct --slurm`.\n#SBATCH --job-name={name}\n#SBATCH --output={}\n", log.display());
    if let Some(p) = &opts.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(t) = &opts.time {
        s += &format!("#SBATCH --time={t}\n");
    }
    for a in &opts.sbatch_args {
        s += &format!("#SBATCH {a}\n");
    }
    s
}

/// Each job uses the CPUs Slurm gave it, not every core of the node.
const THREADS: &str =
    "export RAYON_NUM_THREADS=\"${SLURM_CPUS_PER_TASK:-${SLURM_CPUS_ON_NODE:-1}}\"\n";

fn task_flags(args: &TaskArgs) -> String {
    let mut s = String::new();
    if let Some(c) = &args.config {
        s += &format!(" --config {}", qp(c));
    }
    if let Some(m) = &args.model {
        s += &format!(" --model {}", qp(m));
    }
    if let Some(d) = args.max_dim {
        s += &format!(" --max-dim {d}");
    }
    s
}

/// The slurm folder of a run (its scripts, logs, reports and jobs.json).
pub fn slurm_dir(out: &Path) -> PathBuf {
    out.join("slurm")
}

/// Writes the scripts for `runs` and submits them (unless `dry_run`). Returns what was submitted; None where
/// nothing is left to do (every view has depth and every scene is fused).
pub fn submit(
    runs: &[SceneRun],
    cfg: &PipelineConfig,
    model: &ModelSource,
    args: &TaskArgs,
    opts: &SlurmOptions,
) -> Result<Option<Submission>> {
    let exe = std::env::current_exe()
        .map_err(|e| Error::Other(format!("cannot find the msder binary: {e}")))?;
    let args = TaskArgs {
        config: args.config.as_deref().map(absolute).transpose()?,
        model: args.model.as_deref().map(absolute).transpose()?,
        max_dim: args.max_dim,
    };
    let runs: Vec<SceneRun> = runs
        .iter()
        .map(|r| {
            Ok(SceneRun {
                scene: absolute(&r.scene)?,
                out: absolute(&r.out)?,
            })
        })
        .collect::<Result<_>>()?;
    // Per scene: what is missing, and its pixels (shares are balanced by pixels, not by counts).
    let mut pixels: Vec<(usize, u64)> = Vec::new();
    let mut keys: Vec<(usize, usize)> = Vec::new();
    let mut to_fuse = Vec::new();
    for (i, r) in runs.iter().enumerate() {
        let scene = Scene::load(&r.scene)?;
        if crate::sfm::plain_photos_dir(&r.scene).is_some() {
            return Err(Error::format(&r.scene, "plain photos: calibrate them first with `msder reconstruct` on one machine (it keeps OUT/sfm/dense), then give that to --slurm"));
        }
        std::fs::create_dir_all(slurm_dir(&r.out).join("logs"))
            .map_err(|e| Error::io(&r.out, e))?;
        std::fs::create_dir_all(slurm_dir(&r.out).join("reports"))
            .map_err(|e| Error::io(&r.out, e))?;
        let missing = missing_views(&scene, &r.out, cfg, model)?;
        let fused = r.out.join("fused.ply").is_file() && r.out.join("run.json").is_file();
        if !missing.is_empty() || !fused {
            to_fuse.push(i);
        }
        for v in missing {
            let c = &scene.views[v].camera;
            keys.push((i, v));
            pixels.push((keys.len() - 1, c.width as u64 * c.height as u64));
        }
    }
    if to_fuse.is_empty() {
        return Ok(None);
    }
    let groups = balance(&pixels, opts.tasks.max(1));
    let tasks: Vec<Vec<Share>> = groups
        .iter()
        .map(|g| {
            let mut shares = Vec::new();
            for i in 0..runs.len() {
                let views: Vec<usize> = g
                    .iter()
                    .map(|&k| keys[k])
                    .filter(|k| k.0 == i)
                    .map(|k| k.1)
                    .collect();
                shares.extend(ranges(&views).into_iter().map(|(start, end)| Share {
                    scene: i,
                    start,
                    end,
                }));
            }
            shares
        })
        .collect();
    let first = slurm_dir(&runs[0].out);
    let mut scripts = Vec::new();
    // The depth array.
    let depth_script = first.join("depth.sbatch");
    if !tasks.is_empty() {
        let mut s = sbatch_header("msder-depth", &first.join("logs/depth-%a.log"), opts);
        s += &format!("#SBATCH --array=0-{}\nset -euo pipefail\n{THREADS}echo \"msder depth task $SLURM_ARRAY_TASK_ID on $(hostname)\"\ncase \"$SLURM_ARRAY_TASK_ID\" in\n", tasks.len() - 1);
        for (t, shares) in tasks.iter().enumerate() {
            s += &format!("{t})\n");
            for sh in shares {
                let r = &runs[sh.scene];
                let report = slurm_dir(&r.out)
                    .join(format!("reports/views-{:06}-{:06}.json", sh.start, sh.end));
                s += &format!(
                    "    {} reconstruct {} -o {} --views {}..{} --stage depth --quiet --report {}{}\n",
                    qp(&exe),
                    qp(&r.scene),
                    qp(&r.out),
                    sh.start,
                    sh.end,
                    qp(&report),
                    task_flags(&args)
                );
            }
            s += "    ;;\n";
        }
        s += "*) echo \"no share for task $SLURM_ARRAY_TASK_ID\" >&2; exit 1 ;;\nesac\n";
        write_atomic(&depth_script, |w| w.write_all(s.as_bytes()))?;
        scripts.push(depth_script.clone());
    }
    // One fusion job per scene.
    let mut fusion_scripts = Vec::new();
    for &i in &to_fuse {
        let r = &runs[i];
        let dir = slurm_dir(&r.out);
        let mut s = sbatch_header("msder-fuse", &dir.join("logs/fuse.log"), opts);
        s += &format!(
            "set -euo pipefail\n{THREADS}echo \"msder fusion on $(hostname)\"\n{} reconstruct {} -o {} --stage fuse --quiet --task-reports {}{}\n",
            qp(&exe),
            qp(&r.scene),
            qp(&r.out),
            qp(&dir.join("reports")),
            task_flags(&args)
        );
        let path = dir.join("fuse.sbatch");
        write_atomic(&path, |w| w.write_all(s.as_bytes()))?;
        scripts.push(path.clone());
        fusion_scripts.push((i, path));
    }
    let mut submission = Submission {
        array_job: None,
        fusion_jobs: Vec::new(),
        tasks,
        scenes: runs.iter().map(|r| r.scene.display().to_string()).collect(),
        outs: runs.iter().map(|r| r.out.display().to_string()).collect(),
        scripts: scripts.iter().map(|p| p.display().to_string()).collect(),
    };
    if opts.dry_run {
        return Ok(Some(submission));
    }
    if !submission.tasks.is_empty() {
        submission.array_job = Some(sbatch(&depth_script, &[])?);
    }
    for (_, path) in &fusion_scripts {
        let dep: Vec<String> = match &submission.array_job {
            Some(a) => vec![
                format!("--dependency=afterok:{a}"),
                "--kill-on-invalid-dep=yes".into(),
            ],
            None => Vec::new(),
        };
        submission.fusion_jobs.push(sbatch(path, &dep)?);
    }
    for r in &runs {
        crate::io::write_json(&slurm_dir(&r.out).join("jobs.json"), &submission)?;
    }
    Ok(Some(submission))
}

/// Submits a script and returns its job id.
fn sbatch(script: &Path, extra: &[String]) -> Result<String> {
    let out = Command::new("sbatch")
        .arg("--parsable")
        .args(extra)
        .arg(script)
        .output()
        .map_err(|e| Error::Other(format!("cannot run sbatch ({e}): is Slurm installed here? (`bash scripts/slurm-local.sh start` brings up a private one)")))?;
    if !out.status.success() {
        return Err(Error::Other(format!(
            "sbatch {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() {
        return Err(Error::Other(format!(
            "sbatch {} printed no job id",
            script.display()
        )));
    }
    Ok(id)
}

/// The jobs of an earlier submission for `out` that are still queued or running.
pub fn active_jobs(out: &Path) -> Result<Option<Submission>> {
    let path = slurm_dir(out).join("jobs.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let sub: Submission = serde_json::from_str(&text)
        .map_err(|e| Error::format(&path, format!("not a submission record: {e}")))?;
    let ids = sub.job_ids();
    Ok((!queued(&ids)?.is_empty()).then_some(sub))
}

/// `(job id, state)` of the given jobs (and their array tasks) that Slurm still lists in its queue.
fn queued(ids: &[String]) -> Result<Vec<(String, String)>> {
    if ids.is_empty() {
        return Ok(Vec::new());
    }
    let out = Command::new("squeue")
        .args(["-h", "-o", "%i|%T", "-j"])
        .arg(ids.join(","))
        .output()
        .map_err(|e| Error::Other(format!("cannot run squeue: {e}")))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        // squeue refuses ids it no longer knows ("Invalid job id specified"): they are not queued.
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("Invalid job id") {
            return Ok(Vec::new());
        }
        return Err(Error::Other(format!("squeue failed: {}", err.trim())));
    }
    Ok(text
        .lines()
        .filter_map(|l| l.split_once('|'))
        .map(|(a, b)| (a.trim().to_string(), b.trim().to_string()))
        .collect())
}

/// Final state and exit code of each job (array tasks one by one) as `scontrol show job` reports them.
fn final_states(id: &str) -> Vec<(String, String, String)> {
    let Ok(out) = Command::new("scontrol")
        .args(["show", "job", "-o", id])
        .output()
    else {
        return Vec::new();
    };
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            let field = |k: &str| {
                l.split_whitespace()
                    .find_map(|w| w.strip_prefix(k))
                    .unwrap_or("")
                    .to_string()
            };
            let job = match (field("ArrayJobId="), field("ArrayTaskId=")) {
                (a, t) if !a.is_empty() && !t.is_empty() => format!("{a}_{t}"),
                _ => field("JobId="),
            };
            (job, field("JobState="), field("ExitCode="))
        })
        .collect()
}

/// Follows a submission until every fusion job has left the queue; `progress(done, total)` counts views with
/// depth. Ok when every fusion job completed; otherwise an error saying which tasks failed (with the last lines
/// of their logs) and which views are missing.
pub fn wait(
    sub: &Submission,
    cfg: &PipelineConfig,
    model: &ModelSource,
    progress: &dyn Fn(usize, usize),
) -> Result<()> {
    let scenes: Vec<Scene> = sub
        .scenes
        .iter()
        .map(|s| Scene::load(Path::new(s)))
        .collect::<Result<_>>()?;
    let (_, model_fp, _) = model.load()?;
    let stamp = view_stamp(cfg, model_fp);
    let total: usize = scenes.iter().map(|s| s.len()).sum();
    let count_done = || -> usize {
        scenes
            .iter()
            .zip(&sub.outs)
            .map(|(s, o)| {
                (0..s.len())
                    .filter(|&v| view_done(Path::new(o), v, &stamp))
                    .count()
            })
            .sum()
    };
    let ids = sub.job_ids();
    let mut failures = 0;
    loop {
        progress(count_done(), total);
        match queued(&ids) {
            Ok(q) => {
                failures = 0;
                let fusion_left = q.iter().any(|(id, _)| sub.fusion_jobs.contains(id));
                if !fusion_left {
                    break;
                }
            }
            Err(e) => {
                failures += 1;
                if failures > 10 {
                    return Err(e);
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(1000));
    }
    progress(count_done(), total);
    let mut problems = Vec::new();
    if let Some(a) = &sub.array_job {
        let mut states = final_states(a);
        states.sort_by_key(|(job, _, _)| {
            job.rsplit_once('_')
                .and_then(|(_, t)| t.parse::<usize>().ok())
        });
        for (job, state, code) in states {
            if state != "COMPLETED" {
                let task: Option<usize> = job.rsplit_once('_').and_then(|(_, t)| t.parse().ok());
                let shares = task
                    .and_then(|t| sub.tasks.get(t))
                    .map(|s| {
                        s.iter()
                            .map(|s| format!("{}..{}", s.start, s.end))
                            .collect::<Vec<_>>()
                            .join(" ")
                    })
                    .unwrap_or_default();
                let log = task.map(|t| {
                    slurm_dir(Path::new(&sub.outs[0])).join(format!("logs/depth-{t}.log"))
                });
                let tail = log
                    .as_ref()
                    .and_then(|l| std::fs::read_to_string(l).ok())
                    .map(|t| {
                        let lines: Vec<&str> = t.lines().filter(|l| !l.trim().is_empty()).collect();
                        lines[lines.len().saturating_sub(3)..].join("\n    ")
                    })
                    .unwrap_or_default();
                problems.push(format!(
                    "depth task {job} (views {shares}) ended {state} (exit {code}); its log {}:\n    {tail}",
                    log.map(|l| l.display().to_string()).unwrap_or_default()
                ));
            }
        }
    }
    for (i, f) in sub.fusion_jobs.iter().enumerate() {
        for (job, state, code) in final_states(f) {
            if state != "COMPLETED" {
                let out = sub.outs.get(i).cloned().unwrap_or_default();
                problems.push(format!(
                    "fusion job {job} of {out} ended {state} (exit {code}){}",
                    if state == "CANCELLED" && sub.array_job.is_some() {
                        ": a depth task failed, so it did not run"
                    } else {
                        ""
                    }
                ));
            }
        }
    }
    // Jobs Slurm has forgotten: judge by the outputs.
    let unfused: Vec<&String> = sub
        .outs
        .iter()
        .filter(|o| !Path::new(o).join("fused.ply").is_file())
        .collect();
    if problems.is_empty() && unfused.is_empty() {
        return Ok(());
    }
    let missing: Vec<String> = scenes
        .iter()
        .zip(&sub.outs)
        .filter_map(|(s, o)| {
            let m: Vec<String> = (0..s.len())
                .filter(|&v| !view_done(Path::new(o), v, &stamp))
                .map(|v| v.to_string())
                .collect();
            (!m.is_empty()).then(|| format!("{o}: views {}", m.join(", ")))
        })
        .collect();
    Err(Error::Other(format!(
        "the cluster run did not finish:\n  {}\n  without depth: {}\n  rerun the same command to submit only the missing views",
        if problems.is_empty() { format!("not fused: {}", unfused.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")) } else { problems.join("\n  ") },
        if missing.is_empty() { "none".to_string() } else { missing.join("; ") }
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_balance_pixels_and_stay_contiguous() {
        // Eight small views and two four times larger (16 units): 4 tasks, each within one view's pixels of a
        // quarter (4 units).
        let px: Vec<(usize, u64)> = (0..10)
            .map(|v| (v, if v == 2 || v == 7 { 4 } else { 1 }))
            .collect();
        let g = balance(&px, 4);
        assert_eq!(g.len(), 4);
        assert_eq!(g.concat(), (0..10).collect::<Vec<_>>());
        let sums: Vec<u64> = g.iter().map(|g| g.iter().map(|&v| px[v].1).sum()).collect();
        assert!(sums.iter().all(|&s| s <= 4 + 4), "{sums:?}");
        // Equal views: equal counts.
        let even: Vec<(usize, u64)> = (0..12).map(|v| (v, 7)).collect();
        assert!(balance(&even, 4).iter().all(|g| g.len() == 3));
        // A scene whose second half has 4x the pixels: the first task takes more views than the last.
        let halves: Vec<(usize, u64)> = (0..10).map(|v| (v, if v < 5 { 1 } else { 4 })).collect();
        let g = balance(&halves, 2);
        assert!(g[0].len() > g[1].len(), "{g:?}");
        // More tasks than views: one view each; no empty task.
        let g = balance(&px[..3], 8);
        assert_eq!(g, vec![vec![0], vec![1], vec![2]]);
        assert_eq!(balance(&px[..4], 1), vec![vec![0, 1, 2, 3]]);
    }

    #[test]
    fn views_become_ranges() {
        assert_eq!(ranges(&[0, 1, 2, 5, 7, 8]), vec![(0, 3), (5, 6), (7, 9)]);
        assert!(ranges(&[]).is_empty());
    }

    #[test]
    fn shell_words_are_quoted() {
        assert_eq!(quote("a b"), "'a b'");
        assert_eq!(quote("it's"), r"'it'\''s'");
    }
}
