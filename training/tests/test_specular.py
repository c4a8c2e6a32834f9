"""m(I) against its definition and, when the Rust test provides them, against endosfm's own weights."""
import glob
import os
import unittest

import numpy as np
import torch

from training import specular
from training.data import load_gray


def reference(gray_u8):
    """By the definition, in float64: v / 255 > 0.7, 3x3 max filter, direct 9x9 Gaussian (sigma 4)
    sum with reflect-101 indices."""
    h, w = gray_u8.shape
    bright = gray_u8.astype(np.float64) / 255.0 > 0.7
    dil = np.zeros_like(bright)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            sh = np.zeros_like(bright)
            ys = slice(max(0, dy), h + min(0, dy))
            yd = slice(max(0, -dy), h + min(0, -dy))
            xs = slice(max(0, dx), w + min(0, dx))
            xd = slice(max(0, -dx), w + min(0, -dx))
            sh[yd, xd] = bright[ys, xs]
            dil |= sh
    k = np.exp(-((np.arange(9) - 4.0) ** 2) / 32.0)
    k /= k.sum()

    def r101(i, n):
        while i < 0 or i >= n:
            i = -i if i < 0 else 2 * (n - 1) - i
        return i

    out = np.zeros((h, w))
    d = dil.astype(np.float64)
    for y in range(h):
        for x in range(w):
            s = 0.0
            for j in range(9):
                yy = r101(y + j - 4, h)
                for i in range(9):
                    s += k[j] * k[i] * d[yy, r101(x + i - 4, w)]
            out[y, x] = s
    return np.clip(out, 0, 1)


class SpecularMask(unittest.TestCase):
    def test_threshold_is_strict_at_0_7(self):
        g = np.zeros((12, 12), np.uint8)
        g[2, 2] = 178  # 0.698: not specular
        self.assertEqual(specular.weight_from_u8(g).max(), 0.0)
        g[8, 8] = 179  # 0.702: specular
        m = specular.weight_from_u8(g)
        self.assertGreater(m[8, 8], 0.0)
        self.assertEqual(m[0, 0], 0.0)  # more than 4 + 1 pixels away: outside the blur and dilation

    def test_matches_the_definition(self):
        rng = np.random.default_rng(3)
        g = (rng.random((23, 31)) * 200).astype(np.uint8)
        g[rng.random(g.shape) > 0.97] = 250
        g[0, 5] = 255  # highlights on the border exercise reflect-101
        g[22, 30] = 200
        got = specular.weight_from_u8(g)
        want = reference(g)
        self.assertLess(np.abs(got - want).max(), 1e-6)
        self.assertGreater(want.max(), 0.3)

    def test_batch_and_errors(self):
        x = torch.rand(2, 1, 16, 16)
        self.assertEqual(tuple(specular.specularity_weight(x).shape), (2, 1, 16, 16))
        with self.assertRaises(ValueError):
            specular.specularity_weight(torch.rand(1, 3, 16, 16))

    def test_same_as_endosfm(self):
        """Weights written by tests/training_smoke.rs with endosfm_video::specularity_weight: raw
        little-endian f32 next to the frame it was computed from."""
        d = os.environ.get("ENDOSFM_SPECULAR_FIXTURES")
        if not d:
            self.skipTest("ENDOSFM_SPECULAR_FIXTURES not set (tests/training_smoke.rs sets it)")
        pairs = sorted(glob.glob(os.path.join(d, "*.f32")))
        self.assertTrue(pairs, f"no .f32 fixtures in {d}")
        n_spec = 0
        for f in pairs:
            g = load_gray(f[:-4] + ".png")
            rust = np.fromfile(f, dtype="<f4").reshape(g.shape)
            ours = specular.weight_from_u8(g)
            self.assertLess(np.abs(ours - rust).max(), 1e-5, f)
            n_spec += int((rust > 0).sum())
        self.assertGreater(n_spec, 0, "the fixtures hold no specular pixel: the comparison would be vacuous")


if __name__ == "__main__":
    unittest.main()
