//! `msder synth`: Generate a synthetic scene with exact ground truth (MVSNet layout + gt_depth, masks, gt_points.ply).

use super::common::{parse_sensor_noise, parse_size};
use msder::synth::{write_scene, Preset, SynthOptions};
use msder::Result;
use std::path::PathBuf;

// The arguments of `msder synth`; its help text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Preset::Dtu)]
    pub preset: Preset,
    /// Number of views (the stereo preset always renders 2).
    #[arg(long, default_value_t = 10)]
    pub views: usize,
    /// Image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x512", value_parser = parse_size)]
    pub size: (u32, u32),
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Spacing of the ground-truth surface samples in gt_points.ply (scene units, mm).
    #[arg(long, default_value_t = 1.0)]
    pub gt_spacing: f64,
    /// Texture surfaces with crops of the photographs in this folder (repeatable).
    #[arg(long = "texture-dir")]
    pub texture_dirs: Vec<PathBuf>,
    /// Share of the surfaces (all but one weakly textured object) that take a photo texture.
    #[arg(long, default_value_t = 0.5)]
    pub photo_share: f64,
    /// Gaussian sensor noise in every image, standard deviation in grey levels; 0 = the preset's own (the
    /// dark ring's 1, none otherwise).
    #[arg(long, default_value_t = 0.0, value_parser = parse_sensor_noise)]
    pub sensor_noise: f64,
}

pub fn run(args: SynthArgs) -> Result<()> {
    let SynthArgs {
        out,
        preset,
        views,
        size,
        seed,
        gt_spacing,
        texture_dirs,
        photo_share,
        sensor_noise,
    } = args;
    let photos = msder::synth::PhotoBank::load_dirs(&texture_dirs)?;
    let options = SynthOptions {
        photos,
        photo_share,
        preset,
        views,
        width: size.0,
        height: size.1,
        seed,
        gt_spacing,
        lighting_jitter: 1.0,
        exposure: 1.0,
        sensor_noise,
    };
    let s = write_scene(&options, &out)?;
    println!(
        "wrote {} views and {} ground-truth points (spacing {}) to {} in {:.1} s",
        s.views,
        s.gt_points,
        s.gt_spacing,
        out.display(),
        s.seconds
    );
    Ok(())
}
