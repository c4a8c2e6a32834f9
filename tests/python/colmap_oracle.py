"""pycolmap 4.2.1 / plyfile oracle for endosfm-colmap's tests (crates/colmap/tests/pycolmap_oracle.rs).

Subcommands (all write JSON or exit non-zero with a message on stderr):
  dump-db DB OUT.json          what pycolmap reads from a database (opened in place: pass a copy)
  synth-db DB OUT.json         pycolmap.synthesize_dataset into DB, then dump-db
  map DB IMAGE_DIR OUT_DIR     pycolmap.incremental_mapping; prints a JSON summary
  synth-model DIR              a synthetic reconstruction written to DIR/bin (binary) and DIR/txt (text)
  compare-models A B           pycolmap reads both; cameras, poses, 2D points, tracks and points must agree
  dump-model DIR OUT.json      what pycolmap reads from a model
  read-ply FILE OUT.json       what plyfile reads from a PLY file
"""
import json
import sys

import numpy as np


def rigid(r):
    q = r.rotation.quat  # pycolmap order: x, y, z, w
    return {"qvec": [float(q[3]), float(q[0]), float(q[1]), float(q[2])], "tvec": [float(v) for v in r.translation]}


def mat(m):
    return None if m is None else [[float(v) for v in row] for row in np.asarray(m)]


def cam(c):
    if c is None:
        return None
    return {"camera_id": int(c.camera_id), "model": int(c.model.value), "width": int(c.width), "height": int(c.height),
            "params": [float(p) for p in c.params], "prior": bool(c.has_prior_focal_length)}


def tvg(g):
    return {"config": int(g.config), "inliers": np.asarray(g.inlier_matches).astype(int).tolist(), "F": mat(g.F), "E": mat(g.E),
            "H": mat(g.H), "pose": None if g.cam2_from_cam1 is None else rigid(g.cam2_from_cam1),
            "camera1": cam(g.camera1), "camera2": cam(g.camera2)}


def dump_db(path, out):
    import pycolmap
    db = pycolmap.Database.open(path)
    images = db.read_all_images()
    ids = sorted(int(i.image_id) for i in images)
    res = {"cameras": [cam(c) for c in db.read_all_cameras()],
           "images": [{"image_id": int(i.image_id), "name": i.name, "camera_id": int(i.camera_id)} for i in images],
           "num_rigs": int(db.num_rigs()), "num_frames": int(db.num_frames()),
           "keypoints": {}, "descriptors": {}, "matches": [], "two_view_geometries": []}
    for i in ids:
        if db.exists_keypoints(i):
            k = db.read_keypoints(i)
            res["keypoints"][str(i)] = {"cols": int(k.shape[1]) if k.ndim == 2 else 0, "data": [float(v) for v in k.reshape(-1)]}
        if db.exists_descriptors(i):
            d = db.read_descriptors(i)
            a = np.asarray(d.data)
            res["descriptors"][str(i)] = {"type": int(d.type.value), "rows": int(a.shape[0]), "cols": int(a.shape[1]),
                                          "dtype": str(a.dtype), "hex": a.tobytes().hex()}
    for a in ids:
        for b in ids:
            if a == b:
                continue
            if db.exists_matches(a, b):
                res["matches"].append({"pair": [a, b], "matches": np.asarray(db.read_matches(a, b)).astype(int).tolist()})
            if db.exists_two_view_geometry(a, b):
                res["two_view_geometries"].append({"pair": [a, b], "geometry": tvg(db.read_two_view_geometry(a, b))})
    db.close()
    with open(out, "w") as f:
        json.dump(res, f)


def synth_options():
    import pycolmap
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 2
    o.num_cameras_per_rig = 1
    o.num_frames_per_rig = 3
    o.num_points3D = 60
    o.camera_model_id = pycolmap.CameraModelId.OPENCV_FISHEYE
    o.camera_params = [717.21, 717.48, 735.36, 552.80, -0.13893, -0.0012396, 0.00091258, -4.07e-5]
    o.camera_width = 1440
    o.camera_height = 1080
    o.two_view_geometry_has_relative_pose = True
    return o


def synth_db(path, out):
    import pycolmap
    db = pycolmap.Database.open(path)
    pycolmap.synthesize_dataset(synth_options(), db)
    db.close()
    dump_db(path, out)


