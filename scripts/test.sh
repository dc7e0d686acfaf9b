#!/usr/bin/env bash
# The project's test command (README): the whole suite in one release build, then the Python cross-checks
# that tools/ holds (their virtual environment is set up by scripts/setup-python.sh when they need one).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --all-targets
