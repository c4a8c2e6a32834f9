#!/usr/bin/env python3
"""Tunes endosfm's frame-selection defaults through the whole pipeline on rendered scenes.

For every rendered scene (the output of `endosfm scene render`: video.mp4, sparse/0_text/cameras.txt,
gt/) and every selection policy, runs `endosfm reconstruct` with that policy and evaluates the
models against the exact ground truth (`endosfm eval gt`). Prints one table row per run and writes
all figures to OUT/selection.json.

"Coverage" is the share of the video's frames (every decoded frame, kept or not) whose time lies
inside the span of a registered segment: it is what a user gets out of the clip, whereas the
registered count alone rewards keeping redundant frames.

    scripts/bench/tune_selection.py --bin target/release/endosfm --out out/tune \\
        --scene hard=/tmp/hard --policy keep-all=--keep-all-frames \\
        --policy default= --policy 'motion2=--min-motion 2'

Only the standard library is used.
"""
import argparse
import csv
import json
import os
import shlex
import subprocess
import sys
import time


def camera_of(scene_dir):
    """MODEL and comma-joined params of the scene's ground-truth camera (cameras.txt)."""
    with open(os.path.join(scene_dir, "sparse", "0_text", "cameras.txt")) as f:
        for line in f:
            parts = line.split()
            if line.startswith("#") or len(parts) < 5:
                continue
            return parts[1], ",".join(parts[4:])
    raise SystemExit(f"{scene_dir}: no camera in sparse/0_text/cameras.txt")


def frames_table(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def coverage(frames, segments):
    """Share of decoded frames whose index lies within a registered segment's first..last frame."""
    spans = []
    for seg in segments:
        first = int(seg["first_image"].split("_")[-1].split(".")[0])
        last = int(seg["last_image"].split("_")[-1].split(".")[0])
        spans.append((first, last))
    if not frames:
        return 0.0
    inside = sum(1 for r in frames if any(a <= int(r["index"]) <= b for a, b in spans))
    return inside / len(frames)


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else float("nan")


def run(cmd, log):
    log.write("$ " + shlex.join(cmd) + "\n")
    log.flush()
    t0 = time.monotonic()
    p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    return p.returncode, time.monotonic() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default="target/release/endosfm")
    ap.add_argument("--out", required=True)
    ap.add_argument("--scene", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--policy", action="append", required=True, metavar="NAME=EXTRACT FLAGS")
    ap.add_argument("--extra", default="", help="more reconstruct flags for every run")
    args = ap.parse_args()

    os.makedirs(args.out, exist_ok=True)
    rows = []
    json_path = os.path.join(args.out, "selection.json")
    if os.path.exists(json_path):
        rows = json.load(open(json_path))
    done = {(r["scene"], r["policy"]) for r in rows}
    header = ("scene", "policy", "decoded", "kept", "blur", "motion", "expo", "registered", "segments",
              "largest", "coverage", "ATE%", "rot_p50", "match_s", "map_s")
    print(" | ".join(header))
    for r in rows:
        print(" | ".join(str(r[k]) for k in header))
    for scene in args.scene:
        sname, sdir = scene.split("=", 1)
        model, params = camera_of(sdir)
        for pol in args.policy:
            pname, flags = pol.split("=", 1)
            if (sname, pname) in done:
                continue
            run_dir = os.path.join(args.out, sname, pname)
            set_args = []
            # Extract flags go through reconstruct's --set STAGE.FLAG=VALUE.
            toks = shlex.split(flags)
            i = 0
            while i < len(toks):
                flag = toks[i].lstrip("-")
                if i + 1 < len(toks) and not toks[i + 1].startswith("--"):
                    set_args += ["--set", f"extract.{flag}={toks[i + 1]}"]
                    i += 2
                else:
                    set_args += ["--set", f"extract.{flag}=true"]
                    i += 1
            with open(os.path.join(args.out, f"{sname}_{pname}.log"), "a") as log:
                rc, wall = run([args.bin, "-q", "reconstruct", os.path.join(sdir, "video.mp4"), "--out", run_dir,
                                "--camera", model, "--camera-params", params, *set_args,
                                *shlex.split(args.extra)], log)
                eval_json = os.path.join(run_dir, "eval_gt.json")
                if rc == 0:
                    rc, _ = run([args.bin, "-q", "eval", "gt", run_dir, "--scene-gt", sdir, "--json", eval_json], log)
            frames = frames_table(os.path.join(run_dir, "frames.csv"))
            reasons = [r["reason"] for r in frames]
            summary = json.load(open(os.path.join(run_dir, "summary.json")))
            ev = json.load(open(eval_json)) if rc == 0 and os.path.exists(eval_json) else {}
            segs = ev.get("segments", [])
            rot = [median(s["trajectory"]["rotation_errors_deg"]) for s in segs]
            row = {
                "scene": sname,
                "policy": pname,
                "flags": flags,
                "rc": rc,
                "decoded": len(frames),
                "kept": sum(1 for r in reasons if r in ("", "kept")),
                "blur": reasons.count("blurred"),
                "motion": reasons.count("too_little_motion"),
                "expo": reasons.count("underexposed") + reasons.count("overexposed"),
                "registered": ev.get("registered_frames", summary.get("num_registered_images", 0)),
                "segments": len(segs),
                "largest": ev.get("largest_segment_frames", 0),
                "coverage": round(coverage(frames, segs), 3),
                "ATE%": round(100 * ev.get("mean_ate_fraction_of_path", float("nan")), 3),
                "rot_p50": round(max(rot), 3) if rot else None,
                "match_s": round(summary.get("stages", {}).get("match_s", 0), 1),
                "map_s": round(summary.get("stages", {}).get("map_s", 0), 1),
                "wall_s": round(wall, 1),
            }
            rows.append(row)
            json.dump(rows, open(json_path, "w"), indent=1)
            print(" | ".join(str(row[k]) for k in header), flush=True)


if __name__ == "__main__":
    sys.exit(main())
