//! The command line: one file per subcommand (its clap arguments and its body); this file only dispatches.

use clap::{Parser, Subcommand};
use msder::Result;

mod bench;
mod calibrate;
mod colmap_export;
mod common;
mod demo;
mod eval_depth;
mod fuse;
mod infer;
mod reconstruct;
mod score;
mod select_views;
mod synth;
mod train;

#[derive(Parser)]
#[command(
    name = "msder",
    version,
    about = "Calibrated photos to dense coloured point clouds (MSDER-MVS), and DTU / Tanks-and-Temples scoring"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole pipeline on a scene folder: select views, infer depth, fuse (resumable).
    Reconstruct(reconstruct::ReconstructArgs),
    /// Choose source views per reference view and write pair.txt.
    SelectViews(select_views::SelectViewsArgs),
    /// Infer depth and confidence maps with the MSDER network.
    Infer(infer::InferArgs),
    /// Filter depth maps by photometric and geometric consistency and fuse them into a PLY.
    Fuse(fuse::FuseArgs),
    /// Write a run's depth maps as a COLMAP dense workspace (images/, sparse/, stereo/ with .bin maps and configs).
    ColmapExport(colmap_export::ColmapExportArgs),
    /// Score a point cloud DTU-style or Tanks-and-Temples-style.
    Score {
        #[command(subcommand)]
        kind: score::ScoreKind,
    },
    /// Train the MSDER network.
    Train(train::TrainArgs),
    /// Measure a model's depth quality: real stereo pairs with dense GT (Middlebury layout) and generated held-out scenes.
    EvalDepth(eval_depth::EvalDepthArgs),
    /// Fit fusion's calibrated confidence ([fusion.calibration]) on generated scenes with exact ground truth and print the reliability curves.
    Calibrate(calibrate::CalibrateArgs),
    /// Benchmarks measured in one process (medians of several runs, peak RSS).
    Bench {
        #[command(subcommand)]
        what: bench::BenchKind,
    },
    /// Generate a synthetic scene with exact ground truth (MVSNet layout + gt_depth, masks, gt_points.ply).
    Synth(synth::SynthArgs),
    /// Generate a scene, reconstruct it with the shipped model and score it against its ground truth.
    Demo(demo::DemoArgs),
}

pub fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Reconstruct(args) => reconstruct::run(args),
        Command::SelectViews(args) => select_views::run(args),
        Command::Infer(args) => infer::run(args),
        Command::Fuse(args) => fuse::run(args),
        Command::ColmapExport(args) => colmap_export::run(args),
        Command::Score { kind } => score::run(kind),
        Command::Train(args) => train::run(args),
        Command::EvalDepth(args) => eval_depth::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Bench { what } => bench::run(what),
        Command::Synth(args) => synth::run(args),
        Command::Demo(args) => demo::run(args),
    }
}
