//! `[depth]` in pipeline.toml: the network's architecture and the hyper-parameters of its forward pass (cascade,
//! aggregation, census costs, refinement), and the dense completion of its maps (`[depth.complete]`).

use super::net::aggregate::SgmPenalties;
use super::net::Architecture;
use crate::depthmap::complete::CompleteConfig;
use serde::{Deserialize, Serialize};

/// `[depth]` in pipeline.toml.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// The architecture a model file must have (`[depth.architecture]`).
    pub architecture: Architecture,
    /// Stage-2 plane interval as a fraction of stage 1's (see pipeline.toml for how 0.075 was chosen).
    pub stage2_interval_ratio: f64,
    /// Gauss-Newton steps after stage 2 (0 turns the refinement off).
    pub gn_steps: usize,
    /// Largest Gauss-Newton step, in stage-2 intervals.
    pub gn_max_step_intervals: f64,
    /// Damping added to J^T J.
    pub gn_eps: f64,
    /// Windowed Gauss-Newton steps on the images after the feature refinement (`net::subpixel`; 0 = off), its
    /// window radius, the prior's deviation and the largest change, both in pixels of epipolar motion.
    pub subpixel_steps: usize,
    pub subpixel_radius: usize,
    pub subpixel_prior_px: f64,
    pub subpixel_max_px: f64,
    /// Window pixels farther than this from the centre's depth (pixels of epipolar motion per pixel of distance)
    /// do not count.
    pub subpixel_edge_px: f64,
    /// The refinement uses the batch's best this many sources (0 = all).
    pub subpixel_sources: usize,
    /// Views per inference (reference + sources).
    pub num_views: usize,
    /// At inference, stage 1's depth is the expected depth over the planes within this many of the most probable
    /// one (`regress::probabilities_and_depth_host`'s window) instead of over all of them; 0 = all (what training
    /// regresses).
    pub stage1_window: usize,
    /// Sample stage-1 planes uniformly in inverse depth (a plane step moves a projection by about the same number of
    /// pixels at every depth; see pipeline.toml for how it was chosen).
    pub inverse_depth: bool,
    /// With inverse_depth: stage 2's step follows the local stage-1 spacing (depth^2 x the inverse-depth step)
    /// instead of the range's mean spacing.
    pub stage2_local_interval: bool,
    /// Downsize images whose longer side exceeds this (0 = keep the size).
    pub max_dim: u32,
    /// MiB a run that infers several views may keep of views between batches (decoded images, features, census
    /// codes; `mvs::infer::ViewCache`), 0 = none. Changes only the time and the memory, never a map, so it is not
    /// part of a view's stamp.
    pub view_cache_mb: usize,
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
            stage2_interval_ratio: 0.075,
            gn_steps: 1,
            gn_max_step_intervals: 1.0,
            gn_eps: 1e-6,
            subpixel_steps: 2,
            subpixel_radius: 2,
            subpixel_prior_px: 0.25,
            subpixel_max_px: 0.5,
            subpixel_edge_px: 2.0,
            subpixel_sources: 2,
            num_views: 5,
            stage1_window: 2,
            inverse_depth: true,
            stage2_local_interval: true,
            max_dim: 0,
            view_cache_mb: 512,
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
        let most = super::net::warp::MAX_COST_CHANNELS;
        if a.stage1_channels > most || a.detail_channels > most {
            return Err(format!(
                "depth.architecture: stage1_channels and detail_channels must be at most {most}"
            ));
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
        if !(self.subpixel_prior_px > 0.0
            && self.subpixel_prior_px.is_finite()
            && self.subpixel_max_px > 0.0
            && self.subpixel_max_px.is_finite()
            && self.subpixel_edge_px > 0.0
            && self.subpixel_edge_px.is_finite())
        {
            return Err(
                "depth: subpixel_prior_px, subpixel_max_px and subpixel_edge_px must be positive"
                    .into(),
            );
        }
        if self.subpixel_radius > 32 {
            return Err("depth.subpixel_radius must be at most 32".into());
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

    /// The sub-pixel refinement's settings.
    pub fn subpixel(&self) -> super::net::subpixel::SubpixelParams {
        super::net::subpixel::SubpixelParams {
            steps: self.subpixel_steps,
            radius: self.subpixel_radius,
            prior_px: self.subpixel_prior_px,
            max_px: self.subpixel_max_px,
            edge_px: self.subpixel_edge_px,
        }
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
