#!/usr/bin/env python3
"""COLMAP's own SIFT pipeline (pycolmap 4.2.1) on the frames endosfm used: the baseline that
`endosfm compare` and the benchmark report measure endosfm against.

Same camera (fixed intrinsics), sequential matching with the same overlap, and the incremental mapper
with the settings colonoscopy needs (init_max_forward_motion 1.0, init_min_tri_angle 8). Writes
OUT/database.db, OUT/sparse/N/ (COLMAP binary models, one per segment) and OUT/timings.json.

    .endosfm/venv/bin/python scripts/baseline/colmap_sift.py --images FRAMES --out OUT \
        --camera OPENCV_FISHEYE --camera-params fx,fy,cx,cy,k1,k2,k3,k4 [--overlap 10] [--mask MASK.png]
"""
import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import pycolmap


def apply_mapper_options(options, seed):
    """The baseline's mapper options (pycolmap.IncrementalPipelineOptions), shared with
    scripts/bench/synth_db.py: seeded, intrinsics fixed, COLMAP's video-friendly initial pair."""
    options.random_seed = seed
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.init_max_forward_motion = 1.0
    options.mapper.init_min_tri_angle = 8.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", required=True, type=Path, help="folder of frames (PNG/JPEG)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--camera", required=True, help="COLMAP camera model name, e.g. PINHOLE")
    ap.add_argument("--camera-params", required=True, help="comma-separated parameters in COLMAP's order")
    ap.add_argument("--overlap", type=int, default=10, help="sequential matching: each frame with the next N")
    ap.add_argument("--mask", type=Path, help="camera mask PNG (white = valid), applied to every frame")
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    if pycolmap.__version__ != "4.2.1":
        print(f"warning: pycolmap {pycolmap.__version__}, the baseline is defined on 4.2.1", file=sys.stderr)
    if not args.images.is_dir():
        print(f"error: {args.images}: not a folder of frames", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    db = args.out / "database.db"
    if db.exists():
        db.unlink()
    sparse = args.out / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    pycolmap.set_random_seed(args.seed)

    timings = {}
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = args.camera
    reader.camera_params = args.camera_params
    if args.mask:
        reader.camera_mask_path = str(args.mask)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = args.threads
    t = time.perf_counter()
    pycolmap.extract_features(db, args.images, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    timings["extract_s"] = time.perf_counter() - t

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = args.threads
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = args.overlap
    t = time.perf_counter()
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    timings["match_s"] = time.perf_counter() - t

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = args.threads
    apply_mapper_options(options, args.seed)
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(db, args.images, sparse, options=options)
    timings["map_s"] = time.perf_counter() - t

    summary = {"pycolmap": pycolmap.__version__, "timings": timings, "segments": []}
    for idx, rec in sorted(models.items()):
        names = sorted(img.name for img in rec.images.values())
        summary["segments"].append({
            "index": idx,
            "registered": rec.num_reg_images(),
            "points": rec.num_points3D(),
            "mean_track_length": rec.compute_mean_track_length(),
            "mean_reprojection_error": rec.compute_mean_reprojection_error(),
            "first": names[0] if names else None,
            "last": names[-1] if names else None,
        })
    (args.out / "timings.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
