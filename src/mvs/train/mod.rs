//! `msder train`: the network trained on generated scenes (or MVSNet-layout scenes with `gt_depth/`), with the
//! paper's loss and schedule (Adam 0.9/0.999, lr halved at 10/12/14 of 16 epochs, scaled to the run length),
//! checkpoints with optimizer state, resume, and validation on held-out generated scenes.
//!
//! `data` makes the samples (generated scenes, or folders with ground truth), `loss` scores the network's
//! outputs against them, `optim` is the optimiser and its schedule; this file is the loop.

pub mod data;
pub mod loss;
pub mod optim;
pub mod photometric;
pub mod unlabeled;

pub use data::{synthetic_sample, synthetic_sample_with, Sample};
pub use loss::{sample_loss, LossWeights};
pub use optim::{learning_rate, Adam};

use super::net::{MsderNet, Weights};
use super::DepthConfig;
use crate::error::{Error, Result};
use crate::scene::{Scene, ViewPairs};
use crate::synth::PhotoBank;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Everything a training run is configured by.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainOptions {
    /// `synthetic` or a folder of MVSNet-layout scenes with `gt_depth/`.
    pub data: String,
    pub out: PathBuf,
    pub resume: Option<PathBuf>,
    /// Start from these weights (a model file) with a fresh optimizer: fine-tuning.
    pub init: Option<PathBuf>,
    pub epochs: usize,
    pub steps_per_epoch: usize,
    pub width: u32,
    pub height: u32,
    pub views: usize,
    pub seed: u64,
    pub lr: f64,
    pub checkpoint_every: usize,
    pub validation_samples: usize,
    /// Folders of photographs to texture generated scenes with (synthetic data only; validation scenes never are).
    pub texture_dirs: Vec<PathBuf>,
    /// Share of the surfaces that take a photo texture when `texture_dirs` is given.
    pub photo_share: f64,
    /// Generated samples get Gaussian sensor noise of a standard deviation drawn per sample from 0 to this
    /// (grey levels); 0 = none.
    pub sensor_noise: f64,
    /// Real scenes without ground truth, trained on with pseudo-labels (`unlabeled`).
    pub unlabeled: Vec<PathBuf>,
    /// Share of the samples drawn from them.
    pub unlabeled_share: f64,
    /// How their pseudo-labels are made.
    pub pseudo: unlabeled::PseudoLabelConfig,
    /// Self-training rounds: the pseudo-labels are made again with the current weights at the start of each.
    pub pseudo_rounds: usize,
    /// The losses' weights (the unlabeled samples' among them).
    pub loss: LossWeights,
    /// The command line, recorded in the model's metadata.
    pub command: String,
    /// Start from these weights (as `init`, without a file): self-adaptation starts from the model in use.
    #[serde(skip)]
    pub init_weights: Option<std::sync::Arc<Weights>>,
    /// More metadata for the model and its checkpoints.
    pub extra_metadata: Vec<(String, String)>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            data: "synthetic".into(),
            out: PathBuf::from("model.safetensors"),
            resume: None,
            init: None,
            epochs: 16,
            steps_per_epoch: 100,
            width: 160,
            height: 128,
            views: 3,
            seed: 0,
            lr: 1e-3,
            checkpoint_every: 50,
            validation_samples: 4,
            texture_dirs: Vec::new(),
            photo_share: 0.5,
            sensor_noise: 0.0,
            unlabeled: Vec::new(),
            unlabeled_share: 0.5,
            pseudo: Default::default(),
            pseudo_rounds: 1,
            loss: Default::default(),
            command: String::new(),
            init_weights: None,
            extra_metadata: Vec::new(),
        }
    }
}

/// Validation metrics of the refined depth: mean |error| in stage-2 intervals and share within 1% relative.
pub fn validate(net: &MsderNet, cfg: &DepthConfig, samples: &[Sample]) -> Result<(f64, f64)> {
    let (mut err, mut within, mut n) = (0.0f64, 0usize, 0usize);
    for s in samples {
        let out = net
            .forward(&s.batch, cfg, false)
            .map_err(|e| Error::Other(e.to_string()))?;
        let d = out
            .refined
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::Other(e.to_string()))?;
        for (p, g) in d.iter().zip(&s.gt) {
            if *g as f64 >= s.batch.depth_min && (*g as f64) <= s.batch.depth_max {
                let e = (*p as f64 - *g as f64).abs();
                err += e / out.interval2;
                within += (e < 0.01 * *g as f64) as usize;
                n += 1;
            }
        }
    }
    Ok((err / n.max(1) as f64, within as f64 / n.max(1) as f64))
}

