// `!(x > 0.0)` is used on purpose throughout: it also rejects NaN, which `x <= 0.0` would let through.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops over small fixed axes (x, y, z) read better than iterator chains here.
#![allow(clippy::needless_range_loop, clippy::type_complexity)]
//! msder: calibrated photos to dense coloured point clouds with the MSDER-MVS network, and DTU /
//! Tanks-and-Temples style scoring. Each pipeline stage is a module usable on its own.

pub mod alloc;
pub mod bench;
pub mod camera;
pub mod colmap_dense;
pub mod config;
pub mod depthmap;
pub mod error;
pub mod fusion;
pub mod fuzzing;
pub mod io;
pub mod lock;
pub mod mvs;
pub mod nn;
pub mod noise;
pub mod pipeline;
pub mod profile;
pub mod sampling;
pub mod scene;
pub mod score;
pub mod select;
pub mod sfm;
pub mod slurm;
pub mod synth;

pub use error::{Error, Result};
