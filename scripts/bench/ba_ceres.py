#!/usr/bin/env python3
"""Ceres side of the bundle-adjustment benchmark (crates/bench/src/bin/ba.rs runs it).

Reads a BAL file, builds the identical problem as a pycolmap Reconstruction (BAL cameras are
COLMAP RADIAL cameras with cx = cy = 0 after flipping the camera frame by diag(1, -1, -1) and
negating observed y; see crates/sfm/src/bundle_adjustment/bal.rs), runs pycolmap's Ceres bundle
adjuster with the given solver settings and prints one JSON object with the results.
"""
import argparse
import json
import math
import sys
import time

import numpy as np
import pycolmap
from pycolmap._core import pyceres


def read_bal(path):
    with open(path) as f:
        data = f.read().split()
    nc, np_, no = int(data[0]), int(data[1]), int(data[2])
    pos = 3
    obs = np.array(data[pos:pos + 4 * no], dtype=np.float64).reshape(no, 4)
    pos += 4 * no
    cams = np.array(data[pos:pos + 9 * nc], dtype=np.float64).reshape(nc, 9)
    pos += 9 * nc
    pts = np.array(data[pos:pos + 3 * np_], dtype=np.float64).reshape(np_, 3)
    return cams, pts, obs


def rodrigues(v):
    theta = np.linalg.norm(v)
    if theta < 1e-300:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def build(cams, pts, obs):
    rec = pycolmap.Reconstruction()
    flip = np.diag([1.0, -1.0, -1.0])
    per_image = [[] for _ in range(len(cams))]
    for k, (c, p, x, y) in enumerate(obs):
        per_image[int(c)].append((int(p), x, -y))
    for i, c in enumerate(cams):
        cam = pycolmap.Camera(model="RADIAL", width=1, height=1, params=[c[6], 0.0, 0.0, c[7], c[8]], camera_id=i + 1)
        rec.add_camera_with_trivial_rig(cam)
    point_ids = []
    for p in pts:
        point_ids.append(rec.add_point3D(p, pycolmap.Track()))
    for i, c in enumerate(cams):
        r = flip @ rodrigues(c[0:3])
        t = flip @ c[3:6]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r), t)
        xy = np.array([[x, y] for (_, x, y) in per_image[i]], dtype=np.float64).reshape(-1, 2)
        img = pycolmap.Image(name=f"{i}", keypoints=xy, camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pose)
    for i in range(len(cams)):
        for k, (p, _, _) in enumerate(per_image[i]):
            rec.add_observation(point_ids[p], pycolmap.TrackElement(i + 1, k))
    return rec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bal")
    ap.add_argument("--max-iterations", type=int, default=100)
    ap.add_argument("--function-tolerance", type=float, default=1e-6)
    ap.add_argument("--gradient-tolerance", type=float, default=1e-10)
    ap.add_argument("--parameter-tolerance", type=float, default=1e-8)
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--linear-solver", default="SPARSE_SCHUR")
    args = ap.parse_args()

    cams, pts, obs = read_bal(args.bal)
    t0 = time.perf_counter()
    rec = build(cams, pts, obs)
    t_build = time.perf_counter() - t0

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = True
    opts.refine_principal_point = False
    opts.refine_extra_params = True
    opts.print_summary = False
    ceres = opts.ceres
    ceres.auto_select_solver_type = False
    ceres.loss_function_type = pycolmap.LossFunctionType.TRIVIAL
    so = ceres.solver_options
    so.linear_solver_type = getattr(pyceres.LinearSolverType, args.linear_solver)
    so.preconditioner_type = pyceres.PreconditionerType.JACOBI
    so.max_num_iterations = args.max_iterations
    so.function_tolerance = args.function_tolerance
    so.gradient_tolerance = args.gradient_tolerance
    so.parameter_tolerance = args.parameter_tolerance
    so.num_threads = args.threads
    so.minimizer_progress_to_stdout = False
    so.logging_type = pyceres.LoggingType.SILENT

    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.UNSPECIFIED)

    t1 = time.perf_counter()
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
    summary = adjuster.solve()
    t_solve = time.perf_counter() - t1
    cs = summary.ceres_summary
    iters = cs.num_successful_steps + cs.num_unsuccessful_steps
    out = {
        "initial_cost": cs.initial_cost,
        "final_cost": cs.final_cost,
        "iterations": iters,
        "successful_steps": cs.num_successful_steps,
        "unsuccessful_steps": cs.num_unsuccessful_steps,
        "termination": str(cs.termination_type),
        "message": cs.message,
        "linear_solver": str(cs.linear_solver_type_used),
        "threads": cs.num_threads_used,
        "ceres_total_time_s": cs.total_time_in_seconds,
        "minimizer_time_s": cs.minimizer_time_in_seconds,
        "linear_solver_time_s": cs.linear_solver_time_in_seconds,
        "residual_evaluation_time_s": cs.residual_evaluation_time_in_seconds,
        "jacobian_evaluation_time_s": cs.jacobian_evaluation_time_in_seconds,
        "wall_time_s": t_solve,
        "time_per_iteration_s": cs.minimizer_time_in_seconds / max(iters, 1),
        "build_time_s": t_build,
        "num_residuals": cs.num_residuals,
        "num_parameters": cs.num_effective_parameters,
    }
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main()
