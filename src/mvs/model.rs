//! The whole network: features, the two-stage cascade, regression, refinement; its hyper-parameters
//! (`[depth]` in pipeline.toml) and its weights files (safetensors with the architecture in the metadata).

use super::aggregate::{semi_global_logits_tensor, Aggregation, SgmPenalties};
use super::census;
use super::complete::CompleteConfig;
use super::features::FeatureNet;
use super::refine::{gauss_newton_step, gauss_newton_step_tensor, GnParams};
use super::regress::{confidence, expected_depth, probabilities};
use super::regularize::CostRegularizer;
use super::warp::{variance_cost, ViewWarp};
use crate::camera::Camera;
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// What a weights file must match: every shape of the network follows from these.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Architecture {
    /// Channels of the semantic (1/4 resolution) branch.
    pub semantic_channels: usize,
    /// Channels of the full-resolution detail branch (= stage-2 feature channels).
    pub detail_channels: usize,
    /// Channels of the FPN level-1 (stage-1) features.
    pub stage1_channels: usize,
    /// Width of the spatial regularisation branch.
    pub reg_width: usize,
    /// Depth planes of stage 1 (over the whole range) and stage 2 (around the stage-1 depth).
    pub stage1_planes: usize,
    pub stage2_planes: usize,
}

impl Default for Architecture {
    fn default() -> Self {
        Architecture {
            semantic_channels: 32,
            detail_channels: 8,
            stage1_channels: 16,
            reg_width: 8,
            stage1_planes: 48,
            stage2_planes: 8,
        }
    }
}

impl Architecture {
    pub fn stage2_channels(&self) -> usize {
        self.detail_channels
    }
}

/// `[depth]` in pipeline.toml.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// The architecture a model file must have (`[depth.architecture]`).
    pub architecture: Architecture,
    /// Stage-2 plane interval as a fraction of stage 1's.
    pub stage2_interval_ratio: f64,
    /// Gauss-Newton steps after stage 2 (0 turns the refinement off).
    pub gn_steps: usize,
    /// Largest Gauss-Newton step, in stage-2 intervals.
    pub gn_max_step_intervals: f64,
    /// Damping added to J^T J.
    pub gn_eps: f64,
    /// Views per inference (reference + sources).
    pub num_views: usize,
    /// Sample stage-1 planes uniformly in inverse depth (large outdoor ranges).
    pub inverse_depth: bool,
    /// Downsize images whose longer side exceeds this (0 = keep the size).
    pub max_dim: u32,
    /// Semi-global aggregation of the stage-1 costs, in inference and training (`aggregate`): the penalty for a one-plane
    /// step between neighbours and for a larger one, in nats; both 0 turn it off.
    pub sgm_p1: f64,
    pub sgm_p2: f64,
    /// Colour difference scale of the image-guided p2 (`SgmPenalties::edge`; 0 = constant p2).
    pub sgm_edge: f64,
    /// Weight in nats of the stage-1 census cost (`census`: share of differing census bits, 0..1) added to the
    /// learned costs before the aggregation; 0 = off.
    pub census_weight: f64,
    /// Weight in nats of the stage-2 census cost (`CensusCodes::pixel_cost`: over each pixel's 3x3 window at its
    /// own planes) added to the learned stage-2 costs; 0 = off.
    pub census_weight_stage2: f64,
    /// Edge-aware upsampling of the stage-1 depth (`CensusCodes::edge_aware_upsample`): where a pixel's four
    /// stage-1 neighbours differ by more than this many stage-1 intervals, it takes the one its census prefers
    /// instead of their blend; 0 = plain bilinear.
    pub edge_tolerance: f64,
    /// Dense completion of depth maps (`[depth.complete]`; used by `eval-depth` and `infer --complete`).
    pub complete: CompleteConfig,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig {
            architecture: Architecture::default(),
            stage2_interval_ratio: 0.25,
            gn_steps: 1,
            gn_max_step_intervals: 4.0,
            gn_eps: 1e-6,
            num_views: 5,
            inverse_depth: false,
            max_dim: 0,
            sgm_p1: 4.0,
            sgm_p2: 32.0,
            sgm_edge: 0.0,
            census_weight: 128.0,
            census_weight_stage2: 2048.0,
            edge_tolerance: 2.0,
            complete: CompleteConfig::default(),
        }
    }
}

