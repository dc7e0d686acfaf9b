//! `msder fuse`: Filter depth maps by photometric and geometric consistency and fuse them into a PLY.

use super::common::{parse_views, progress_bar, scene_pairs};
use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder fuse`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct FuseArgs {
    #[arg(required_unless_present = "merge")]
    pub scene: Option<PathBuf>,
    /// The run folder with depth/ and confidence/ (what `msder infer -o RUN` wrote), or COLMAP's stereo/ folder.
    #[arg(long, required_unless_present = "merge")]
    pub depths: Option<PathBuf>,
    /// Merge parts that `fuse --views a..b -o PART` wrote, given in view order, into the -o file (the same bytes
    /// as one unsplit fusion with fusion.voxel_size = 0); nothing is fused.
    #[arg(long, num_args = 1.., conflicts_with_all = ["scene", "depths", "views", "masks"], requires = "out")]
    pub merge: Vec<PathBuf>,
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
        merge,
    } = args;
    if !merge.is_empty() {
        let out = out.expect("clap requires -o with --merge");
        let n = msder::io::merge_ply_parts(&merge, &out)?;
        println!(
            "merged {} parts: {n} points -> {}",
            merge.len(),
            out.display()
        );
        return Ok(());
    }
    let (scene, depths) = (
        scene.expect("clap requires SCENE without --merge"),
        depths.expect("clap requires --depths without --merge"),
    );
    let cfg = PipelineConfig::load_or_default(config.as_deref())?;
    // Fusion reads the views' maps: no run may be writing them meanwhile (parts of a split fusion share the folder).
    let _lock = msder::lock::lock_folder(
        &depths,
        msder::lock::Access::for_shard(views.is_some()),
        &format!(
            "msder fuse {} --depths {}",
            scene.display(),
            depths.display()
        ),
    )?;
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
