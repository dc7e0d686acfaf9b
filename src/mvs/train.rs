//! `msder train`: the network trained on generated scenes (or MVSNet-layout scenes with `gt_depth/`), with the
//! paper's loss and schedule (Adam 0.9/0.999, lr halved at 10/12/14 of 16 epochs, scaled to the run length),
//! checkpoints with optimizer state, resume, and validation on held-out generated scenes.
//!
//! Adam is written here because candle_nn's AdamW keeps its moments private, so they could not be checkpointed.

use super::loss::{downsample_gt, smooth_l1, LossWeights};
use super::model::{image_tensor, DepthConfig, MsderNet, ViewBatch, Weights};
use crate::error::{Error, Result};
use crate::synth::{PhotoBank, Preset, SynthOptions, SynthScene};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    /// The command line, recorded in the model's metadata.
    pub command: String,
}

/// One training example.
pub struct Sample {
    pub batch: ViewBatch,
    /// Reference ground-truth depth, H*W, 0 = unknown.
    pub gt: Vec<f32>,
}

/// Builds a sample from a generated scene: a random preset and reference view, its nearest views as sources.
pub fn synthetic_sample(
    seed: u64,
    width: u32,
    height: u32,
    views: usize,
    device: &Device,
) -> Result<Sample> {
    synthetic_sample_with(seed, width, height, views, None, 0.0, device)
}

/// `synthetic_sample` whose surfaces may also be textured with crops of `photos` (`--texture-dir`).
pub fn synthetic_sample_with(
    seed: u64,
    width: u32,
    height: u32,
    views: usize,
    photos: Option<&Arc<PhotoBank>>,
    photo_share: f64,
    device: &Device,
) -> Result<Sample> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5151_7a7a);
    // Mostly DTU-like caps, some rings, and some rectified pairs (stereo: always 2 views, like Middlebury).
    let u: f64 = rng.random();
    let preset = if u < 0.55 {
        Preset::Dtu
    } else if u < 0.75 {
        Preset::Ring
    } else {
        Preset::Stereo
    };
    let n_cams = match preset {
        Preset::Dtu => rng.random_range(8..=14),
        Preset::Ring => rng.random_range(10..=18),
        Preset::Stereo => 2,
    };
    // 2 to `views` views, the full count most of the time.
    let views = if preset == Preset::Stereo || views <= 2 {
        2
    } else if rng.random_bool(0.25) {
        rng.random_range(2..views)
    } else {
        views
    };
    let opts = SynthOptions {
        preset,
        views: n_cams,
        width,
        height,
        seed,
        gt_spacing: 10.0,
        lighting_jitter: rng.random_range(0.0..2.0),
        photos: photos.cloned(),
        photo_share,
    };
    let mut scene = SynthScene::build(&opts)?;
    if preset == Preset::Stereo {
        // Baselines from a third to twice the preset's: disparity ranges vary like real stereo rigs'.
        let b = rng.random_range(20.0..120.0);
        let left = scene.cameras[0].clone();
        scene.cameras[1].t = left.t - nalgebra::Vector3::new(b, 0.0, 0.0);
    }
    let r = rng.random_range(0..scene.cameras.len());
    let c0 = scene.cameras[r].center();
    let mut order: Vec<usize> = (0..scene.cameras.len()).filter(|&i| i != r).collect();
    order.sort_by(|&a, &b| {
        (scene.cameras[a].center() - c0)
            .norm()
            .total_cmp(&(scene.cameras[b].center() - c0).norm())
    });
    // Mostly the nearest views, sometimes a farther one: baselines vary.
    let mut chosen = vec![r];
    for k in 0..views - 1 {
        let pick = if rng.random_bool(0.2) {
            (k + rng.random_range(0..3)).min(order.len() - 1)
        } else {
            k
        };
        let v = order[pick.min(order.len() - 1)];
        if !chosen.contains(&v) {
            chosen.push(v);
        } else if let Some(&alt) = order.iter().find(|o| !chosen.contains(o)) {
            chosen.push(alt);
        }
    }
    let mut imgs = Vec::new();
    let mut gt = Vec::new();
    for (k, &v) in chosen.iter().enumerate() {
        let rendered = scene.render(v);
        if k == 0 {
            gt = rendered.depth.data.clone();
        }
        imgs.push(image_tensor(&rendered.rgb, device).map_err(|e| Error::Other(e.to_string()))?);
    }
    let valid: Vec<f32> = gt.iter().copied().filter(|&d| d > 0.0).collect();
    if valid.len() < gt.len() / 10 {
        return Err(Error::Other(format!(
            "sample {seed}: the reference sees too little"
        )));
    }
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    let hi = valid.iter().copied().fold(0.0f32, f32::max) as f64;
    let images = Tensor::stack(&imgs, 0).map_err(|e| Error::Other(e.to_string()))?;
    let cameras = chosen.iter().map(|&v| scene.cameras[v].clone()).collect();
    Ok(Sample {
        batch: ViewBatch {
            images,
            cameras,
            depth_min: lo * rng.random_range(0.9..0.98),
            depth_max: hi * rng.random_range(1.02..1.1),
        },
        gt,
    })
}

