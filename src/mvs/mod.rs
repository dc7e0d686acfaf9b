//! Depth inference with the MSDER network (DESIGN.md, the seed paper): `net` is the forward pass, one file per
//! part; `train` teaches it (samples, loss, optimiser, loop); `infer` runs it on a scene's views and writes the
//! maps; `eval` measures its depth against dense ground truth. `config` is `[depth]` in pipeline.toml.
//!
//! Dependencies run one way: `train`, `infer` and `eval` use `net`; `net` uses only the camera, the sampling
//! helpers and candle (never `synth`, `select`, fusion or the maps on disk).

pub mod adapt;
pub mod config;
pub mod eval;
pub mod infer;
pub mod net;
pub mod train;

pub use config::DepthConfig;
pub use net::{Architecture, MsderNet, NetOutput, ViewBatch, Weights};
