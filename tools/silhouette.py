#!/usr/bin/env python3
"""Silhouette agreement of a fused cloud with a scene's object masks: the share of points that project into the
mask (255), over every view the point projects into, and the mask recall: the share of the masks' pixels that
some point projects into, on a grid of 4x4-pixel cells (so that recall does not depend on the cloud's density
below one point per cell).

Usage: python tools/silhouette.py CLOUD.ply SCENE   (SCENE has cams/%08d_cam.txt and masks/%08d.png)
"""
import glob
import os
import sys

import cv2
import numpy as np
import open3d as o3d


def main():
    ply, scene = sys.argv[1], sys.argv[2]
    p = np.asarray(o3d.io.read_point_cloud(ply).points)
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
        hit_total += int((m[vv[inb], u[inb]] > 127).sum())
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


if __name__ == "__main__":
    main()
