"""Training pairs from endosfm frames: random 256x256 crops, SuperPoint-style homographic warps, and
(for rendered scenes) pairs of real frames with exact correspondences from depth and poses."""
import csv
import json
import math
import os

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def to_gray_u8(img):
    """8-bit gray as endosfm's video stage makes it from RGB: (77 R + 150 G + 29 B + 128) >> 8."""
    a = np.asarray(img)
    if a.ndim == 2:
        return a.astype(np.uint8) if a.dtype == np.uint8 else np.clip(a, 0, 255).astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"only 8-bit images are supported, got {a.dtype}")
    rgb = a[..., :3].astype(np.uint32)
    return ((77 * rgb[..., 0] + 150 * rgb[..., 1] + 29 * rgb[..., 2] + 128) >> 8).astype(np.uint8)


def load_gray(path):
    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "RGB", "RGBA", "P", "I;16"):
                im = im.convert("RGB")
            if im.mode == "P":
                im = im.convert("RGB")
            return to_gray_u8(np.asarray(im))
    except OSError as e:
        raise ValueError(f"{path}: not a readable image ({e})") from e


def frame_files(directory):
    """The frames of a folder: DIR/images/* for a rendered scene (`endosfm scene render`), else DIR/*."""
    if not os.path.isdir(directory):
        raise ValueError(f"--frames {directory}: not a directory")
    d = os.path.join(directory, "images") if os.path.isdir(os.path.join(directory, "images")) else directory
    files = sorted(os.path.join(d, f) for f in os.listdir(d) if f.lower().endswith(IMAGE_EXT))
    if not files:
        raise ValueError(f"--frames {directory}: no images ({', '.join(IMAGE_EXT)}) in {d}")
    return d, files


def sample_homography(rng, size, max_angle=math.pi / 4, scale=(0.8, 1.25), perspective=0.1, shift=0.15):
    """A random homography between two size x size crops (pixel coordinates, centres at integers),
    composed like SuperPoint's training warps: perspective corner jitter, scale, in-plane rotation,
    translation, all about the crop centre. Returns H (3x3, float64) mapping I to I'."""
    c = (size - 1) / 2.0
    src = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    dst = src + rng.uniform(-perspective, perspective, size=(4, 2))
    s = math.exp(rng.uniform(math.log(scale[0]), math.log(scale[1])))
    a = rng.uniform(-max_angle, max_angle)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = (dst @ R.T) * s + rng.uniform(-shift, shift, size=2) * 2
    src = src * c + c
    dst = dst * c + c
    return homography_dlt(src, dst)


def homography_dlt(src, dst):
    A = []
    for (x, y), (u, v) in zip(src, dst):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.asarray(A))
    H = vt[-1].reshape(3, 3)
    return H / H[2, 2]


def apply_h(H, pts):
    """pts [N, 2] (x, y) -> [N, 2] through the homography H (torch or numpy float64)."""
    p = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(H).T
    return p[:, :2] / p[:, 2:3]


def _grid(xs, ys, w, h):
    """Pixel coordinates -> grid_sample's normalised coordinates (align_corners=False)."""
    return torch.stack([(2 * xs + 1) / w - 1, (2 * ys + 1) / h - 1], dim=-1)


class FramePool:
    """All frames of some folders in memory as 8-bit gray, with optional rendered-scene ground truth."""

    def __init__(self, dirs, min_side=256):
        self.frames, self.names, self.scene = [], [], []
        self.scenes = []
        for d in dirs:
            img_dir, files = frame_files(d)
            gt = SceneTruth.open(d)
            si = len(self.scenes)
            self.scenes.append(gt)
            for f in files:
                g = load_gray(f)
                if min(g.shape) < min_side:
                    raise ValueError(f"{f}: {g.shape[1]}x{g.shape[0]} is smaller than the {min_side}-pixel crops")
                self.frames.append(g)
                self.names.append(f)
                self.scene.append(si)
        self.index_in_scene = {}
        for i, (s, n) in enumerate(zip(self.scene, self.names)):
            self.index_in_scene[(s, os.path.basename(n))] = i

    def __len__(self):
        return len(self.frames)


