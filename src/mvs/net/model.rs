//! The whole network composed from its parts: features, the two-stage cascade (learned variance cost, census
//! costs, aggregation, regularisation, regression), the Gauss-Newton refinement; and its architecture (what a
//! weights file must match).

use super::aggregate::{semi_global_logits_host, semi_global_logits_tensor, Aggregation};
use super::census;
use super::features::FeatureNet;
use super::refine::{gauss_newton_step_channels_last, gauss_newton_step_tensor, GnParams};
use super::regress::{confidence, expected_depth, probabilities, probabilities_and_depth_host};
use super::regularize::CostRegularizer;
use super::subpixel;
use super::upsample::upsample4;
use super::warp::{variance_cost, variance_cost_inference, SourceFeatures};
use super::with_host_values;
use crate::camera::{Camera, ViewWarp};
use crate::mvs::config::DepthConfig;
use crate::profile::{timed, Part};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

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

/// Input of one inference: views (reference first), images normalised, all of one size that is a multiple of 8.
pub struct ViewBatch {
    /// (V, 3, H, W).
    pub images: Tensor,
    /// Cameras at the image resolution, reference first.
    pub cameras: Vec<Camera>,
    pub depth_min: f64,
    pub depth_max: f64,
}

/// What inference needs of one view besides its image: both FPN levels and its census codes (None when every
/// census part is off), for a normalised image padded to `size` with `channels` channels.
pub struct ViewFeatures {
    pub size: (usize, usize),
    pub channels: usize,
    /// (C1, H/4, W/4) and its values.
    pub level1: ((usize, usize, usize), Vec<f32>),
    /// (C2, H, W) and its values channels-last (H, W, C2), as the stage-2 cost and the refinement read them.
    pub level2: ((usize, usize, usize), Arc<Vec<f32>>),
    pub codes: Option<Arc<Vec<u64>>>,
}

impl ViewFeatures {
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        4 * (self.level1.1.len() + self.level2.1.len())
            + 8 * self.codes.as_ref().map_or(0, |c| c.len())
    }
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

/// A stage's source features: a tensor (S, C, h, w) (training, and stage 1), or already channels-last on the host
/// (stage 2 and the refinement in inference).
#[derive(Clone, Copy)]
enum Sources<'a> {
    Tensor(&'a Tensor),
    ChannelsLast(&'a SourceFeatures),
}

/// One cascade stage's probability volume (planes, h, w), depth (h, w) and plane interval.
struct StageOutput {
    prob: Tensor,
    depth: Tensor,
    interval: f64,
    /// Stage 2 with `stage2_local_interval`: its step in inverse depth (the step at depth d is d^2 x this).
    inverse_step: Option<f64>,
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
    normalized_image_into(img, (w, h), &mut data);
    Tensor::from_vec(data, (3, h, w), device)
}

/// `image_tensor`'s values, zero-padded (the normalised mean) at the right and bottom to `pw` x `ph`, which keeps
/// the intrinsics unchanged, written into `out` (3 x ph x pw, every element written): the same values as
/// `image_tensor` followed by candle's `pad_with_zeros`, made in place so that a batch's images need not be
/// stacked (a copy of the whole batch). A cached view's pixels give the same values as decoding it again.
pub fn normalized_image_into(img: &image::RgbImage, (pw, ph): (usize, usize), out: &mut [f32]) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    assert!(
        pw >= w && ph >= h && out.len() == 3 * ph * pw,
        "normalised image: {w}x{h} into {pw}x{ph}"
    );
    let raw = img.as_raw();
    for c in 0..3 {
        let plane = &mut out[c * ph * pw..(c + 1) * ph * pw];
        for y in 0..h {
            let row = &mut plane[y * pw..(y + 1) * pw];
            for (x, v) in row[..w].iter_mut().enumerate() {
                *v = raw[(y * w + x) * 3 + c] as f32 / 255.0;
            }
            row[w..].fill(0.0);
        }
        plane[h * pw..].fill(0.0);
        // The statistics over the image's own pixels, summed in its row-major order.
        let pixels = || (0..h).flat_map(|y| y * pw..y * pw + w);
        let mean = pixels().map(|i| plane[i] as f64).sum::<f64>() / (h * w) as f64;
        let var = pixels()
            .map(|i| (plane[i] as f64 - mean).powi(2))
            .sum::<f64>()
            / (h * w) as f64;
        let inv = 1.0 / (var.sqrt() + 1e-3);
        for y in 0..h {
            plane[y * pw..y * pw + w]
                .iter_mut()
                .for_each(|v| *v = ((*v as f64 - mean) * inv) as f32);
        }
    }
}