impl DepthConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let a = &self.architecture;
        if a.stage1_planes < 2 || a.stage2_planes < 2 {
            return Err("depth.architecture: stage1_planes and stage2_planes must be >= 2".into());
        }
        if [
            a.semantic_channels,
            a.detail_channels,
            a.stage1_channels,
            a.reg_width,
        ]
        .contains(&0)
        {
            return Err("depth.architecture: channel counts must be positive".into());
        }
        if self.num_views < 2 {
            return Err("depth.num_views must be >= 2".into());
        }
        if !(self.stage2_interval_ratio > 0.0
            && self.gn_max_step_intervals > 0.0
            && self.gn_eps > 0.0)
        {
            return Err(
                "depth: stage2_interval_ratio, gn_max_step_intervals and gn_eps must be positive"
                    .into(),
            );
        }
        if !(self.sgm_p1 >= 0.0 && self.sgm_p2 >= self.sgm_p1 && self.sgm_edge >= 0.0) {
            return Err("depth: need 0 <= sgm_p1 <= sgm_p2 and sgm_edge >= 0".into());
        }
        if !(self.census_weight >= 0.0
            && self.census_weight.is_finite()
            && self.census_weight_stage2 >= 0.0
            && self.census_weight_stage2.is_finite())
        {
            return Err("depth.census_weight and census_weight_stage2 must be >= 0".into());
        }
        if !(self.edge_tolerance >= 0.0 && self.edge_tolerance.is_finite()) {
            return Err("depth.edge_tolerance must be >= 0".into());
        }
        self.complete.validate()
    }

    /// The stage-1 aggregation's penalties, None when it is off.
    pub fn sgm(&self) -> Option<SgmPenalties> {
        (self.sgm_p2 > 0.0).then_some(SgmPenalties {
            p1: self.sgm_p1 as f32,
            p2: self.sgm_p2 as f32,
            edge: self.sgm_edge as f32,
        })
    }
}

/// Input of one inference: views (reference first), images normalised, all of one size that is a multiple of 8.
pub struct ViewBatch {
    /// (V, 3, H, W).
    pub images: Tensor,
    /// Cameras at the image resolution, reference first.
    pub cameras: Vec<Camera>,
    pub depth_min: f64,
    pub depth_max: f64,
}

/// Network outputs for the reference view.
pub struct NetOutput {
    /// Stage-1 depth at 1/4 resolution (h, w).
    pub depth1: Tensor,
    /// Stage-2 depth at full resolution (H, W).
    pub depth2: Tensor,
    /// After Gauss-Newton refinement (H, W).
    pub refined: Tensor,
    /// Confidence at full resolution, H*W row-major: sqrt(stage-1 confidence (upsampled) x stage-2 confidence).
    pub confidence: Vec<f32>,
    /// Stage-1 and stage-2 plane intervals.
    pub interval1: f64,
    pub interval2: f64,
}

/// The network.
pub struct MsderNet {
    pub arch: Architecture,
    features: FeatureNet,
    reg1: CostRegularizer,
    reg2: CostRegularizer,
}

/// Normalises an RGB image (H, W) to a (3, H, W) tensor with zero mean and unit variance per channel (robust to
/// the lighting changes between views).
pub fn image_tensor(img: &image::RgbImage, device: &Device) -> candle_core::Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * h * w];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * h * w + i] = px.0[c] as f32 / 255.0;
        }
    }
    for c in 0..3 {
        let plane = &mut data[c * h * w..(c + 1) * h * w];
        let mean = plane.iter().map(|&v| v as f64).sum::<f64>() / plane.len() as f64;
        let var = plane
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / plane.len() as f64;
        let inv = 1.0 / (var.sqrt() + 1e-3);
        plane
            .iter_mut()
            .for_each(|v| *v = ((*v as f64 - mean) * inv) as f32);
    }
    Tensor::from_vec(data, (3, h, w), device)
}

/// The two source rows (or columns) of a map of `n` rows that output row `i` of a 4x bilinear upsampling blends,
/// and the weight of the second (pixel-centre aligned, clamped at the borders).
#[inline]
pub fn upsample4_taps(i: usize, n: usize) -> (usize, usize, f32) {
    let s = ((i as f64 + 0.5) / 4.0 - 0.5).clamp(0.0, (n - 1) as f64);
    let i0 = (s.floor() as usize).min(n.saturating_sub(2));
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, (s - i0 as f64) as f32)
}

