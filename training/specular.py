"""The specularity mask m(I) of E-SuperPoint (Barbed et al.), the same weights as the Rust
`endosfm_video::specularity_weight`: gray > 0.7 (strict; gray level 179 and above on 8 bits),
3x3 dilation, 9x9 Gaussian blur with sigma 4, reflect-101 borders, clamped to [0, 1]."""
import math

import numpy as np
import torch
import torch.nn.functional as F

THRESHOLD = 0.7
KERNEL = 9
SIGMA = 4.0


def gaussian_kernel(size=KERNEL, sigma=SIGMA):
    r = size // 2
    k = torch.tensor([math.exp(-((i - r) ** 2) / (2 * sigma * sigma)) for i in range(size)], dtype=torch.float64)
    return k / k.sum()


def specular_pixels(gray, threshold=THRESHOLD):
    """gray: tensor [B, 1, H, W] in [0, 1]. 1.0 where a 3x3 neighbour (inside the image) is > threshold."""
    bright = (gray > threshold).to(gray.dtype)
    # Max filter: padding with -inf-like zeros is the same as ignoring outside pixels for a binary map.
    return F.max_pool2d(bright, 3, stride=1, padding=1)


def specularity_weight(gray, threshold=THRESHOLD, size=KERNEL, sigma=SIGMA):
    """m(I) for a batch of gray images [B, 1, H, W] in [0, 1]; no gradient flows (it is a label)."""
    if gray.dim() != 4 or gray.shape[1] != 1:
        raise ValueError(f"specularity_weight expects [B, 1, H, W], got {list(gray.shape)}")
    with torch.no_grad():
        spec = specular_pixels(gray, threshold)
        k = gaussian_kernel(size, sigma).to(gray.dtype)
        r = size // 2
        h, w = spec.shape[-2:]
        if h <= r or w <= r:
            raise ValueError(f"image {w}x{h} is too small for the {size}x{size} blur")
        # reflect-101 (OpenCV's default, like the Rust code) is torch's "reflect" padding.
        x = F.pad(spec, (r, r, 0, 0), mode="reflect")
        x = F.conv2d(x, k.view(1, 1, 1, size))
        x = F.pad(x, (0, 0, r, r), mode="reflect")
        x = F.conv2d(x, k.view(1, 1, size, 1))
        return x.clamp(0.0, 1.0)


def weight_from_u8(gray_u8):
    """m(I) of an 8-bit gray numpy image [H, W], as float32 [H, W] (for checks against Rust)."""
    g = torch.from_numpy(np.asarray(gray_u8, dtype=np.float32) / 255.0)[None, None]
    return specularity_weight(g.double())[0, 0].float().numpy()