/// Floats of cost volume the regulariser takes at once (its activations are a few times that).
const REGULARISER_CHUNK_FLOATS: usize = 8 << 20;

/// Floats of cost volume one variance pass makes (rounded down to whole regulariser chunks): 128 MB, two of
/// stage 2's planes at 1600x1200 (every plane at 640x512). One pass per plane took 2.7 s there, four planes 1.3-1.5 s
/// (an older build). Today's build (`msder bench infer --scene dtu_scan65 --views 5`): two planes 0.53-0.56 s, four
/// 0.41 s, but four put a 234 MB tensor on top of the peak: `msder infer` over dtu_scan65's views 0..8 (with
/// `alloc::return_freed_memory`) reached a maximum resident size of 1,544,160 KiB instead of 1,427,848-1,451,880.
const COST_CHUNK_FLOATS: usize = 32 << 20;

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
    /// `parts` are the profile's parts for this stage's learned cost and its regularisation.
    #[allow(clippy::too_many_arguments)]
    fn stage(
        &self,
        reg: &CostRegularizer,
        f_ref: &Tensor,
        f_src: Sources,
        hyps: &Tensor,
        warps: &[ViewWarp],
        train: bool,
        sgm: Option<Aggregation>,
        extra_cost: Option<(Vec<f32>, f64)>,
        window: usize,
        (cost_part, reg_part): (Part, Part),
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (d, h, w) = hyps.dims3()?;
        let c = f_ref.dim(0)?;
        let dev = hyps.device().clone();
        if train {
            let Sources::Tensor(f_src) = f_src else {
                candle_core::bail!("training needs the source features as a tensor");
            };
            let logits = reg.forward(&variance_cost(f_ref, f_src, hyps, warps)?)?;
            let logits = match extra_cost {
                Some((c, weight)) => (logits - (Tensor::from_vec(c, (d, h, w), &dev)? * weight)?)?,
                None => logits,
            };
            let logits = match sgm {
                Some(agg) => timed(Part::Aggregation, || {
                    semi_global_logits_tensor(&logits, agg)
                })?,
                None => logits,
            };
            return timed(Part::Regression, || {
                let prob = probabilities(&logits)?;
                let depth = expected_depth(&prob, hyps)?;
                Ok((prob, depth))
            });
        }
        // The cost is made several regulariser chunks at a time: one pass over a pixel's planes finds their
        // source taps in cache (they are a pixel or so apart), where a pass per plane fetched them again.
        let reg_chunk = plane_chunk(d, c * h * w, REGULARISER_CHUNK_FLOATS);
        let chunk = (plane_chunk(d, c * h * w, COST_CHUNK_FLOATS) / reg_chunk).max(1) * reg_chunk;
        let built;
        let sources = match f_src {
            Sources::Tensor(t) => {
                built = timed(cost_part, || SourceFeatures::new(t))?;
                &built
            }
            Sources::ChannelsLast(s) => s,
        };
        let (mut sp, mut red) = (Vec::new(), Vec::new());
        let mut start = 0;
        while start < d {
            let n = chunk.min(d - start);
            let cost = timed(cost_part, || {
                variance_cost_inference(f_ref, sources, &hyps.narrow(0, start, n)?, warps)
            })?;
            let mut k = 0;
            while k < n {
                let m = reg_chunk.min(n - k);
                let (s, r) = timed(reg_part, || reg.planes_forward(&cost.narrow(0, k, m)?))?;
                sp.push(s);
                red.push(r);
                k += m;
            }
            start += n;
        }
        // From here on the host does what the tensor ops of the training path do, in their order and so to the
        // same bits: the spatial and depth-context logits added, the extra cost weighted and subtracted, the
        // aggregation, the regression. One parallel pass each instead of single-threaded candle ops (and the
        // concatenation of the spatial chunks is not needed).
        let logits = timed(reg_part, || {
            let context = reg.context(&Tensor::cat(&red, 0)?)?;
            combined_logits_host(
                &sp,
                &context,
                extra_cost.as_ref().map(|(c, w)| (&c[..], *w)),
            )
        })?;
        // What the regression does not read goes first (the peak at 1600x1200 is a few of these volumes).
        drop((sp, red, extra_cost));
        let logits = match &sgm {
            Some(agg) => {
                let aggregated = timed(Part::Aggregation, || {
                    semi_global_logits_host(&logits, (d, h, w), agg)
                });
                drop(logits);
                aggregated
            }
            None => logits,
        };
        let (prob, depth) = timed(Part::Regression, || {
            with_host_values(hyps, |hy| {
                probabilities_and_depth_host(&logits, hy, d, window)
            })
        })?;
        Ok((
            Tensor::from_vec(prob, (d, h, w), &dev)?,
            Tensor::from_vec(depth, (h, w), &dev)?,
        ))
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
        let v = check_batch(batch)?;
        if !train {
            // Image by image (less memory than the whole batch at once), as a run that reuses views does it.
            let views = (0..v)
                .map(|i| Ok(Arc::new(self.view_features(&batch.images.get(i)?, cfg)?)))
                .collect::<candle_core::Result<Vec<_>>>()?;
            return self.forward_inference(batch, cfg, views);
        }
        let (f1, f2) = timed(Part::Features, || self.features.forward(&batch.images))?;
        let codes = timed(Part::CensusCodes, || census_codes(cfg, &batch.images))?;
        let (f2_ref, f2_src) = (f2.get(0)?, f2.narrow(0, 1, v - 1)?);
        self.cascade(
            batch,
            cfg,
            (&f1, &f2_ref, Sources::Tensor(&f2_src)),
            codes,
            train,
        )
    }

    /// One view's features (both FPN levels) and census codes (when a census part is on) for inference, from its
    /// normalised, padded image (3, H, W): what a batch needs of each view, so a run can keep them for the next
    /// batches that use the view.
    pub fn view_features(
        &self,
        image: &Tensor,
        cfg: &DepthConfig,
    ) -> candle_core::Result<ViewFeatures> {
        let (c, hh, ww) = image.dims3()?;
        let (level1, level2) = timed(Part::Features, || {
            let (a, (level2_dims, level2)) =
                self.features.forward_channels_last(&image.unsqueeze(0)?)?;
            let (_, c1, h1, w1) = a.dims4()?;
            Ok::<_, candle_core::Error>((
                ((c1, h1, w1), with_host_values(&a, |x| x.to_vec())?),
                (level2_dims, Arc::new(level2)),
            ))
        })?;
        let codes = timed(Part::CensusCodes, || {
            census_on(cfg)
                .then(|| {
                    with_host_values(image, |host| {
                        Arc::new(census::view_codes(
                            &census::view_channels(host, 0, c, hh * ww),
                            (hh, ww),
                        ))
                    })
                })
                .transpose()
        })?;
        Ok(ViewFeatures {
            size: (hh, ww),
            channels: c,
            level1,
            level2,
            codes,
        })
    }

    /// Inference from every view's `view_features` (reference first, in the batch's order).
    pub fn forward_inference(
        &self,
        batch: &ViewBatch,
        cfg: &DepthConfig,
        views: Vec<Arc<ViewFeatures>>,
    ) -> candle_core::Result<NetOutput> {
        let v = check_batch(batch)?;
        let (_, c, hh, ww) = batch.images.dims4()?;
        if views.len() != v || views.iter().any(|f| f.size != (hh, ww) || f.channels != c) {
            candle_core::bail!(
                "features of {} views do not fit a batch of {v} at {ww}x{hh}",
                views.len()
            );
        }
        let dev = batch.images.device();
        let same = |f: &Arc<ViewFeatures>| {
            (f.level1.0, f.level2.0) == (views[0].level1.0, views[0].level2.0)
        };
        if !views.iter().all(same) {
            candle_core::bail!("features of different shapes in one batch");
        }
        // Level 1 (small) stacked for every view; level 2 the reference's as a tensor and the sources'
        // channels-last, as the stage-2 cost and the refinement read them (no stacked (V, C, H, W) copy).
        let (f1, f2_ref) = timed(Part::Features, || {
            let ((c1, h1, w1), first) = &views[0].level1;
            let mut all = Vec::with_capacity(v * first.len());
            for f in &views {
                all.extend_from_slice(&f.level1.1);
            }
            let ((c2, h2, w2), reference) = &views[0].level2;
            Ok::<_, candle_core::Error>((
                Tensor::from_vec(all, (v, *c1, *h1, *w1), dev)?,
                Tensor::from_vec(
                    super::warp::planar(reference, *c2, h2 * w2),
                    (*c2, *h2, *w2),
                    dev,
                )?,
            ))
        })?;
        let sources2 =
            SourceFeatures::from_views(views[1..].iter().map(|f| f.level2.1.clone()).collect());
        let codes = if census_on(cfg) {
            let Some(codes) = views
                .iter()
                .map(|f| f.codes.clone())
                .collect::<Option<Vec<_>>>()
            else {
                candle_core::bail!(
                    "the census parts are on, but a view's features have no census codes"
                );
            };
            Some(census::CensusCodes::from_views(codes, c, (hh, ww)))
        } else {
            None
        };
        // The maps are copied now: what no cache holds goes before the stages.
        drop(views);
        self.cascade(
            batch,
            cfg,
            (&f1, &f2_ref, Sources::ChannelsLast(&sources2)),
            codes,
            false,
        )
    }

    /// The cascade and the refinement from both FPN levels of every view (V, C, h, w) and the census codes.
    fn cascade(
        &self,
        batch: &ViewBatch,
        cfg: &DepthConfig,
        (f1, f2_ref, f2_src): (&Tensor, &Tensor, Sources),
        codes: Option<census::CensusCodes>,
        train: bool,
    ) -> candle_core::Result<NetOutput> {
        let (_, _, hh, ww) = batch.images.dims4()?;
        let warps: Vec<ViewWarp> = batch.cameras[1..]
            .iter()
            .map(|c| ViewWarp::new(&batch.cameras[0], c))
            .collect();
        let s1 = self.stage1(batch, cfg, f1, codes.as_ref(), &warps, train)?;
        let s2 = self.stage2(batch, cfg, (f2_ref, f2_src), codes, &warps, &s1, train)?;
        // Gauss-Newton refinement on the full-resolution features, then the two stages' confidence.
        let params = GnParams {
            eps: cfg.gn_eps as f32,
            max_step: (cfg.gn_max_step_intervals * s2.interval) as f32,
            max_step_per_depth_sq: s2
                .inverse_step
                .map(|k| (cfg.gn_max_step_intervals * k) as f32),
        };
        let refined = timed(Part::Refinement, || {
            refine(
                &s2.depth,
                f2_ref,
                f2_src,
                &warps,
                cfg.gn_steps,
                params,
                train,
            )
        })?;
        // Inference only: the windowed step on the images (no parameters to learn, nothing to back-propagate).
        let refined = if train || cfg.subpixel_steps == 0 {
            refined
        } else {
            // Stage 2's freed memory goes back first: the step's 200 MB of buffers at 1600x1200 did not fit the
            // holes stage 2 left, and the maximum resident size over dtu_scan65's 49 views was set here
            // (1,461,744-1,470,776 KiB; 1,422,308-1,437,568 with this, for 0-3% more time).
            crate::alloc::return_freed_memory_for_view(hh * ww);
            timed(Part::Subpixel, || {
                let d = refined.flatten_all()?.to_vec1::<f32>()?;
                let (v, c) = (batch.images.dim(0)?, batch.images.dim(1)?);
                let out = with_host_values(&batch.images, |all| {
                    let n = c * hh * ww;
                    // The best sources only (the batch's are in pair.txt's order).
                    let k = match cfg.subpixel_sources {
                        0 => v - 1,
                        k => k.min(v - 1),
                    };
                    let sources: Vec<&[f32]> = (1..=k).map(|i| &all[i * n..(i + 1) * n]).collect();
                    subpixel::refine_on_images(
                        &d,
                        &all[..n],
                        &sources,
                        &warps[..k],
                        (c, hh, ww),
                        &cfg.subpixel(),
                    )
                })?;
                Tensor::from_vec(out, (hh, ww), refined.device())
            })?
        };
        let (d1, d2) = (self.arch.stage1_planes, self.arch.stage2_planes);
        let (h, w) = (hh / 4, ww / 4);
        let conf = timed(Part::Regression, || {
            fused_confidence(&s1.prob, &s2.prob, (d1, h, w), (d2, hh, ww))
        })?;
        Ok(NetOutput {
            depth1: s1.depth,
            depth2: s2.depth,
            refined,
            confidence: conf,
            interval1: s1.interval,
            interval2: s2.interval,
        })
    }

    /// Stage 1 at 1/4 resolution: planes over the whole depth range, the learned cost (and the census cost)
    /// regularised and aggregated. `warps` are the full-resolution warps (the census works there).
    fn stage1(
        &self,
        batch: &ViewBatch,
        cfg: &DepthConfig,
        f1: &Tensor,
        codes: Option<&census::CensusCodes>,
        warps: &[ViewWarp],
        train: bool,
    ) -> candle_core::Result<StageOutput> {
        let (v, _, hh, ww) = batch.images.dims4()?;
        let (h, w) = (hh / 4, ww / 4);
        let dev = batch.images.device();
        let (lo, hi) = (batch.depth_min, batch.depth_max);
        let d1 = self.arch.stage1_planes;
        let planes = stage1_planes(d1, lo, hi, cfg.inverse_depth);
        let interval = (hi - lo) / (d1 - 1) as f64;
        let census = match codes {
            Some(codes) if cfg.census_weight > 0.0 => {
                let cost = timed(Part::CensusStage1, || codes.stage1_cost(warps, &planes));
                Some((cost, cfg.census_weight))
            }
            _ => None,
        };
        let hyps1 = Tensor::from_vec(planes, (d1, 1, 1), dev)?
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
        let (prob, depth) = self.stage(
            &self.reg1,
            &f1.get(0)?,
            Sources::Tensor(&f1.narrow(0, 1, v - 1)?),
            &hyps1,
            &warps1,
            train,
            Self::aggregation(cfg, &batch.images, (h, w))?,
            census,
            // At inference the depth comes from the most probable plane's window (training regresses over all).
            cfg.stage1_window,
            (Part::Stage1Cost, Part::Regularize1),
        )?;
        Ok(StageOutput {
            prob,
            depth,
            interval,
            inverse_step: None,
        })
    }

    /// Stage 2 at full resolution: planes around the upsampled, detached stage-1 depth (edge-aware when the
    /// census is on), the learned cost plus the stage-2 census cost, regularised.
    #[allow(clippy::too_many_arguments)]
    fn stage2(
        &self,
        batch: &ViewBatch,
        cfg: &DepthConfig,
        (f2_ref, f2_src): (&Tensor, Sources),
        codes: Option<census::CensusCodes>,
        warps: &[ViewWarp],
        s1: &StageOutput,
        train: bool,
    ) -> candle_core::Result<StageOutput> {
        let (_, _, hh, ww) = batch.images.dims4()?;
        if !train {
            // Stage 1's and the features' freed memory goes back before stage 2's larger tensors.
            crate::alloc::return_freed_memory_for_view(hh * ww);
        }
        let (h, w) = (hh / 4, ww / 4);
        let dev = batch.images.device();
        let d2 = self.arch.stage2_planes;
        let interval = s1.interval * cfg.stage2_interval_ratio;
        // With inverse-depth planes (and the option on) the stage-2 step follows the local stage-1 spacing,
        // depth^2 x the inverse-depth step, instead of the range's mean spacing.
        let inverse_step = (cfg.inverse_depth && cfg.stage2_local_interval).then(|| {
            let d1 = self.arch.stage1_planes;
            cfg.stage2_interval_ratio * (1.0 / batch.depth_min - 1.0 / batch.depth_max)
                / (d1 - 1) as f64
        });
        let d1_host = s1.depth.detach().flatten_all()?.to_vec1::<f32>()?;
        let hyp2 = timed(Part::Upsampling, || {
            let up = match &codes {
                Some(codes) if cfg.edge_tolerance > 0.0 => codes.edge_aware_upsample(
                    &d1_host,
                    (h, w),
                    warps,
                    (cfg.edge_tolerance * s1.interval) as f32,
                ),
                _ => upsample4(&d1_host, h, w),
            };
            stage2_planes(&up, d2, interval, inverse_step, batch.depth_min)
        });
        let census2 = match &codes {
            Some(codes) if cfg.census_weight_stage2 > 0.0 => {
                let c = timed(Part::CensusStage2, || codes.pixel_cost(warps, &hyp2, d2));
                Some((c, cfg.census_weight_stage2))
            }
            _ => None,
        };
        // The census parts are done: the codes (0.23 GB at 1600x1200 x 5 views) go before the learned cost. Their
        // memory stays with the process for stage 2's tensors (handing it back to the kernel here made every view
        // fault its pages in again, at the same peak).
        drop(codes);
        let hyps2 = Tensor::from_vec(hyp2, (d2, hh, ww), dev)?;
        let (prob, depth) = self.stage(
            &self.reg2,
            f2_ref,
            f2_src,
            &hyps2,
            warps,
            train,
            None,
            census2,
            // Stage 2's depth over all its planes (they span about one stage-1 interval).
            0,
            (Part::Stage2Cost, Part::Regularize2),
        )?;
        Ok(StageOutput {
            prob,
            depth,
            interval,
            inverse_step,
        })
    }
}

