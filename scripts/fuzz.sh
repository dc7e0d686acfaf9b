#!/usr/bin/env bash
# Coverage-guided fuzzing of every reader of user files with AFL++ (cargo-afl: it works on the stable toolchain,
# where cargo-fuzz / libFuzzer needs nightly).
#   bash scripts/fuzz.sh seeds            # (re)makes the seed corpora in fuzz/corpus/ from generated files
#   bash scripts/fuzz.sh [TARGET] [SECONDS]   # fuzzes one target (default: every one in turn, 600 s each)
# Findings land in fuzz/out/TARGET/default/{crashes,hangs}; each becomes a fix and a file in fuzz/regressions/TARGET/,
# which tests/fuzz_corpora.rs replays with the corpora as ordinary tests.
set -euo pipefail
cd "$(dirname "$0")/.."
targets=(cam pair colmap_cameras_txt colmap_images_txt colmap_points_txt colmap_cameras_bin colmap_images_bin
    colmap_points_bin colmap_array pfm ply mat tnt_crop tnt_trans pipeline_toml safetensors image)

seeds() {
    cargo build --release --bin msder
    local m=target/release/msder tmp
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' RETURN
    "$m" synth --out "$tmp/s" --views 3 --size 48x32 --gt-spacing 40 --seed 1 >/dev/null
    "$m" select-views "$tmp/s" -o "$tmp/pair.txt" >/dev/null
    mkdir -p "$tmp/run"
    cp -r "$tmp/s/gt_depth" "$tmp/run/depth"
    printf '[fusion]\nconf_threshold = 0.0\nmin_views = 1\n' > "$tmp/f.toml"
    "$m" fuse "$tmp/s" --depths "$tmp/run" --config "$tmp/f.toml" -o "$tmp/fused.ply" >/dev/null
    "$m" colmap-export "$tmp/s" --depths "$tmp/run" -o "$tmp/ws" --config "$tmp/f.toml" >/dev/null
    rm -rf fuzz/corpus
    for t in "${targets[@]}"; do mkdir -p "fuzz/corpus/$t"; done
    cp "$tmp/s/cams/00000000_cam.txt" fuzz/corpus/cam/
    printf 'extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n500 0 320\n0 500 240\n0 0 1\n\n425 800\n' > fuzz/corpus/cam/min_max.txt
    cp "$tmp/pair.txt" fuzz/corpus/pair/
    cp "$tmp/ws/sparse/cameras.bin" fuzz/corpus/colmap_cameras_bin/
    cp "$tmp/ws/sparse/images.bin" fuzz/corpus/colmap_images_bin/
    cp "$tmp/ws/sparse/points3D.bin" fuzz/corpus/colmap_points_bin/
    if command -v colmap >/dev/null; then
        colmap model_converter --input_path "$tmp/ws/sparse" --output_path "$tmp/ws/sparse" --output_type TXT >/dev/null
        cp "$tmp/ws/sparse/cameras.txt" fuzz/corpus/colmap_cameras_txt/
        cp "$tmp/ws/sparse/images.txt" fuzz/corpus/colmap_images_txt/
        head -n 20 "$tmp/ws/sparse/points3D.txt" > fuzz/corpus/colmap_points_txt/points3D.txt
    fi
    cp "$tmp/ws/stereo/depth_maps/00000000.png.geometric.bin" fuzz/corpus/colmap_array/depth.bin
    cp "$tmp/ws/stereo/normal_maps/00000000.png.geometric.bin" fuzz/corpus/colmap_array/normals.bin
    cp "$tmp/s/gt_depth/00000000.pfm" fuzz/corpus/pfm/
    cp "$tmp/s/gt_points.ply" fuzz/corpus/ply/binary_normals_colours.ply
    printf 'ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n' > fuzz/corpus/ply/ascii_face.ply
    if [ -x .venv/bin/python ]; then
        .venv/bin/python - <<'PY'
import numpy as np, scipy.io
scipy.io.savemat('fuzz/corpus/mat/obsmask.mat', {'ObsMask': np.ones((3, 2, 2), dtype=np.uint8), 'BB': np.array([[0., 0, 0], [3, 2, 2]]), 'Res': np.array([[1.0]])}, do_compression=False)
scipy.io.savemat('fuzz/corpus/mat/plane_compressed.mat', {'P': np.array([[0.], [0], [1], [-1]])}, do_compression=True)
PY
    fi
    printf '{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z", "axis_min": -1.0, "axis_max": 1.0, "bounding_polygon": [[0, 0, 0], [1, 0, 0], [1, 1, 0]]}\n' > fuzz/corpus/tnt_crop/crop.json
    printf '1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n' > fuzz/corpus/tnt_trans/trans.txt
    cp pipeline.toml fuzz/corpus/pipeline_toml/
    cp models/msder-synth.safetensors fuzz/corpus/safetensors/
    cp "$tmp/s/images/00000000.png" fuzz/corpus/image/
    .venv/bin/python -c "
from PIL import Image; Image.open('fuzz/corpus/image/00000000.png').convert('RGB').save('fuzz/corpus/image/small.jpg', quality=60)" 2>/dev/null || true
    du -sh fuzz/corpus
}

fuzz_one() {
    local t=$1 secs=$2
    mkdir -p "fuzz/out/$t"
    (cd fuzz && cargo afl build --release 2>&1 | tail -1)
    # -m: a memory limit in MB (an allocation blow-up is a crash); -t: a hang is an input that runs over 2 s.
    MSDER_FUZZ_TARGET="$t" AFL_AUTORESUME=1 AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 \
        cargo afl fuzz -i "fuzz/corpus/$t" -o "fuzz/out/$t" -m 2048 -t 2000 -V "$secs" \
        fuzz/target/release/msder-fuzz > "fuzz/out/$t.log" 2>&1 || true
    local stats="fuzz/out/$t/default/fuzzer_stats"
    if [ -f "$stats" ]; then
        awk -v t="$t" '/^(execs_done|run_time|saved_crashes|saved_hangs|corpus_count|execs_per_sec) /{a[$1]=$3}
            END {printf "%-20s %8s s %10s execs %8s/s corpus %5s crashes %s hangs %s\n", t, a["run_time"], a["execs_done"], a["execs_per_sec"], a["corpus_count"], a["saved_crashes"], a["saved_hangs"]}' "$stats"
    else
        echo "$t: no fuzzer_stats (see fuzz/out/$t.log)"
        tail -5 "fuzz/out/$t.log"
    fi
}

case "${1:-all}" in
    seeds) seeds ;;
    all) for t in "${targets[@]}"; do fuzz_one "$t" "${2:-600}"; done ;;
    *) fuzz_one "$1" "${2:-600}" ;;
esac
