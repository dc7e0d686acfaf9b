#!/usr/bin/env python3
"""Benchmarks `msder fuse` against a straightforward NumPy/OpenCV implementation of the reference procedure (the
shape of the CasMVSNet / PatchmatchNet evaluation scripts), on the same depth maps, in one run, and compares the
kept-pixel masks.

By default: a generated 49-view 1600x1200 DTU-like scene, its exact depth with 0.1% Gaussian noise and 5% outliers,
confidence 1. Usage: python tools/bench_fusion.py [--views 49] [--size 1600x1200] [--msder target/release/msder]
Prints wall times, peak RSS, the speed-up and the mask agreement. The reference runs twice: for the masks alone, and
with the eval scripts' output stage (world points with the reference image's colours, written as a binary PLY), which
is the job `msder fuse` does (msder also estimates normals and averages colours over the consistent views).
"""
import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np


def read_pfm(path):
    with open(path, "rb") as f:
        header = f.readline().decode().rstrip()
        w, h = map(int, re.match(r"^(\d+)\s(\d+)\s$", f.readline().decode()).groups())
        scale = float(f.readline().rstrip())
        data = np.fromfile(f, "<f" if scale < 0 else ">f").reshape((h, w, 3) if header == "PF" else (h, w))
    return np.flipud(data).copy()


def write_pfm(path, data):
    data = np.flipud(data.astype(np.float32))
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1.000000\n" % (data.shape[1], data.shape[0]))
        data.astype("<f").tofile(f)


def read_cam(path):
    t = open(path).read().split()
    e = np.array(t[1:17], dtype=np.float64).reshape(4, 4)
    k = np.array(t[18:27], dtype=np.float64).reshape(3, 3)
    return k, e


def read_pairs(path):
    t = open(path).read().split()
    n, i, pairs = int(t[0]), 1, {}
    for _ in range(n):
        r, m = int(t[i]), int(t[i + 1])
        pairs[r] = [int(t[i + 2 + 2 * j]) for j in range(m)]
        i += 2 + 2 * m
    return pairs


# The reference procedure, as the MVSNet-family evaluation scripts write it.
def reproject_with_depth(depth_ref, k_ref, e_ref, depth_src, k_src, e_src):
    h, w = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(0, w), np.arange(0, h))
    x_ref, y_ref = x_ref.reshape([-1]), y_ref.reshape([-1])
    xyz_ref = np.matmul(np.linalg.inv(k_ref), np.vstack((x_ref, y_ref, np.ones_like(x_ref))) * depth_ref.reshape([-1]))
    xyz_src = np.matmul(np.matmul(e_src, np.linalg.inv(e_ref)), np.vstack((xyz_ref, np.ones_like(x_ref))))[:3]
    k_xyz_src = np.matmul(k_src, xyz_src)
    xy_src = k_xyz_src[:2] / k_xyz_src[2:3]
    x_src = xy_src[0].reshape([h, w]).astype(np.float32)
    y_src = xy_src[1].reshape([h, w]).astype(np.float32)
    sampled = cv2.remap(depth_src, x_src, y_src, interpolation=cv2.INTER_LINEAR)
    xyz_src = np.matmul(np.linalg.inv(k_src), np.vstack((xy_src, np.ones_like(x_ref))) * sampled.reshape([-1]))
    xyz_re = np.matmul(np.matmul(e_ref, np.linalg.inv(e_src)), np.vstack((xyz_src, np.ones_like(x_ref))))[:3]
    depth_re = xyz_re[2].reshape([h, w]).astype(np.float32)
    k_xyz_re = np.matmul(k_ref, xyz_re)
    xy_re = k_xyz_re[:2] / k_xyz_re[2:3]
    return depth_re, xy_re[0].reshape([h, w]).astype(np.float32), xy_re[1].reshape([h, w]).astype(np.float32)


def check_geometric_consistency(depth_ref, k_ref, e_ref, depth_src, k_src, e_src):
    h, w = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(0, w), np.arange(0, h))
    depth_re, x_re, y_re = reproject_with_depth(depth_ref, k_ref, e_ref, depth_src, k_src, e_src)
    dist = np.sqrt((x_re - x_ref) ** 2 + (y_re - y_ref) ** 2)
    rel = np.abs(depth_re - depth_ref) / depth_ref
    mask = np.logical_and(dist < 1, rel < 0.01)
    depth_re[~mask] = 0
    return mask, depth_re


