#!/usr/bin/env python3
"""Renders a point cloud (PLY) as seen by one camera of a scene (MVSNet cam file): a z-buffered splat of the
points' colours, to look at a reconstruction without a GUI.

Usage: python tools/render_cloud.py CLOUD.ply SCENE VIEW OUT.png [--scale 0.5] [--splat 1]
"""
import argparse

import cv2
import numpy as np
import open3d as o3d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("scene")
    ap.add_argument("view", type=int)
    ap.add_argument("out")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--splat", type=int, default=1)
    a = ap.parse_args()
    t = open(f"{a.scene}/cams/{a.view:08}_cam.txt").read().split()
    e = np.array(t[1:17], dtype=np.float64).reshape(4, 4)
    k = np.array(t[18:27], dtype=np.float64).reshape(3, 3)
    img0 = cv2.imread([f"{a.scene}/images/{a.view:08}.{x}" for x in ("png", "jpg")][0])
    if img0 is None:
        img0 = cv2.imread(f"{a.scene}/images/{a.view:08}.jpg")
    h, w = img0.shape[:2]
    w2, h2 = int(w * a.scale), int(h * a.scale)
    k = k.copy()
    k[:2] *= a.scale
    pcd = o3d.io.read_point_cloud(a.ply)
    p = np.asarray(pcd.points)
    c = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else np.full((len(p), 3), 200, np.uint8)
    cam = (e[:3, :3] @ p.T + e[:3, 3:4]).T
    front = cam[:, 2] > 0
    cam, c = cam[front], c[front]
    uv = (k @ cam.T).T
    u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
    img = np.full((h2, w2, 3), 255, np.uint8)
    zbuf = np.full((h2, w2), np.inf)
    order = np.argsort(-cam[:, 2])
    for dy in range(-a.splat + 1, a.splat):
        for dx in range(-a.splat + 1, a.splat):
            uu, vv = u[order] + dx, v[order] + dy
            ok = (uu >= 0) & (vv >= 0) & (uu < w2) & (vv < h2)
            img[vv[ok], uu[ok]] = c[order][ok][:, ::-1]
            zbuf[vv[ok], uu[ok]] = cam[order][ok, 2]
    side = cv2.resize(img0, (w2, h2))
    cv2.imwrite(a.out, np.hstack([side, img]))
    print(f"{a.out}: {int(np.isfinite(zbuf).sum())} pixels covered by {len(p)} points")


if __name__ == "__main__":
    main()
