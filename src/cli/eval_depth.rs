//! `msder eval-depth`: Measure a model's depth quality: real stereo pairs with dense GT (Middlebury layout) and generated held-out scenes.

use super::common::{parse_size, tempdir_path};
use msder::config::PipelineConfig;
use msder::pipeline::ModelSource;
use msder::{Error, Result};
use std::path::PathBuf;

// The arguments of `msder eval-depth`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct EvalDepthArgs {
    /// Weights file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A folder of two-view scenes with gt_depth/ (e.g. ../shared/data/middlebury_stereo).
    #[arg(long)]
    pub stereo: Option<PathBuf>,
    /// Number of generated held-out scenes (seeds 2000000 + i, never used in training).
    #[arg(long, default_value_t = 4)]
    pub generated: usize,
    #[arg(long, default_value = "320x256", value_parser = parse_size)]
    pub size: (u32, u32),
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    /// Write the tables here as JSON.
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// pipeline.toml whose [depth] settings to evaluate with (default: the built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Adapt the model to each stereo pair first, on that pair's own two images (`--adapt`, no ground truth),
    /// for this many steps; 0 = off. The per-pair times are in the JSON.
    #[arg(long, default_value_t = 0)]
    pub adapt_steps: usize,
}

pub fn run(args: EvalDepthArgs) -> Result<()> {
    let EvalDepthArgs {
        model,
        stereo,
        generated,
        size,
        views,
        out,
        config,
        adapt_steps,
    } = args;
    use msder::mvs::eval::{eval_generated, eval_stereo};
    let cfg = PipelineConfig::load_or_default(config.as_deref())?;
    let src = model.map(ModelSource::File).unwrap_or(ModelSource::Shipped);
    let (weights, fingerprint, name) = src.load()?;
    weights.check_architecture(&cfg.depth.architecture, std::path::Path::new(&name))?;
    let net = weights.network(&candle_core::Device::Cpu)?;
    let mut stereo_rows = Vec::new();
    if let Some(dir) = &stereo {
        let mut scenes: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| Error::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("gt_depth").is_dir())
            .collect();
        scenes.sort();
        println!(
            "{:<14} {:>9} {:>8} {:>10}   network alone: {:>8} {:>10}",
            "scene", "GT px", "bad 2px", "within 1%", "bad 2px", "within 1%"
        );
        let adapt_tmp = tempdir_path("adapt");
        for sc in scenes {
            let r = if adapt_steps > 0 {
                let dir = adapt_tmp.join(sc.file_name().unwrap_or_default());
                let (w, report) = msder::mvs::adapt::adapt_model(
                    &sc,
                    &weights,
                    fingerprint,
                    &cfg.depth,
                    &cfg.adapt.with_steps(Some(adapt_steps)),
                    &dir,
                    &|_, _| {},
                )?;
                let mut r = eval_stereo(
                    &sc,
                    &w.network(&candle_core::Device::Cpu)?,
                    &cfg.depth,
                    cfg.fusion.texture_radius,
                )?;
                r.adapt_seconds = Some(report.seconds);
                let _ = std::fs::remove_dir_all(&dir);
                r
            } else {
                eval_stereo(&sc, &net, &cfg.depth, cfg.fusion.texture_radius)?
            };
            println!(
                "{:<14} {:>9} {:>7.1}% {:>9.1}%                  {:>7.1}% {:>9.1}%",
                r.scene,
                r.gt_pixels,
                100.0 * r.bad2,
                100.0 * r.within_1pct,
                100.0 * r.bad2_network,
                100.0 * r.within_1pct_network
            );
            stereo_rows.push(r);
        }
        let _ = std::fs::remove_dir_all(&adapt_tmp);
        let n = stereo_rows.len().max(1) as f64;
        let total_px: usize = stereo_rows.iter().map(|r| r.gt_pixels).sum();
        let mean = |f: fn(&msder::mvs::eval::StereoRow) -> f64| {
            100.0 * stereo_rows.iter().map(f).sum::<f64>() / n
        };
        println!(
            "{:<14} {:>9} {:>7.1}% {:>9.1}%                  {:>7.1}% {:>9.1}%   (mean over scenes)",
            "all",
            total_px,
            mean(|r| r.bad2),
            mean(|r| r.within_1pct),
            mean(|r| r.bad2_network),
            mean(|r| r.within_1pct_network)
        );
    }
    let mut reliability_json = serde_json::Value::Null;
    if !stereo_rows.is_empty() {
        print_bad_by_kind(&stereo_rows);
        reliability_json = print_stereo_reliability(&stereo_rows, &cfg.fusion.calibration);
    }
    let tmp = tempdir_path("eval");
    let mut gen_rows = Vec::new();
    if generated > 0 {
        println!(
            "{:<10} {:>9} {:>12} {:>10}",
            "held-out", "pixels", "median rel", "within 1%"
        );
    }
    for i in 0..generated {
        let r = eval_generated(2_000_000 + i as u64, size, views, &net, &cfg.depth, &tmp)?;
        println!(
            "{:<10} {:>9} {:>11.3}% {:>9.1}%",
            r.seed,
            r.pixels,
            100.0 * r.median_rel_error,
            100.0 * r.within_1pct
        );
        gen_rows.push(r);
    }
    let _ = std::fs::remove_dir_all(&tmp);
    if let Some(o) = out {
        let json = serde_json::json!({"model": name, "stereo": stereo_rows, "generated": gen_rows, "stereo_reliability": reliability_json});
        msder::io::write_json(&o, &json)?;
    }
    Ok(())
}

