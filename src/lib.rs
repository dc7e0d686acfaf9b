//! msder: calibrated photos to dense coloured point clouds with the MSDER-MVS network, and DTU /
//! Tanks-and-Temples style scoring. Each pipeline stage is a module usable on its own.

pub mod bench;
pub mod camera;
pub mod config;
pub mod error;
pub mod fusion;
pub mod io;
pub mod mvs;
pub mod nn;
pub mod pipeline;
pub mod scene;
pub mod score;
pub mod select;
pub mod synth;

pub use error::{Error, Result};
