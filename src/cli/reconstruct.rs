//! `msder reconstruct`: Run the whole pipeline on a scene folder: select views, infer depth, fuse (resumable).

use super::common::{parse_views, progress_bar};
use msder::config::PipelineConfig;
use msder::pipeline::{reconstruct, ModelSource, ReconstructOptions, Stage};
use msder::scene::Scene;
use msder::slurm::{SceneRun, SlurmOptions, TaskArgs};
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder reconstruct`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct ReconstructArgs {
    /// The scene folder (MVSNet, COLMAP, or plain photos); with --slurm --scenes, leave it out.
    #[arg(required_unless_present = "scenes")]
    pub scene: Option<PathBuf>,
    #[arg(short, long)]
    pub out: PathBuf,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Weights file (default: the model shipped inside msder).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Only these reference views, `a..b` or one index (several processes can share a scene).
    #[arg(long)]
    pub views: Option<String>,
    /// Downsize images whose longer side exceeds this many pixels.
    #[arg(long)]
    pub max_dim: Option<u32>,
    /// Recompute every view and redo view selection.
    #[arg(long)]
    pub force: bool,
    /// Also write the maps as a COLMAP dense workspace here (see `msder colmap-export`).
    #[arg(long)]
    pub colmap_out: Option<PathBuf>,
    /// Which stages run: all (default), depth (never fuses), fuse (no inference; an error naming the views
    /// without depth). A cluster's tasks run one each.
    #[arg(long, value_enum, default_value_t = Stage::All)]
    pub stage: Stage,
    /// Write the run report here instead of OUT/run.json (processes sharing OUT each write their own).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Merge the run reports in this folder (a cluster's depth tasks) into run.json's `tasks`.
    #[arg(long)]
    pub task_reports: Option<PathBuf>,
    /// First fine-tune a copy of the model on this scene's own images (pseudo-labels from the model where the
    /// views agree), write it to OUT/adapted.safetensors and reconstruct with it; resumable, recorded in run.json.
    #[arg(long)]
    pub adapt: bool,
    /// Training steps of --adapt (default: adapt.steps in pipeline.toml).
    #[arg(long, requires = "adapt")]
    pub adapt_steps: Option<usize>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub slurm: SlurmArgs,
}

/// `--slurm` and its options.
#[derive(clap::Args)]
pub struct SlurmArgs {
    /// Submit to Slurm instead of running here: a job array of depth tasks and a fusion job after it (scripts,
    /// logs and reports in OUT/slurm/). Rerunning the same command submits only the views still missing.
    #[arg(long)]
    pub slurm: bool,
    /// Depth tasks in the array (shares balanced by pixels).
    #[arg(long, default_value_t = 4, requires = "slurm")]
    pub tasks: usize,
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// Time limit of each job (Slurm's --time, for example 2:00:00).
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// More sbatch arguments for every job, repeatable (for example --sbatch-arg=--cpus-per-task=8).
    #[arg(long = "sbatch-arg", requires = "slurm", allow_hyphen_values = true)]
    pub sbatch_args: Vec<String>,
    /// Write the batch scripts, submit nothing.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
    /// Follow the jobs with a progress bar until fusion ends, and exit with its status.
    #[arg(long, requires = "slurm")]
    pub wait: bool,
    /// Resubmit the views a failed or cancelled run left without depth (what rerunning the command does anyway).
    #[arg(long, requires = "slurm")]
    pub requeue: bool,
    /// Every scene folder in DIR at once: one array over all their views, one fusion job per scene, outputs in
    /// OUT/<scene name>/.
    #[arg(long, requires = "slurm", conflicts_with = "scene")]
    pub scenes: Option<PathBuf>,
}

pub fn run(args: ReconstructArgs) -> Result<()> {
    let ReconstructArgs {
        scene,
        out,
        config,
        model,
        views,
        max_dim,
        force,
        colmap_out,
        stage,
        report,
        task_reports,
        quiet,
        slurm,
        adapt,
        adapt_steps,
    } = args;
    if slurm.slurm && adapt {
        return Err(msder::Error::Config(
            "--adapt runs here, on the whole scene: adapt once without --slurm, then submit with --model \
             OUT/adapted.safetensors"
                .into(),
        ));
    }
    if slurm.slurm {
        return run_slurm(
            scene,
            out,
            config,
            model,
            max_dim,
            views.is_some(),
            &slurm,
            quiet,
        );
    }
    let scene = scene.expect("clap requires SCENE without --scenes");
    let mut cfg = PipelineConfig::load_or_default(config.as_deref())?;
    if let Some(m) = max_dim {
        cfg.depth.max_dim = m;
    }
    let views = match views.as_deref() {
        Some(_) if msder::sfm::plain_photos_dir(&scene).is_some() => {
            return Err(msder::Error::Config(format!(
                "--views needs calibrated cameras, and {} holds plain photos: run `msder reconstruct` on it once \
                 without --views (it calibrates them into OUT/sfm/dense), then share OUT/sfm/dense",
                scene.display()
            )))
        }
        Some(v) => Some(parse_views(Some(v), Scene::load(&scene)?.len())?),
        None => None,
    };
    let adapt = adapt.then(|| cfg.adapt.with_steps(adapt_steps));
    let opts = ReconstructOptions {
        scene,
        out,
        config: cfg,
        model: model.map(ModelSource::File).unwrap_or(ModelSource::Shipped),
        views,
        force,
        stage,
        report,
        task_reports,
        adapt,
    };
    let report = run_reconstruct(&opts, quiet)?;
    if !quiet {
        print_report(&report, &opts.out);
    }
    if let Some(dir) = &colmap_out {
        let scene = Scene::load(std::path::Path::new(&report.calibrated_scene))?;
        let pairs =
            msder::scene::mvsnet::read_pairs(&opts.out.join("pair.txt"), Some(scene.len()))?;
        let e = msder::colmap_dense::export_workspace(
            &scene,
            &pairs,
            &opts.out,
            &opts.config.fusion,
            dir,
        )?;
        super::colmap_export::print_export(&e);
    }
    Ok(())
}

pub fn run_reconstruct(
    opts: &ReconstructOptions,
    quiet: bool,
) -> Result<msder::pipeline::RunReport> {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal() && !quiet;
    let bars: std::sync::Mutex<Option<(String, indicatif::ProgressBar)>> =
        std::sync::Mutex::new(None);
    let report = reconstruct(opts, &|stage, done, total| {
        if quiet {
            return;
        }
        if !tty {
            eprintln!("{stage}: {done}/{total}");
            return;
        }
        let mut g = bars.lock().expect("progress lock");
        if g.as_ref().is_none_or(|(s, _)| s != stage) {
            if let Some((_, b)) = g.take() {
                b.finish_and_clear();
            }
            *g = Some((stage.to_string(), progress_bar(total as u64, stage)));
        }
        if let Some((_, b)) = g.as_ref() {
            b.set_position(done as u64);
        }
    })?;
    if let Some((_, b)) = bars.lock().expect("progress lock").take() {
        b.finish_and_clear();
    }
    Ok(report)
}

pub fn print_report(r: &msder::pipeline::RunReport, out: &std::path::Path) {
    for w in &r.warnings {
        log::warn!("{w}");
    }
    if let Some(s) = &r.sfm {
        println!(
            "{} COLMAP registered {} of {} photos ({} sparse points, mean reprojection error {:.2} px) -> {}",
            if s.reused { "calibration reused:" } else { "calibrated:" },
            s.registered,
            s.images,
            s.points3d,
            s.mean_reprojection_error_px,
            s.workspace
        );
    }
    let times: Vec<String> = r
        .stages
        .iter()
        .map(|s| format!("{} {:.1} s", s.stage, s.seconds))
        .collect();
    println!(
        "{} views ({} inferred, {} reused) with {}; {}; peak memory {:.0} MB",
        r.views_total,
        r.views_inferred.len(),
        r.views_reused.len(),
        r.model,
        times.join(", "),
        r.peak_rss_mb.unwrap_or(f64::NAN)
    );
    match (&r.fused_ply, r.points) {
        (Some(p), Some(n)) => println!(
            "fused cloud: {p} ({n} points); depth previews in {}",
            out.join("previews").display()
        ),
        _ => println!(
            "no fused cloud yet; depth maps in {}",
            out.join("depth").display()
        ),
    }
}

/// `--slurm`: submit (or write, or follow) a cluster run.
#[allow(clippy::too_many_arguments)]
fn run_slurm(
    scene: Option<PathBuf>,
    out: PathBuf,
    config: Option<PathBuf>,
    model: Option<PathBuf>,
    max_dim: Option<u32>,
    has_views: bool,
    a: &SlurmArgs,
    quiet: bool,
) -> Result<()> {
    if has_views {
        return Err(msder::Error::Config(
            "--slurm shares the views out itself: leave out --views".into(),
        ));
    }
    let mut cfg = PipelineConfig::load_or_default(config.as_deref())?;
    if let Some(m) = max_dim {
        cfg.depth.max_dim = m;
    }
    let runs: Vec<SceneRun> = match (&a.scenes, scene) {
        (Some(dir), _) => {
            let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| msder::Error::io(dir, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir() && Scene::load(p).is_ok())
                .collect();
            dirs.sort();
            if dirs.is_empty() {
                return Err(msder::Error::format(
                    dir,
                    "no scene folder in it (MVSNet or COLMAP layout)",
                ));
            }
            dirs.into_iter()
                .map(|d| SceneRun {
                    out: out.join(d.file_name().expect("a folder entry has a name")),
                    scene: d,
                })
                .collect()
        }
        (None, Some(scene)) => vec![SceneRun { scene, out }],
        (None, None) => unreachable!("clap requires SCENE or --scenes"),
    };
    let model_source = model
        .clone()
        .map(ModelSource::File)
        .unwrap_or(ModelSource::Shipped);
    let opts = SlurmOptions {
        tasks: a.tasks,
        partition: a.partition.clone(),
        time: a.time.clone(),
        sbatch_args: a.sbatch_args.clone(),
        dry_run: a.dry_run,
        wait: a.wait,
    };
    // An earlier submission still in the queue is followed (--wait) or named, never submitted twice.
    let mut submission = None;
    for r in &runs {
        if let Some(active) = msder::slurm::active_jobs(&r.out)? {
            if !a.wait {
                return Err(msder::Error::Other(format!(
                    "{}: jobs {} of an earlier submission are still queued or running: follow them with --wait, \
                     or cancel them with scancel",
                    r.out.display(),
                    active.job_ids().join(", ")
                )));
            }
            submission = Some(active);
        }
    }
    if submission.is_none() {
        let args = TaskArgs {
            config,
            model,
            max_dim,
        };
        match msder::slurm::submit(&runs, &cfg, &model_source, &args, &opts)? {
            None => {
                println!("every view has depth and every scene is fused: nothing to submit");
                return Ok(());
            }
            Some(s) if opts.dry_run => {
                println!(
                    "wrote {} (nothing submitted): {} depth task(s) over {} scene(s)",
                    s.scripts.join(", "),
                    s.tasks.len(),
                    s.scenes.len()
                );
                return Ok(());
            }
            Some(s) => {
                println!(
                    "submitted depth array {} ({} tasks) and fusion job(s) {}; follow them with `squeue -j {}` or \
                     this command with --wait; logs in {}",
                    s.array_job.as_deref().unwrap_or("(none: every view has depth)"),
                    s.tasks.len(),
                    s.fusion_jobs.join(", "),
                    s.job_ids().join(","),
                    msder::slurm::slurm_dir(&runs[0].out).join("logs").display()
                );
                submission = Some(s);
            }
        }
    }
    if !opts.wait {
        return Ok(());
    }
    let s = submission.expect("submitted or found");
    let bar: std::sync::Mutex<Option<indicatif::ProgressBar>> = std::sync::Mutex::new(None);
    let result = msder::slurm::wait(&s, &cfg, &model_source, &|done, total| {
        if quiet {
            return;
        }
        let mut b = bar.lock().expect("bar lock");
        let b = b.get_or_insert_with(|| progress_bar(total as u64, "slurm"));
        b.set_position(done as u64);
    });
    if let Some(b) = bar.lock().expect("bar lock").take() {
        b.finish_and_clear();
    }
    result?;
    for o in &s.outs {
        println!(
            "fused: {}",
            std::path::Path::new(o).join("fused.ply").display()
        );
    }
    Ok(())
}
