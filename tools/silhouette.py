#!/usr/bin/env python3
"""Silhouette agreement of a fused cloud with a scene's object masks: the share of points that project into the
mask (255), over every view the point projects into, and the mask recall: the share of the masks' pixels that
some point projects into, on a grid of 4x4-pixel cells (so that recall does not depend on the cloud's density
below one point per cell).

With --plane TOL it also splits the points by where they are: on the object (inside the masks in at least half
of the views they project into), within TOL scene units of the dominant plane among the other points (on DTU the
table the object stands on, which the masks leave out although it is a real surface: RANSAC, seeded), or neither
(off every surface the scene has).

Usage: python tools/silhouette.py CLOUD.ply SCENE [--plane TOL]   (SCENE has cams/%08d_cam.txt and masks/%08d.png)
"""
import argparse
import glob
import os

import cv2
import numpy as np
import open3d as o3d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("scene")
    ap.add_argument("--plane", type=float, default=0.0, help="split the points off the object by this plane distance")
    a = ap.parse_args()
    ply, scene = a.ply, a.scene
    p = np.asarray(o3d.io.read_point_cloud(ply).points)
    # Per point: the views it projects into, and those where it falls inside the mask.
    seen = np.zeros(len(p), dtype=np.int32)
    in_mask = np.zeros(len(p), dtype=np.int32)
    inside_total = hit_total = 0
    mask_cells = covered_cells = 0
    cell = 4
    for cam in sorted(glob.glob(os.path.join(scene, "cams", "*_cam.txt"))):
        v = os.path.basename(cam)[:8]
        mask_path = os.path.join(scene, "masks", f"{v}.png")
        if not os.path.exists(mask_path):
            continue
        t = open(cam).read().split()
        e = np.array(t[1:17], dtype=np.float64).reshape(4, 4)
        k = np.array(t[18:27], dtype=np.float64).reshape(3, 3)
        m = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE)
        h, w = m.shape
        c = (e[:3, :3] @ p.T + e[:3, 3:4]).T
        uv = (k @ c.T).T
        ok = c[:, 2] > 0
        u = np.round(uv[ok, 0] / uv[ok, 2]).astype(int)
        vv = np.round(uv[ok, 1] / uv[ok, 2]).astype(int)
        inb = (u >= 0) & (vv >= 0) & (u < w) & (vv < h)
        inside_total += int(inb.sum())
        hits = m[vv[inb], u[inb]] > 127
        hit_total += int(hits.sum())
        if a.plane > 0:
            idx = np.flatnonzero(ok)[inb]
            seen[idx] += 1
            in_mask[idx] += hits
        # A cell is on the object when most of its pixels are.
        hc, wc = h // cell, w // cell
        cells = m[: hc * cell, : wc * cell].reshape(hc, cell, wc, cell).mean(axis=(1, 3)) > 127
        hit = np.zeros((hc, wc), bool)
        cu, cv = u[inb] // cell, vv[inb] // cell
        ok = (cu < wc) & (cv < hc)
        hit[cv[ok], cu[ok]] = True
        mask_cells += int(cells.sum())
        covered_cells += int((cells & hit).sum())
    share = hit_total / max(inside_total, 1)
    recall = covered_cells / max(mask_cells, 1)
    print(
        f"{len(p)} points; {hit_total} of {inside_total} projections fall inside the object masks: {100 * share:.1f}%; "
        f"mask recall {100 * recall:.1f}% ({covered_cells} of {mask_cells} {cell}x{cell} cells)"
    )
    if a.plane > 0:
        split_by_plane(p, in_mask * 2 >= np.maximum(seen, 1), a.plane)


def split_by_plane(p, on_object, tol):
    """Prints how many of the points off the object lie within tol of the dominant plane among them."""
    off = ~on_object
    n = len(p)
    if off.sum() < 3:
        print(f"{n} points; {int(off.sum())} off the object: no plane to fit")
        return
    o3d.utility.random.seed(0)
    rest = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[off]))
    (pa, pb, pc, pd), _ = rest.segment_plane(distance_threshold=tol, ransac_n=3, num_iterations=2000)
    normal = np.array([pa, pb, pc])
    on_plane = off & (np.abs(p @ normal + pd) / np.linalg.norm(normal) < tol)
    neither = off & ~on_plane

    def pct(k):
        return f"{int(k.sum())} ({100 * k.sum() / max(n, 1):.1f}%)"

    print(f"{n} points: on the object {pct(on_object)}, within {tol} of the plane {pct(on_plane)}, neither {pct(neither)}")


if __name__ == "__main__":
    main()
