//! The MSDER forward pass, one file per part, in the order the data flows:
//! `features` (dual-branch FPN) -> `warp` (fused warp + variance cost) and `census` (hand-crafted costs) ->
//! `aggregate` (semi-global, stage 1) -> `regularize` (2D-only) -> `regress` (soft-argmin, confidence) ->
//! `upsample` (stage 1 to stage 2) -> `refine` (Gauss-Newton on the features) -> `subpixel` (windowed Gauss-Newton on
//! the images). `model` composes them; `weights` loads and saves
//! them; `conv` is the tiled convolution the parts are built from.

pub mod aggregate;
pub mod census;
pub mod conv;
mod direct_conv;
pub mod features;
pub mod model;
pub mod refine;
pub mod regress;
pub mod regularize;
pub mod subpixel;
pub mod upsample;
pub mod warp;
pub mod weights;

pub use model::{
    image_tensor, normalized_image_into, Architecture, MsderNet, NetOutput, ViewBatch, ViewFeatures,
};
pub use weights::Weights;

/// Runs `f` on the f32 values of `t` (row-major), in place when `t` is a contiguous CPU tensor (the large
/// feature maps and images are read where they are instead of copied), else on a host copy.
pub fn with_host_values<R>(
    t: &candle_core::Tensor,
    f: impl FnOnce(&[f32]) -> R,
) -> candle_core::Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let candle_core::Storage::Cpu(cpu) = &*storage {
            if let (Ok(all), Some((a, b))) = (cpu.as_slice::<f32>(), layout.contiguous_offsets()) {
                return Ok(f(&all[a..b]));
            }
        }
    }
    let host = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(f(&host))
}
