//! `msder calibrate`: Fit fusion's calibrated confidence (`[fusion.calibration]`) on generated scenes with exact
//! ground truth, and print the reliability curves of the raw and the calibrated confidence.

use super::common::{parse_sensor_noise, parse_size, tempdir_path};
use msder::config::PipelineConfig;
use msder::fusion::calibration::{calibration_error, features, reliability, Calibration};
use msder::mvs::eval::{generated_outcomes, PixelOutcome};
use msder::pipeline::ModelSource;
use msder::synth::{Preset, SynthOptions};
use msder::Result;
use std::path::PathBuf;

/// Seeds of the scenes the fit uses (fit + i) and of those it is checked on (check + i): apart from training's
/// and from `eval-depth`'s held-out scenes (2000000 + i).
const FIT_SEEDS: u64 = 3_000_000;
const CHECK_SEEDS: u64 = 3_100_000;
/// The generated scenes, (preset, exposure): each preset also over-exposed, because real photographs saturate
/// (DTU's bright skull) where the depth carried in from the textured surroundings is often right, while a black
/// backdrop is where it is wrong; a fit without saturated surfaces took every saturated pixel for wrong.
const SCENE_KINDS: [(Preset, f64); 6] = [
    (Preset::Dtu, 1.0),
    (Preset::Dtu, 2.0),
    (Preset::Ring, 1.0),
    (Preset::Ring, 2.0),
    (Preset::DarkRing, 1.0),
    (Preset::DarkRing, 2.0),
];

// The arguments of `msder calibrate`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// Weights file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// pipeline.toml whose [depth] (inference) and [fusion] texture_radius to calibrate for.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Scenes per preset (dtu, ring, dark-ring; each at exposure 1 and 2) to fit on, and as many others to check on.
    #[arg(long, default_value_t = 1)]
    pub scenes: usize,
    /// Views per scene (every one is a reference).
    #[arg(long, default_value_t = 12)]
    pub views: usize,
    #[arg(long, default_value = "320x256", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Use every N-th pixel of each depth map.
    #[arg(long, default_value_t = 4)]
    pub stride: usize,
    /// Gaussian sensor noise in the generated scenes' images, standard deviation in grey levels; 0 = each
    /// preset's own (the dark ring's 1, none otherwise). The default is about the noise of the photographs the
    /// project has (DTU's 1.0, the Middlebury pairs' median 0.9), and of the levels tried (0-2) it and 1.5 give
    /// the fit best calibrated on those pairs; renders without noise make a textured pixel look surer than it is
    /// in a photograph.
    #[arg(long, default_value_t = 1.0, value_parser = parse_sensor_noise)]
    pub sensor_noise: f64,
    /// Write the fit and the reliability curves here as JSON.
    #[arg(short, long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: CalibrateArgs) -> Result<()> {
    let cfg = PipelineConfig::load_or_default(args.config.as_deref())?;
    let src = args
        .model
        .map(ModelSource::File)
        .unwrap_or(ModelSource::Shipped);
    let (weights, _, name) = src.load()?;
    weights.check_architecture(&cfg.depth.architecture, std::path::Path::new(&name))?;
    let net = weights.network(&candle_core::Device::Cpu)?;
    let tmp = tempdir_path("calibrate");
    let outcomes = |base: u64| -> Result<Vec<PixelOutcome>> {
        let mut all = Vec::new();
        for (preset, exposure) in SCENE_KINDS {
            for i in 0..args.scenes {
                let opts = SynthOptions {
                    preset,
                    views: args.views,
                    width: args.size.0,
                    height: args.size.1,
                    seed: base + i as u64,
                    gt_spacing: 10.0,
                    exposure,
                    sensor_noise: args.sensor_noise,
                    ..Default::default()
                };
                let o = generated_outcomes(
                    &opts,
                    &net,
                    &cfg.depth,
                    cfg.fusion.texture_radius,
                    args.stride,
                    &tmp,
                )?;
                let right = o.iter().filter(|p| p.right).count();
                eprintln!(
                    "{preset:?} exposure {exposure} seed {}: {} pixels, {:.1}% within 1%",
                    opts.seed,
                    o.len(),
                    100.0 * right as f64 / o.len().max(1) as f64
                );
                all.extend(o);
            }
        }
        Ok(all)
    };
    let fit_set = outcomes(FIT_SEEDS)?;
    let check_set = outcomes(CHECK_SEEDS)?;
    let _ = std::fs::remove_dir_all(&tmp);
    let samples: Vec<([f64; 4], bool)> = fit_set
        .iter()
        .map(|p| {
            (
                features(p.confidence, p.texture_ratio, p.saturated),
                p.right,
            )
        })
        .collect();
    let fit = Calibration::fit(&samples).map_err(msder::Error::Other)?;
    let (mut curves, mut errors) = (serde_json::Map::new(), serde_json::Map::new());
    for (set_name, set) in [("fit", &fit_set), ("check", &check_set)] {
        let right: Vec<bool> = set.iter().map(|p| p.right).collect();
        let raw: Vec<f32> = set.iter().map(|p| p.confidence).collect();
        let calibrated: Vec<f32> = set
            .iter()
            .map(|p| fit.probability(p.confidence, p.texture_ratio, p.saturated))
            .collect();
        for (what, predicted) in [("raw confidence", raw), ("calibrated", calibrated)] {
            let bins = reliability(&predicted, &right, 10);
            println!(
                "{set_name} scenes, {what}: {} pixels, calibration error {:.3}",
                set.len(),
                calibration_error(&bins)
            );
            println!(
                "  {:>9} {:>9} {:>10} {:>9}",
                "bin", "pixels", "predicted", "observed"
            );
            for b in &bins {
                println!(
                    "  {:.1}-{:.1}   {:>9} {:>10.3} {:>9.3}",
                    b.lo, b.hi, b.pixels, b.predicted, b.observed
                );
            }
            let key = format!("{set_name} {what}");
            errors.insert(key.clone(), calibration_error(&bins).into());
            curves.insert(key, serde_json::to_value(&bins).unwrap_or_default());
        }
    }
    println!(
        "\n[fusion.calibration]\nconfidence_logit = {}\ntexture_log = {}\ntexture_log_sq = {}\nsaturated = {}\nbias = {}",
        fit.confidence_logit, fit.texture_log, fit.texture_log_sq, fit.saturated, fit.bias
    );
    if let Some(o) = args.out {
        let json = serde_json::json!({"model": name, "calibration": fit, "reliability": curves, "calibration_error": errors});
        msder::io::write_json(&o, &json)?;
    }
    Ok(())
}
