#!/usr/bin/env python3
"""The share of a fused cloud's points that are dark (max(R, G, B) below a level, 40 by default): on scenes shot
against a black backdrop (templeSparseRing, dinoSparseRing) those are the backdrop, not the object.

Usage: python tools/dark_share.py CLOUD.ply [--below 40]
"""
import argparse

import numpy as np
import open3d as o3d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("--below", type=int, default=40)
    a = ap.parse_args()
    c = np.asarray(o3d.io.read_point_cloud(a.ply).colors) * 255.0
    dark = int((np.round(c).max(axis=1) < a.below).sum()) if len(c) else 0
    n = len(c)
    print(f"{n} points; {dark} dark (max(R,G,B) < {a.below}): {100 * dark / max(n, 1):.2f}%; {n - dark} object points")


if __name__ == "__main__":
    main()
