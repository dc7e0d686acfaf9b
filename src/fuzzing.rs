//! The fuzz targets: every reader of user files, fed arbitrary bytes. `fuzz/` drives them with AFL++ (cargo-afl,
//! which works on the stable toolchain; see scripts/fuzz.sh), and `tests/fuzz_corpora.rs` replays the corpora
//! and every input that once found a bug as ordinary tests. A reader may refuse its input with an error; it must
//! never panic, hang or allocate what the input merely claims.

use std::path::PathBuf;

/// Each target: its name and the file extension its reader expects.
pub const TARGETS: &[(&str, &str)] = &[
    ("cam", "txt"),
    ("pair", "txt"),
    ("colmap_cameras_txt", "txt"),
    ("colmap_images_txt", "txt"),
    ("colmap_points_txt", "txt"),
    ("colmap_cameras_bin", "bin"),
    ("colmap_images_bin", "bin"),
    ("colmap_points_bin", "bin"),
    ("colmap_array", "bin"),
    ("pfm", "pfm"),
    ("ply", "ply"),
    ("mat", "mat"),
    ("tnt_crop", "json"),
    ("tnt_trans", "txt"),
    ("pipeline_toml", "toml"),
    ("safetensors", "safetensors"),
    ("image", "img"),
];

thread_local! {
    /// One scratch file per thread and extension: the readers take paths, as users give them.
    static SCRATCH: std::cell::RefCell<Option<PathBuf>> = const { std::cell::RefCell::new(None) };
}

fn scratch(ext: &str, data: &[u8]) -> PathBuf {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        let dir = s.get_or_insert_with(|| {
            let base = if std::path::Path::new("/dev/shm").is_dir() {
                PathBuf::from("/dev/shm")
            } else {
                std::env::temp_dir()
            };
            let d = base.join(format!(
                "msder-fuzz-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            let _ = std::fs::create_dir_all(&d);
            d
        });
        let path = dir.join(format!("input.{ext}"));
        std::fs::write(&path, data).expect("scratch file");
        path
    })
}

/// Runs target `name` on `data`: whether its reader accepted the input (refusing it is fine too), None for an unknown
/// target.
pub fn run_target(name: &str, data: &[u8]) -> Option<bool> {
    use crate::scene::{colmap, mvsnet};
    let &(_, ext) = TARGETS.iter().find(|t| t.0 == name)?;
    let p = scratch(ext, data);
    let p = p.as_path();
    match name {
        "cam" => Some(mvsnet::read_cam(p).is_ok()),
        "pair" => Some(mvsnet::read_pairs(p, None).is_ok()),
        "colmap_cameras_txt" => Some(colmap::read_cameras_txt(p).is_ok()),
        "colmap_images_txt" => Some(colmap::read_images_txt(p).is_ok()),
        "colmap_points_txt" => Some(colmap::read_points_txt(p).is_ok()),
        "colmap_cameras_bin" => Some(colmap::read_cameras_bin(p).is_ok()),
        "colmap_images_bin" => Some(colmap::read_images_bin(p).is_ok()),
        "colmap_points_bin" => Some(colmap::read_points_bin(p).is_ok()),
        "colmap_array" => Some(crate::io::colmap_array::decode_colmap_array(data).is_ok()),
        "pfm" => Some(crate::io::read_pfm(p).is_ok()),
        "ply" => Some(crate::io::read_ply(p).is_ok()),
        // An ObsMask file or a Plane file: either reading is an acceptance.
        "mat" => Some(
            crate::score::mat::read_obs_mask(p).is_ok() | crate::score::mat::read_plane(p).is_ok(),
        ),
        "tnt_crop" => Some(crate::score::tnt::CropVolume::load(p).is_ok()),
        "tnt_trans" => Some(crate::score::tnt::read_matrix(p).is_ok()),
        "pipeline_toml" => {
            Some(crate::config::PipelineConfig::parse(&String::from_utf8_lossy(data), p).is_ok())
        }
        "safetensors" => Some(crate::mvs::Weights::from_bytes(data, p).is_ok()),
        "image" => Some(crate::scene::load_rgb(p).is_ok()),
        _ => None,
    }
}