/// Bilinear upsampling of a (h, w) map by 4 to (4h, 4w), pixel-centre aligned (host side: the stage-1 depth is
/// detached, and candle's upsample_bilinear2d has no backward anyway).
pub fn upsample4(src: &[f32], h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (4 * h, 4 * w);
    let mut out = vec![0f32; oh * ow];
    for y in 0..oh {
        let (y0, y1, fy) = upsample4_taps(y, h);
        for x in 0..ow {
            let (x0, x1, fx) = upsample4_taps(x, w);
            let a = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
            let b = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
            out[y * ow + x] = a * (1.0 - fy) + b * fy;
        }
    }
    out
}

/// Planes per chunk so that a chunk of the cost volume holds about `budget` floats (inference only).
fn plane_chunk(planes: usize, per_plane: usize, budget: usize) -> usize {
    (budget / per_plane.max(1)).clamp(1, planes)
}

impl MsderNet {
    pub fn new(arch: &Architecture, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(MsderNet {
            arch: arch.clone(),
            features: FeatureNet::new(arch, vb.pp("features"))?,
            reg1: CostRegularizer::new(
                arch.stage1_channels,
                arch.reg_width,
                arch.stage1_planes,
                vb.pp("reg1"),
            )?,
            reg2: CostRegularizer::new(
                arch.stage2_channels(),
                arch.reg_width,
                arch.stage2_planes,
                vb.pp("reg2"),
            )?,
        })
    }

    /// Regularised logits -> probabilities -> depth, the cost built chunk by chunk of planes when not training.
    #[allow(clippy::too_many_arguments)]
    fn stage(
        &self,
        reg: &CostRegularizer,
        f_ref: &Tensor,
        f_src: &Tensor,
        hyps: &Tensor,
        warps: &[ViewWarp],
        train: bool,
        sgm: Option<Aggregation>,
        extra_cost: Option<Tensor>,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (d, h, w) = hyps.dims3()?;
        let c = f_ref.dim(0)?;
        let logits = if train {
            reg.forward(&variance_cost(f_ref, f_src, hyps, warps)?)?
        } else {
            let chunk = plane_chunk(d, c * h * w, 8 << 20);
            let (mut sp, mut red) = (Vec::new(), Vec::new());
            let mut start = 0;
            while start < d {
                let n = chunk.min(d - start);
                let cost = variance_cost(f_ref, f_src, &hyps.narrow(0, start, n)?, warps)?;
                let (s, r) = reg.planes_forward(&cost)?;
                sp.push(s);
                red.push(r);
                start += n;
            }
            reg.combine(&Tensor::cat(&sp, 0)?, &Tensor::cat(&red, 0)?)?
        };
        let logits = match extra_cost {
            Some(c) => (logits - c)?,
            None => logits,
        };
        let logits = match sgm {
            Some(agg) => semi_global_logits_tensor(&logits, agg)?,
            None => logits,
        };
        let prob = probabilities(&logits)?;
        let depth = expected_depth(&prob, hyps)?;
        Ok((prob, depth))
    }

    /// The stage-1 aggregation for this batch: None when off; guided by the reference image averaged over 4x4
    /// blocks (the stage-1 resolution) when `sgm_edge` > 0.
    fn aggregation(
        cfg: &DepthConfig,
        images: &Tensor,
        (h, w): (usize, usize),
    ) -> candle_core::Result<Option<Aggregation>> {
        let Some(pen) = cfg.sgm() else {
            return Ok(None);
        };
        if pen.edge <= 0.0 {
            return Ok(Some(Aggregation::constant(pen)));
        }
        let guide = images.narrow(0, 0, 1)?.detach().avg_pool2d(4)?;
        let c = guide.dim(1)?;
        if guide.dims4()? != (1, c, h, w) {
            candle_core::bail!(
                "guide image {:?} does not match the stage-1 size {h}x{w}",
                guide.dims()
            );
        }
        let data = guide.flatten_all()?.to_vec1::<f32>()?;
        Ok(Some(Aggregation::guided(pen, data, c)))
    }

