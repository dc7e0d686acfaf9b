//! Helpers the subcommands share: sizes and view ranges on the command line, the scene's source views, progress
//! bars, scratch folders.

use msder::config::PipelineConfig;
use msder::scene::Scene;
use msder::select::select_views;
use msder::{Error, Result};
use std::path::PathBuf;

pub fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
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

/// `--sensor-noise`: a standard deviation in grey levels, finite and not negative.
pub fn parse_sensor_noise(s: &str) -> std::result::Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!(
            "'{s}' is not a standard deviation in grey levels (a finite number >= 0)"
        )),
    }
}

pub fn tempdir_path(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("msder-{tag}-{}", std::process::id()))
}

/// Source views: RUN/pair.txt (or, for COLMAP's stereo folder, its patch-match.cfg where it names them), else the
/// scene's pair.txt, else view selection.
pub fn scene_pairs(
    scene: &Scene,
    run: &std::path::Path,
    cfg: &PipelineConfig,
) -> Result<Vec<msder::scene::ViewPairs>> {
    let run_pairs = run.join("pair.txt");
    if run_pairs.is_file() {
        return msder::scene::mvsnet::read_pairs(&run_pairs, Some(scene.len()));
    }
    if let Some(p) = msder::colmap_dense::read_patch_match_cfg(&run.join("patch-match.cfg"), scene)?
    {
        return Ok(p);
    }
    match &scene.pairs {
        Some(p) => Ok(p.clone()),
        None => {
            log::info!(
                "{}: no pair.txt, selecting source views",
                scene.root.display()
            );
            Ok(select_views(scene, &cfg.select)?.pairs)
        }
    }
}

/// Parses `a..b` (end exclusive) or a single index into a range of views.
pub fn parse_views(spec: Option<&str>, n: usize) -> Result<std::ops::Range<usize>> {
    let bad = |s: &str| {
        Error::Config(format!(
            "--views '{s}': expected a..b or an index below {n}"
        ))
    };
    let r = match spec {
        None => 0..n,
        Some(s) => match s.split_once("..") {
            Some((a, b)) => {
                let a: usize = if a.is_empty() {
                    0
                } else {
                    a.parse().map_err(|_| bad(s))?
                };
                let b: usize = if b.is_empty() {
                    n
                } else {
                    b.parse().map_err(|_| bad(s))?
                };
                a..b
            }
            None => {
                let a: usize = s.parse().map_err(|_| bad(s))?;
                a..a + 1
            }
        },
    };
    if r.start >= r.end || r.end > n {
        return Err(bad(spec.unwrap_or("")));
    }
    Ok(r)
}

/// A progress bar on a terminal, plain log lines otherwise.
pub fn progress_bar(len: u64, stage: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} views, {elapsed} elapsed, ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(stage.to_string());
    bar
}
