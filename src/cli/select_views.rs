//! `msder select-views`: Choose source views per reference view and write pair.txt.

use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::select::{select_views, write_pair_file};
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder select-views`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct SelectViewsArgs {
    pub scene: PathBuf,
    /// Where to write pair.txt (default SCENE/pair.txt).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// Replace a pair.txt that msder did not write.
    #[arg(long)]
    pub force: bool,
    /// Estimate each view's depth range from the sparse points even when the cams give one.
    #[arg(long)]
    pub estimate_range: bool,
    /// Source views per reference view (overrides [select] num_sources).
    #[arg(long)]
    pub num_sources: Option<usize>,
    /// Also write the scene in the MVSNet layout here (images, cams with depth ranges, pair.txt).
    #[arg(long)]
    pub export_mvsnet: Option<PathBuf>,
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn run(args: SelectViewsArgs) -> Result<()> {
    let SelectViewsArgs {
        scene,
        out,
        force,
        estimate_range,
        num_sources,
        export_mvsnet,
        config,
    } = args;
    let mut cfg = PipelineConfig::load_or_default(config.as_deref())?.select;
    cfg.estimate_range |= estimate_range;
    if let Some(n) = num_sources {
        cfg.num_sources = n;
    }
    let mut loaded = Scene::load(&scene)?;
    let sel = select_views(&loaded, &cfg)?;
    for w in &sel.warnings {
        log::warn!("{w}");
    }
    let path = out.unwrap_or_else(|| scene.join("pair.txt"));
    write_pair_file(&path, &sel.pairs, force)?;
    println!(
        "{} views, scored by {:?}; wrote {}",
        loaded.len(),
        sel.method,
        path.display()
    );
    for (i, p) in sel.pairs.iter().enumerate() {
        let r = sel.ranges[i].as_ref();
        let top: Vec<String> = p
            .sources
            .iter()
            .take(3)
            .map(|(j, s)| format!("{j} ({s:.2})"))
            .collect();
        println!(
            "  view {i:3}: sources {}{}; depth {}{}",
            top.join(", "),
            if p.sources.len() > 3 {
                format!(" +{}", p.sources.len() - 3)
            } else {
                String::new()
            },
            r.map(|r| format!("{:.4} .. {:.4} ({:?})", r.min, r.max, r.source))
                .unwrap_or_else(|| "unknown".into()),
            sel.suggested_planes[i]
                .map(|n| format!(", {n} inverse-depth planes suggested"))
                .unwrap_or_default()
        );
    }
    if let Some(dir) = export_mvsnet {
        for (v, r) in loaded.views.iter_mut().zip(&sel.ranges) {
            v.depth_range = r.clone();
        }
        loaded.pairs = Some(sel.pairs.clone());
        msder::scene::mvsnet::write_scene(&loaded, &dir)?;
        println!(
            "exported the scene in the MVSNet layout to {}",
            dir.display()
        );
    }
    Ok(())
}
