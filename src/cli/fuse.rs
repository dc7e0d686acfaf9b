//! `msder fuse`: Filter depth maps by photometric and geometric consistency and fuse them into a PLY.

use super::common::{parse_views, progress_bar, scene_pairs};
use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder fuse`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct FuseArgs {
    pub scene: PathBuf,
    /// The run folder with depth/ and confidence/ (what `msder infer -o RUN` wrote).
    #[arg(long)]
    pub depths: PathBuf,
    /// Output PLY (default RUN/fused.ply).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// Reference views to fuse, `a..b` or one index; default all.
    #[arg(long)]
    pub views: Option<String>,
    /// Also write each view's kept pixels as PNG masks in this folder.
    #[arg(long)]
    pub masks: Option<PathBuf>,
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn run(args: FuseArgs) -> Result<()> {
    let FuseArgs {
        scene,
        depths,
        out,
        views,
        masks,
        config,
    } = args;
    let cfg = PipelineConfig::load_or_default(config.as_deref())?;
    let loaded = Scene::load(&scene)?;
    let pairs = scene_pairs(&loaded, &depths, &cfg)?;
    let range: Vec<usize> = parse_views(views.as_deref(), loaded.len())?.collect();
    let bar = progress_bar(range.len() as u64, "fuse");
    let start = std::time::Instant::now();
    let out = out.unwrap_or_else(|| depths.join("fused.ply"));
    let fused = msder::fusion::fuse_to_ply(
        &loaded,
        &pairs,
        &depths,
        &cfg.fusion,
        Some(&range),
        &|| bar.inc(1),
        masks.as_deref(),
        &out,
    )?;
    bar.finish_and_clear();
    let kept: usize = fused.stats.iter().map(|s| s.kept).sum();
    let valid: usize = fused.stats.iter().map(|s| s.valid).sum();
    if fused.points == 0 {
        log::warn!(
            "no pixel passed the filters: {} is an empty cloud",
            out.display()
        );
    }
    println!(
        "fused {} views in {:.1} s: {} points ({:.1}% of the {} depth pixels) -> {}",
        range.len(),
        start.elapsed().as_secs_f64(),
        fused.points,
        100.0 * kept as f64 / valid.max(1) as f64,
        valid,
        out.display()
    );
    Ok(())
}
