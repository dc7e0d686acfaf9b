//! `msder train`: Train the MSDER network.

use super::common::{parse_sensor_noise, parse_size, progress_bar};
use msder::config::PipelineConfig;
use msder::mvs::train::unlabeled::PseudoLabelConfig;
use msder::mvs::train::{train, LossWeights, TrainOptions};
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder train`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// `synthetic` (scenes generated on the fly), or a folder: the DTU training layout (Cameras/train,
    /// Depths/, Rectified/) or MVSNet-layout scenes with gt_depth/.
    #[arg(long, default_value = "synthetic")]
    pub data: String,
    /// Also texture generated scenes with crops of the photographs in this folder (repeatable).
    /// Validation scenes stay procedural.
    #[arg(long = "texture-dir")]
    pub texture_dirs: Vec<PathBuf>,
    /// Share of the surfaces (all but one weakly textured object) that take a photo texture.
    #[arg(long, default_value_t = 0.5)]
    pub photo_share: f64,
    /// Gaussian sensor noise in the generated samples: a standard deviation drawn per sample from 0 to this
    /// many grey levels (renders have none, photographs do); 0 = none.
    #[arg(long, default_value_t = 0.0, value_parser = parse_sensor_noise)]
    pub sensor_noise: f64,
    /// The model file to write (a checkpoint with optimizer state goes beside it).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from a checkpoint (OUT.ckpt.safetensors).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Start from a model file with a fresh optimizer and schedule (fine-tuning).
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[arg(long, default_value_t = 16)]
    pub epochs: usize,
    #[arg(long, default_value_t = 100)]
    pub steps_per_epoch: usize,
    /// Training image size, WIDTHxHEIGHT (multiples of 8).
    #[arg(long, default_value = "160x128", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Views per sample (reference + sources).
    #[arg(long, default_value_t = 3)]
    pub views: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 50)]
    pub checkpoint_every: usize,
    #[arg(long, default_value_t = 4)]
    pub validation_samples: usize,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A real scene without ground truth (MVSNet or COLMAP layout) to train on with pseudo-labels (repeatable):
    /// the pipeline's own depth where at least --pseudo-min-agree sources agree geometrically, weighted by its
    /// confidence.
    #[arg(long)]
    pub unlabeled: Vec<PathBuf>,
    /// Share of the samples drawn from the --unlabeled scenes.
    #[arg(long, default_value_t = 0.5)]
    pub unlabeled_share: f64,
    /// Self-training rounds: the pseudo-labels are made again with the current weights at the start of each.
    #[arg(long, default_value_t = 1)]
    pub pseudo_rounds: usize,
    /// Longer image side the pseudo-labels are made at (the windows the samples are cut from).
    #[arg(long, default_value_t = 640)]
    pub pseudo_max_dim: u32,
    /// Sources that must agree (round trip < 1 px and < 1% depth) for a pixel to keep its pseudo-label.
    #[arg(long, default_value_t = 2)]
    pub pseudo_min_agree: usize,
    /// Weight of the unlabeled samples' pseudo-label loss (0: the photometric loss alone).
    #[arg(long, default_value_t = 1.0)]
    pub pseudo_weight: f64,
    /// Weight of the unlabeled samples' photometric loss (each source warped through the refined depth: SSIM,
    /// L1 and gradient L1 against the reference, the --photometric-best lowest sources per pixel); 0 = off.
    #[arg(long, default_value_t = 0.0)]
    pub photometric_weight: f64,
    #[arg(long, default_value_t = 1)]
    pub photometric_best: usize,
    /// Weight of the unlabeled samples' edge-aware smoothness loss of the refined depth; 0 = off.
    #[arg(long, default_value_t = 0.0)]
    pub smoothness_weight: f64,
}

pub fn run(args: TrainArgs) -> Result<()> {
    let TrainArgs {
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
        sensor_noise,
        unlabeled,
        unlabeled_share,
        pseudo_rounds,
        pseudo_max_dim,
        pseudo_min_agree,
        pseudo_weight,
        photometric_weight,
        photometric_best,
        smoothness_weight,
    } = args;
    let cfg = PipelineConfig::load_or_default(config.as_deref())?;
    let opts = TrainOptions {
        texture_dirs,
        photo_share,
        sensor_noise,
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
        unlabeled,
        unlabeled_share,
        pseudo: PseudoLabelConfig {
            max_dim: pseudo_max_dim,
            min_agree: pseudo_min_agree.max(1),
            ..Default::default()
        },
        pseudo_rounds: pseudo_rounds.max(1),
        loss: LossWeights {
            pseudo_label: pseudo_weight,
            photometric: photometric_weight,
            smoothness: smoothness_weight,
            best_sources: photometric_best.max(1),
            ..Default::default()
        },
        command: std::env::args().collect::<Vec<_>>().join(" "),
        init_weights: None,
        extra_metadata: Vec::new(),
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
