#!/usr/bin/env bash
# Installs COLMAP (Debian's package, 3.8 on bookworm; CPU only) when `colmap` is missing: msder uses it for plain
# photos (its SfM) and the tests use it to check our COLMAP workspaces. Needs root (or sudo) and the Debian mirror.
set -euo pipefail
if command -v colmap >/dev/null 2>&1; then
    exit 0
fi
as_root=()
if [ "$(id -u)" != 0 ]; then
    as_root=(sudo)
fi
export DEBIAN_FRONTEND=noninteractive
"${as_root[@]}" apt-get update -qq
"${as_root[@]}" apt-get install -y -qq --no-install-recommends colmap >/dev/null
colmap help | head -1
