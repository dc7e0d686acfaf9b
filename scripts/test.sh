#!/usr/bin/env bash
# The project's test command (README): the whole Rust suite in one release build, then the Python cross-checks
# in tools/ (open3d for the scorer, MeshLab for the fused PLY), whose environment scripts/setup-python.sh installs.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --all-targets
cargo build --release --bin msder
bash scripts/setup-python.sh
.venv/bin/python tools/check_scorer_open3d.py --quick --msder target/release/msder
# A fused cloud (from exact depth of a generated scene) must open in MeshLab and Open3D with normals and colours.
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
target/release/msder synth --out "$tmp/scene" --views 6 --size 320x256 --gt-spacing 4 --seed 5
mkdir -p "$tmp/run"
cp -r "$tmp/scene/gt_depth" "$tmp/run/depth"
printf '[fusion]\nconf_threshold = 0.0\n' > "$tmp/fusion.toml"
target/release/msder fuse "$tmp/scene" --depths "$tmp/run" --config "$tmp/fusion.toml"
.venv/bin/python tools/check_meshlab.py "$tmp/run/fused.ply" --min-points 10000