def random_crop(rng, gray, size, scale_range=(0.5, 1.0), max_dark=0.3, tries=20):
    """A scale and crop offset (in the resized frame) whose crop is mostly inside the image circle."""
    h, w = gray.shape
    for _ in range(tries):
        s = rng.uniform(*scale_range)
        s = max(s, size / min(h, w))
        rh, rw = int(round(h * s)), int(round(w * s))
        y0 = int(rng.integers(0, rh - size + 1))
        x0 = int(rng.integers(0, rw - size + 1))
        # Darkness on the unresized frame is a good enough test.
        sy0, sx0, ss = int(y0 / s), int(x0 / s), int(size / s)
        patch = gray[sy0:sy0 + ss, sx0:sx0 + ss]
        if (patch < 8).mean() <= max_dark:
            return s, x0, y0
    return s, x0, y0


def resized(gray_u8, s):
    t = torch.from_numpy(gray_u8.astype(np.float32) / 255.0)[None, None]
    if abs(s - 1.0) < 1e-9:
        return t
    h, w = gray_u8.shape
    return F.interpolate(t, (int(round(h * s)), int(round(w * s))), mode="bilinear", align_corners=False, antialias=True)


def homographic_pair(rng, gray_u8, size=256):
    """I, I' (each [1, size, size] in [0, 1]), valid' (1 where I' saw the frame) and H (I -> I')."""
    s, x0, y0 = random_crop(rng, gray_u8, size)
    big = resized(gray_u8, s)
    img = big[0, :, y0:y0 + size, x0:x0 + size]
    H = sample_homography(rng, size)
    Hinv = np.linalg.inv(H)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    src = apply_h(Hinv, np.stack([xs.ravel(), ys.ravel()], 1))
    sx = torch.from_numpy(src[:, 0] + x0).float().view(size, size)
    sy = torch.from_numpy(src[:, 1] + y0).float().view(size, size)
    bh, bw = big.shape[-2:]
    grid = _grid(sx, sy, bw, bh)[None]
    warped = F.grid_sample(big, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    valid = ((sx >= 0) & (sx <= bw - 1) & (sy >= 0) & (sy <= bh - 1)).float()[None]
    return img.contiguous(), warped, valid, H


class SceneTruth:
    """Ground truth of a folder written by `endosfm scene render` (gt/camera.json, gt/poses.csv, depth/)."""

    def __init__(self, root, camera, poses):
        self.root, self.camera, self.poses = root, camera, poses

    @staticmethod
    def open(d):
        cam, poses = os.path.join(d, "gt", "camera.json"), os.path.join(d, "gt", "poses.csv")
        if not (os.path.isfile(cam) and os.path.isfile(poses)):
            return None
        with open(cam) as f:
            camera = json.load(f)
        table = {}
        with open(poses) as f:
            # frame,name,time_s,qw,qx,qy,qz,tx,ty,tz; the header line is a '#' comment.
            for n, row in enumerate(csv.reader(f), 1):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                if len(row) != 10:
                    raise ValueError(f"{poses}:{n}: expected 10 columns, found {len(row)}")
                v = [float(x) for x in row[3:]]
                table[row[1]] = (quat_to_r(v[:4]), np.array(v[4:]))
        return SceneTruth(d, camera, table)

    def intrinsics(self):
        m, p = self.camera["model"], self.camera["params"]
        if m == "PINHOLE":
            return p[0], p[1], p[2], p[3]
        if m == "SIMPLE_PINHOLE":
            return p[0], p[0], p[1], p[2]
        raise ValueError(
            f"{self.root}: ground-truth correspondences support PINHOLE/SIMPLE_PINHOLE scenes, not {m} "
            "(train this scene with homographic pairs instead)"
        )

    def depth_mm(self, name):
        p = os.path.join(self.root, "depth", name)
        with Image.open(p) as im:
            d = np.asarray(im).astype(np.float64)
        unit = float(self.camera.get("depth_unit_mm", 0.01))
        out = d * unit
        out[d == 0] = np.nan
        out[d >= 65535] = np.nan
        return out


def quat_to_r(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def gt_correspondences(truth, name_a, name_b, pts_a, depth_tol=0.02):
    """Exact correspondences between two rendered frames: pixels pts_a [N, 2] of frame A (full
    resolution, centres at integers) -> pixels of frame B, and a mask of those visible in B (in the
    image, depth consistent within depth_tol relative: not occluded)."""
    fx, fy, cx, cy = truth.intrinsics()
    da, db = truth.depth_mm(name_a), truth.depth_mm(name_b)
    h, w = da.shape
    xi = np.clip(np.round(pts_a[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(pts_a[:, 1]).astype(int), 0, h - 1)
    z = da[yi, xi]
    # COLMAP's pixel convention puts the centre of pixel (0, 0) at (0.5, 0.5).
    X = np.stack([(pts_a[:, 0] + 0.5 - cx) / fx * z, (pts_a[:, 1] + 0.5 - cy) / fy * z, z], 1)
    Ra, ta = truth.poses[name_a]
    Rb, tb = truth.poses[name_b]
    world = (X - ta) @ Ra  # R^T (X - t)
    Xb = world @ Rb.T + tb
    zb = Xb[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = fx * Xb[:, 0] / zb + cx - 0.5
        v = fy * Xb[:, 1] / zb + cy - 0.5
    ok = np.isfinite(z) & (zb > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    ub = np.clip(np.round(np.nan_to_num(u)).astype(int), 0, w - 1)
    vb = np.clip(np.round(np.nan_to_num(v)).astype(int), 0, h - 1)
    zseen = db[vb, ub]
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(zseen) & (np.abs(zseen - zb) <= depth_tol * zb)
    return np.stack([u, v], 1), ok


def gt_pair(rng, pool, index, size=256, max_gap=3):
    """I (frame t), I' (frame t + k, same crop) and the exact correspondences of I's cell centres.
    Returns (I, I', valid', pts_a [N, 2] crop pixels, pts_b [N, 2] crop pixels), or None when the
    frame has no partner or too few visible correspondences."""
    s_i = pool.scene[index]
    truth = pool.scenes[s_i]
    name_a = os.path.basename(pool.names[index])
    base = os.path.splitext(name_a)[0]
    prefix, digits = base.rstrip("0123456789"), base[len(base.rstrip("0123456789")):]
    if not digits:
        return None
    k = int(rng.integers(1, max_gap + 1)) * (1 if rng.random() < 0.5 else -1)
    # The other direction when the first runs off either end of the sequence.
    for kk in (k, -k):
        name_b = f"{prefix}{int(digits) + kk:0{len(digits)}d}{os.path.splitext(name_a)[1]}"
        j = pool.index_in_scene.get((s_i, name_b))
        if j is not None:
            break
    if j is None or name_b not in truth.poses or name_a not in truth.poses:
        return None
    ga, gb = pool.frames[index], pool.frames[j]
    s, x0, y0 = random_crop(rng, ga, size)
    ia = resized(ga, s)[0, :, y0:y0 + size, x0:x0 + size].contiguous()
    ib = resized(gb, s)[0, :, y0:y0 + size, x0:x0 + size].contiguous()
    cells = (np.stack(np.meshgrid(np.arange(size // 8), np.arange(size // 8)), -1).reshape(-1, 2) * 8 + 3.5)
    full = (cells + [x0, y0] + 0.5) / s - 0.5  # crop pixel -> full-resolution pixel
    fb, ok = gt_correspondences(truth, name_a, name_b, full)
    pb = (fb + 0.5) * s - 0.5 - [x0, y0]
    ok &= (pb[:, 0] >= 0) & (pb[:, 0] <= size - 1) & (pb[:, 1] >= 0) & (pb[:, 1] <= size - 1)
    if ok.sum() < 16:
        return None
    valid = torch.ones(1, size, size)
    return ia, ib, valid, cells[ok], pb[ok]
