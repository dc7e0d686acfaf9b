//! `msder colmap-export`: write a run's depth maps as a COLMAP dense workspace (for `colmap stereo_fusion`,
//! `poisson_mesher`, `delaunay_mesher`).

use super::common::scene_pairs;
use msder::colmap_dense::{export_workspace, ColmapExport};
use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::Result;
use std::path::{Path, PathBuf};

// The arguments of `msder colmap-export`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct ColmapExportArgs {
    pub scene: PathBuf,
    /// The run folder with depth/ and confidence/ (what `msder infer -o RUN` or `reconstruct -o RUN` wrote).
    #[arg(long)]
    pub depths: PathBuf,
    /// The COLMAP workspace to write (images/, sparse/, stereo/).
    #[arg(short, long)]
    pub out: PathBuf,
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn run(args: ColmapExportArgs) -> Result<()> {
    let cfg = PipelineConfig::load_or_default(args.config.as_deref())?;
    let scene = Scene::load(&args.scene)?;
    let pairs = scene_pairs(&scene, &args.depths, &cfg)?;
    let e = export_workspace(&scene, &pairs, &args.depths, &cfg.fusion, &args.out)?;
    print_export(&e);
    Ok(())
}

/// What `--colmap-out` and `colmap-export` print.
pub fn print_export(e: &ColmapExport) {
    println!(
        "COLMAP workspace: {} ({} views with maps, {} images, {} sparse points{}); fuse it with \
         `colmap stereo_fusion --workspace_path {} --output_path {}`",
        e.workspace.display(),
        e.views,
        e.images,
        e.points3d,
        if e.points_from_scene {
            ", the scene's own"
        } else {
            " encoding our source views"
        },
        e.workspace.display(),
        Path::new(&e.workspace).join("fused.ply").display()
    );
}