/// The number of views of a batch the forward pass can run: a reference and at least one source, each with a
/// camera, at a size that is a multiple of 8.
fn check_batch(batch: &ViewBatch) -> candle_core::Result<usize> {
    let (v, _, hh, ww) = batch.images.dims4()?;
    if v < 2 || batch.cameras.len() != v {
        candle_core::bail!(
            "need a reference and at least one source view with cameras ({v} images, {} cameras)",
            batch.cameras.len()
        );
    }
    if hh % 8 != 0 || ww % 8 != 0 {
        candle_core::bail!("image size {ww}x{hh} must be a multiple of 8 (pad first)");
    }
    Ok(v)
}

/// Whether any of the three census parts is on (they share the codes).
fn census_on(cfg: &DepthConfig) -> bool {
    cfg.census_weight > 0.0 || cfg.census_weight_stage2 > 0.0 || cfg.edge_tolerance > 0.0
}

/// The census codes of every view at full resolution, when any of the three census parts is on.
fn census_codes(
    cfg: &DepthConfig,
    images: &Tensor,
) -> candle_core::Result<Option<census::CensusCodes>> {
    if !census_on(cfg) {
        return Ok(None);
    }
    let (v, c, hh, ww) = images.dims4()?;
    with_host_values(images, |host| {
        let views: Vec<Vec<&[f32]>> = (0..v)
            .map(|i| census::view_channels(host, i, c, hh * ww))
            .collect();
        Some(census::CensusCodes::new(&views, (hh, ww)))
    })
}

