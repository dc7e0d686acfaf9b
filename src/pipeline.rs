//! `msder reconstruct`: the whole pipeline on a scene folder (load, select views, infer every view, fuse), resumable.
//! Every output is written to a temporary name and renamed; a view whose depth and confidence exist with a
//! matching config and model fingerprint is not recomputed, so rerunning an interrupted command finishes the job
//! and `--views` lets several processes share one scene.

use crate::config::PipelineConfig;
use crate::depthmap::{confidence_path, depth_path};
use crate::error::{write_atomic, Error, Result};
use crate::fusion::fuse_to_ply;
use crate::mvs::infer::{batch_views, infer_view_cached, write_view, ViewCache};
use crate::mvs::Weights;
use crate::scene::{mvsnet, Scene, ViewPairs};
use crate::select::{fingerprint, select_views};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The model shipped with msder (trained by `msder train`, see models/README.md), embedded in the binary.
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../models/msder-synth.safetensors");

/// Where the model comes from.
#[derive(Clone, Debug)]
pub enum ModelSource {
    Shipped,
    File(PathBuf),
}

impl ModelSource {
    /// The weights, their fingerprint and a name for reports.
    pub fn load(&self) -> Result<(Weights, u64, String)> {
        match self {
            ModelSource::Shipped => {
                let w = Weights::from_bytes(
                    SHIPPED_MODEL,
                    Path::new("shipped model (models/msder-synth.safetensors)"),
                )?;
                Ok((w, fingerprint(SHIPPED_MODEL), "shipped msder-synth".into()))
            }
            ModelSource::File(p) => {
                let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
                Ok((
                    Weights::load(p)?,
                    fingerprint(&bytes),
                    p.display().to_string(),
                ))
            }
        }
    }
}

pub struct ReconstructOptions {
    pub scene: PathBuf,
    pub out: PathBuf,
    pub config: PipelineConfig,
    pub model: ModelSource,
    pub views: Option<std::ops::Range<usize>>,
    pub force: bool,
    /// Which stages run (a cluster's depth tasks and its fusion job run one each).
    pub stage: Stage,
    /// Where the run report goes (default OUT/run.json): depth tasks sharing a folder each write their own.
    pub report: Option<PathBuf>,
    /// A folder of depth tasks' reports to merge into this run's report (`tasks`).
    pub task_reports: Option<PathBuf>,
    /// Fine-tune a copy of the model on the scene's own images first (`mvs::adapt`) and reconstruct with it.
    pub adapt: Option<crate::mvs::adapt::AdaptOptions>,
}

/// The stages `reconstruct` runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Depth for the views that lack it, then fusion once every view has it.
    #[default]
    All,
    /// Depth only (never fuses).
    Depth,
    /// Fusion only: an error naming the views whose depth is missing.
    Fuse,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct StageTime {
    pub stage: String,
    pub seconds: f64,
}

/// `run.json`.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub scene: String,
    /// The scene the dense pipeline read: `scene` itself, or COLMAP's undistorted workspace of plain photos.
    pub calibrated_scene: String,
    /// COLMAP's calibration of plain photos (registered images, reprojection error, times), when there was one.
    pub sfm: Option<crate::sfm::SfmReport>,
    pub format: String,
    pub views_total: usize,
    pub views_inferred: Vec<usize>,
    pub views_reused: Vec<usize>,
    pub model: String,
    pub model_fingerprint: String,
    pub config_fingerprint: String,
    pub config: PipelineConfig,
    pub stages: Vec<StageTime>,
    /// Seconds per part of inference (`profile::Part`), summed over the views this run inferred.
    pub inference_parts: serde_json::Value,
    pub peak_rss_mb: Option<f64>,
    pub points: Option<usize>,
    pub fused_ply: Option<String>,
    pub warnings: Vec<String>,
    pub stage: Stage,
    /// The machine this ran on, and its Slurm job (array job and task) where it ran under Slurm.
    pub host: String,
    pub slurm_job: Option<String>,
    /// The depth tasks' reports, where this run fused a scene that a cluster's tasks inferred.
    pub tasks: Vec<serde_json::Value>,
    /// Self-adaptation (`--adapt`): steps, time, losses; the model it made is `model`.
    pub adaptation: Option<crate::mvs::adapt::AdaptReport>,
}