def run_map(db, image_dir, out_dir):
    import pycolmap
    opts = pycolmap.IncrementalPipelineOptions()
    opts.mapper.init_min_tri_angle = 4.0
    opts.mapper.init_max_forward_motion = 1.0
    opts.min_model_size = 3
    recs = pycolmap.incremental_mapping(db, image_dir, out_dir, options=opts)
    summary = [{"registered": int(r.num_reg_images()), "points": int(r.num_points3D()),
                "mean_reprojection_error": float(r.compute_mean_reprojection_error())} for r in recs.values()]
    print(json.dumps(summary))


def synth_model(d):
    import os
    import pycolmap
    o = synth_options()
    o.num_rigs = 1
    o.num_cameras_per_rig = 2
    db = pycolmap.Database.open(os.path.join(d, "synth.db"))
    rec = pycolmap.synthesize_dataset(o, db)
    db.close()
    # Colours and errors so that every field is exercised.
    for i, pid in enumerate(sorted(rec.points3D.keys())):
        p = rec.points3D[pid]
        p.color = np.array([i % 256, (7 * i) % 256, 255 - i % 256], dtype=np.uint8)
        p.error = 0.1 * i + 1.0 / 3.0
    for sub, write in (("bin", rec.write_binary), ("txt", rec.write_text)):
        os.makedirs(os.path.join(d, sub), exist_ok=True)
        write(os.path.join(d, sub))


def model_dict(path):
    import pycolmap
    rec = pycolmap.Reconstruction(path)
    return {
        "cameras": {str(k): cam(c) for k, c in rec.cameras.items()},
        "images": {str(k): {"name": im.name, "camera_id": int(im.camera_id), "pose": rigid(im.cam_from_world()),
                            "points2D": [[float(p.xy[0]), float(p.xy[1]), int(p.point3D_id) if p.has_point3D() else -1]
                                         for p in im.points2D]}
                   for k, im in rec.images.items() if im.has_pose},
        "points3D": {str(k): {"xyz": [float(v) for v in p.xyz], "color": [int(v) for v in p.color], "error": float(p.error),
                              "track": [[int(e.image_id), int(e.point2D_idx)] for e in p.track.elements]}
                     for k, p in rec.points3D.items()},
        "num_rigs": int(rec.num_rigs()), "num_frames": int(rec.num_frames()),
    }


def close(a, b, path=""):
    if isinstance(a, dict):
        if set(a) != set(b):
            raise AssertionError(f"{path}: keys differ: {sorted(set(a) ^ set(b))[:5]}")
        for k in a:
            close(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        if len(a) != len(b):
            raise AssertionError(f"{path}: lengths {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        # Poses of non-reference rig sensors are composed from frames; 1e-12 covers that rounding.
        if abs(a - b) > 1e-12 * max(1.0, abs(a)):
            raise AssertionError(f"{path}: {a!r} != {b!r}")
    elif a != b:
        raise AssertionError(f"{path}: {a!r} != {b!r}")


def compare_models(a, b):
    close(model_dict(a), model_dict(b))
    print("models agree")


def dump_model(d, out):
    with open(out, "w") as f:
        json.dump(model_dict(d), f)


def read_ply(path, out):
    from plyfile import PlyData
    ply = PlyData.read(path)
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    res = {"format": "ascii" if ply.text else {"<": "binary_little_endian", ">": "binary_big_endian"}[ply.byte_order], "count": int(v.count), "properties": names,
           "types": [str(v.data.dtype[n]) for n in names],
           "xyz": [[float(v[c][i]) for c in ("x", "y", "z")] for i in range(v.count)]}
    if "nx" in names:
        res["normals"] = [[float(v[c][i]) for c in ("nx", "ny", "nz")] for i in range(v.count)]
    if "red" in names:
        res["colors"] = [[int(v[c][i]) for c in ("red", "green", "blue")] for i in range(v.count)]
    with open(out, "w") as f:
        json.dump(res, f)


def main():
    cmd, args = sys.argv[1], sys.argv[2:]
    {"dump-db": dump_db, "synth-db": synth_db, "map": run_map, "synth-model": synth_model,
     "compare-models": compare_models, "dump-model": dump_model, "read-ply": read_ply}[cmd](*args)


if __name__ == "__main__":
    main()
