//! `msder infer`: Infer depth and confidence maps with the MSDER network.

use super::common::{parse_views, progress_bar};
use msder::config::PipelineConfig;
use msder::mvs::infer::{batch_views, infer_view_cached, write_view, ViewCache};
use msder::mvs::Weights;
use msder::pipeline::ModelSource;
use msder::scene::Scene;
use msder::select::select_views;
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder infer`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct InferArgs {
    pub scene: PathBuf,
    /// Weights file (safetensors written by msder; default: the model shipped inside msder).
    #[arg(long, conflicts_with = "init")]
    pub model: Option<PathBuf>,
    /// Create a model instead of loading one: `random` (default architecture, for tests and benchmarks).
    #[arg(long, value_parser = ["random"])]
    pub init: Option<String>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Save the created model here.
    #[arg(long)]
    pub save_model: Option<PathBuf>,
    /// Views to infer, `a..b` (end exclusive) or one index; default all.
    #[arg(long)]
    pub views: Option<String>,
    #[arg(short, long)]
    pub out: PathBuf,
    /// Downsize images whose longer side exceeds this many pixels.
    #[arg(long)]
    pub max_dim: Option<u32>,
    /// Also write dense completed maps to OUT/depth_dense ([depth.complete]: check against the sources'
    /// maps, fill the rest from the row's background, median); fusion keeps reading the raw ones.
    #[arg(long)]
    pub complete: bool,
    /// Also write the maps as a COLMAP dense workspace here (see `msder colmap-export`).
    #[arg(long)]
    pub colmap_out: Option<PathBuf>,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// First fine-tune a copy of the model on this scene's own images (as `reconstruct --adapt`): the model goes
    /// to OUT/adapted.safetensors, what adaptation did to OUT/adaptation.json.
    #[arg(long, conflicts_with_all = ["init", "views"])]
    pub adapt: bool,
    /// Training steps of --adapt (default: adapt.steps in pipeline.toml).
    #[arg(long, requires = "adapt")]
    pub adapt_steps: Option<usize>,
}

pub fn run(args: InferArgs) -> Result<()> {
    let InferArgs {
        scene,
        model,
        init,
        seed,
        save_model,
        views,
        out,
        max_dim,
        complete,
        colmap_out,
        config,
        adapt,
        adapt_steps,
    } = args;
    let mut cfg = PipelineConfig::load_or_default(config.as_deref())?;
    if let Some(m) = max_dim {
        cfg.depth.max_dim = m;
    }
    // The shipped model unless a file or a random init is asked for, as `reconstruct`, `demo` and `eval-depth` do.
    let (weights, fingerprint) = match (&model, &init) {
        (None, Some(_)) => (Weights::random(&cfg.depth.architecture, seed)?, 0),
        (file, _) => {
            let source = file
                .clone()
                .map(ModelSource::File)
                .unwrap_or(ModelSource::Shipped);
            let (w, fp, name) = source.load()?;
            w.check_architecture(&cfg.depth.architecture, std::path::Path::new(&name))?;
            (w, fp)
        }
    };
    if let Some(p) = &save_model {
        weights.save(p)?;
        println!("saved the model to {}", p.display());
    }
    let loaded = Scene::load(&scene)?;
    let pairs = match &loaded.pairs {
        Some(p) => p.clone(),
        None => {
            log::info!("{}: no pair.txt, selecting source views", scene.display());
            select_views(&loaded, &cfg.select)?.pairs
        }
    };
    let range = parse_views(views.as_deref(), loaded.len())?;
    let _lock = msder::lock::lock_folder(
        &out,
        msder::lock::Access::for_shard(views.is_some()),
        &format!("msder infer {} -o {}", scene.display(), out.display()),
    )?;
    let weights = if adapt {
        let options = cfg.adapt.with_steps(adapt_steps);
        let bar = progress_bar(options.steps as u64, "adapt");
        let (w, report) = msder::mvs::adapt::adapt_model(
            &scene,
            &weights,
            fingerprint,
            &cfg.depth,
            &options,
            &out,
            &|done, _| bar.set_position(done as u64),
        )?;
        bar.finish_and_clear();
        msder::io::write_json(&out.join("adaptation.json"), &report)?;
        println!(
            "adapted the model in {} steps ({:.0} s{}): {}",
            report.steps,
            report.seconds,
            if report.reused { ", reused" } else { "" },
            report.model
        );
        w
    } else {
        weights
    };
    let device = candle_core::Device::Cpu;
    let net = weights.network(&device)?;
    let bar = progress_bar(range.len() as u64, "infer");
    let start = std::time::Instant::now();
    let sources_of = |v: usize| msder::scene::source_views(&pairs, v);
    let mut cache = ViewCache::new(
        cfg.depth.view_cache_mb,
        range
            .clone()
            .map(|v| batch_views(v, &sources_of(v), cfg.depth.num_views))
            .collect(),
    );
    for v in range.clone() {
        let r = infer_view_cached(
            &loaded,
            &net,
            &cfg.depth,
            v,
            &sources_of(v),
            &device,
            &mut cache,
        )?;
        write_view(&out, &loaded, &r)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    println!(
        "inferred {} views in {:.1} s ({:.2} s/view); depth maps in {}",
        range.len(),
        start.elapsed().as_secs_f64(),
        start.elapsed().as_secs_f64() / range.len().max(1) as f64,
        out.join("depth").display()
    );
    if let Some(dir) = &colmap_out {
        let e = msder::colmap_dense::export_workspace(&loaded, &pairs, &out, &cfg.fusion, dir)?;
        super::colmap_export::print_export(&e);
    }
    if complete {
        let views: Vec<usize> = range.clone().collect();
        let n = msder::depthmap::complete::complete_run(
            &loaded,
            &out,
            &views,
            &pairs,
            cfg.depth.num_views - 1,
            &cfg.depth.complete,
        )?;
        println!(
            "completed {n} depth maps in {}",
            out.join("depth_dense").display()
        );
    }
    Ok(())
}