/// This machine's name.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| std::env::var("HOSTNAME").unwrap_or_default())
}

/// The Slurm job this process runs in: `ARRAY_TASK` for an array task, the job id otherwise.
pub fn slurm_job() -> Option<String> {
    let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    match (var("SLURM_ARRAY_JOB_ID"), var("SLURM_ARRAY_TASK_ID")) {
        (Some(a), Some(t)) => Some(format!("{a}_{t}")),
        _ => var("SLURM_JOB_ID"),
    }
}

/// Peak resident memory of this process (Linux), in MB.
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The fingerprint a view's outputs are stamped with: depth-related config and model.
pub fn view_stamp(cfg: &PipelineConfig, model_fp: u64) -> String {
    let mut depth = serde_json::json!(cfg.depth);
    // The cache's size changes no map (and stamps made before it existed stay valid).
    if let Some(d) = depth.as_object_mut() {
        d.remove("view_cache_mb");
    }
    let relevant = serde_json::json!({ "depth": depth, "select": cfg.select });
    format!(
        "{:016x}-{:016x}",
        fingerprint(relevant.to_string().as_bytes()),
        model_fp
    )
}

fn stamp_path(out: &Path, v: usize) -> PathBuf {
    out.join("depth").join(format!("{v:08}.stamp"))
}

/// Whether view `v` is already done with this stamp: the stamp matches and both maps are whole (a map cut short,
/// or a stamp whose map is gone, means the view is redone).
pub fn view_done(out: &Path, v: usize, stamp: &str) -> bool {
    std::fs::read_to_string(stamp_path(out, v)).is_ok_and(|s| s.trim() == stamp)
        && crate::io::pfm::is_whole_pfm(&depth_path(out, v))
        && crate::io::pfm::is_whole_pfm(&confidence_path(out, v))
}