/// The run folder of unlabeled scene `k`'s pseudo-labels in self-training round `round`.
pub fn pseudo_dir(out: &Path, round: usize, k: usize) -> PathBuf {
    out.with_extension("pseudo")
        .join(format!("round{round}"))
        .join(format!("scene{k}"))
}

fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

fn save_checkpoint(
    path: &Path,
    arch: &crate::mvs::Architecture,
    vm: &VarMap,
    adam: &Adam,
    meta: &HashMap<String, String>,
) -> Result<()> {
    let mut w = Weights::from_varmap(arch, vm, meta.clone());
    w.metadata
        .insert("msder.train.step".into(), adam.step.to_string());
    w.tensors.extend(adam.state());
    // The optimizer state makes this no valid model file for `infer` (extra tensors): it is a checkpoint.
    w.save(path)
}

/// Trains and writes the model; returns the final validation metrics.
pub fn train(
    opts: &TrainOptions,
    cfg: &DepthConfig,
    mut on_step: impl FnMut(usize, usize, f64, f64),
) -> Result<(f64, f64)> {
    let folder = if opts.data == "synthetic" {
        None
    } else {
        Some(data::FolderData::open(Path::new(&opts.data))?)
    };
    if folder.is_some() && !opts.texture_dirs.is_empty() {
        return Err(Error::Config(
            "--texture-dir textures generated scenes: it needs --data synthetic".into(),
        ));
    }
    // Checked before any work: a folder that cannot be trained on is named at once.
    let unlabeled_scenes: Vec<(Scene, Vec<ViewPairs>)> = opts
        .unlabeled
        .iter()
        .map(|d| unlabeled::open_unlabeled(d))
        .collect::<Result<_>>()?;
    if !(0.0..=1.0).contains(&opts.unlabeled_share) {
        return Err(Error::Config(format!(
            "--unlabeled-share {}: a share between 0 and 1",
            opts.unlabeled_share
        )));
    }
    let photos = PhotoBank::load_dirs(&opts.texture_dirs)?;
    if let Some(bank) = &photos {
        log::info!("texturing generated scenes with {:?}", bank);
    }
    let mut data_rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0xd47a);
    if !opts.width.is_multiple_of(8) || !opts.height.is_multiple_of(8) {
        return Err(Error::Config(format!(
            "--size {}x{}: training sizes must be multiples of 8",
            opts.width, opts.height
        )));
    }
    let device = Device::Cpu;
    let total = opts.epochs * opts.steps_per_epoch;
    let (init, start_step, resume_state) = match &opts.resume {
        Some(p) => {
            let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
            let mut all = candle_core::safetensors::load_buffer(&bytes, &device)
                .map_err(|e| Error::format(p, e.to_string()))?;
            let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
                .map_err(|e| Error::format(p, e.to_string()))?;
            let meta = meta.metadata().clone().unwrap_or_default();
            let step: usize = meta
                .get("msder.train.step")
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| Error::format(p, "not a training checkpoint (no step)"))?;
            let arch: crate::mvs::Architecture = serde_json::from_str(
                meta.get("msder.architecture")
                    .map(String::as_str)
                    .unwrap_or("{}"),
            )
            .map_err(|e| Error::format(p, e.to_string()))?;
            let adam_state: HashMap<String, Tensor> = all
                .iter()
                .filter(|(k, _)| k.starts_with("adam."))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            all.retain(|k, _| !k.starts_with("adam."));
            (
                Weights {
                    arch,
                    metadata: meta,
                    tensors: all,
                },
                step,
                Some(adam_state),
            )
        }
        None => match (&opts.init, &opts.init_weights) {
            (Some(p), _) => (Weights::load(p)?, 0, None),
            (None, Some(w)) => (
                Weights {
                    arch: w.arch.clone(),
                    metadata: w.metadata.clone(),
                    tensors: w.tensors.clone(),
                },
                0,
                None,
            ),
            (None, None) => (Weights::random(&cfg.architecture, opts.seed)?, 0, None),
        },
    };
    init.check_architecture(
        &cfg.architecture,
        opts.resume
            .as_deref()
            .or(opts.init.as_deref())
            .unwrap_or(Path::new("random init")),
    )?;
    if opts.resume.is_some() && opts.init.is_some() {
        return Err(Error::Config(
            "--resume and --init exclude each other (a checkpoint already has weights)".into(),
        ));
    }
    let (vm, net) = init.trainable(&device)?;
    let mut adam = Adam::new(&vm).map_err(|e| Error::Other(e.to_string()))?;
    if let Some(state) = &resume_state {
        adam.restore(state, start_step)?;
    }
    let mut meta = HashMap::new();
    meta.insert("msder.train.data".into(), opts.data.clone());
    // A resumed run keeps the command that started it and records the resuming one beside it.
    match init
        .metadata
        .get("msder.train.command")
        .filter(|_| opts.resume.is_some())
    {
        Some(first) => {
            meta.insert("msder.train.command".into(), first.clone());
            meta.insert("msder.train.resumed_with".into(), opts.command.clone());
        }
        None => {
            meta.insert("msder.train.command".into(), opts.command.clone());
        }
    }
    if let Some(p) = &opts.init {
        meta.insert("msder.train.init".into(), p.display().to_string());
    }
    meta.extend(opts.extra_metadata.iter().cloned());
    meta.insert(
        "msder.train.options".into(),
        serde_json::to_string(opts).unwrap_or_default(),
    );
    // The [depth] settings the run trained with (the stage-1 aggregation is part of the trained forward pass).
    meta.insert(
        "msder.train.depth_config".into(),
        serde_json::to_string(cfg).unwrap_or_default(),
    );
    let val: Vec<Sample> = (0..opts.validation_samples)
        .filter_map(|i| {
            synthetic_sample(
                1_000_000_007 + i as u64,
                opts.width,
                opts.height,
                opts.views,
                &device,
            )
            .ok()
        })
        .collect();
    let csv = opts.out.with_extension("csv");
    if start_step == 0 {
        crate::error::write_atomic(&csv, |w| {
            std::io::Write::write_all(
                w,
                b"step,epoch,train_loss,lr,val_error_intervals,val_within_1pct,seconds\n",
            )
        })?;
    }
    let loss_weights = opts.loss;
    let started = std::time::Instant::now();
    // A resumed run's CSV continues the clock of the run it resumes (the last line's seconds).
    let seconds_before: f64 = if start_step > 0 {
        std::fs::read_to_string(&csv)
            .ok()
            .and_then(|t| {
                t.lines()
                    .last()
                    .and_then(|l| l.rsplit(',').next())
                    .and_then(|v| v.trim().parse().ok())
            })
            .unwrap_or(0.0)
    } else {
        0.0
    };
    let mut recent = Vec::new();
    let mut history: Vec<(f64, f64, f64)> = Vec::new();
    let mut last = (f64::NAN, f64::NAN);
    let rounds = opts.pseudo_rounds.max(1);
    let round_len = total.div_ceil(rounds).max(1);
    let mut pseudo: Option<(usize, Vec<unlabeled::PseudoScene>)> = None;
    let mut unlabeled_rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        opts.seed ^ 0x0a1b_e1ed ^ (start_step as u64).wrapping_mul(0x9e37_79b9),
    );
    let mut sample_seed = opts
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(start_step as u64);
    for step in start_step..total {
        let lr = learning_rate(opts.lr, step, total);
        if !unlabeled_scenes.is_empty() && pseudo.as_ref().map(|p| p.0) != Some(step / round_len) {
            let round = step / round_len;
            let w = Weights::from_varmap(&cfg.architecture, &vm, HashMap::new());
            let current = w.network(&device)?;
            let mut scenes = Vec::with_capacity(unlabeled_scenes.len());
            for (k, (scene, pairs)) in unlabeled_scenes.iter().enumerate() {
                let cache = pseudo_dir(&opts.out, round, k);
                let started = std::time::Instant::now();
                let ps = unlabeled::pseudo_label_scene(
                    scene,
                    pairs,
                    &current,
                    cfg,
                    &opts.pseudo,
                    &cache,
                    |_, _| {},
                )?;
                let shares: Vec<f64> = ps.views.iter().map(|v| v.labelled_share()).collect();
                log::info!(
                    "round {round}: pseudo-labels of {} in {:.0} s, {:.1}% of the pixels labelled",
                    scene.root.display(),
                    started.elapsed().as_secs_f64(),
                    100.0 * shares.iter().sum::<f64>() / shares.len().max(1) as f64
                );
                scenes.push(ps);
            }
            pseudo = Some((round, scenes));
        }
        let use_unlabeled = pseudo.is_some() && unlabeled_rng.random_bool(opts.unlabeled_share);
        let mut failures = 0;
        let sample = loop {
            sample_seed = sample_seed.wrapping_add(1);
            failures += 1;
            if failures > 200 {
                return Err(Error::Other(format!(
                    "--data {}: 200 samples in a row could not be made",
                    opts.data
                )));
            }
            let s = match (&folder, &pseudo) {
                (_, Some((_, scenes))) if use_unlabeled => {
                    let k = unlabeled_rng.random_range(0..scenes.len());
                    scenes[k].sample(
                        &mut unlabeled_rng,
                        opts.width,
                        opts.height,
                        opts.views,
                        &device,
                    )
                }
                (None, _) => synthetic_sample_with(
                    sample_seed,
                    opts.width,
                    opts.height,
                    opts.views,
                    photos.as_ref(),
                    opts.photo_share,
                    opts.sensor_noise,
                    &device,
                ),
                (Some(f), _) => {
                    f.sample(&mut data_rng, opts.width, opts.height, opts.views, &device)
                }
            };
            if let Ok(s) = s {
                break s;
            }
        };
        let (loss, _) = sample_loss(&net, cfg, &sample, loss_weights)
            .map_err(|e| Error::Other(e.to_string()))?;
        let lv = loss
            .to_scalar::<f32>()
            .map_err(|e| Error::Other(e.to_string()))? as f64;
        if lv.is_finite() {
            let grads = loss.backward().map_err(|e| Error::Other(e.to_string()))?;
            adam.apply(&grads, lr)
                .map_err(|e| Error::Other(e.to_string()))?;
        }
        recent.push(lv);
        on_step(step + 1, total, lv, lr);
        let done = step + 1;
        if done % opts.checkpoint_every == 0 || done == total {
            save_checkpoint(
                &checkpoint_path(&opts.out),
                &cfg.architecture,
                &vm,
                &adam,
                &meta,
            )?;
        }
        if done % opts.steps_per_epoch == 0 || done == total {
            let w = Weights::from_varmap(&cfg.architecture, &vm, HashMap::new());
            let eval_net = w.network(&device)?;
            last = validate(&eval_net, cfg, &val)?;
            let mean_loss = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
            recent.clear();
            let line = format!(
                "{done},{},{mean_loss:.5},{lr:.3e},{:.4},{:.4},{:.0}\n",
                done / opts.steps_per_epoch,
                last.0,
                last.1,
                seconds_before + started.elapsed().as_secs_f64()
            );
            let mut text = std::fs::read_to_string(&csv).unwrap_or_default();
            text += &line;
            crate::error::write_atomic(&csv, |w| std::io::Write::write_all(w, text.as_bytes()))?;
            log::info!("step {done}/{total}: train loss {mean_loss:.4}, validation error {:.3} intervals, {:.1}% within 1%", last.0, 100.0 * last.1);
            let mut final_meta = meta.clone();
            final_meta.insert("msder.train.steps".into(), done.to_string());
            final_meta.insert("msder.train.seed".into(), opts.seed.to_string());
            final_meta.insert(
                "msder.train.val_error_intervals".into(),
                format!("{:.4}", last.0),
            );
            Weights::from_varmap(&cfg.architecture, &vm, final_meta).save(&opts.out)?;
            history.push((done as f64, mean_loss, last.1));
            let first_loss = history[0].1.max(1e-12);
            let steps: Vec<f64> = history.iter().map(|h| h.0).collect();
            let within: Vec<f64> = history.iter().map(|h| h.2).collect();
            let loss: Vec<f64> = history
                .iter()
                .map(|h| (h.1 / first_loss).min(1.0))
                .collect();
            // Red: validation share within 1%; blue: training loss relative to the first epoch's.
            crate::score::report::write_plot(
                &opts.out.with_extension("png"),
                &crate::score::report::curve_plot(&steps, &within, &loss, f64::NAN),
            )?;
        }
    }
    let _ = DType::F32;
    Ok(last)
}
