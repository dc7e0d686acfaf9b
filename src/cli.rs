use clap::{Parser, Subcommand};
use msder::config::PipelineConfig;
use msder::io::read_ply;
use msder::mvs::infer::{infer_view, write_view};
use msder::mvs::model::Weights;
use msder::mvs::train::{train, TrainOptions};
use msder::pipeline::{reconstruct, ModelSource, ReconstructOptions};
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
    /// Run the whole pipeline on a scene folder: select views, infer depth, fuse (resumable).
    Reconstruct {
        scene: PathBuf,
        #[arg(short, long)]
        out: PathBuf,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Weights file (default: the model shipped inside msder).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Only these reference views, `a..b` or one index (several processes can share a scene).
        #[arg(long)]
        views: Option<String>,
        /// Downsize images whose longer side exceeds this many pixels.
        #[arg(long)]
        max_dim: Option<u32>,
        /// Recompute every view and redo view selection.
        #[arg(long)]
        force: bool,
        /// No progress output.
        #[arg(long)]
        quiet: bool,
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
    Infer {
        scene: PathBuf,
        /// Weights file (safetensors written by msder).
        #[arg(long, conflicts_with = "init")]
        model: Option<PathBuf>,
        /// Create a model instead of loading one: `random` (default architecture, for tests and benchmarks).
        #[arg(long, value_parser = ["random"])]
        init: Option<String>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Save the created model here.
        #[arg(long)]
        save_model: Option<PathBuf>,
        /// Views to infer, `a..b` (end exclusive) or one index; default all.
        #[arg(long)]
        views: Option<String>,
        #[arg(short, long)]
        out: PathBuf,
        /// Downsize images whose longer side exceeds this many pixels.
        #[arg(long)]
        max_dim: Option<u32>,
        /// Also write dense completed maps to OUT/depth_dense ([depth.complete]: check against the sources'
        /// maps, fill the rest from the row's background, median); fusion keeps reading the raw ones.
        #[arg(long)]
        complete: bool,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Filter depth maps by photometric and geometric consistency and fuse them into a PLY.
    Fuse {
        scene: PathBuf,
        /// The run folder with depth/ and confidence/ (what `msder infer -o RUN` wrote).
        #[arg(long)]
        depths: PathBuf,
        /// Output PLY (default RUN/fused.ply).
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// Reference views to fuse, `a..b` or one index; default all.
        #[arg(long)]
        views: Option<String>,
        /// Also write each view's kept pixels as PNG masks in this folder.
        #[arg(long)]
        masks: Option<PathBuf>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Score a point cloud DTU-style or Tanks-and-Temples-style.
    Score {
        #[command(subcommand)]
        kind: ScoreKind,
    },
    /// Train the MSDER network.
    Train {
        /// `synthetic` (scenes generated on the fly), or a folder: the DTU training layout (Cameras/train,
        /// Depths/, Rectified/) or MVSNet-layout scenes with gt_depth/.
        #[arg(long, default_value = "synthetic")]
        data: String,
        /// Also texture generated scenes with crops of the photographs in this folder (repeatable).
        /// Validation scenes stay procedural.
        #[arg(long = "texture-dir")]
        texture_dirs: Vec<PathBuf>,
        /// Share of the surfaces (all but one weakly textured object) that take a photo texture.
        #[arg(long, default_value_t = 0.5)]
        photo_share: f64,
        /// The model file to write (a checkpoint with optimizer state goes beside it).
        #[arg(long)]
        out: PathBuf,
        /// Continue from a checkpoint (OUT.ckpt.safetensors).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Start from a model file with a fresh optimizer and schedule (fine-tuning).
        #[arg(long)]
        init: Option<PathBuf>,
        #[arg(long, default_value_t = 16)]
        epochs: usize,
        #[arg(long, default_value_t = 100)]
        steps_per_epoch: usize,
        /// Training image size, WIDTHxHEIGHT (multiples of 8).
        #[arg(long, default_value = "160x128", value_parser = parse_size)]
        size: (u32, u32),
        /// Views per sample (reference + sources).
        #[arg(long, default_value_t = 3)]
        views: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 50)]
        checkpoint_every: usize,
        #[arg(long, default_value_t = 4)]
        validation_samples: usize,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Measure a model's depth quality: real stereo pairs with dense GT (Middlebury layout) and generated held-out scenes.
    EvalDepth {
        /// Weights file (default: the shipped model).
        #[arg(long)]
        model: Option<PathBuf>,
        /// A folder of two-view scenes with gt_depth/ (e.g. ../shared/data/middlebury_stereo).
        #[arg(long)]
        stereo: Option<PathBuf>,
        /// Number of generated held-out scenes (seeds 2000000 + i, never used in training).
        #[arg(long, default_value_t = 4)]
        generated: usize,
        #[arg(long, default_value = "320x256", value_parser = parse_size)]
        size: (u32, u32),
        #[arg(long, default_value_t = 5)]
        views: usize,
        /// Write the tables here as JSON.
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// pipeline.toml whose [depth] settings to evaluate with (default: the built-in defaults).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Benchmarks measured in one process (medians of several runs, peak RSS).
    Bench {
        #[command(subcommand)]
        what: BenchKind,
    },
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
        /// Texture surfaces with crops of the photographs in this folder (repeatable).
        #[arg(long = "texture-dir")]
        texture_dirs: Vec<PathBuf>,
        /// Share of the surfaces (all but one weakly textured object) that take a photo texture.
        #[arg(long, default_value_t = 0.5)]
        photo_share: f64,
    },
    /// Generate a scene, reconstruct it with the shipped model and score it against its ground truth.
    Demo {
        #[arg(short, long, default_value = "msder-demo")]
        out: PathBuf,
        /// Weights file (default: the shipped model).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value_t = 8)]
        views: usize,
        #[arg(long, default_value = "480x384", value_parser = parse_size)]
        size: (u32, u32),
        #[arg(long, default_value_t = 2026)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum BenchKind {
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
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long, default_value_t = 0)]
        max_dim: u32,
        /// pipeline.toml whose [depth] settings to use (e.g. to time the stage-1 aggregation off).
        #[arg(long)]
        config: Option<PathBuf>,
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

#[derive(Subcommand)]
enum ScoreKind {
    /// DTU accuracy / completeness / overall (scene units, mm for DTU).
    Dtu {
        /// The predicted cloud (or mesh: its triangles are sampled).
        #[arg(long)]
        pred: PathBuf,
        /// The official DTU evaluation folder (Points/stl, ObsMask), with --scan.
        #[arg(long, requires = "scan")]
        dtu_root: Option<PathBuf>,
        #[arg(long)]
        scan: Option<u32>,
        /// A ground-truth cloud instead of the official layout.
        #[arg(long, conflicts_with = "dtu_root")]
        gt: Option<PathBuf>,
        /// With --gt: an ObsMask .mat (ObsMask, BB, Res) and a Plane .mat (P).
        #[arg(long)]
        obs_mask: Option<PathBuf>,
        #[arg(long)]
        plane: Option<PathBuf>,
        /// With --gt and no ObsMask: cut the prediction to this box, xmin,ymin,zmin,xmax,ymax,zmax.
        #[arg(long)]
        bbox: Option<String>,
        /// Greedy radius downsample of the prediction (0 = off).
        #[arg(long, default_value_t = 0.2)]
        downsample: f64,
        #[arg(long, default_value_t = 20.0)]
        max_dist: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Tanks-and-Temples precision / recall / F-score at threshold tau.
    Tnt {
        #[arg(long)]
        pred: PathBuf,
        #[arg(long)]
        gt: PathBuf,
        #[arg(long)]
        tau: f64,
        /// The official crop volume json.
        #[arg(long)]
        crop: Option<PathBuf>,
        /// 4x4 alignment matrix applied to the prediction.
        #[arg(long)]
        trans: Option<PathBuf>,
        /// Refine the alignment with point-to-point ICP with scale, in three passes.
        #[arg(long)]
        icp: bool,
        /// Skip the tau/2 voxel downsample of both clouds.
        #[arg(long)]
        no_downsample: bool,
        #[arg(short, long)]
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

fn tempdir_path(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("msder-{tag}-{}", std::process::id()))
}

/// Source views: RUN/pair.txt, else the scene's pair.txt, else view selection.
fn scene_pairs(
    scene: &Scene,
    run: &std::path::Path,
    cfg: &PipelineConfig,
) -> Result<Vec<msder::scene::ViewPairs>> {
    let run_pairs = run.join("pair.txt");
    if run_pairs.is_file() {
        return msder::scene::mvsnet::read_pairs(&run_pairs, Some(scene.len()));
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
fn parse_views(spec: Option<&str>, n: usize) -> Result<std::ops::Range<usize>> {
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
fn progress_bar(len: u64, stage: &str) -> indicatif::ProgressBar {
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

fn score_command(kind: ScoreKind) -> Result<()> {
    // Scoring is short and allocates its clouds and trees once: small pages fault in cheaply, where huge pages
    // may first make the kernel compact memory (see the function). Inference and training keep them (TLB reach).
    msder::alloc::disable_transparent_huge_pages();
    use msder::score::{check_cloud, dtu, mat, report, tnt};
    match kind {
        ScoreKind::Dtu {
            pred,
            dtu_root,
            scan,
            gt,
            obs_mask,
            plane,
            bbox,
            downsample,
            max_dist,
            seed,
            out,
        } => {
            let start = std::time::Instant::now();
            let (gt_path, obs_path, plane_path) = match (&dtu_root, scan, &gt) {
                (Some(root), Some(n), _) => (
                    root.join(format!("Points/stl/stl{n:03}_total.ply")),
                    Some(root.join(format!("ObsMask/ObsMask{n}_10.mat"))),
                    Some(root.join(format!("ObsMask/Plane{n}.mat"))),
                ),
                (None, _, Some(g)) => (g.clone(), obs_mask.clone(), plane.clone()),
                _ => {
                    return Err(Error::Config(
                        "give --dtu-root DIR --scan N, or --gt G.ply".into(),
                    ))
                }
            };
            let (pred_cloud, gt_cloud) = rayon::join(|| read_ply(&pred), || read_ply(&gt_path));
            let (pred_cloud, gt_cloud) = (pred_cloud?, gt_cloud?);
            check_cloud(&pred_cloud, &pred, "predicted")?;
            check_cloud(&gt_cloud, &gt_path, "ground-truth")?;
            let bbox = match bbox {
                Some(s) => {
                    let v: Vec<f64> = s
                        .split(',')
                        .map(|t| t.trim().parse::<f64>())
                        .collect::<std::result::Result<_, _>>()
                        .map_err(|_| {
                            Error::Config(format!("--bbox '{s}': six numbers, comma-separated"))
                        })?;
                    if v.len() != 6 {
                        return Err(Error::Config(format!(
                            "--bbox '{s}': six numbers, comma-separated"
                        )));
                    }
                    Some([[v[0], v[1], v[2]], [v[3], v[4], v[5]]])
                }
                None => None,
            };
            let masks = dtu::DtuMasks {
                obs: obs_path.as_deref().map(mat::read_obs_mask).transpose()?,
                bbox,
                plane: plane_path.as_deref().map(mat::read_plane).transpose()?,
            };
            let points = if pred_cloud.faces.is_empty() {
                pred_cloud.positions.clone()
            } else {
                dtu::sample_mesh(&pred_cloud, downsample.max(1e-6))
            };
            let params = dtu::DtuParams {
                downsample,
                max_dist,
                seed,
                ..Default::default()
            };
            log::debug!("read in {:.2} s", start.elapsed().as_secs_f64());
            let d = dtu::score(&points, &gt_cloud.positions, &masks, &params);
            log::debug!("scored at {:.2} s", start.elapsed().as_secs_f64());
            if d.scores.accuracy_points == 0 {
                log::warn!(
                    "no predicted point lies inside the mask/box: accuracy is undefined (NaN)"
                );
            }
            std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
            report::write_dtu_clouds(&out, &d, 10.0, max_dist)?;
            let s = &d.scores;
            let mut json = serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
            json["benchmark"] = "dtu".into();
            json["parameters"] =
                serde_json::to_value(&params).map_err(|e| Error::Other(e.to_string()))?;
            json["pred"] = pred.display().to_string().into();
            json["gt"] = gt_path.display().to_string().into();
            json["seconds"] = start.elapsed().as_secs_f64().into();
            msder::io::write_json(&out.join("scores.json"), &json)?;
            println!("DTU: accuracy {:.4} (median {:.4}), completeness {:.4} (median {:.4}), overall {:.4}", s.accuracy, s.accuracy_median, s.completeness, s.completeness_median, s.overall);
            println!(
                "  prediction {} points -> {} after downsampling, {} in the box, {} in the mask ({} under {max_dist}); GT {} points, {} above the plane ({} under {max_dist})",
                s.pred_points, s.pred_downsampled, s.pred_in_box, s.pred_in_mask, s.accuracy_points, s.gt_points, s.gt_above_plane, s.completeness_points
            );
            println!(
                "  scores, error clouds in {} ({:.1} s)",
                out.display(),
                start.elapsed().as_secs_f64()
            );
            Ok(())
        }
        ScoreKind::Tnt {
            pred,
            gt,
            tau,
            crop,
            trans,
            icp,
            no_downsample,
            out,
        } => {
            let start = std::time::Instant::now();
            if !(tau > 0.0) {
                return Err(Error::Config("--tau must be positive".into()));
            }
            let (p, g) = rayon::join(|| read_ply(&pred), || read_ply(&gt));
            let (p, g) = (p?, g?);
            check_cloud(&p, &pred, "predicted")?;
            check_cloud(&g, &gt, "ground-truth")?;
            let crop = crop.as_deref().map(tnt::CropVolume::load).transpose()?;
            let mut m = match &trans {
                Some(t) => tnt::read_matrix(t)?,
                None => nalgebra::Matrix4::identity(),
            };
            if icp {
                m = tnt::refine_alignment(&p.positions, &g.positions, &m, tau);
            }
            let aligned = tnt::transform(&p.positions, &m);
            log::debug!("read in {:.2} s", start.elapsed().as_secs_f64());
            let d = tnt::score(&aligned, &g.positions, tau, crop.as_ref(), !no_downsample);
            log::debug!("scored at {:.2} s", start.elapsed().as_secs_f64());
            std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
            report::write_tnt_clouds(&out, &d)?;
            let s = &d.scores;
            report::write_plot(
                &out.join("curves.png"),
                &report::curve_plot(
                    &s.curve_thresholds,
                    &s.precision_curve,
                    &s.recall_curve,
                    tau,
                ),
            )?;
            let mut json = serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
            json["benchmark"] = "tnt".into();
            json["parameters"] = serde_json::json!({"tau": tau, "downsample": !no_downsample, "icp": icp, "crop": crop.is_some(), "trans": trans.as_ref().map(|t| t.display().to_string())});
            json["alignment"] = serde_json::to_value(m.transpose().as_slice())
                .map_err(|e| Error::Other(e.to_string()))?;
            json["seconds"] = start.elapsed().as_secs_f64().into();
            msder::io::write_json(&out.join("scores.json"), &json)?;
            println!(
                "T&T at tau {tau}: precision {:.4}, recall {:.4}, F-score {:.4}",
                s.precision, s.recall, s.fscore
            );
            println!("  {} of {} predicted and {} of {} GT points evaluated; curves, clouds and scores in {} ({:.1} s)", s.pred_evaluated, s.pred_points, s.gt_evaluated, s.gt_points, out.display(), start.elapsed().as_secs_f64());
            Ok(())
        }
    }
}

fn run_reconstruct(opts: &ReconstructOptions, quiet: bool) -> Result<msder::pipeline::RunReport> {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal() && !quiet;
    let bars: std::sync::Mutex<Option<(String, indicatif::ProgressBar)>> =
        std::sync::Mutex::new(None);
    let report = reconstruct(opts, &|stage, done, total| {
        if quiet {
            return;
        }
        if !tty {
            eprintln!("{stage}: {done}/{total}");
            return;
        }
        let mut g = bars.lock().expect("progress lock");
        if g.as_ref().is_none_or(|(s, _)| s != stage) {
            if let Some((_, b)) = g.take() {
                b.finish_and_clear();
            }
            *g = Some((stage.to_string(), progress_bar(total as u64, stage)));
        }
        if let Some((_, b)) = g.as_ref() {
            b.set_position(done as u64);
        }
    })?;
    if let Some((_, b)) = bars.lock().expect("progress lock").take() {
        b.finish_and_clear();
    }
    Ok(report)
}

fn print_report(r: &msder::pipeline::RunReport, out: &std::path::Path) {
    for w in &r.warnings {
        log::warn!("{w}");
    }
    let times: Vec<String> = r
        .stages
        .iter()
        .map(|s| format!("{} {:.1} s", s.stage, s.seconds))
        .collect();
    println!(
        "{} views ({} inferred, {} reused) with {}; {}; peak memory {:.0} MB",
        r.views_total,
        r.views_inferred.len(),
        r.views_reused.len(),
        r.model,
        times.join(", "),
        r.peak_rss_mb.unwrap_or(f64::NAN)
    );
    match (&r.fused_ply, r.points) {
        (Some(p), Some(n)) => println!(
            "fused cloud: {p} ({n} points); depth previews in {}",
            out.join("previews").display()
        ),
        _ => println!(
            "no fused cloud yet; depth maps in {}",
            out.join("depth").display()
        ),
    }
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
            texture_dirs,
            photo_share,
        } => {
            let photos = msder::synth::PhotoBank::load_dirs(&texture_dirs)?;
            let options = SynthOptions {
                photos,
                photo_share,
                preset,
                views,
                width: size.0,
                height: size.1,
                seed,
                gt_spacing,
                lighting_jitter: 1.0,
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
        Command::Reconstruct {
            scene,
            out,
            config,
            model,
            views,
            max_dim,
            force,
            quiet,
        } => {
            let mut cfg = PipelineConfig::load_or_default(config.as_deref())?;
            if let Some(m) = max_dim {
                cfg.depth.max_dim = m;
            }
            let n = Scene::load(&scene)?.len();
            let views = views
                .as_deref()
                .map(|v| parse_views(Some(v), n))
                .transpose()?;
            let opts = ReconstructOptions {
                scene,
                out,
                config: cfg,
                model: model.map(ModelSource::File).unwrap_or(ModelSource::Shipped),
                views,
                force,
            };
            let report = run_reconstruct(&opts, quiet)?;
            if !quiet {
                print_report(&report, &opts.out);
            }
            Ok(())
        }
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
        Command::Infer {
            scene,
            model,
            init,
            seed,
            save_model,
            views,
            out,
            max_dim,
            complete,
            config,
        } => {
            let mut cfg = PipelineConfig::load_or_default(config.as_deref())?;
            if let Some(m) = max_dim {
                cfg.depth.max_dim = m;
            }
            let weights = match (&model, &init) {
                (Some(p), _) => {
                    let w = Weights::load(p)?;
                    w.check_architecture(&cfg.depth.architecture, p)?;
                    w
                }
                (None, Some(_)) => Weights::random(&cfg.depth.architecture, seed)?,
                (None, None) => {
                    return Err(Error::Config("give --model FILE or --init random".into()))
                }
            };
            if let Some(p) = &save_model {
                weights.save(p)?;
                println!("saved the model to {}", p.display());
            }
            let loaded = Scene::load(&scene)?;
            let pairs = match &loaded.pairs {
                Some(p) => p.clone(),
                None => {
                    log::info!("{}: no pair.txt, selecting source views", scene.display());
                    select_views(&loaded, &cfg.select)?.pairs
                }
            };
            let range = parse_views(views.as_deref(), loaded.len())?;
            let device = candle_core::Device::Cpu;
            let net = weights.network(&device)?;
            let bar = progress_bar(range.len() as u64, "infer");
            let start = std::time::Instant::now();
            for v in range.clone() {
                let sources: Vec<usize> = pairs
                    .iter()
                    .find(|p| p.reference == v)
                    .map(|p| p.sources.iter().map(|s| s.0).collect())
                    .unwrap_or_default();
                let r = infer_view(&loaded, &net, &cfg.depth, v, &sources, &device)?;
                write_view(&out, &loaded, &r)?;
                bar.inc(1);
            }
            bar.finish_and_clear();
            println!(
                "inferred {} views in {:.1} s ({:.2} s/view); depth maps in {}",
                range.len(),
                start.elapsed().as_secs_f64(),
                start.elapsed().as_secs_f64() / range.len().max(1) as f64,
                out.join("depth").display()
            );
            if complete {
                let views: Vec<usize> = range.clone().collect();
                let n = msder::mvs::complete::complete_run(
                    &loaded,
                    &out,
                    &views,
                    &pairs,
                    cfg.depth.num_views - 1,
                    &cfg.depth.complete,
                )?;
                println!(
                    "completed {n} depth maps in {}",
                    out.join("depth_dense").display()
                );
            }
            Ok(())
        }
        Command::Fuse {
            scene,
            depths,
            out,
            views,
            masks,
            config,
        } => {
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
        Command::Score { kind } => score_command(kind),
        Command::Bench { what } => match what {
            BenchKind::Infer {
                scene,
                size,
                views,
                view,
                runs,
                max_dim,
                config,
            } => {
                let cfg = PipelineConfig::load_or_default(config.as_deref())?;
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
                let row =
                    msder::bench::bench_infer(&loaded, view, views, runs, max_dim, &cfg.depth)?;
                let _ = std::fs::remove_dir_all(&tmp);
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
                    msder::bench::bench_fuse_view(
                        &loaded,
                        &pairs,
                        &depths,
                        &cfg.fusion,
                        view,
                        runs
                    )?
                );
                Ok(())
            }
        },
        Command::EvalDepth {
            model,
            stereo,
            generated,
            size,
            views,
            out,
            config,
        } => {
            use msder::mvs::eval::{eval_generated, eval_stereo};
            let cfg = PipelineConfig::load_or_default(config.as_deref())?;
            let src = model.map(ModelSource::File).unwrap_or(ModelSource::Shipped);
            let (weights, _, name) = src.load()?;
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
                for sc in scenes {
                    let r = eval_stereo(&sc, &net, &cfg.depth)?;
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
                let json = serde_json::json!({"model": name, "stereo": stereo_rows, "generated": gen_rows});
                msder::io::write_json(&o, &json)?;
            }
            Ok(())
        }
        Command::Train {
            data,
            out,
            resume,
            init,
            epochs,
            steps_per_epoch,
            size,
            views,
            seed,
            lr,
            checkpoint_every,
            validation_samples,
            config,
            texture_dirs,
            photo_share,
        } => {
            let cfg = PipelineConfig::load_or_default(config.as_deref())?;
            let opts = TrainOptions {
                texture_dirs,
                photo_share,
                data,
                out: out.clone(),
                resume,
                init,
                epochs,
                steps_per_epoch,
                width: size.0,
                height: size.1,
                views,
                seed,
                lr,
                checkpoint_every: checkpoint_every.max(1),
                validation_samples,
                command: std::env::args().collect::<Vec<_>>().join(" "),
            };
            let bar = progress_bar((epochs * steps_per_epoch) as u64, "train");
            let start = std::time::Instant::now();
            let (err, within) = train(&opts, &cfg.depth, |step, total, loss, lr| {
                bar.set_position(step as u64);
                bar.set_message(format!("loss {loss:.4}"));
                if bar.is_hidden() && (step % 10 == 0 || step == total) {
                    log::info!(
                        "step {step}/{total} loss {loss:.4} lr {lr:.2e} ({:.2} s/step)",
                        start.elapsed().as_secs_f64() / step as f64
                    );
                }
            })?;
            bar.finish_and_clear();
            println!("trained {} steps in {:.0} s; validation error {err:.3} intervals, {:.1}% within 1%; model {}", epochs * steps_per_epoch, start.elapsed().as_secs_f64(), 100.0 * within, out.display());
            Ok(())
        }
        Command::Demo {
            out,
            model,
            views,
            size,
            seed,
        } => demo(&out, model, views, size, seed),
    }
}