/// Stage 1's `d1` plane depths from `lo` to `hi`, uniform in depth or in inverse depth.
fn stage1_planes(d1: usize, lo: f64, hi: f64, inverse_depth: bool) -> Vec<f32> {
    (0..d1)
        .map(|k| {
            let t = k as f64 / (d1 - 1) as f64;
            if inverse_depth {
                (1.0 / (1.0 / lo + t * (1.0 / hi - 1.0 / lo))) as f32
            } else {
                (lo + t * (hi - lo)) as f32
            }
        })
        .collect()
}

/// Stage 2's per-pixel planes (plane-major, `d2` x pixels): `d2` steps of `interval2` centred on the upsampled
/// stage-1 depth, kept above half the near end of the range.
/// With `inverse_step` (the stage-2 step in inverse depth) the step at depth u is u^2 x inverse_step instead.
fn stage2_planes(
    up: &[f32],
    d2: usize,
    interval2: f64,
    inverse_step: Option<f64>,
    lo: f64,
) -> Vec<f32> {
    let n = up.len();
    let mut hyp2 = vec![0f32; d2 * n];
    for k in 0..d2 {
        let t = k as f64 - (d2 - 1) as f64 / 2.0;
        for (o, &u) in hyp2[k * n..(k + 1) * n].iter_mut().zip(up) {
            let u = u as f64;
            let step = inverse_step.map_or(interval2, |s| u * u * s);
            *o = (u + t * step).max(lo * 0.5) as f32;
        }
    }
    hyp2
}

