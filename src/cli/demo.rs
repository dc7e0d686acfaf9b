//! `msder demo`: Generate a scene, reconstruct it with the shipped model and score it against its ground truth.

use super::common::parse_size;
use super::reconstruct::{print_report, run_reconstruct};
use msder::config::PipelineConfig;
use msder::io::read_ply;
use msder::pipeline::{ModelSource, ReconstructOptions};
use msder::synth::{write_scene, Preset, SynthOptions};
use msder::{Error, Result};
use std::path::PathBuf;

// The arguments of `msder demo`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct DemoArgs {
    #[arg(short, long, default_value = "msder-demo")]
    pub out: PathBuf,
    /// Weights file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    #[arg(long, default_value = "480x384", value_parser = parse_size)]
    pub size: (u32, u32),
    #[arg(long, default_value_t = 2026)]
    pub seed: u64,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let DemoArgs {
        out,
        model,
        views,
        size,
        seed,
    } = args;
    demo(&out, model, views, size, seed)
}

fn demo(
    out: &std::path::Path,
    model: Option<PathBuf>,
    views: usize,
    size: (u32, u32),
    seed: u64,
) -> Result<()> {
    use msder::score::dtu;
    let start = std::time::Instant::now();
    let scene_dir = out.join("scene");
    let options = SynthOptions {
        preset: Preset::Dtu,
        views,
        width: size.0,
        height: size.1,
        seed,
        gt_spacing: 1.0,
        lighting_jitter: 1.0,
        ..Default::default()
    };
    let s = write_scene(&options, &scene_dir)?;
    println!(
        "generated a DTU-like scene: {} views at {}x{}, {} ground-truth points ({:.1} s)",
        s.views, size.0, size.1, s.gt_points, s.seconds
    );
    let run = out.join("run");
    let opts = ReconstructOptions {
        scene: scene_dir.clone(),
        out: run.clone(),
        config: PipelineConfig::default(),
        model: model.map(ModelSource::File).unwrap_or(ModelSource::Shipped),
        views: None,
        force: false,
        stage: Default::default(),
        report: None,
        task_reports: None,
        adapt: None,
    };
    let report = run_reconstruct(&opts, false)?;
    print_report(&report, &run);
    let fused = read_ply(&run.join("fused.ply"))?;
    let gt = read_ply(&scene_dir.join("gt_points.ply"))?;
    if fused.is_empty() {
        return Err(Error::Other(
            "the fused cloud is empty: nothing to score".into(),
        ));
    }
    let masks = dtu::DtuMasks {
        obs: None,
        bbox: None,
        plane: None,
    };
    let params = dtu::DtuParams {
        downsample: 0.2,
        ..Default::default()
    };
    let d = dtu::score(&fused.positions, &gt.positions, &masks, &params);
    let sc = out.join("score");
    std::fs::create_dir_all(&sc).map_err(|e| Error::io(&sc, e))?;
    msder::score::report::write_dtu_clouds(&sc, &d, 10.0, params.max_dist)?;
    let mut json = serde_json::to_value(&d.scores).map_err(|e| Error::Other(e.to_string()))?;
    json["benchmark"] = "dtu (generated scene, mm)".into();
    msder::io::write_json(&sc.join("scores.json"), &json)?;
    println!(
        "DTU-style score against the scene's ground truth (mm): accuracy {:.3}, completeness {:.3}, overall {:.3}",
        d.scores.accuracy, d.scores.completeness, d.scores.overall
    );
    println!(
        "open {} in MeshLab; previews in {}; error clouds in {} (total {:.0} s)",
        run.join("fused.ply").display(),
        run.join("previews").display(),
        sc.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