/// Adam with bias correction and no weight decay; its moments can be saved and restored.
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(vm: &VarMap) -> candle_core::Result<Self> {
        let data = vm.data().lock().expect("varmap lock");
        let mut vars: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            vars,
            m,
            v,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    pub fn apply(
        &mut self,
        grads: &candle_core::backprop::GradStore,
        lr: f64,
    ) -> candle_core::Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            self.m[i] = ((&self.m[i] * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            self.v[i] = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let update = ((&self.m[i] / c1)? / ((&self.v[i] / c2)?.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (update * lr)?)?)?;
        }
        Ok(())
    }

    fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("adam.m.{name}"), self.m[i].clone());
            out.insert(format!("adam.v.{name}"), self.v[i].clone());
        }
        out
    }

    fn restore(&mut self, tensors: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let (m, v) = (
                tensors.get(&format!("adam.m.{name}")),
                tensors.get(&format!("adam.v.{name}")),
            );
            match (m, v) {
                (Some(m), Some(v)) => {
                    self.m[i] = m.clone();
                    self.v[i] = v.clone();
                }
                _ => {
                    return Err(Error::Other(format!(
                        "checkpoint lacks the optimizer state of {name}"
                    )))
                }
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Learning rate at `step` of `total`: halved at 10/16, 12/16 and 14/16 of the run (the paper's 16-epoch schedule).
pub fn learning_rate(base: f64, step: usize, total: usize) -> f64 {
    let f = step as f64 / total.max(1) as f64;
    let halvings = [10.0 / 16.0, 12.0 / 16.0, 14.0 / 16.0]
        .iter()
        .filter(|&&m| f >= m)
        .count();
    base * 0.5f64.powi(halvings as i32)
}

/// The loss of one sample, and the refined depth for reporting.
pub fn sample_loss(
    net: &MsderNet,
    cfg: &DepthConfig,
    s: &Sample,
    weights: LossWeights,
) -> candle_core::Result<(Tensor, f64)> {
    let out = net.forward(&s.batch, cfg, true)?;
    let (hh, ww) = out.depth2.dims2()?;
    let dev = out.depth2.device().clone();
    let lo = s.batch.depth_min as f32;
    let hi = s.batch.depth_max as f32;
    let in_range = |d: f32| if d >= lo && d <= hi { 1f32 } else { 0f32 };
    let gt = Tensor::from_vec(s.gt.clone(), (hh, ww), &dev)?;
    let mask = Tensor::from_vec(
        s.gt.iter().map(|&d| in_range(d)).collect::<Vec<_>>(),
        (hh, ww),
        &dev,
    )?;
    let gt_q = downsample_gt(&s.gt, hh, ww);
    let mask_q = Tensor::from_vec(
        gt_q.iter().map(|&d| in_range(d)).collect::<Vec<_>>(),
        (hh / 4, ww / 4),
        &dev,
    )?;
    let gt_q = Tensor::from_vec(gt_q, (hh / 4, ww / 4), &dev)?;
    let l1 = smooth_l1(&out.depth1, &gt_q, &mask_q, out.interval1)?;
    let l2 = smooth_l1(&out.depth2, &gt, &mask, out.interval2)?;
    let lr = smooth_l1(&out.refined, &gt, &mask, out.interval2)?;
    let total = ((l1 * weights.stage1)? + (l2 * weights.stage2)? + (lr * weights.refined)?)?;
    Ok((total, out.interval2))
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

fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

fn save_checkpoint(
    path: &Path,
    arch: &super::Architecture,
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
        Some(super::data::FolderData::open(Path::new(&opts.data))?)
    };
    if folder.is_some() && !opts.texture_dirs.is_empty() {
        return Err(Error::Config(
            "--texture-dir textures generated scenes: it needs --data synthetic".into(),
        ));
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
            let arch: super::Architecture = serde_json::from_str(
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
        None => match &opts.init {
            Some(p) => (Weights::load(p)?, 0, None),
            None => (Weights::random(&cfg.architecture, opts.seed)?, 0, None),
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
    let loss_weights = LossWeights::default();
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
    let mut sample_seed = opts
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(start_step as u64);
    for step in start_step..total {
        let lr = learning_rate(opts.lr, step, total);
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
            let s = match &folder {
                None => synthetic_sample_with(
                    sample_seed,
                    opts.width,
                    opts.height,
                    opts.views,
                    photos.as_ref(),
                    opts.photo_share,
                    &device,
                ),
                Some(f) => f.sample(&mut data_rng, opts.width, opts.height, opts.views, &device),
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
