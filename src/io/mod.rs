//! File formats: PFM depth maps, PLY point clouds, PNG previews.

pub mod pfm;
pub mod ply;
pub mod preview;

pub use pfm::{read_pfm, write_pfm, FloatImage};
pub use ply::{read_ply, write_ply, PointCloud};
