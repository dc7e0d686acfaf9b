#!/usr/bin/env python3
"""Renders a point cloud (PLY) as seen by one camera of a scene (MVSNet cam file): a z-buffered splat of the
points' colours, to look at a reconstruction without a GUI.

Usage: python tools/render_cloud.py CLOUD.ply SCENE VIEW OUT.png [--scale 0.5] [--splat 1] [--orbit AZ EL]

--orbit AZ EL renders from a viewpoint none of the cameras has: VIEW's intrinsics, looking at the cloud's median
point from the cameras' mean distance, at elevation EL degrees above the plane the camera centres lie in (a ring's
plane, a dome's base; 90 = from above, on the cameras' side) and azimuth AZ degrees from VIEW's direction.
"""
import argparse
import glob

import cv2
import numpy as np
import open3d as o3d


def camera_centres(scene):
    out = []
    for f in sorted(glob.glob(f"{scene}/cams/*_cam.txt")):
        t = open(f).read().split()
        e = np.array(t[1:17], dtype=np.float64).reshape(4, 4)
        out.append(-e[:3, :3].T @ e[:3, 3])
    return np.array(out)


def orbit_extrinsic(ply, scene, e_view, az, el):
    """World-to-camera 4x4 of a virtual camera (see the module doc)."""
    target = np.median(np.asarray(o3d.io.read_point_cloud(ply).points), axis=0)
    centres = camera_centres(scene)
    # The normal of the plane the centres lie in, on the cameras' side of the target (VIEW's image up).
    _, _, vt = np.linalg.svd(centres - centres.mean(axis=0))
    up = vt[2]
    # VIEW's image "up" in world coordinates: minus the second row of its rotation.
    if np.dot(up, -e_view[1, :3]) < 0:
        up = -up
    radius = np.linalg.norm(centres - target, axis=1).mean()
    c_view = -e_view[:3, :3].T @ e_view[:3, 3]
    fwd0 = c_view - target
    fwd0 -= np.dot(fwd0, up) * up
    fwd0 /= np.linalg.norm(fwd0)
    side0 = np.cross(up, fwd0)
    az, el = np.radians(az), np.radians(el)
    horiz = np.cos(az) * fwd0 + np.sin(az) * side0
    centre = target + radius * (np.cos(el) * horiz + np.sin(el) * up)
    z = target - centre
    z /= np.linalg.norm(z)
    # Image "down" (y) as near the world's -up as the view direction allows (from above: toward VIEW's side).
    down = -up - np.dot(-up, z) * z
    if np.linalg.norm(down) < 1e-6:
        down = -horiz
    down /= np.linalg.norm(down)
    x = np.cross(down, z)
    r = np.vstack([x, down, z])
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = -r @ centre
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("scene")
    ap.add_argument("view", type=int)
    ap.add_argument("out")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--splat", type=int, default=1)
    ap.add_argument("--orbit", type=float, nargs=2, metavar=("AZ", "EL"))
    a = ap.parse_args()
    t = open(f"{a.scene}/cams/{a.view:08}_cam.txt").read().split()
    e = np.array(t[1:17], dtype=np.float64).reshape(4, 4)
    k = np.array(t[18:27], dtype=np.float64).reshape(3, 3)
    if a.orbit:
        e = orbit_extrinsic(a.ply, a.scene, e, *a.orbit)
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
