//! `msder score dtu|tnt`: DTU accuracy / completeness / overall, Tanks-and-Temples precision / recall / F-score.

use msder::io::read_ply;
use msder::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum ScoreKind {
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

pub fn run(kind: ScoreKind) -> Result<()> {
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
            let staged = msder::error::StagedFiles::new(&out)?;
            staged.named_as_target(report::write_dtu_clouds(
                staged.staging_dir(),
                &d,
                10.0,
                max_dist,
            ))?;
            let s = &d.scores;
            let mut json = serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
            json["benchmark"] = "dtu".into();
            json["parameters"] =
                serde_json::to_value(&params).map_err(|e| Error::Other(e.to_string()))?;
            json["pred"] = pred.display().to_string().into();
            json["gt"] = gt_path.display().to_string().into();
            json["seconds"] = start.elapsed().as_secs_f64().into();
            staged.named_as_target(msder::io::write_json(&staged.path("scores.json"), &json))?;
            staged.commit()?;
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
            let staged = msder::error::StagedFiles::new(&out)?;
            staged.named_as_target(report::write_tnt_clouds(staged.staging_dir(), &d))?;
            let s = &d.scores;
            staged.named_as_target(report::write_plot(
                &staged.path("curves.png"),
                &report::curve_plot(
                    &s.curve_thresholds,
                    &s.precision_curve,
                    &s.recall_curve,
                    tau,
                ),
            ))?;
            let mut json = serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
            json["benchmark"] = "tnt".into();
            json["parameters"] = serde_json::json!({"tau": tau, "downsample": !no_downsample, "icp": icp, "crop": crop.is_some(), "trans": trans.as_ref().map(|t| t.display().to_string())});
            json["alignment"] = serde_json::to_value(m.transpose().as_slice())
                .map_err(|e| Error::Other(e.to_string()))?;
            json["seconds"] = start.elapsed().as_secs_f64().into();
            staged.named_as_target(msder::io::write_json(&staged.path("scores.json"), &json))?;
            staged.commit()?;
            println!(
                "T&T at tau {tau}: precision {:.4}, recall {:.4}, F-score {:.4}",
                s.precision, s.recall, s.fscore
            );
            println!("  {} of {} predicted and {} of {} GT points evaluated; curves, clouds and scores in {} ({:.1} s)", s.pred_evaluated, s.pred_points, s.gt_evaluated, s.gt_points, out.display(), start.elapsed().as_secs_f64());
            Ok(())
        }
    }
}
