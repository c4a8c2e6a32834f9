"""ONNX export with exactly the I/O endosfm reads (docs/MODELS.md):
- xfeat: `image` [1, 1, H, W] -> `feats`, `keypoints`, `heatmap` (the graph of models/xfeat.onnx:
  scripts/models/export_xfeat.py's ExportXFeat, legacy exporter, opset 17);
- superpoint: `image` [1, 1, H, W] -> `semi` [1, 65, H/8, W/8], `desc` [1, 256, H/8, W/8].

    python -m training.export --checkpoint OUT/checkpoint.pt --out model.onnx
"""
import argparse
import hashlib
import json
import sys

import numpy as np
import torch

OUTPUTS = {"xfeat": ["feats", "keypoints", "heatmap"], "superpoint": ["semi", "desc"]}


def export_onnx(model, path, meta=None, check=True):
    """Writes model (a models.*Model) to path and checks ONNX Runtime against PyTorch; returns the
    largest absolute difference per output."""
    from export_xfeat import synthetic_frame  # on sys.path through training.models

    arch = model.arch
    module = model.export_module().eval()
    names = OUTPUTS[arch]
    dummy = torch.from_numpy(synthetic_frame(256, 320, 1))[None, None]
    axes = {"image": {2: "height", 3: "width"}}
    for n in names:
        axes[n] = {2: "height_8", 3: "width_8"}
    with torch.no_grad():
        torch.onnx.export(module, (dummy,), path, input_names=["image"], output_names=names,
                          dynamic_axes=axes, opset_version=17, do_constant_folding=True, dynamo=False)
    import onnx

    m = onnx.load(path)
    onnx.checker.check_model(m)
    for k, v in {"endosfm.arch": arch, **(meta or {})}.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    m.producer_name = "endosfm training/export.py"
    onnx.save(m, path)
    diffs = {}
    if check:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        x = synthetic_frame(224, 288, 2)[None, None]
        with torch.no_grad():
            ref = [r.numpy() for r in module(torch.from_numpy(x))]
        got = sess.run(None, {"image": x})
        for n, r, g in zip(names, ref, got):
            d = float(np.abs(r - g).max())
            diffs[n] = d
            if d > 1e-3 * max(1.0, float(np.abs(r).max())):
                raise RuntimeError(f"ONNX Runtime differs from PyTorch on {n} by {d}")
    return diffs


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv=None):
    from . import models

    ap = argparse.ArgumentParser(prog="python -m training.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="checkpoint.pt written by training.finetune")
    ap.add_argument("--out", required=True, help="output .onnx")
    ap.add_argument("--xfeat-wheel", default=models.DEFAULT_WHEEL)
    a = ap.parse_args(argv)
    try:
        ck = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
        arch = ck["arch"]
        model, _ = models.build(arch, None if arch == "superpoint" else None, wheel=a.xfeat_wheel)
        model.net.load_state_dict(ck["model"])
    except (OSError, KeyError, RuntimeError, ValueError) as e:
        print(f"training.export: error: {a.checkpoint}: {e}", file=sys.stderr)
        return 1
    diffs = export_onnx(model, a.out, {"endosfm.training_iteration": ck["iteration"]})
    print(json.dumps({"onnx": a.out, "arch": arch, "iteration": ck["iteration"], "max_abs_diff_ort_vs_torch": diffs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
