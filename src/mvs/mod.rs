//! The MSDER network (../shared/DESIGN.md): dual-branch FPN features, a two-stage cascade with a fused
//! warp + variance cost, 2D-only cost regularisation, soft-argmin depth with MVSNet-style confidence, and the
//! parameter-free Gauss-Newton refinement.

pub mod aggregate;
pub mod census;
pub mod complete;
pub mod conv;
pub mod data;
pub mod eval;
pub mod features;
pub mod infer;
pub mod loss;
pub mod model;
pub mod refine;
pub mod regress;
pub mod regularize;
pub mod train;
pub mod warp;

pub use model::{Architecture, DepthConfig, MsderNet, NetOutput, ViewBatch};
