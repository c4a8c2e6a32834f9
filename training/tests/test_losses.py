"""Losses, pseudo-labels and warps on inputs whose values are known exactly."""
import math
import unittest

import numpy as np
import torch
import torch.nn.functional as F

from training import data, losses


def one_hot_logits(h8, w8, cells):
    """Logits that put (almost) all probability of each cell on the given class (default dustbin)."""
    x = torch.full((1, 65, h8, w8), -30.0)
    x[:, 64] = 30.0
    for (i, j), c in cells.items():
        x[0, :, i, j] = -30.0
        x[0, c, i, j] = 30.0
    return x


class Specularity(unittest.TestCase):
    def test_exact_value(self):
        # One keypoint at pixel (x=10, y=5): cell (0, 1), class 5 * 8 + 2.
        x = one_hot_logits(2, 2, {(0, 1): 5 * 8 + 2})
        m = torch.zeros(1, 1, 16, 16)
        m[0, 0, 5, 10] = 0.5
        m[0, 0, 0, 0] = 1.5
        self.assertAlmostEqual(float(losses.specularity_loss(x, m)), 0.5 / 2.0, places=6)

    def test_zero_without_specularity(self):
        x = torch.randn(2, 65, 4, 4)
        self.assertEqual(float(losses.specularity_loss(x, torch.zeros(2, 1, 32, 32))), 0.0)

    def test_gradient_lowers_specular_mass(self):
        torch.manual_seed(0)
        x = torch.randn(1, 65, 4, 4, requires_grad=True)
        m = torch.zeros(1, 1, 32, 32)
        m[0, 0, 8:16, 8:16] = 1.0
        before = float(losses.specularity_loss(x, m))
        losses.specularity_loss(x, m).backward()
        with torch.no_grad():
            after = float(losses.specularity_loss(x - 10.0 * x.grad, m))
        self.assertLess(after, before)


class Labels(unittest.TestCase):
    def test_heatmap_layout(self):
        x = one_hot_logits(2, 3, {(1, 2): 3 * 8 + 6})
        p = losses.heatmap(x)[0]
        self.assertEqual(tuple(p.shape), (16, 24))
        y, xx = np.unravel_index(int(p.argmax()), p.shape)
        self.assertEqual((int(xx), int(y)), (2 * 8 + 6, 1 * 8 + 3))

    def test_nms_threshold_top_k(self):
        p = torch.zeros(40, 40)
        p[10, 10], p[12, 13], p[30, 30], p[5, 35], p[20, 20] = 0.5, 0.4, 0.3, 0.2, 0.01
        pts, s = losses.nms_points(p, 0.015, nms=9, top_k=600)
        # (13, 12) is within 4 pixels of the stronger (10, 10); 0.01 is under the threshold.
        self.assertEqual(pts.tolist(), [[10, 10], [30, 30], [35, 5]])
        pts, _ = losses.nms_points(p, 0.015, nms=9, top_k=2)
        self.assertEqual(pts.tolist(), [[10, 10], [30, 30]])

    def test_cell_labels_and_detector_loss(self):
        pts = torch.tensor([[10, 5], [11, 6], [0, 0]])
        lab = losses.cell_labels(pts, 2, 2, torch.tensor([0.2, 0.9, 0.5]))
        self.assertEqual(lab.tolist(), [[0, 6 * 8 + 3], [64, 64]])  # the stronger point wins its cell
        x = torch.randn(1, 65, 2, 2)
        want = -np.mean([float(F.log_softmax(x[0, :, i, j], 0)[lab[i, j]]) for i in range(2) for j in range(2)])
        self.assertAlmostEqual(float(losses.detector_loss(x, lab[None])), want, places=5)
        valid = torch.ones(1, 1, 16, 16)
        valid[0, 0, 15, 15] = 0
        ig = losses.ignore_invalid_cells(lab[None], valid)
        self.assertEqual(ig[0].tolist(), [[0, 51], [64, -100]])


