//! `msder bench infer|conv|fuse`: benchmarks measured in one process (medians of several runs, peak RSS).

use super::common::{parse_size, scene_pairs, tempdir_path};
use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::synth::{write_scene, Preset, SynthOptions};
use msder::Result;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum BenchKind {
    /// Depth inference with the default architecture: seconds per view and peak RSS (run one size per process).
    Infer {
        /// A scene to use (default: a generated one at --size).
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long, default_value = "640x512", value_parser = parse_size)]
        size: (u32, u32),
        #[arg(long, default_value_t = 3)]
        views: usize,
        #[arg(long, default_value_t = 0)]
        view: usize,
        /// Infer this many reference views from --view on in each run, reusing views between them as `msder
        /// infer` does (`[depth] view_cache_mb`); times are per reference view.
        #[arg(long, default_value_t = 1)]
        references: usize,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long, default_value_t = 0)]
        max_dim: u32,
        /// pipeline.toml whose [depth] settings to use (e.g. to time the stage-1 aggregation off).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Weights file (default: the shipped model, whose smooth depth is what users' runs see).
        #[arg(long, conflicts_with = "random_weights")]
        model: Option<PathBuf>,
        /// Random weights instead (their noisy stage-1 depth scatters stage 2's memory accesses).
        #[arg(long)]
        random_weights: bool,
    },
    /// candle's conv2d against ours on the network's conv shapes (and the 48x32x128x160 shape).
    Conv {
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Only the shape with this index (0-5, in the printed order).
        #[arg(long)]
        only: Option<usize>,
    },
    /// Filtering and fusion of one reference view on one thread, its maps loaded first (`msder fuse`'s kernel).
    Fuse {
        scene: PathBuf,
        /// The run folder with depth/ and confidence/ (as for `msder fuse`).
        #[arg(long)]
        depths: PathBuf,
        #[arg(long, default_value_t = 0)]
        view: usize,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

pub fn run(what: BenchKind) -> Result<()> {
    match what {
        BenchKind::Infer {
            scene,
            size,
            views,
            view,
            references,
            runs,
            max_dim,
            config,
            model,
            random_weights,
        } => {
            let cfg = PipelineConfig::load_or_default(config.as_deref())?;
            let weights = if random_weights {
                msder::mvs::Weights::random(&cfg.depth.architecture, 0)?
            } else {
                let source = model
                    .map(msder::pipeline::ModelSource::File)
                    .unwrap_or(msder::pipeline::ModelSource::Shipped);
                let (w, _, name) = source.load()?;
                w.check_architecture(&cfg.depth.architecture, std::path::Path::new(&name))?;
                w
            };
            let tmp = tempdir_path("bench");
            let root = match scene {
                Some(s) => s,
                None => {
                    let o = SynthOptions {
                        preset: Preset::Dtu,
                        views: views.max(6),
                        width: size.0,
                        height: size.1,
                        seed: 1,
                        gt_spacing: 20.0,
                        lighting_jitter: 1.0,
                        ..Default::default()
                    };
                    write_scene(&o, &tmp)?;
                    tmp.clone()
                }
            };
            let loaded = Scene::load(&root)?;
            let row = msder::bench::bench_infer(
                &loaded, &weights, view, views, runs, max_dim, &cfg.depth, references,
            )?;
            let _ = std::fs::remove_dir_all(&tmp);
            eprint!("{}", msder::bench::infer_parts_table(&row));
            println!("{row}");
            Ok(())
        }
        BenchKind::Conv { runs, only } => {
            let shapes: [msder::bench::ConvShape; 6] = [
                (48, 32, 32, 128, 160, 3, 1),
                (1, 3, 8, 512, 640, 3, 1),
                (1, 8, 8, 512, 640, 3, 1),
                (1, 16, 16, 256, 320, 3, 2),
                (8, 8, 8, 512, 640, 3, 1),
                (48, 16, 8, 128, 160, 3, 1),
            ];
            for (i, sh) in shapes.into_iter().enumerate() {
                if only.is_some_and(|o| o != i) {
                    continue;
                }
                println!("{}", msder::bench::bench_conv(sh, runs)?);
            }
            Ok(())
        }
        BenchKind::Fuse {
            scene,
            depths,
            view,
            runs,
            config,
        } => {
            let cfg = PipelineConfig::load_or_default(config.as_deref())?;
            let loaded = Scene::load(&scene)?;
            let pairs = scene_pairs(&loaded, &depths, &cfg)?;
            println!(
                "{}",
                msder::bench::bench_fuse_view(&loaded, &pairs, &depths, &cfg.fusion, view, runs)?
            );
            Ok(())
        }
    }
}