def write_ply_xyz_rgb(path, xyz, rgb):
    """Binary little-endian PLY with float x y z and uchar red green blue, as the eval scripts' plyfile output
    (written with one numpy structured array: faster than plyfile, so the reference is not slowed by it)."""
    vertex = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    with open(path, "wb") as f:
        f.write(b"ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
                b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n" % len(xyz))
        vertex.tofile(f)


def reference_fusion(scene, run, views, pairs, num_src=10, min_views=3, conf_thr=0.5, out_ply=None):
    """Masks and point count; with `out_ply`, also the fused points in world coordinates with the reference image's
    colours, written as a PLY (the eval scripts' output stage)."""
    masks, points, xyz_all, rgb_all = {}, 0, [], []
    cams = {v: read_cam(os.path.join(scene, "cams", f"{v:08}_cam.txt")) for v in range(views)}
    for r in range(views):
        k_ref, e_ref = cams[r]
        depth_ref = read_pfm(os.path.join(run, "depth", f"{r:08}.pfm"))
        conf = read_pfm(os.path.join(run, "confidence", f"{r:08}.pfm"))
        photo = conf > conf_thr
        all_src, geo_sum = [], 0
        for s in pairs[r][:num_src]:
            k_s, e_s = cams[s]
            m, d = check_geometric_consistency(depth_ref, k_ref, e_ref, read_pfm(os.path.join(run, "depth", f"{s:08}.pfm")), k_s, e_s)
            geo_sum = geo_sum + m.astype(np.int32)
            all_src.append(d)
        fused = (sum(all_src) + depth_ref) / (geo_sum + 1)
        geo = geo_sum >= min_views
        final = np.logical_and(photo, geo) & (depth_ref > 0)
        masks[r] = final
        points += int(final.sum())
        if out_ply is None:
            _ = fused[final]
            continue
        img = cv2.imread(os.path.join(scene, "images", f"{r:08}.png"))[:, :, ::-1]
        h, w = depth_ref.shape
        x, y = np.meshgrid(np.arange(0, w), np.arange(0, h))
        x, y, d = x[final], y[final], fused[final]
        xyz_ref = np.matmul(np.linalg.inv(k_ref), np.vstack((x, y, np.ones_like(x))) * d)
        xyz_world = np.matmul(np.linalg.inv(e_ref), np.vstack((xyz_ref, np.ones_like(x))))[:3]
        xyz_all.append(xyz_world.T.astype(np.float32))
        rgb_all.append(img[final])
    if out_ply is not None:
        write_ply_xyz_rgb(out_ply, np.concatenate(xyz_all), np.concatenate(rgb_all))
    return masks, points


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--msder", default="target/release/msder")
    ap.add_argument("--views", type=int, default=49)
    ap.add_argument("--size", default="1600x1200")
    ap.add_argument("--keep", help="keep the generated scene and maps in this folder and reuse them on the next run")
    a = ap.parse_args()
    tmp = a.keep or tempfile.mkdtemp(prefix="msder-fusebench-")
    scene, run = os.path.join(tmp, "scene"), os.path.join(tmp, "run")
    if a.keep and os.path.isfile(os.path.join(run, "depth", f"{a.views - 1:08}.pfm")):
        print(f"reusing the scene and maps in {tmp}")
        return bench(a, scene, run)
    os.makedirs(tmp, exist_ok=True)
    t = time.perf_counter()
    subprocess.run([a.msder, "synth", "--out", scene, "--views", str(a.views), "--size", a.size, "--gt-spacing", "50", "--seed", "7"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run([a.msder, "select-views", scene], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"scene: {a.views} views at {a.size} in {time.perf_counter() - t:.0f} s")
    os.makedirs(os.path.join(run, "depth")), os.makedirs(os.path.join(run, "confidence"))
    rng = np.random.default_rng(1)
    for v in range(a.views):
        d = read_pfm(os.path.join(scene, "gt_depth", f"{v:08}.pfm"))
        valid = d > 0
        noisy = d * (1 + 0.001 * rng.normal(size=d.shape))
        out = valid & (rng.random(d.shape) < 0.05)
        noisy[out] = rng.uniform(d[valid].min(), d[valid].max(), size=int(out.sum()))
        noisy[~valid] = 0
        write_pfm(os.path.join(run, "depth", f"{v:08}.pfm"), noisy)
        write_pfm(os.path.join(run, "confidence", f"{v:08}.pfm"), np.ones_like(d))
    return bench(a, scene, run)


def bench(a, scene, run):
    pairs = read_pairs(os.path.join(scene, "pair.txt"))
    masks_dir = os.path.join(run, "masks")
    out_ply = os.path.join(run, "fused.ply")
    if os.path.exists(out_ply):
        os.remove(out_ply)  # replacing a large file costs its deletion; time a fresh write, as in a new run
    t = time.perf_counter()
    subprocess.run([a.msder, "fuse", scene, "--depths", run, "--masks", masks_dir, "-o", out_ply], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_msder = time.perf_counter() - t
    rss_msder = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    t = time.perf_counter()
    ref_masks, ref_points = reference_fusion(scene, run, a.views, pairs)
    t_ref_masks = time.perf_counter() - t
    ref_ply = os.path.join(run, "reference.ply")
    t = time.perf_counter()
    reference_fusion(scene, run, a.views, pairs, out_ply=ref_ply)
    t_ref = time.perf_counter() - t
    os.remove(ref_ply)
    rss_ref = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    same = diff = 0
    for v in range(a.views):
        ours = cv2.imread(os.path.join(masks_dir, f"{v:08}.png"), cv2.IMREAD_GRAYSCALE) > 0
        same += int((ours == ref_masks[v]).sum())
        diff += int((ours != ref_masks[v]).sum())
        if v == 0:
            only_ours, only_ref = int((ours & ~ref_masks[v]).sum()), int((~ours & ref_masks[v]).sum())
    total_kept = sum(int(m.sum()) for m in ref_masks.values())
    print(f"msder fuse: {t_msder:.1f} s, peak RSS {rss_msder:.0f} MB (the largest child process)")
    print(f"NumPy/OpenCV reference: {t_ref:.1f} s with its PLY output ({t_ref_masks:.1f} s for the masks alone), "
          f"peak RSS {rss_ref:.0f} MB; {ref_points} points")
    print(f"speed-up {t_ref / t_msder:.1f}x ({t_ref_masks / t_msder:.1f}x against the masks alone)")
    print(f"kept-pixel masks: {diff} of {same + diff} pixels differ ({100 * diff / max(total_kept, 1):.4f}% of the {total_kept} kept); view 0: {only_ours} only msder, {only_ref} only the reference")


if __name__ == "__main__":
    sys.exit(main())