/// `steps` Gauss-Newton steps on the stage-2 depth: differentiable when training, on the host otherwise.
fn refine(
    depth2: &Tensor,
    f_ref: &Tensor,
    f_src: Sources,
    warps: &[ViewWarp],
    steps: usize,
    params: GnParams,
    train: bool,
) -> candle_core::Result<Tensor> {
    let mut refined = depth2.clone();
    if train {
        let Sources::Tensor(f_src) = f_src else {
            candle_core::bail!("training needs the source features as a tensor");
        };
        for _ in 0..steps {
            refined = gauss_newton_step_tensor(&refined, f_ref, f_src, warps, params)?;
        }
    } else if steps > 0 {
        let (hh, ww) = depth2.dims2()?;
        let c2 = f_ref.dim(0)?;
        let mut d = refined.flatten_all()?.to_vec1::<f32>()?;
        let built;
        let sources = match f_src {
            Sources::Tensor(t) => {
                built = SourceFeatures::new(t)?;
                &built
            }
            Sources::ChannelsLast(s) => s,
        };
        with_host_values(f_ref, |fr| {
            for _ in 0..steps {
                d = gauss_newton_step_channels_last(
                    &d,
                    fr,
                    &sources.channels_last(),
                    warps,
                    (c2, hh, ww),
                    params,
                )
                .0;
            }
        })?;
        refined = Tensor::from_vec(d, (hh, ww), depth2.device())?;
    }
    Ok(refined)
}

