//! Self-adaptation (`msder reconstruct --adapt`, `msder infer --adapt`): a copy of the model is fine-tuned on the
//! scene's own images with the unlabeled losses (`train::unlabeled`: pseudo-labels from the model in use, kept
//! where the views agree), written to OUT/adapted.safetensors, and the scene is then reconstructed with it.
//! Resumable: a checkpoint every few steps (OUT/adapted.ckpt.safetensors) and the pseudo-labels' maps
//! (OUT/adapted.pseudo/) survive a kill; an adapted model made from the same base model with the same options is
//! reused as it is.

use super::train::unlabeled::PseudoLabelConfig;
use super::train::{train, LossWeights, TrainOptions};
use super::{DepthConfig, Weights};
use crate::error::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `[adapt]` in pipeline.toml: how `--adapt` fine-tunes the model on a scene.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptOptions {
    pub steps: usize,
    /// Training windows, at most this size (smaller where the scene's working images are).
    pub width: u32,
    pub height: u32,
    /// Views per sample (reference + sources).
    pub views: usize,
    pub lr: f64,
    pub seed: u64,
    pub pseudo: PseudoLabelConfig,
    pub loss: LossWeights,
}

impl Default for AdaptOptions {
    fn default() -> Self {
        AdaptOptions {
            steps: 40,
            width: 448,
            height: 384,
            views: 3,
            lr: 5e-5,
            seed: 0,
            pseudo: PseudoLabelConfig::default(),
            loss: LossWeights::default(),
        }
    }
}

impl AdaptOptions {
    /// These options with `steps` instead of their own, where given (`--adapt-steps`).
    pub fn with_steps(&self, steps: Option<usize>) -> Self {
        AdaptOptions {
            steps: steps.unwrap_or(self.steps).max(1),
            ..self.clone()
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.steps == 0 || self.views < 2 || !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err("adapt: need steps >= 1, views >= 2 and lr > 0".into());
        }
        if self.width < 32
            || self.height < 32
            || !self.width.is_multiple_of(8)
            || !self.height.is_multiple_of(8)
        {
            return Err("adapt.width and adapt.height must be multiples of 8, at least 32".into());
        }
        self.pseudo.validate()?;
        self.loss.validate()
    }
}

/// What adaptation did, for run.json.
#[derive(Clone, Debug, Serialize)]
pub struct AdaptReport {
    pub model: String,
    pub base_fingerprint: String,
    pub steps: usize,
    /// The step this process started at (0 = from the base model; more = resumed from the checkpoint).
    pub resumed_at_step: usize,
    /// Whether an adapted model of the same base and options was reused without training.
    pub reused: bool,
    pub seconds: f64,
    pub width: u32,
    pub height: u32,
    /// The loss of each step this process ran.
    pub losses: Vec<f64>,
    pub options: AdaptOptions,
}

/// Where the adapted model goes.
pub fn adapted_path(out: &Path) -> PathBuf {
    out.join("adapted.safetensors")
}

/// Adapts `base` (fingerprint `base_fp`) to the scene at `scene_root`; returns the adapted weights and the report.
pub fn adapt_model(
    scene_root: &Path,
    base: &Weights,
    base_fp: u64,
    depth: &DepthConfig,
    opts: &AdaptOptions,
    out: &Path,
    progress: &dyn Fn(usize, usize),
) -> Result<(Weights, AdaptReport)> {
    let started = std::time::Instant::now();
    let path = adapted_path(out);
    let ckpt = path.with_extension("ckpt.safetensors");
    // Windows no larger than the working images (multiples of 8).
    let scene = crate::scene::Scene::load(scene_root)?;
    let (ww, wh) = scene
        .views
        .iter()
        .map(|v| super::infer::working_size(v.camera.width, v.camera.height, opts.pseudo.max_dim))
        .fold((u32::MAX, u32::MAX), |a, b| (a.0.min(b.0), a.1.min(b.1)));
    let width = (opts.width.min(ww) / 8 * 8).max(8);
    let height = (opts.height.min(wh) / 8 * 8).max(8);
    let stamp = serde_json::to_string(&(format!("{base_fp:016x}"), opts, width, height))
        .unwrap_or_default();
    let mut report = AdaptReport {
        model: path.display().to_string(),
        base_fingerprint: format!("{base_fp:016x}"),
        steps: opts.steps,
        resumed_at_step: 0,
        reused: false,
        seconds: 0.0,
        width,
        height,
        losses: Vec::new(),
        options: opts.clone(),
    };
    if let Ok(w) = Weights::load(&path) {
        let meta = |k: &str| w.metadata.get(k).cloned();
        if meta("msder.adapt.stamp") == Some(stamp.clone())
            && meta("msder.train.steps") == Some(opts.steps.to_string())
        {
            report.reused = true;
            report.resumed_at_step = opts.steps;
            report.seconds = started.elapsed().as_secs_f64();
            return Ok((w, report));
        }
    }
    // A checkpoint of the same adaptation resumes it; any other is stale.
    let resume = match std::fs::read(&ckpt) {
        Ok(bytes) => {
            let meta = safetensors::SafeTensors::read_metadata(&bytes)
                .ok()
                .and_then(|(_, m)| m.metadata().clone());
            let same = meta
                .as_ref()
                .and_then(|m| m.get("msder.adapt.stamp"))
                .is_some_and(|s| *s == stamp);
            if same {
                report.resumed_at_step = meta
                    .as_ref()
                    .and_then(|m| m.get("msder.train.step"))
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(0);
                Some(ckpt.clone())
            } else {
                None
            }
        }
        Err(_) => None,
    };
    if resume.is_none() {
        // Stale maps and labels belong to another base model or options.
        let _ = std::fs::remove_dir_all(path.with_extension("pseudo"));
    }
    let topts = TrainOptions {
        out: path.clone(),
        init_weights: if resume.is_none() {
            Some(std::sync::Arc::new(Weights {
                arch: base.arch.clone(),
                metadata: base.metadata.clone(),
                tensors: base.tensors.clone(),
            }))
        } else {
            None
        },
        resume,
        epochs: 1,
        steps_per_epoch: opts.steps.max(1),
        width,
        height,
        views: opts.views,
        seed: opts.seed,
        lr: opts.lr,
        checkpoint_every: 5,
        validation_samples: 0,
        unlabeled: vec![scene_root.to_path_buf()],
        unlabeled_share: 1.0,
        pseudo: opts.pseudo.clone(),
        pseudo_rounds: 1,
        loss: opts.loss,
        command: format!("adapt {}", scene_root.display()),
        extra_metadata: vec![("msder.adapt.stamp".into(), stamp)],
        ..Default::default()
    };
    let losses = std::cell::RefCell::new(Vec::new());
    train(&topts, depth, |step, total, loss, _| {
        losses.borrow_mut().push(loss);
        progress(step, total);
    })?;
    let w = Weights::load(&path)?;
    if w.metadata.get("msder.train.steps") != Some(&opts.steps.max(1).to_string()) {
        return Err(Error::format(
            &path,
            "adaptation ended before its last step",
        ));
    }
    report.losses = losses.into_inner();
    report.seconds = started.elapsed().as_secs_f64();
    Ok((w, report))
}