    /// Runs the cascade and the refinement. `train` keeps the graph for backpropagation (whole batch at once,
    /// differentiable Gauss-Newton); otherwise features are extracted image by image and costs chunk by chunk.
    pub fn forward(
        &self,
        batch: &ViewBatch,
        cfg: &DepthConfig,
        train: bool,
    ) -> candle_core::Result<NetOutput> {
        let (v, _, hh, ww) = batch.images.dims4()?;
        if v < 2 || batch.cameras.len() != v {
            candle_core::bail!("need a reference and at least one source view with cameras ({v} images, {} cameras)", batch.cameras.len());
        }
        if hh % 8 != 0 || ww % 8 != 0 {
            candle_core::bail!("image size {ww}x{hh} must be a multiple of 8 (pad first)");
        }
        let dev = batch.images.device().clone();
        let (f1, f2) = if train {
            self.features.forward(&batch.images)?
        } else {
            let mut l1 = Vec::with_capacity(v);
            let mut l2 = Vec::with_capacity(v);
            for i in 0..v {
                let (a, b) = self.features.forward(&batch.images.narrow(0, i, 1)?)?;
                l1.push(a);
                l2.push(b);
            }
            (Tensor::cat(&l1, 0)?, Tensor::cat(&l2, 0)?)
        };
        let (h, w) = (hh / 4, ww / 4);
        // Stage 1: planes over the whole range.
        let a = &self.arch;
        let d1 = a.stage1_planes;
        let (lo, hi) = (batch.depth_min, batch.depth_max);
        let planes: Vec<f32> = (0..d1)
            .map(|k| {
                let t = k as f64 / (d1 - 1) as f64;
                if cfg.inverse_depth {
                    (1.0 / (1.0 / lo + t * (1.0 / hi - 1.0 / lo))) as f32
                } else {
                    (lo + t * (hi - lo)) as f32
                }
            })
            .collect();
        let interval1 = (hi - lo) / (d1 - 1) as f64;
        let warps_full: Vec<ViewWarp> = batch.cameras[1..]
            .iter()
            .map(|c| ViewWarp::new(&batch.cameras[0], c))
            .collect();
        let codes = if cfg.census_weight > 0.0
            || cfg.census_weight_stage2 > 0.0
            || cfg.edge_tolerance > 0.0
        {
            let host = batch.images.detach().flatten_all()?.to_vec1::<f32>()?;
            let c = batch.images.dim(1)?;
            let views: Vec<Vec<&[f32]>> = (0..v)
                .map(|i| census::view_channels(&host, i, c, hh * ww))
                .collect();
            Some(census::CensusCodes::new(&views, (hh, ww)))
        } else {
            None
        };
        let census = match &codes {
            Some(codes) if cfg.census_weight > 0.0 => {
                let cost = codes.stage1_cost(&warps_full, &planes);
                Some((Tensor::from_vec(cost, (d1, h, w), &dev)? * cfg.census_weight)?)
            }
            _ => None,
        };
        let hyps1 = Tensor::from_vec(planes, (d1, 1, 1), &dev)?
            .broadcast_as((d1, h, w))?
            .contiguous()?;
        let cams1: Vec<Camera> = batch
            .cameras
            .iter()
            .map(|c| c.scaled(w as u32, h as u32))
            .collect();
        let warps1: Vec<ViewWarp> = cams1[1..]
            .iter()
            .map(|c| ViewWarp::new(&cams1[0], c))
            .collect();
        let (prob1, depth1) = self.stage(
            &self.reg1,
            &f1.get(0)?,
            &f1.narrow(0, 1, v - 1)?,
            &hyps1,
            &warps1,
            train,
            Self::aggregation(cfg, &batch.images, (h, w))?,
            census,
        )?;
        // Stage 2: planes around the upsampled, detached stage-1 depth.
        let d1_host = depth1.detach().flatten_all()?.to_vec1::<f32>()?;
        let up = match &codes {
            Some(codes) if cfg.edge_tolerance > 0.0 => codes.edge_aware_upsample(
                &d1_host,
                (h, w),
                &warps_full,
                (cfg.edge_tolerance * interval1) as f32,
            ),
            _ => upsample4(&d1_host, h, w),
        };
        let d2 = a.stage2_planes;
        let interval2 = interval1 * cfg.stage2_interval_ratio;
        let mut hyp2 = vec![0f32; d2 * hh * ww];
        for k in 0..d2 {
            let off = (k as f64 - (d2 - 1) as f64 / 2.0) * interval2;
            for (o, &u) in hyp2[k * hh * ww..(k + 1) * hh * ww].iter_mut().zip(&up) {
                *o = (u as f64 + off).max(lo * 0.5) as f32;
            }
        }
        let census2 = match &codes {
            Some(codes) if cfg.census_weight_stage2 > 0.0 => {
                let c = codes.pixel_cost(&warps_full, &hyp2, d2);
                Some((Tensor::from_vec(c, (d2, hh, ww), &dev)? * cfg.census_weight_stage2)?)
            }
            _ => None,
        };
        let hyps2 = Tensor::from_vec(hyp2, (d2, hh, ww), &dev)?;
        let warps2 = warps_full;
        let f2_ref = f2.get(0)?;
        let f2_src = f2.narrow(0, 1, v - 1)?;
        let (prob2, depth2) = self.stage(
            &self.reg2, &f2_ref, &f2_src, &hyps2, &warps2, train, None, census2,
        )?;
        // Gauss-Newton refinement on the full-resolution features.
        let params = GnParams {
            eps: cfg.gn_eps as f32,
            max_step: (cfg.gn_max_step_intervals * interval2) as f32,
        };
        let mut refined = depth2.clone();
        if train {
            for _ in 0..cfg.gn_steps {
                refined = gauss_newton_step_tensor(&refined, &f2_ref, &f2_src, &warps2, params)?;
            }
        } else if cfg.gn_steps > 0 {
            let c2 = f2_ref.dim(0)?;
            let fr = f2_ref.flatten_all()?.to_vec1::<f32>()?;
            let fs = f2_src.flatten_all()?.to_vec1::<f32>()?;
            let mut d = refined.flatten_all()?.to_vec1::<f32>()?;
            for _ in 0..cfg.gn_steps {
                d = gauss_newton_step(&d, &fr, &fs, &warps2, (c2, hh, ww), params).0;
            }
            refined = Tensor::from_vec(d, (hh, ww), &dev)?;
        }
        let c1 = confidence(&prob1.detach().flatten_all()?.to_vec1::<f32>()?, d1, h * w);
        let c1_up = upsample4(&c1, h, w);
        let c2 = confidence(
            &prob2.detach().flatten_all()?.to_vec1::<f32>()?,
            d2,
            hh * ww,
        );
        let conf = c1_up
            .iter()
            .zip(&c2)
            .map(|(a, b)| (a.max(0.0) * b.max(0.0)).sqrt())
            .collect();
        Ok(NetOutput {
            depth1,
            depth2,
            refined,
            confidence: conf,
            interval1,
            interval2,
        })
    }
}

