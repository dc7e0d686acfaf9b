//! File formats: PFM depth maps, COLMAP's dense arrays, PLY point clouds, PNG previews.

pub mod colmap_array;
pub mod pfm;
pub mod ply;
pub mod preview;

pub use colmap_array::{read_colmap_array, write_colmap_array};
pub use pfm::{read_pfm, write_pfm, FloatImage};
pub use ply::{
    merge_ply_parts, read_ply, write_ply, write_ply_parts, PlyLayout, PlyStream, PointCloud,
};

use crate::error::{write_atomic, Error, Result};
use std::path::Path;

/// Saves an image as PNG atomically.
pub fn save_png(path: &Path, img: &image::DynamicImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::Other(format!("{}: cannot encode PNG: {e}", path.display())))?;
    write_atomic(path, |w| std::io::Write::write_all(w, &bytes))
}

/// Writes a value as pretty JSON atomically.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::Other(format!("{}: {e}", path.display())))?;
    write_atomic(path, |w| std::io::Write::write_all(w, text.as_bytes()))
}
