"""Before/after comparison of feature models with endosfm's own tools: for every dataset and model,
`endosfm extract` -> `endosfm match` (sequential) -> `endosfm eval matches` (with the scene's
ground-truth model as reference when there is one, and --images for the keypoints on specular
pixels). Writes OUT/<dataset>/<model>/{database.db, metrics.json} and OUT/summary.json.

    python -m training.evaluate --out DIR --model before=models/xfeat.onnx --model after=RUN/model.onnx \\
        --dataset hard=SCENE_DIR --dataset lap=../shared/data/laparoscopy_rvimlab/frames_320x240
    python -m training.evaluate --table OUT/summary.json [OTHER/summary.json ...]
"""
import argparse
import json
import os
import sqlite3
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def camera_args(d):
    """--camera/--camera-params from a rendered scene's gt/camera.json; none for plain folders."""
    p = os.path.join(d, "gt", "camera.json")
    if not os.path.isfile(p):
        return []
    with open(p) as f:
        cam = json.load(f)
    return ["--camera", cam["model"], "--camera-params", ",".join(repr(float(v)) for v in cam["params"])]


def specular_fraction(db):
    """Keypoints on specular pixels (gray > 0.7) over all keypoints, from endosfm's extract statistics."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        cols = [r[1] for r in con.execute("PRAGMA table_info(endosfm_feature_stats)")]
        kp = next(c for c in cols if "keypoint" in c and "specular" not in c)
        sp = next(c for c in cols if "specular" in c and "fraction" not in c)
        n, s = con.execute(f"SELECT SUM({kp}), SUM({sp}) FROM endosfm_feature_stats").fetchone()
    finally:
        con.close()
    return {"keypoints": int(n or 0), "on_specular": int(s or 0), "fraction_on_specular": (s or 0) / n if n else None}


def table(summary):
    """Markdown rows: the paper's metrics per dataset and model (rotation errors need a reference)."""
    f = lambda v, d=1: "–" if v is None else f"{v:.{d}f}"  # noqa: E731
    rows = ["| data | model | features/img | outside S % | inliers/pair | inliers w/o S | grid % | pGT inliers |"
            " rot. err. p50 ° | rot. < 30° % | keypoints on specular % |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for ds, models in summary.items():
        for m, r in models.items():
            a, w, sp = r["all"], r["without_specular"], r["specular"]
            keep = 100 * w["features_per_image"] / a["features_per_image"] if a["features_per_image"] else None
            rot = a["rotation_error_deg"][4] if a["rotation_error_deg"] else None
            frac = 100 * sp["fraction_on_specular"] if sp["fraction_on_specular"] is not None else None
            rows.append(f"| {ds} | {m} | {f(a['features_per_image'], 0)} | {f(keep)} | {f(a['inliers_per_pair'], 0)} | "
                        f"{f(w['inliers_per_pair'], 0)} | {f(a['grid_coverage_pct'])} | {f(a['pgt_inliers_per_pair'], 0)} | "
                        f"{f(rot, 3)} | {f(a['rotation_under_30_pct'])} | {f(frac, 2)} |")
    return "\n".join(rows)


def run(cmd, log):
    t = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    log.write("$ " + " ".join(cmd) + f"\n{r.stderr}\n")
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return time.time() - t


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", action="append", required=True, help="NAME=PATH.onnx")
    ap.add_argument("--dataset", action="append", required=True, help="NAME=DIR (rendered scene or frame folder)")
    ap.add_argument("--endosfm", default=os.path.join(ROOT, "target", "release", "endosfm"))
    ap.add_argument("--threads", default="2")
    ap.add_argument("--overlap", default="5")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--table"]:
        # python -m training.evaluate --table SUMMARY.json ...: the markdown table of earlier runs.
        merged = {}
        for path in argv[1:]:
            with open(path) as f:
                for ds, models in json.load(f).items():
                    merged.setdefault(ds, {}).update(models)
        print(table(merged))
        return 0
    a = ap.parse_args(argv)
    summary = {}
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "commands.log"), "a") as log:
        for ds in a.dataset:
            dname, ddir = ds.split("=", 1)
            images = os.path.join(ddir, "images") if os.path.isdir(os.path.join(ddir, "images")) else ddir
            ref = os.path.join(ddir, "sparse", "0")
            for m in a.model:
                mname, mpath = m.split("=", 1)
                out = os.path.join(a.out, dname, mname)
                os.makedirs(out, exist_ok=True)
                db = os.path.join(out, "database.db")
                for f in (db, os.path.join(out, "frames.csv")):
                    if os.path.exists(f):
                        os.remove(f)
                g = [a.endosfm, "--threads", a.threads, "-q"]
                te = run(g + ["extract", images, "--database", db, "--model", mpath, "--keep-all-frames"] + camera_args(ddir), log)
                tm = run(g + ["match", "--database", db, "--overlap", a.overlap], log)
                ev = g + ["eval", "matches", db, "--images", images, "--format", "json", "--output", os.path.join(out, "metrics.json")]
                if os.path.isdir(ref):
                    ev += ["--reference", ref]
                run(ev, log)
                with open(os.path.join(out, "metrics.json")) as f:
                    metrics = json.load(f)
                metrics["specular"] = specular_fraction(db)
                metrics["seconds"] = {"extract": round(te, 1), "match": round(tm, 1)}
                summary.setdefault(dname, {})[mname] = metrics
                print(f"{dname} / {mname}: done", file=sys.stderr, flush=True)
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