/// The regulariser's logits on the host: the spatial chunks (concatenated over the planes) plus the depth
/// context, minus `extra` x weight where given. The same f32 operations in the same order as the tensor path's
/// `spatial + context` (candle's add), `Tensor * weight` (candle's affine: c * weight + 0) and the subtraction.
fn combined_logits_host(
    spatial: &[Tensor],
    context: &Tensor,
    extra: Option<(&[f32], f64)>,
) -> candle_core::Result<Vec<f32>> {
    let total = context.elem_count();
    if let Some((e, _)) = extra {
        if e.len() != total {
            candle_core::bail!("extra cost of {} values for logits of {total}", e.len());
        }
    }
    let mut out = vec![0f32; total];
    with_host_values(context, |ctx| {
        let mut at = 0;
        for s in spatial {
            with_host_values(s, |sv| -> candle_core::Result<()> {
                let end = at + sv.len();
                if end > total {
                    candle_core::bail!("spatial logits larger than the context's {total}");
                }
                let (o, c) = (&mut out[at..end], &ctx[at..end]);
                match extra {
                    Some((e, weight)) => {
                        let (e, weight) = (&e[at..end], weight as f32);
                        o.par_iter_mut()
                            .zip(sv.par_iter().zip(c.par_iter().zip(e)))
                            .for_each(|(o, (a, (b, x)))| *o = (a + b) - (x * weight + 0.0));
                    }
                    None => o
                        .par_iter_mut()
                        .zip(sv.par_iter().zip(c))
                        .for_each(|(o, (a, b))| *o = a + b),
                }
                at = end;
                Ok(())
            })??;
        }
        if at != total {
            candle_core::bail!("spatial logits of {at} values for a context of {total}");
        }
        Ok(())
    })??;
    Ok(out)
}

