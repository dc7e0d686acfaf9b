//! The MSDER forward pass, one file per part, in the order the data flows:
//! `features` (dual-branch FPN) -> `warp` (fused warp + variance cost) and `census` (hand-crafted costs) ->
//! `aggregate` (semi-global, stage 1) -> `regularize` (2D-only) -> `regress` (soft-argmin, confidence) ->
//! `upsample` (stage 1 to stage 2) -> `refine` (Gauss-Newton). `model` composes them; `weights` loads and saves
//! them; `conv` is the tiled convolution the parts are built from.

pub mod aggregate;
pub mod census;
pub mod conv;
pub mod features;
pub mod model;
pub mod refine;
pub mod regress;
pub mod regularize;
pub mod upsample;
pub mod warp;
pub mod weights;

pub use model::{image_tensor, Architecture, MsderNet, NetOutput, ViewBatch};
pub use weights::Weights;