fn check_writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let probe = dir.join(format!(".msder-write-test-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(|e| {
        Error::io(
            dir,
            std::io::Error::new(e.kind(), format!("output folder is not writable: {e}")),
        )
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Runs the pipeline; `progress(stage, done, total)` is called as views finish.
pub fn reconstruct(
    opts: &ReconstructOptions,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> Result<RunReport> {
    let mut stages = Vec::new();
    let mut warnings = Vec::new();
    // One writer per output folder, except shards that share it by design (see `lock`).
    check_writable(&opts.out)?;
    let shard = opts.views.is_some() || opts.stage == Stage::Depth;
    let _lock = crate::lock::lock_folder(
        &opts.out,
        crate::lock::Access::for_shard(shard),
        &format!(
            "msder reconstruct {} -o {}",
            opts.scene.display(),
            opts.out.display()
        ),
    )?;
    // Temporary files of runs that were killed are never read; tidy them away.
    if !shard {
        for sub in ["", "depth", "confidence", "depth_stage1", "previews"] {
            let n = crate::error::remove_stale_temporaries(&opts.out.join(sub));
            if n > 0 {
                log::info!(
                    "{}: removed {n} temporary file(s) of an interrupted run",
                    opts.out.join(sub).display()
                );
            }
        }
    }
    // Plain photos are calibrated first (COLMAP's SfM into OUT/sfm), then the dense pipeline reads its workspace.
    let (scene_root, sfm) = match crate::sfm::plain_photos_dir(&opts.scene) {
        Some(photos) => {
            let t = Instant::now();
            let r =
                crate::sfm::calibrate(&photos, &opts.out.join("sfm"), &opts.config.sfm, progress)?;
            if !r.reused {
                crate::sfm::invalidate_dense_run(&opts.out)?;
            }
            warnings.extend(r.warnings.iter().cloned());
            stages.push(StageTime {
                stage: "sfm".into(),
                seconds: t.elapsed().as_secs_f64(),
            });
            (PathBuf::from(&r.workspace), Some(r))
        }
        None => (opts.scene.clone(), None),
    };
    let t = Instant::now();
    let scene = Scene::load(&scene_root)?;
    let (mut weights, mut model_fp, mut model_name) = opts.model.load()?;
    let model_path = match &opts.model {
        ModelSource::File(p) => p.clone(),
        ModelSource::Shipped => PathBuf::from("shipped model"),
    };
    weights.check_architecture(&opts.config.depth.architecture, &model_path)?;
    stages.push(StageTime {
        stage: "load".into(),
        seconds: t.elapsed().as_secs_f64(),
    });
    // View selection: the scene's pair.txt, else ours (kept in OUT/pair.txt).
    let t = Instant::now();
    let pairs: Vec<ViewPairs> = match &scene.pairs {
        Some(p) if !opts.force => p.clone(),
        _ => {
            let sel = select_views(&scene, &opts.config.select)?;
            warnings.extend(sel.warnings.iter().cloned());
            sel.pairs
        }
    };
    // Written only when it changes: processes sharing the folder (`--views` shards) then never write it at once.
    let pair_path = opts.out.join("pair.txt");
    let unchanged = mvsnet::read_pairs(&pair_path, Some(scene.len())).is_ok_and(|p| p == pairs);
    if !unchanged {
        mvsnet::write_pairs(&pair_path, &pairs)?;
    }
    stages.push(StageTime {
        stage: "select".into(),
        seconds: t.elapsed().as_secs_f64(),
    });
    // Self-adaptation: the views are then inferred (and recognised as done) with the adapted model.
    let mut adaptation = None;
    if let Some(a) = &opts.adapt {
        if shard || opts.stage == Stage::Fuse {
            return Err(Error::Config(
                "--adapt adapts the model to the whole scene: it runs with neither --views nor a depth or fuse \
                 stage of its own (adapt once, then share OUT/adapted.safetensors with --model)"
                    .into(),
            ));
        }
        let t = Instant::now();
        let (w, r) = crate::mvs::adapt::adapt_model(
            &scene_root,
            &weights,
            model_fp,
            &opts.config.depth,
            a,
            &opts.out,
            &|done, total| progress("adapt", done, total),
        )?;
        let path = crate::mvs::adapt::adapted_path(&opts.out);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        model_fp = fingerprint(&bytes);
        model_name = format!("{} (adapted from {model_name})", path.display());
        weights = w;
        adaptation = Some(r);
        stages.push(StageTime {
            stage: "adapt".into(),
            seconds: t.elapsed().as_secs_f64(),
        });
    }
    // Depth per view, skipping views done with the same config and model.
    let t = Instant::now();
    let range = opts.views.clone().unwrap_or(0..scene.len());
    if range.end > scene.len() || range.is_empty() {
        return Err(Error::Config(format!(
            "--views {range:?}: the scene has {} views",
            scene.len()
        )));
    }
    let stamp = view_stamp(&opts.config, model_fp);
    let device = candle_core::Device::Cpu;
    let net = weights.network(&device)?;
    let (mut inferred, mut reused) = (Vec::new(), Vec::new());
    crate::profile::reset();
    let infer_range = if opts.stage == Stage::Fuse {
        0..0
    } else {
        range.clone()
    };
    let sources_of = |v: usize| crate::scene::source_views(&pairs, v);
    // Each view's state read once: the cache's schedule and the loop below both need it.
    let done: Vec<bool> = infer_range
        .clone()
        .map(|v| !opts.force && view_done(&opts.out, v, &stamp))
        .collect();
    let to_infer: Vec<usize> = infer_range
        .clone()
        .zip(&done)
        .filter(|&(v, &d)| !d && !sources_of(v).is_empty())
        .map(|(v, _)| v)
        .collect();
    let mut cache = ViewCache::new(
        opts.config.depth.view_cache_mb,
        to_infer
            .iter()
            .map(|&v| batch_views(v, &sources_of(v), opts.config.depth.num_views))
            .collect(),
    );
    for (k, v) in infer_range.enumerate() {
        if done[k] {
            reused.push(v);
        } else {
            let sources = sources_of(v);
            if sources.is_empty() {
                warnings.push(format!("view {v}: no source view, skipped"));
                continue;
            }
            let r = infer_view_cached(
                &scene,
                &net,
                &opts.config.depth,
                v,
                &sources,
                &device,
                &mut cache,
            )
            .map_err(|e| Error::Other(format!("view {v} ('{}'): {e}", scene.views[v].name)))?;
            write_view(&opts.out, &scene, &r)?;
            write_atomic(&stamp_path(&opts.out, v), |w| {
                std::io::Write::write_all(w, stamp.as_bytes())
            })?;
            inferred.push(v);
        }
        progress("infer", k + 1, range.len());
    }
    stages.push(StageTime {
        stage: "infer".into(),
        seconds: t.elapsed().as_secs_f64(),
    });
    let inference_parts = crate::profile::PartTimes::now().to_json();
    // Fusion once every view has its maps.
    let missing: Vec<usize> = (0..scene.len())
        .filter(|&v| !view_done(&opts.out, v, &stamp))
        .collect();
    let (mut points, mut fused_ply) = (None, None);
    if opts.stage == Stage::Fuse && !missing.is_empty() {
        let list: Vec<String> = missing.iter().take(20).map(|v| v.to_string()).collect();
        return Err(Error::Other(format!(
            "not fusing {}: {} of its {} views have no depth yet (views {}{}); rerun the depth tasks for them",
            scene_root.display(),
            missing.len(),
            scene.len(),
            list.join(", "),
            if missing.len() > 20 { ", ..." } else { "" }
        )));
    }
    if missing.is_empty() && opts.stage != Stage::Depth {
        let t = Instant::now();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let n = scene.len();
        let ply = opts.out.join("fused.ply");
        let fused = fuse_to_ply(
            &scene,
            &pairs,
            &opts.out,
            &opts.config.fusion,
            None,
            &|| {
                let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress("fuse", k, n);
            },
            None,
            &ply,
        )?;
        if fused.points == 0 {
            warnings.push("no pixel passed the fusion filters: fused.ply is empty".into());
        }
        points = Some(fused.points);
        fused_ply = Some(ply.display().to_string());
        stages.push(StageTime {
            stage: "fuse".into(),
            seconds: t.elapsed().as_secs_f64(),
        });
    } else if opts.stage == Stage::All {
        warnings.push(format!(
            "{} view(s) have no depth yet (first: {}): fuse after every part has run (`msder fuse {} --depths {}`)",
            missing.len(),
            missing[0],
            scene_root.display(),
            opts.out.display()
        ));
    }
    let report = RunReport {
        scene: opts.scene.display().to_string(),
        calibrated_scene: scene_root.display().to_string(),
        sfm,
        format: format!("{:?}", scene.format),
        views_total: scene.len(),
        views_inferred: inferred,
        views_reused: reused,
        model: model_name,
        model_fingerprint: format!("{model_fp:016x}"),
        config_fingerprint: stamp,
        config: opts.config.clone(),
        stages,
        inference_parts,
        peak_rss_mb: peak_rss_mb(),
        points,
        fused_ply,
        warnings,
        stage: opts.stage,
        host: host_name(),
        slurm_job: slurm_job(),
        tasks: match &opts.task_reports {
            Some(dir) => read_task_reports(dir)?,
            None => Vec::new(),
        },
        adaptation,
    };
    let report_path = opts
        .report
        .clone()
        .unwrap_or_else(|| opts.out.join("run.json"));
    crate::io::write_json(&report_path, &report)?;
    Ok(report)
}

/// The JSON reports in `dir`, in file-name order.
fn read_task_reports(dir: &Path) -> Result<Vec<serde_json::Value>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    files
        .iter()
        .map(|f| {
            let text = std::fs::read_to_string(f).map_err(|e| Error::io(f, e))?;
            serde_json::from_str(&text)
                .map_err(|e| Error::format(f, format!("not a run report: {e}")))
        })
        .collect()
}
