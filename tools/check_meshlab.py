#!/usr/bin/env python3
"""Loads a PLY written by msder with MeshLab (pymeshlab) and open3d and confirms vertex count, normals and colours.

Usage: python tools/check_meshlab.py FILE.ply [--min-points N]
Prints what each library sees and ends with 'N passed, M failed'; exit status 1 if any check failed.
"""
import argparse
import sys

import numpy as np
import open3d as o3d
import pymeshlab


def header_vertex_count(path):
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("ascii", "replace").strip()
            if line.startswith("element vertex"):
                return int(line.split()[2])
            if line == "end_header":
                break
    raise SystemExit(f"{path}: no vertex element in the header")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("--min-points", type=int, default=1)
    a = ap.parse_args()
    results = []

    def check(name, ok, detail):
        results.append(ok)
        print(f"{'PASS' if ok else 'FAIL'} {name}: {detail}")

    n = header_vertex_count(a.ply)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(a.ply)
    m = ms.current_mesh()
    check("meshlab vertex count", m.vertex_number() == n and n >= a.min_points, f"{m.vertex_number()} (header {n})")
    normals = m.vertex_normal_matrix()
    lengths = np.linalg.norm(normals, axis=1) if len(normals) else np.array([1.0])
    check("meshlab normals", normals.shape == (n, 3) and np.allclose(lengths, 1.0, atol=1e-3), f"shape {normals.shape}, |n| {lengths.min():.4f}..{lengths.max():.4f}")
    colors = m.vertex_color_matrix()
    varied = len(colors) > 0 and float(colors[:, :3].std()) > 0.01
    check("meshlab colours", colors.shape[0] == n and varied, f"shape {colors.shape}, std {float(colors[:, :3].std()) if len(colors) else 0:.3f}")
    pcd = o3d.io.read_point_cloud(a.ply)
    check("open3d", len(pcd.points) == n and pcd.has_normals() and pcd.has_colors(), f"{len(pcd.points)} points, normals {pcd.has_normals()}, colours {pcd.has_colors()}")
    passed = sum(results)
    print(f"{passed} passed, {len(results) - passed} failed")
    sys.exit(0 if passed == len(results) else 1)


if __name__ == "__main__":
    main()