class Descriptors(unittest.TestCase):
    def test_sparse_loss_exact(self):
        da = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        db = torch.tensor([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)]])
        # positives: 1 - 1 = 0, 1 - 0.7071; negatives: d0.d'1 = 0.7071 - 0.2, d1.d'0 = 0 -> 0.
        want = (1 - math.sqrt(0.5)) / 2 + (math.sqrt(0.5) - 0.2) / 2
        self.assertAlmostEqual(float(losses.sparse_descriptor_loss(da, db)), want, places=6)

    def test_dual_softmax(self):
        d = F.normalize(torch.randn(8, 16), dim=1)
        good, correct = losses.dual_softmax_loss(d, d)
        bad, _ = losses.dual_softmax_loss(d, d.flip(0))
        self.assertLess(float(good), float(bad))
        self.assertEqual(correct.tolist(), [1.0] * 8)

    def test_sample_descriptors_at_cell_centres(self):
        desc = torch.randn(4, 3, 5)
        pts = torch.tensor([[8 * 2 + 3.5, 8 * 1 + 3.5]])
        got = losses.sample_descriptors(desc, pts, (24, 40))
        self.assertLess(float((got[0] - F.normalize(desc[:, 1, 2], dim=0)).abs().max()), 1e-6)


class Warps(unittest.TestCase):
    def test_dlt_recovers_homography(self):
        H = np.array([[1.1, 0.05, 3.0], [-0.02, 0.95, -4.0], [1e-4, -2e-4, 1.0]])
        src = np.array([[0, 0], [100, 0], [100, 80], [0, 80]], float)
        self.assertLess(np.abs(data.homography_dlt(src, data.apply_h(H, src)) - H).max(), 1e-9)

    def test_homographic_pair_is_consistent(self):
        rng = np.random.default_rng(5)
        yy, xx = np.mgrid[0:300, 0:320]
        frame = (127 + 100 * np.sin(xx / 9.0) * np.cos(yy / 13.0)).astype(np.uint8)
        ia, ib, valid, H = data.homographic_pair(rng, frame, 64)
        # I'(H p) = I(p) where both are inside (bilinear on a smooth image: small differences).
        pts = np.stack(np.meshgrid(np.arange(8, 56, 4), np.arange(8, 56, 4)), -1).reshape(-1, 2).astype(float)
        q = data.apply_h(H, pts)
        ok = (q[:, 0] > 1) & (q[:, 0] < 62) & (q[:, 1] > 1) & (q[:, 1] < 62)
        self.assertGreater(ok.sum(), 20)
        grid = torch.from_numpy(np.stack([(2 * q[ok, 0] + 1) / 64 - 1, (2 * q[ok, 1] + 1) / 64 - 1], -1)).float()
        sampled = F.grid_sample(ib[None], grid[None, None], align_corners=False)[0, 0, 0].numpy()
        orig = ia[0].numpy()[pts[ok, 1].astype(int), pts[ok, 0].astype(int)]
        self.assertLess(np.abs(sampled - orig).max(), 0.05)
        self.assertEqual(ia.shape, (1, 64, 64))

    def test_gray_conversion(self):
        rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [200, 100, 50]]], np.uint8)
        self.assertEqual(data.to_gray_u8(rgb).tolist(), [[77, 149, 29, (77 * 200 + 150 * 100 + 29 * 50 + 128) >> 8]])


class GroundTruth(unittest.TestCase):
    def test_identity_and_translation(self):
        """A fronto-parallel wall at 50 mm; camera B is shifted 5 mm along x: pixels move by f * 5 / 50."""

        class T(data.SceneTruth):
            def depth_mm(self, name):
                return np.full((64, 64), 50.0)

        cam = {"model": "PINHOLE", "params": [100.0, 100.0, 32.0, 32.0], "depth_unit_mm": 0.01}
        poses = {"a": (np.eye(3), np.zeros(3)), "b": (np.eye(3), np.array([-5.0, 0.0, 0.0]))}
        t = T("synthetic", cam, poses)
        pts = np.array([[20.0, 30.0], [50.0, 10.0]])
        pb, ok = data.gt_correspondences(t, "a", "b", pts)
        self.assertEqual(ok.tolist(), [True, True])
        self.assertLess(np.abs(pb - (pts - [10.0, 0.0])).max(), 1e-9)
        pb, ok = data.gt_correspondences(t, "a", "a", pts)
        self.assertLess(np.abs(pb - pts).max(), 1e-9)
        cam2 = dict(cam, model="OPENCV_FISHEYE")
        with self.assertRaises(ValueError):
            T("synthetic", cam2, poses).intrinsics()


if __name__ == "__main__":
    unittest.main()
