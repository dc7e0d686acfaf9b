#!/usr/bin/env bash
# Sets up .venv with the Python packages the cross-checks in tools/ need (open3d, pymeshlab, numpy, scipy) and the
# Debian libraries those wheels load. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
need_apt=()
for lib in libusb-1.0.so.0 libgomp.so.1 libGL.so.1 libEGL.so.1; do
  if ! ldconfig -p | grep -q "$lib"; then need_apt+=("$lib"); fi
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "setup-python: installing Debian libraries for ${need_apt[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libgomp1 libgl1 libegl1 libglib2.0-0 >/dev/null) \
      || echo "setup-python: apt-get failed; the Python checks may not load" >&2
  fi
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
stamp=.venv/.requirements-installed
if [ ! -f "$stamp" ] || ! cmp -s tools/requirements.txt "$stamp"; then
  .venv/bin/pip install -q --disable-pip-version-check -r tools/requirements.txt
  cp tools/requirements.txt "$stamp"
fi