/// Weights: a VarMap (trainable) or plain tensors (inference, no graph kept).
#[derive(Debug)]
pub struct Weights {
    pub arch: Architecture,
    pub metadata: HashMap<String, String>,
    pub tensors: HashMap<String, Tensor>,
}

const ARCH_KEY: &str = "msder.architecture";

/// Names and shapes the architecture needs, from a throwaway VarMap.
pub fn expected_shapes(arch: &Architecture) -> candle_core::Result<Vec<(String, Vec<usize>)>> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    MsderNet::new(arch, vb)?;
    let data = vm.data().lock().expect("varmap lock");
    let mut v: Vec<(String, Vec<usize>)> = data
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    v.sort();
    Ok(v)
}

impl Weights {
    /// A randomly initialised model (Kaiming-uniform weights, small uniform biases), deterministic for a seed.
    pub fn random(arch: &Architecture, seed: u64) -> Result<Weights> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        for (name, shape) in expected_shapes(arch).map_err(|e| Error::Other(e.to_string()))? {
            let n: usize = shape.iter().product();
            let fan_in: usize = if shape.len() == 4 {
                shape[1] * shape[2] * shape[3]
            } else {
                shape.iter().product::<usize>().max(1)
            };
            let bound = if name.ends_with(".weight") {
                (6.0 / fan_in as f64).sqrt()
            } else {
                1.0 / (fan_in as f64).sqrt() * 0.1
            };
            let vals: Vec<f32> = (0..n)
                .map(|_| rng.random_range(-bound..bound) as f32)
                .collect();
            let t = Tensor::from_vec(vals, shape, &Device::Cpu)
                .map_err(|e| Error::Other(e.to_string()))?;
            tensors.insert(name, t);
        }
        let mut metadata = HashMap::new();
        metadata.insert("msder.init".into(), format!("random seed {seed}"));
        Ok(Weights {
            arch: arch.clone(),
            metadata,
            tensors,
        })
    }

    /// Reads a weights file, checking its architecture metadata and every tensor's name and shape.
    pub fn load(path: &Path) -> Result<Weights> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses weights already in memory (`path` names them in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Weights> {
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let arch_json = metadata.get(ARCH_KEY).ok_or_else(|| {
            Error::format(
                path,
                format!("no '{ARCH_KEY}' in the metadata: not an msder model"),
            )
        })?;
        let arch: Architecture = serde_json::from_str(arch_json)
            .map_err(|e| Error::format(path, format!("unreadable architecture metadata: {e}")))?;
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| Error::format(path, format!("cannot read tensors: {e}")))?;
        let expected = expected_shapes(&arch).map_err(|e| Error::Other(e.to_string()))?;
        for (name, shape) in &expected {
            match tensors.get(name) {
                None => return Err(Error::format(path, format!("missing tensor {name}"))),
                Some(t) if t.dims() != shape.as_slice() => {
                    return Err(Error::format(
                        path,
                        format!(
                            "tensor {name} has shape {:?}, the architecture needs {shape:?}",
                            t.dims()
                        ),
                    ))
                }
                Some(t) if t.dtype() != DType::F32 => {
                    return Err(Error::format(path, format!("tensor {name} is not f32")))
                }
                _ => {}
            }
        }
        if let Some(extra) = tensors
            .keys()
            .find(|k| !expected.iter().any(|(n, _)| n == *k))
        {
            return Err(Error::format(
                path,
                format!("unexpected tensor {extra} for this architecture"),
            ));
        }
        Ok(Weights {
            arch,
            metadata,
            tensors,
        })
    }

    /// Checks the file's architecture against the configured one.
    pub fn check_architecture(&self, wanted: &Architecture, path: &Path) -> Result<()> {
        if &self.arch != wanted {
            return Err(Error::format(
                path,
                format!(
                    "model architecture {} differs from the configured [depth.architecture] {}",
                    serde_json::to_string(&self.arch).unwrap_or_default(),
                    serde_json::to_string(wanted).unwrap_or_default()
                ),
            ));
        }
        Ok(())
    }

    /// Writes the weights with the architecture (and any other metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut meta = self.metadata.clone();
        meta.insert(
            ARCH_KEY.into(),
            serde_json::to_string(&self.arch).expect("architecture serialises"),
        );
        meta.insert("msder.format".into(), "1".into());
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let tmp = path.with_extension("safetensors.tmp");
        let mut items: Vec<(&String, &Tensor)> = self.tensors.iter().collect();
        items.sort_by(|a, b| a.0.cmp(b.0));
        safetensors::tensor::serialize_to_file(items, Some(meta), &tmp)
            .map_err(|e| Error::Other(format!("{}: cannot write: {e}", path.display())))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    /// An inference network (no gradient tracking) on `device`.
    pub fn network(&self, device: &Device) -> Result<MsderNet> {
        let ts: HashMap<String, Tensor> = self
            .tensors
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.to_device(device)?.detach())))
            .collect::<candle_core::Result<_>>()
            .map_err(|e| Error::Other(e.to_string()))?;
        let vb = VarBuilder::from_tensors(ts, DType::F32, device);
        MsderNet::new(&self.arch, vb).map_err(|e| Error::Other(e.to_string()))
    }

    /// A trainable VarMap holding these weights, and the network built on it.
    pub fn trainable(&self, device: &Device) -> Result<(VarMap, MsderNet)> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
        let net = MsderNet::new(&self.arch, vb).map_err(|e| Error::Other(e.to_string()))?;
        {
            let data = vm.data().lock().expect("varmap lock");
            for (name, var) in data.iter() {
                let t = self
                    .tensors
                    .get(name)
                    .ok_or_else(|| Error::Other(format!("missing tensor {name}")))?;
                var.set(
                    &t.to_device(device)
                        .map_err(|e| Error::Other(e.to_string()))?,
                )
                .map_err(|e| Error::Other(e.to_string()))?;
            }
        }
        Ok((vm, net))
    }

    /// Copies the current values of a VarMap back into plain tensors.
    pub fn from_varmap(
        arch: &Architecture,
        vm: &VarMap,
        metadata: HashMap<String, String>,
    ) -> Weights {
        let data = vm.data().lock().expect("varmap lock");
        let tensors = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        Weights {
            arch: arch.clone(),
            metadata,
            tensors,
        }
    }
}
