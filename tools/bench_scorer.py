#!/usr/bin/env python3
"""Benchmarks `msder score` against the open3d-based scoring in one run, at 1e6 points.

The cloud pair is check_scorer_open3d.py's (a sphere on a plane, the prediction a noisy subset with outliers and a
hole). Both sides start from the PLY files: msder reads them itself; the Python side's time includes
o3d.io.read_point_cloud. DTU: the full protocol without masks (0.2 mm greedy radius downsample, both distances);
T&T: voxel downsample at tau/2 and both distances, without crop. Each is run --runs times; medians are printed.

Usage: python tools/bench_scorer.py [--msder target/release/msder] [--n 1000000] [--runs 3]
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import open3d as o3d

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from check_scorer_open3d import dtu_reference, make_pair, tnt_open3d, write_cloud  # noqa: E402


def timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--msder", default="target/release/msder")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="msder-scorebench-")
    gt, pred = make_pair(a.n, seed=a.n)
    gp, pp = os.path.join(tmp, "gt.ply"), os.path.join(tmp, "pred.ply")
    write_cloud(gp, gt), write_cloud(pp, pred)
    print(f"{len(pred)} predicted and {len(gt)} GT points")

    def read_both():
        p = np.asarray(o3d.io.read_point_cloud(pp).points)
        g = np.asarray(o3d.io.read_point_cloud(gp).points)
        return p, g

    def msder(*args):
        out = os.path.join(tmp, "out")
        subprocess.run([a.msder, "score", *args, "-o", out], check=True, stdout=subprocess.DEVNULL)

    rows = []
    for name, ours, theirs in [
        ("dtu", lambda: msder("dtu", "--pred", pp, "--gt", gp, "--downsample", "0.2"),
         lambda: dtu_reference(*read_both(), downsample=0.2, seed=1)),
        ("tnt", lambda: msder("tnt", "--pred", pp, "--gt", gp, "--tau", "1.0"),
         lambda: tnt_open3d(*read_both(), 1.0, True)),
    ]:
        # Alternating (after one untimed call of each), so that the machine's slow and fast phases fall on both.
        ours(), theirs()
        times = [(timed(ours), timed(theirs)) for _ in range(a.runs)]
        t_ours = statistics.median(t for t, _ in times)
        t_theirs = statistics.median(t for _, t in times)
        rows.append((name, t_ours, t_theirs))
        print(f"{name}: msder {t_ours:.2f} s, open3d {t_theirs:.2f} s, speed-up {t_theirs / t_ours:.1f}x (medians of {a.runs})")


if __name__ == "__main__":
    sys.exit(main())