/// The confidence at full resolution: sqrt(stage-1 confidence (upsampled) x stage-2 confidence).
fn fused_confidence(
    prob1: &Tensor,
    prob2: &Tensor,
    (d1, h, w): (usize, usize, usize),
    (d2, hh, ww): (usize, usize, usize),
) -> candle_core::Result<Vec<f32>> {
    // The probabilities are read where they are (a copy of stage 2's was 10 MB at 640x480).
    let c1 = with_host_values(prob1, |p| confidence(p, d1, h * w))?;
    let c1_up = upsample4(&c1, h, w);
    let c2 = with_host_values(prob2, |p| confidence(p, d2, hh * ww))?;
    Ok(c1_up
        .par_iter()
        .zip(&c2)
        .map(|(a, b)| (a.max(0.0) * b.max(0.0)).sqrt())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The host combination of the regulariser's logits is the training path's tensor ops bit for bit: spatial
    /// chunks of uneven sizes plus the context, with and without a weighted extra cost subtracted.
    #[test]
    fn host_logits_are_the_tensor_ops_bit_for_bit() {
        use candle_core::Device;
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(23);
        let (d, h, w) = (7, 5, 9);
        let n = h * w;
        let dev = Device::Cpu;
        let mut random = |len: usize, lo: f32, hi: f32| -> Vec<f32> {
            (0..len).map(|_| rng.random_range(lo..hi)).collect()
        };
        let spatial = random(d * n, -30.0, 30.0);
        let context = Tensor::from_vec(random(d * n, -30.0, 30.0), (d, h, w), &dev).unwrap();
        let extra = random(d * n, 0.0, 1.0);
        // Chunks of 3, 3 and 1 planes, as the regulariser makes them.
        let chunks: Vec<Tensor> = [(0, 3), (3, 3), (6, 1)]
            .iter()
            .map(|&(k, m)| {
                Tensor::from_vec(spatial[k * n..(k + m) * n].to_vec(), (m, h, w), &dev).unwrap()
            })
            .collect();
        let whole = Tensor::cat(&chunks, 0).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let host = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let plain = (&whole + &context).unwrap();
        let got = combined_logits_host(&chunks, &context, None).unwrap();
        assert_eq!(bits(&got), bits(&host(plain.clone())));
        for weight in [128.0, 0.37] {
            let e = (Tensor::from_vec(extra.clone(), (d, h, w), &dev).unwrap() * weight).unwrap();
            let want = host((&plain - e).unwrap());
            let got = combined_logits_host(&chunks, &context, Some((&extra, weight))).unwrap();
            assert_eq!(bits(&got), bits(&want), "weight {weight}");
        }
        // Chunks that do not cover the context are an error, not a short result.
        assert!(combined_logits_host(&chunks[..2], &context, None).is_err());
    }
}
