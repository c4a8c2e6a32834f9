#!/usr/bin/env python3
"""Systematic error of verified matches against a rendered scene's exact geometry.

For every third inlier match (i, j) of every verified pair in DB, the keypoint in image i is
lifted to 3D with the scene's ground-truth depth map (bilinear, skipped at holes and depth edges),
moved into camera j with the ground-truth poses and projected; the matched keypoint in j is
compared with that transfer. Prints the error split into its radial component (along the ray from
the principal point: positive = outward) by image radius, by the true zoom between the two views
(radius in j over radius in i; > 1 when j is closer, as in forward motion) and by camera speed.

A detector that follows scale changes exactly has zero mean radial error in every zoom bin. A
radial error that changes sign with the zoom means that the features under-follow (or
over-follow) the change of scale between frames, which a rigid reconstruction of forward motion
turns into scale drift (docs/BENCHMARKS.md, "Incremental mapper").

Usage: match_bias.py DATABASE SCENE_DIR    (SCENE_DIR: `endosfm scene render` output, PINHOLE)
Needs numpy and Pillow (the training venv `.endosfm/venv-export` has both).
"""

import json
import os
import sqlite3
import sys

import numpy as np
from PIL import Image

PAIR_ID_FACTOR = 2147483647


def rotation(qw, qx, qy, qz):
    return np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )


def load_poses(scene):
    poses = {}
    with open(os.path.join(scene, "gt", "poses.csv")) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            _, name, _, qw, qx, qy, qz, tx, ty, tz = line.strip().split(",")
            poses[name] = (
                rotation(*map(float, (qw, qx, qy, qz))),
                np.array([float(tx), float(ty), float(tz)]),
            )
    return poses


def bilinear_depth(depth, x, y):
    """Depth at continuous pixel (x, y) (COLMAP convention: pixel centres at +0.5), or 0."""
    x, y = x - 0.5, y - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    if x0 < 0 or y0 < 0 or x0 + 1 >= depth.shape[1] or y0 + 1 >= depth.shape[0]:
        return 0.0
    v = depth[y0 : y0 + 2, x0 : x0 + 2]
    if (v <= 0).any() or v.max() > 1.05 * v.min():
        return 0.0
    fx, fy = x - x0, y - y0
    return (
        v[0, 0] * (1 - fx) * (1 - fy)
        + v[0, 1] * fx * (1 - fy)
        + v[1, 0] * (1 - fx) * fy
        + v[1, 1] * fx * fy
    )


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    db_path, scene = sys.argv[1], sys.argv[2]
    with open(os.path.join(scene, "gt", "camera.json")) as f:
        camera = json.load(f)
    if camera["model"] not in ("PINHOLE", "SIMPLE_PINHOLE"):
        sys.exit(f"{scene}: camera model {camera['model']}: only PINHOLE scenes are supported")
    p = camera["params"]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if len(p) == 3 else p
    unit = camera["depth_unit_mm"]
    poses = load_poses(scene)
    names_sorted = sorted(poses)
    centres = {n: -poses[n][0].T @ poses[n][1] for n in names_sorted}
    speed = {}
    for k, n in enumerate(names_sorted):
        a, b = max(k - 1, 0), min(k + 1, len(names_sorted) - 1)
        speed[n] = np.linalg.norm(centres[names_sorted[b]] - centres[names_sorted[a]]) / max(1, b - a)

    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    names = dict(con.execute("SELECT image_id, name FROM images"))
    keypoints = {
        iid: np.frombuffer(data, np.float32).reshape(rows, cols)[:, :2]
        for iid, rows, cols, data in con.execute("SELECT image_id, rows, cols, data FROM keypoints")
    }
    depths = {}

    def depth_of(name):
        if name not in depths:
            img = Image.open(os.path.join(scene, "depth", name))
            depths[name] = np.array(img).astype(np.float64) * unit
        return depths[name]

    rows = []
    query = "SELECT pair_id, rows, cols, data FROM two_view_geometries WHERE rows > 0"
    for pair_id, r, c, data in con.execute(query):
        id2 = pair_id % PAIR_ID_FACTOR
        id1 = (pair_id - id2) // PAIR_ID_FACTOR
        n1, n2 = names[id1], names[id2]
        if n1 not in poses or n2 not in poses:
            continue
        (r1, t1), (r2, t2) = poses[n1], poses[n2]
        d1 = depth_of(n1)
        matches = np.frombuffer(data, np.uint32).reshape(r, c)
        for a, b in matches[::3]:
            x, y = keypoints[id1][a]
            z = bilinear_depth(d1, x, y)
            if z <= 0:
                continue
            x1 = np.array([(x - cx) / fx * z, (y - cy) / fy * z, z])
            x2 = r2 @ (r1.T @ (x1 - t1)) + t2
            if x2[2] <= 0:
                continue
            proj = np.array([fx * x2[0] / x2[2] + cx, fy * x2[1] / x2[2] + cy])
            err = keypoints[id2][b] - proj
            radial = proj - [cx, cy]
            radius = np.linalg.norm(radial)
            if radius < 5:
                continue
            u = radial / radius
            radius1 = max(np.hypot(x - cx, y - cy), 1e-6)
            rows.append((speed[n2], radius, radius / radius1, err @ u, np.linalg.norm(err)))
    if not rows:
        sys.exit(f"{db_path}: no verified match could be transferred")
    a = np.array(rows)
    a = a[a[:, 4] < 4.0]  # inliers of the 3 px verification, not depth-map artefacts
    print(f"matches transferred: {len(a)}; |error| median {np.median(a[:, 4]):.3f} px; "
          f"radial mean {a[:, 3].mean():+.3f} px")

    def table(title, column, bins, subset=a):
        print(title)
        for lo, hi in bins:
            s = subset[(subset[:, column] >= lo) & (subset[:, column] < hi)]
            if len(s):
                print(f"  {lo:6.2f} - {hi:6.2f}: n {len(s):7d}  radial mean {s[:, 3].mean():+.3f}  "
                      f"median {np.median(s[:, 3]):+.3f} px  |error| median {np.median(s[:, 4]):.3f} px")

    table("by true zoom (radius in j / radius in i):", 2,
          [(0, 0.97), (0.97, 1.0), (1.0, 1.03), (1.03, 1.08), (1.08, 1.2), (1.2, 3.0)])
    table("by image radius in j (px):", 1, [(0, 50), (50, 100), (100, 150), (150, 200), (200, 400)])
    zoomed = a[(a[:, 2] >= 1.03) & (a[:, 2] < 1.2)]
    table("by camera speed at j (mm per frame), zoom 1.03-1.2 only:", 0,
          [(0, 0.3), (0.3, 0.6), (0.6, 0.9), (0.9, 1.2), (1.2, 3.0)], zoomed)


if __name__ == "__main__":
    main()
