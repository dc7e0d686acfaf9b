//! `msder reconstruct`: Run the whole pipeline on a scene folder: select views, infer depth, fuse (resumable).

use super::common::{parse_views, progress_bar};
use msder::config::PipelineConfig;
use msder::pipeline::{reconstruct, ModelSource, ReconstructOptions};
use msder::scene::Scene;
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder reconstruct`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct ReconstructArgs {
    pub scene: PathBuf,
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
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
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
        quiet,
    } = args;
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
    let opts = ReconstructOptions {
        scene,
        out,
        config: cfg,
        model: model.map(ModelSource::File).unwrap_or(ModelSource::Shipped),
        views,
        force,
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
