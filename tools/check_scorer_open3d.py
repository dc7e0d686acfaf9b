#!/usr/bin/env python3
"""Cross-checks `msder score` against open3d (and numpy/scipy for the DTU mask files).

For generated cloud pairs (noise, outliers, holes; 1e5 and 1e6 points) it computes the DTU and Tanks-and-Temples
metrics with open3d (compute_point_cloud_distance, voxel_down_sample, crop_point_cloud) and compares:
downsampling off: all metrics equal to 1e-9 relative; on: T&T equal to 1e-9, DTU within 1e-3 (shuffle orders differ).
It also writes ObsMask / Plane .mat files with scipy (compressed and not) and checks the masked DTU scores, and times
`msder score` against the open3d computation at 1e6 points.

Usage: python tools/check_scorer_open3d.py [--msder target/release/msder] [--quick]
Ends with a line 'N passed, M failed'; exit status 1 if any failed.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import open3d as o3d
import scipy.io

RESULTS = []


def check(name, ok, detail=""):
    RESULTS.append(ok)
    print(f"{'PASS' if ok else 'FAIL'} {name} {detail}")


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


def make_pair(n, seed, noise=0.3, outliers=0.02, hole=True):
    """GT: samples of a sphere (r 100) on a plane patch; prediction: noisy subset with outliers and a hole (mm)."""
    rng = np.random.default_rng(seed)
    k = n // 2
    v = rng.normal(size=(k, 3))
    sphere = 100.0 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0, 0, 100]
    plane = np.column_stack([rng.uniform(-200, 200, n - k), rng.uniform(-200, 200, n - k), np.zeros(n - k)])
    gt = np.vstack([sphere, plane])
    pred = gt[rng.permutation(n)[: int(0.8 * n)]] + rng.normal(scale=noise, size=(int(0.8 * n), 3))
    if hole:
        pred = pred[np.linalg.norm(pred[:, :2] - [120, 0], axis=1) > 40]
    m = int(outliers * len(pred))
    pred = np.vstack([pred, rng.uniform(-250, 250, size=(m, 3))])
    return gt, pred


def write_cloud(path, pts):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(path, pcd, write_ascii=False)
    # Read back what is in the file (float32 coordinates) so both sides score the same numbers.
    return np.asarray(o3d.io.read_point_cloud(path).points)


def run_msder(msder, args, out):
    t = time.perf_counter()
    subprocess.run([msder, "score", *args, "-o", out], check=True, stdout=subprocess.DEVNULL)
    elapsed = time.perf_counter() - t
    with open(os.path.join(out, "scores.json")) as f:
        return json.load(f), elapsed


def o3d_dist(a, b):
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    return np.asarray(pa.compute_point_cloud_distance(pb))


def tnt_open3d(pred, gt, tau, downsample, crop_json=None):
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pred))
    g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt))
    if crop_json:
        vol = o3d.visualization.read_selection_polygon_volume(crop_json)
        p, g = vol.crop_point_cloud(p), vol.crop_point_cloud(g)
    if downsample:
        p, g = p.voxel_down_sample(tau / 2), g.voxel_down_sample(tau / 2)
    dp = np.asarray(p.compute_point_cloud_distance(g))
    dg = np.asarray(g.compute_point_cloud_distance(p))
    P, R = float((dp < tau).mean()), float((dg < tau).mean())
    return P, R, 2 * P * R / (P + R) if P + R > 0 else 0.0


def dtu_radius_downsample(pts, r, seed):
    rng = np.random.default_rng(seed)
    pts = pts[rng.permutation(len(pts))]
    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    keep = np.ones(len(pts), dtype=bool)
    for i in range(len(pts)):
        if keep[i]:
            _, idx, _ = tree.search_radius_vector_3d(pts[i], r)
            keep[np.asarray(idx)] = False
            keep[i] = True
    return pts[keep]


def dtu_reference(pred, gt, downsample=0.0, obs=None, plane=None, max_dist=20.0, seed=0):
    """The DTU Python evaluation's procedure, restated with numpy + open3d."""
    data = dtu_radius_downsample(pred, downsample, seed) if downsample > 0 else pred
    if obs is not None:
        mask, bb, res = obs
        patch = 60
        inbound = ((data >= bb[:1] - patch) & (data < bb[1:] + patch * 2)).sum(axis=-1) == 3
        data_in = data[inbound]
        grid = np.around((data_in - bb[:1]) / res).astype(np.int32)
        gin = ((grid >= 0) & (grid < np.expand_dims(mask.shape, 0))).sum(axis=-1) == 3
        g = grid[gin]
        in_obs = mask[g[:, 0], g[:, 1], g[:, 2]].astype(bool)
        data_obs = data_in[gin][in_obs]
    else:
        data_in, data_obs = data, data
    stl = gt
    if plane is not None:
        above = (np.concatenate([stl, np.ones_like(stl[:, :1])], -1) * plane.reshape(1, 4)).sum(-1) > 0
        stl = stl[above]
    d2s = o3d_dist(data_obs, gt)
    s2d = o3d_dist(stl, data_in)
    acc = d2s[d2s < max_dist].mean()
    comp = s2d[s2d < max_dist].mean()
    return acc, comp, (acc + comp) / 2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--msder", default="target/release/msder")
    ap.add_argument("--quick", action="store_true", help="skip the 1e6-point pair")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="msder-o3d-")
    sizes = [100_000] if a.quick else [100_000, 1_000_000]
    for n in sizes:
        gt, pred = make_pair(n, seed=n)
        gp, pp = os.path.join(tmp, f"gt{n}.ply"), os.path.join(tmp, f"pred{n}.ply")
        gt, pred = write_cloud(gp, gt), write_cloud(pp, pred)
        tau = 1.0
        crop = os.path.join(tmp, "crop.json")
        with open(crop, "w") as f:
            json.dump({"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z", "axis_min": -5.0, "axis_max": 150.0,
                       "bounding_polygon": [[-150, -150, 0], [150, -120, 0], [100, 150, 0], [-160, 100, 0]],
                       "version_major": 1, "version_minor": 0}, f)
        for ds in (False, True):
            for cj in (None, crop):
                args = ["tnt", "--pred", pp, "--gt", gp, "--tau", str(tau)] + ([] if ds else ["--no-downsample"]) + (["--crop", cj] if cj else [])
                ours, t_ours = run_msder(a.msder, args, os.path.join(tmp, f"tnt{n}{ds}{cj is not None}"))
                t = time.perf_counter()
                P, R, F = tnt_open3d(pred, gt, tau, ds, cj)
                t_o3d = time.perf_counter() - t
                ok = rel(ours["precision"], P) < 1e-9 and rel(ours["recall"], R) < 1e-9 and rel(ours["fscore"], F) < 1e-9
                check(f"tnt n={n} downsample={ds} crop={cj is not None}", ok,
                      f"P {ours['precision']:.6f}/{P:.6f} R {ours['recall']:.6f}/{R:.6f} F {ours['fscore']:.6f}/{F:.6f}; msder {t_ours:.2f} s, open3d {t_o3d:.2f} s")
        # DTU without masks.
        ours, t_ours = run_msder(a.msder, ["dtu", "--pred", pp, "--gt", gp, "--downsample", "0"], os.path.join(tmp, f"dtu{n}"))
        t = time.perf_counter()
        acc, comp, overall = dtu_reference(pred, gt)
        t_o3d = time.perf_counter() - t
        ok = all(rel(ours[k], v) < 1e-9 for k, v in [("accuracy", acc), ("completeness", comp), ("overall", overall)])
        check(f"dtu n={n} downsample=off", ok, f"acc {ours['accuracy']:.6f}/{acc:.6f} comp {ours['completeness']:.6f}/{comp:.6f}; msder {t_ours:.2f} s, numpy+open3d {t_o3d:.2f} s")
        if n == 100_000:
            ours, _ = run_msder(a.msder, ["dtu", "--pred", pp, "--gt", gp, "--downsample", "0.2"], os.path.join(tmp, f"dtuds{n}"))
            acc, comp, overall = dtu_reference(pred, gt, downsample=0.2, seed=1)
            ok = all(rel(ours[k], v) < 1e-3 for k, v in [("accuracy", acc), ("completeness", comp), ("overall", overall)])
            check(f"dtu n={n} downsample=0.2", ok, f"acc {ours['accuracy']:.6f}/{acc:.6f} comp {ours['completeness']:.6f}/{comp:.6f}")
            # ObsMask and Plane .mat files, compressed and not.
            res = 4.0
            bb = np.array([[-210.0, -210.0, -10.0], [210.0, 210.0, 210.0]])
            dims = np.ceil((bb[1] - bb[0]) / res).astype(int) + 1
            rng = np.random.default_rng(3)
            mask = rng.random(tuple(dims)) > 0.3
            plane = np.array([0.0, 0.0, 1.0, -1.0])
            for compress in (False, True):
                om, pm = os.path.join(tmp, f"obs{compress}.mat"), os.path.join(tmp, f"plane{compress}.mat")
                scipy.io.savemat(om, {"ObsMask": mask, "BB": bb, "Res": np.array([[res]])}, do_compression=compress)
                scipy.io.savemat(pm, {"P": plane.reshape(4, 1)}, do_compression=compress)
                ours, _ = run_msder(a.msder, ["dtu", "--pred", pp, "--gt", gp, "--downsample", "0", "--obs-mask", om, "--plane", pm], os.path.join(tmp, f"dtumat{compress}"))
                acc, comp, overall = dtu_reference(pred, gt, obs=(mask, bb, res), plane=plane)
                ok = all(rel(ours[k], v) < 1e-9 for k, v in [("accuracy", acc), ("completeness", comp), ("overall", overall)])
                check(f"dtu with ObsMask/Plane .mat compressed={compress}", ok, f"acc {ours['accuracy']:.6f}/{acc:.6f} comp {ours['completeness']:.6f}/{comp:.6f}")
            # The official folder layout: Points/stl/stl%03d_total.ply, ObsMask/ObsMask%d_10.mat, ObsMask/Plane%d.mat.
            root = os.path.join(tmp, "dtu_root")
            os.makedirs(os.path.join(root, "Points", "stl")), os.makedirs(os.path.join(root, "ObsMask"))
            write_cloud(os.path.join(root, "Points", "stl", "stl001_total.ply"), gt)
            scipy.io.savemat(os.path.join(root, "ObsMask", "ObsMask1_10.mat"), {"ObsMask": mask, "BB": bb, "Res": np.array([[res]])}, do_compression=True)
            scipy.io.savemat(os.path.join(root, "ObsMask", "Plane1.mat"), {"P": plane.reshape(4, 1)})
            ours, _ = run_msder(a.msder, ["dtu", "--pred", pp, "--dtu-root", root, "--scan", "1", "--downsample", "0"], os.path.join(tmp, "dturoot"))
            ok = all(rel(ours[k], v) < 1e-9 for k, v in [("accuracy", acc), ("completeness", comp), ("overall", overall)])
            check("dtu --dtu-root layout", ok, f"acc {ours['accuracy']:.6f}/{acc:.6f}")
    passed = sum(RESULTS)
    print(f"{passed} passed, {len(RESULTS) - passed} failed")
    sys.exit(0 if passed == len(RESULTS) else 1)


if __name__ == "__main__":
    main()
