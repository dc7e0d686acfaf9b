use clap::{Parser, Subcommand};
use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::select::{select_views, write_pair_file};
use msder::synth::{write_scene, Preset, SynthOptions};
use msder::{Error, Result};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "msder",
    version,
    about = "Calibrated photos to dense coloured point clouds (MSDER-MVS), and DTU / Tanks-and-Temples scoring"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole pipeline on a scene folder: select views, infer depth, fuse.
    Reconstruct {
        scene: PathBuf,
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Choose source views per reference view and write pair.txt.
    SelectViews {
        scene: PathBuf,
        /// Where to write pair.txt (default SCENE/pair.txt).
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// Replace a pair.txt that msder did not write.
        #[arg(long)]
        force: bool,
        /// Estimate each view's depth range from the sparse points even when the cams give one.
        #[arg(long)]
        estimate_range: bool,
        /// Source views per reference view (overrides [select] num_sources).
        #[arg(long)]
        num_sources: Option<usize>,
        /// Also write the scene in the MVSNet layout here (images, cams with depth ranges, pair.txt).
        #[arg(long)]
        export_mvsnet: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Infer depth and confidence maps with the MSDER network.
    Infer { scene: PathBuf },
    /// Filter depth maps by photometric and geometric consistency and fuse them into a PLY.
    Fuse { scene: PathBuf },
    /// Score a point cloud DTU-style or Tanks-and-Temples-style.
    Score,
    /// Train the MSDER network.
    Train,
    /// Generate a synthetic scene with exact ground truth (MVSNet layout + gt_depth, masks, gt_points.ply).
    Synth {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value_t = Preset::Dtu)]
        preset: Preset,
        /// Number of views (the stereo preset always renders 2).
        #[arg(long, default_value_t = 10)]
        views: usize,
        /// Image size, WIDTHxHEIGHT.
        #[arg(long, default_value = "640x512", value_parser = parse_size)]
        size: (u32, u32),
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Spacing of the ground-truth surface samples in gt_points.ply (scene units, mm).
        #[arg(long, default_value_t = 1.0)]
        gt_spacing: f64,
    },
    /// Generate a scene, reconstruct it with the shipped model and score it against its ground truth.
    Demo {
        #[arg(short, long, default_value = "msder-demo")]
        out: PathBuf,
    },
}

fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}' is not WIDTHxHEIGHT"))?;
    let w: u32 = w
        .trim()
        .parse()
        .map_err(|_| format!("bad width in '{s}'"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|_| format!("bad height in '{s}'"))?;
    Ok((w, h))
}

fn not_built(name: &str) -> Result<()> {
    Err(Error::Other(format!("`msder {name}` is not built yet")))
}

pub fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Synth {
            out,
            preset,
            views,
            size,
            seed,
            gt_spacing,
        } => {
            let options = SynthOptions {
                preset,
                views,
                width: size.0,
                height: size.1,
                seed,
                gt_spacing,
            };
            let s = write_scene(&options, &out)?;
            println!(
                "wrote {} views and {} ground-truth points (spacing {}) to {} in {:.1} s",
                s.views,
                s.gt_points,
                s.gt_spacing,
                out.display(),
                s.seconds
            );
            Ok(())
        }
        Command::Reconstruct { .. } => not_built("reconstruct"),
        Command::SelectViews {
            scene,
            out,
            force,
            estimate_range,
            num_sources,
            export_mvsnet,
            config,
        } => {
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
        Command::Infer { .. } => not_built("infer"),
        Command::Fuse { .. } => not_built("fuse"),
        Command::Score => not_built("score"),
        Command::Train => not_built("train"),
        Command::Demo { .. } => not_built("demo"),
    }
}
