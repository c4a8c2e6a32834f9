"""Losses of E-SuperPoint (Barbed et al.) and the XFeat adaptation, written from the papers' equations.

Notation: X = 65-channel detector logits per 8x8 cell (channel 64 = dustbin), softmd = softmax over
channels, d2s = depth to space (channel dy*8 + dx -> pixel (8i + dy, 8j + dx), i.e. pixel_shuffle).
"""
import torch
import torch.nn.functional as F

DUSTBIN = 64


def heatmap(logits):
    """d2s(softmd(X))[:, 0]: per-pixel keypoint probability [B, H, W]."""
    return F.pixel_shuffle(F.softmax(logits, dim=1)[:, :DUSTBIN], 8)[:, 0]


def specularity_loss(logits, mask, eps=1e-10):
    """L_s(X, I) = sum(m(I) * d2s(softmd(X))) / (eps + sum(m(I))), per image, averaged over the batch.
    mask: m(I) [B, 1, H, W]."""
    p = heatmap(logits)
    m = mask[:, 0]
    return ((m * p).sum(dim=(1, 2)) / (eps + m.sum(dim=(1, 2)))).mean()


def nms_points(prob, threshold, nms=9, top_k=600, valid=None):
    """Pseudo-label points of one probability map [H, W]: above threshold, local maxima over nms x nms
    windows, the top_k strongest. Returns (points [N, 2] as (x, y) long, scores [N])."""
    p = prob if valid is None else prob * valid
    p = torch.where(p >= threshold, p, torch.zeros_like(p))
    mx = F.max_pool2d(p[None, None], nms, stride=1, padding=nms // 2)[0, 0]
    keep = (p == mx) & (p > 0)
    ys, xs = torch.nonzero(keep, as_tuple=True)
    s = p[ys, xs]
    order = torch.argsort(s, descending=True, stable=True)[:top_k]
    return torch.stack([xs[order], ys[order]], 1), s[order]


def cell_labels(points, h8, w8, scores=None):
    """65-way class per cell [h8, w8]: the position dy*8 + dx of the cell's (strongest) point, else the
    dustbin."""
    lab = torch.full((h8, w8), DUSTBIN, dtype=torch.long)
    if len(points) == 0:
        return lab
    pts = points.long()
    order = torch.arange(len(pts)) if scores is None else torch.argsort(scores, stable=True)
    # Weakest first, so the strongest point of a cell is written last and wins.
    for i in order.tolist():
        x, y = int(pts[i, 0]), int(pts[i, 1])
        if 0 <= x < w8 * 8 and 0 <= y < h8 * 8:
            lab[y // 8, x // 8] = (y % 8) * 8 + (x % 8)
    return lab


def ignore_invalid_cells(labels, valid):
    """Cells with any pixel outside the warped view are ignored (-100) by the detector loss."""
    v = F.max_pool2d(1.0 - valid, 8, 8)[:, 0] > 0
    out = labels.clone()
    out[v] = -100
    return out


def detector_loss(logits, labels):
    """L_p: cross-entropy of the 65-way cell classes against the pseudo-labels (ignored cells: -100)."""
    if (labels != -100).sum() == 0:
        return logits.sum() * 0.0
    return F.cross_entropy(logits, labels, ignore_index=-100)


def sample_descriptors(desc, pts, size_hw):
    """L2-normalised descriptors at pixel positions pts [N, 2] (x, y) of an image of size_hw, bilinear
    from the coarse map desc [C, h8, w8] at cell-centre coordinates ((x + 0.5) / 8 - 0.5)."""
    c, h8, w8 = desc.shape
    d = F.normalize(desc, dim=0)
    gx = ((pts[:, 0] + 0.5) / 8.0 - 0.5 + 0.5) / w8 * 2 - 1
    gy = ((pts[:, 1] + 0.5) / 8.0 - 0.5 + 0.5) / h8 * 2 - 1
    grid = torch.stack([gx, gy], -1).float()[None, None]
    out = F.grid_sample(d[None], grid, mode="bilinear", align_corners=False)[0, :, 0].t()
    return F.normalize(out, dim=1)


def sparse_descriptor_loss(da, db, m_p=1.0, m_n=0.2):
    """E-SuperPoint's sparse descriptor loss on P corresponding descriptors da[j] <-> db[j]:
    l_t = (j = j') max(0, m_p - d.d') + (j != j') max(0, d.d' - m_n); the positive and negative terms
    are averaged separately (P positives, P(P - 1) negatives) so that neither swamps the other."""
    s = da @ db.t()
    p = s.shape[0]
    eye = torch.eye(p, dtype=torch.bool)
    pos = F.relu(m_p - s[eye]).mean()
    neg = F.relu(s[~eye] - m_n).mean() if p > 1 else s.sum() * 0.0
    return pos + neg


def dual_softmax_loss(da, db, temperature=0.1):
    """XFeat-style descriptor loss: negative log-likelihood of the true match under the softmax over
    rows and over columns of the similarity matrix (both directions averaged). Also returns, without
    gradient, which rows are matched correctly by mutual arg-max (the reliability target)."""
    s = (da @ db.t()) / temperature
    idx = torch.arange(s.shape[0])
    loss = -(F.log_softmax(s, dim=1)[idx, idx] + F.log_softmax(s, dim=0)[idx, idx]).mean() / 2
    with torch.no_grad():
        correct = ((s.argmax(1) == idx) & (s.argmax(0) == idx)).float()
    return loss, correct


def reliability_loss(rel, pts, correct):
    """XFeat's reliability head (sigmoid) supervised to predict whether the descriptor at pts is
    matched correctly: binary cross-entropy at the cells of pts."""
    r = rel[0]
    h8, w8 = r.shape
    ci = (pts[:, 1] // 8).long().clamp(0, h8 - 1)
    cj = (pts[:, 0] // 8).long().clamp(0, w8 - 1)
    v = r[ci, cj].clamp(1e-6, 1 - 1e-6)
    return F.binary_cross_entropy(v, correct)
