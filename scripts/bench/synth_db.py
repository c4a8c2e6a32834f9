#!/usr/bin/env python3
"""endosfm map against pycolmap's incremental_mapping on a pycolmap-synthesised database.

Issue 20's comparison: a database from `pycolmap.synthesize_dataset` (one uncalibrated
SIMPLE_RADIAL camera, by default 80 frames and 3,000 points each tracked through every frame,
30 % outlier matches, 0.7 px keypoint noise), copied twice; one copy is mapped by `endosfm map`
(a subprocess, timed from start to exit), the other by `pycolmap.incremental_mapping` (defaults,
no colours; timed in this process), one after the other in one run. Prints per mapper: wall
time, registered frames per model, median rotation error against the synthetic truth (after
the best world rotation, the same measure for both), and the wall ratio, then one JSON line.

With `--database DB` an existing database (e.g. one `endosfm reconstruct` extracted from a real
video) is compared instead of a synthetic one; without a truth no rotation error is printed, and
`--baseline-options` maps with scripts/baseline/colmap_sift.py's mapper options (intrinsics not
refined, init_max_forward_motion 1.0, init_min_tri_angle 8, seed) instead of pycolmap's defaults.
Both mappers' largest model's mean reprojection error is printed either way.

Usage (the test venv has pycolmap 4.2.1):
  .endosfm/venv/bin/python scripts/bench/synth_db.py --out /tmp/synth80
  .endosfm/venv/bin/python scripts/bench/synth_db.py --out DIR --frames 40 --points 1000
  .endosfm/venv/bin/python scripts/bench/synth_db.py --out DIR --database RUN/database.db --baseline-options
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pycolmap

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "baseline"))
from colmap_sift import apply_mapper_options  # noqa: E402  (the baseline's options, one place)


def make_database(args, path, gt_dir):
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_cameras_per_rig = 1
    o.num_frames_per_rig = args.frames
    o.num_points3D = args.points
    o.track_length = -1  # every point in every frame
    o.inlier_match_ratio = args.inlier_ratio
    o.camera_has_prior_focal_length = False
    pycolmap.set_random_seed(args.seed)
    db = pycolmap.Database.open(path)
    gt = pycolmap.synthesize_dataset(o, db)
    gt.write(gt_dir)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = args.noise
    pycolmap.synthesize_noise(noise, gt, db)
    db.close()
    return gt


def rotations(rec):
    """Image name -> world-to-camera rotation matrix of every registered image."""
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            out[im.name] = im.cam_from_world().rotation.matrix()
    return out


def rotation_error_deg(rec, gt):
    """Median angle between estimated and true rotations after the best world rotation."""
    est, tru = rotations(rec), rotations(gt)
    names = sorted(set(est) & set(tru))
    if len(names) < 2:
        return None
    # R_est = R_true * W for the world rotation W: the chordal mean of R_true^T R_est.
    m = sum(tru[n].T @ est[n] for n in names)
    u, _, vt = np.linalg.svd(m)
    w = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    errs = []
    for n in names:
        d = tru[n] @ w @ est[n].T
        errs.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.median(errs))


def largest(models):
    return max(models, key=lambda r: r.num_reg_images()) if models else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="working folder (created; replaced)")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--inlier-ratio", type=float, default=0.7)
    ap.add_argument("--noise", type=float, default=0.7, help="keypoint noise stddev (px)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--endosfm", default="target/release/endosfm")
    ap.add_argument("--map-args", default="", help="extra arguments of endosfm map")
    ap.add_argument("--skip-pycolmap", action="store_true")
    ap.add_argument("--database", help="compare on a copy of this database instead of a synthetic one")
    ap.add_argument("--baseline-options", action="store_true",
                    help="pycolmap with scripts/baseline/colmap_sift.py's mapper options")
    args = ap.parse_args()

    shutil.rmtree(args.out, ignore_errors=True)
    os.makedirs(args.out)
    db = os.path.join(args.out, "database.db")
    gt_dir = os.path.join(args.out, "gt")
    os.makedirs(gt_dir)
    t = time.time()
    if args.database:
        shutil.copy(args.database, db)
        gt = None
        result = {"database": args.database}
    else:
        gt = make_database(args, db, gt_dir)
        print(f"database: {args.frames} frames, {args.points} points, inlier ratio "
              f"{args.inlier_ratio}, noise {args.noise} px ({time.time() - t:.1f} s)", flush=True)
        result = {"frames": args.frames, "points": args.points,
                  "inlier_ratio": args.inlier_ratio, "noise_px": args.noise}

    ours_db = os.path.join(args.out, "endosfm.db")
    shutil.copy(db, ours_db)
    ours_out = os.path.join(args.out, "endosfm")
    cmd = [args.endosfm, "map", "-q", "--database", ours_db, "--out", ours_out]
    cmd += args.map_args.split()
    t = time.time()
    subprocess.run(cmd, check=True)
    ours_s = time.time() - t
    sparse = os.path.join(ours_out, "sparse")
    ours = [pycolmap.Reconstruction(os.path.join(sparse, d))
            for d in sorted(os.listdir(sparse)) if d.isdigit()]
    result["endosfm"] = {
        "wall_s": ours_s,
        "registered": sorted((r.num_reg_images() for r in ours), reverse=True),
        "rot_err_p50_deg": rotation_error_deg(largest(ours), gt) if ours and gt else None,
        "reproj_px": largest(ours).compute_mean_reprojection_error() if ours else None,
    }
    with open(os.path.join(ours_out, "summary.json")) as f:
        st = json.load(f).get("stats", {})
    result["endosfm"]["stats"] = {k: st[k] for k in st if k.startswith(("num_global", "time_"))}
    print("endosfm:", json.dumps(result["endosfm"]), flush=True)

    if not args.skip_pycolmap:
        pyc_db = os.path.join(args.out, "pycolmap.db")
        shutil.copy(db, pyc_db)
        pyc_out = os.path.join(args.out, "pycolmap")
        os.makedirs(pyc_out)
        mo = pycolmap.IncrementalPipelineOptions()
        mo.extract_colors = False
        if args.baseline_options:
            apply_mapper_options(mo, args.seed)
        t = time.time()
        recs = pycolmap.incremental_mapping(pyc_db, args.out, pyc_out, mo)
        pyc_s = time.time() - t
        models = list(recs.values())
        result["pycolmap"] = {
            "wall_s": pyc_s,
            "registered": sorted((r.num_reg_images() for r in models), reverse=True),
            "rot_err_p50_deg": rotation_error_deg(largest(models), gt) if models and gt else None,
            "reproj_px": largest(models).compute_mean_reprojection_error() if models else None,
        }
        print("pycolmap:", json.dumps(result["pycolmap"]), flush=True)
        result["wall_ratio"] = ours_s / pyc_s
        print(f"wall ratio endosfm / pycolmap: {result['wall_ratio']:.3f}")
    print(json.dumps(result))


if __name__ == "__main__":
    sys.exit(main())