/// Where each pair's bad pixels are (`StereoRow::bad_by_kind`), in % of its GT pixels, and the mean over the pairs:
/// what part of the bad-2px share matching could win back (textured pixels) and what needs a prior instead.
fn print_bad_by_kind(rows: &[msder::mvs::eval::StereoRow]) {
    use msder::mvs::eval::{BadPixelBreakdown, KindShares, OCCLUSION_PX, UNTEXTURED_RATIO};
    println!(
        "bad 2px by kind, % of GT pixels (out = outside the right view, occl = occluded in it by > {OCCLUSION_PX} px, \
         untex = texture ratio < {UNTEXTURED_RATIO} or saturated, text = the rest; near = depth too near):"
    );
    println!(
        "{:<14} {:>29}   {:>35}   {:>35}",
        "", "GT pixels", "network alone: bad", "completed: bad"
    );
    let head = |near: bool| {
        format!(
            "{:>6} {:>6} {:>6} {:>6}{}",
            "out",
            "occl",
            "untex",
            "text",
            if near {
                format!(" {:>5}", "near")
            } else {
                String::new()
            }
        )
    };
    println!(
        "{:<14} {}   {}   {}",
        "scene",
        head(false),
        head(true),
        head(true)
    );
    let cells = |k: &KindShares, near: Option<f64>| {
        let mut t: String = k
            .values()
            .iter()
            .map(|v| format!("{:>6.1} ", 100.0 * v))
            .collect();
        if let Some(n) = near {
            t.push_str(&format!("{:>5.1}", 100.0 * n));
        }
        t
    };
    let line = |name: &str, b: &BadPixelBreakdown| {
        println!(
            "{:<14} {}  {}  {}",
            name,
            cells(&b.pixels, None),
            cells(&b.network, Some(b.network_too_near)),
            cells(&b.completed, Some(b.completed_too_near))
        )
    };
    for r in rows {
        line(&r.scene, &r.bad_by_kind);
    }
    let n = rows.len().max(1) as f64;
    let mean = |f: fn(&BadPixelBreakdown) -> &KindShares| {
        let mut m = KindShares::default();
        for r in rows {
            let k = f(&r.bad_by_kind);
            m.out_of_view += k.out_of_view / n;
            m.occluded += k.occluded / n;
            m.untextured += k.untextured / n;
            m.textured += k.textured / n;
        }
        m
    };
    let mean_of =
        |f: fn(&BadPixelBreakdown) -> f64| rows.iter().map(|r| f(&r.bad_by_kind)).sum::<f64>() / n;
    line(
        "all (mean)",
        &BadPixelBreakdown {
            pixels: mean(|b| &b.pixels),
            network: mean(|b| &b.network),
            completed: mean(|b| &b.completed),
            network_too_near: mean_of(|b| b.network_too_near),
            completed_too_near: mean_of(|b| b.completed_too_near),
        },
    );
}

/// The reliability curves of the network maps' raw and calibrated confidence over every pair's GT pixels (real
/// photographs: the calibration was fitted on generated scenes only). Returns them for the JSON.
fn print_stereo_reliability(
    rows: &[msder::mvs::eval::StereoRow],
    calibration: &msder::fusion::calibration::Calibration,
) -> serde_json::Value {
    use msder::fusion::calibration::{calibration_error, reliability};
    let all: Vec<_> = rows.iter().flat_map(|r| r.outcomes.iter()).collect();
    let right: Vec<bool> = all.iter().map(|p| p.right).collect();
    let raw: Vec<f32> = all.iter().map(|p| p.confidence).collect();
    let calibrated: Vec<f32> = all
        .iter()
        .map(|p| calibration.probability(p.confidence, p.texture_ratio, p.saturated))
        .collect();
    let mut out = serde_json::Map::new();
    println!("reliability of the network maps' confidence on the GT pixels (within 1%):");
    println!("  {:>9} {:>21} {:>21}", "", "raw", "calibrated");
    println!(
        "  {:>9} {:>9} {:>5} {:>5} {:>9} {:>5} {:>5}",
        "bin", "pixels", "pred", "obs", "pixels", "pred", "obs"
    );
    let (b_raw, b_cal) = (
        reliability(&raw, &right, 10),
        reliability(&calibrated, &right, 10),
    );
    for (a, b) in b_raw.iter().zip(&b_cal) {
        println!(
            "  {:.1}-{:.1}   {:>9} {:>5.2} {:>5.2} {:>9} {:>5.2} {:>5.2}",
            a.lo, a.hi, a.pixels, a.predicted, a.observed, b.pixels, b.predicted, b.observed
        );
    }
    let (e_raw, e_cal) = (calibration_error(&b_raw), calibration_error(&b_cal));
    println!("  calibration error: raw {e_raw:.3}, calibrated {e_cal:.3}");
    out.insert(
        "raw".into(),
        serde_json::to_value(&b_raw).unwrap_or_default(),
    );
    out.insert(
        "calibrated".into(),
        serde_json::to_value(&b_cal).unwrap_or_default(),
    );
    out.insert("calibration_error_raw".into(), e_raw.into());
    out.insert("calibration_error_calibrated".into(), e_cal.into());
    out.into()
}
