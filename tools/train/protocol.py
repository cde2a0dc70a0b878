"""The correspondence protocol shared by training and evaluation (numpy only).

Paper protocol (PAPER.md, "Training"): for a source pixel ``p`` of image 1 with valid ground
truth ``q``, the candidates in image 2 are the GT pixel ``round(q)`` (index 0) followed by
``n_neg`` negatives drawn uniformly at random among the *other* integer pixels of the window
``round(q) ± radius`` clipped to image 2. Negatives are drawn with replacement (duplicates among
negatives are possible but rare: the window has at least (radius+1)² pixels); a negative may be a
direct neighbour of the GT pixel (the paper does not exclude near-GT negatives, and they are the
hard ones). Scores are inner products; top-1 is correct when candidate 0 has the strictly
highest score (ties count as wrong, the GT is never favoured).

Full-window protocol: every pixel of the clipped window ``round(q) ± radius`` is a candidate; the
best is the highest score with ties going to the first in row-major order (NUMERICS.md §10);
correct when it is ``round(q)``.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np


def round_half_up(x: np.ndarray) -> np.ndarray:
    return np.floor(x + 0.5).astype(np.int64)


def sample_sources(rng: np.random.Generator, valid: np.ndarray, n: int, weight=None) -> np.ndarray:
    """Up to ``n`` distinct source pixels ``[P, 2]`` (x, y) among ``valid``, uniformly or with
    probability proportional to ``weight`` (``[H, W]``, non-negative)."""
    ys, xs = np.nonzero(valid)
    if len(xs) == 0:
        return np.zeros((0, 2), np.int64)
    p = None
    if weight is not None:
        w = weight[ys, xs].astype(np.float64)
        k = min(n, len(xs), int(np.count_nonzero(w)))
        if k == 0:
            return np.zeros((0, 2), np.int64)
        p = w / w.sum()
        n = k
    idx = rng.choice(len(xs), size=min(n, len(xs)), replace=False, p=p)
    return np.stack([xs[idx], ys[idx]], axis=1).astype(np.int64)


def gt_targets(flow: np.ndarray, src: np.ndarray) -> np.ndarray:
    """Rounded GT pixel ``[P, 2]`` (x, y) in image 2 for the source pixels."""
    f = flow[src[:, 1], src[:, 0]]
    return round_half_up(src.astype(np.float64) + f)


def window_bounds(gt: np.ndarray, radius: int, width: int, height: int) -> Tuple[np.ndarray, ...]:
    x0 = np.maximum(gt[:, 0] - radius, 0)
    x1 = np.minimum(gt[:, 0] + radius, width - 1)
    y0 = np.maximum(gt[:, 1] - radius, 0)
    y1 = np.minimum(gt[:, 1] + radius, height - 1)
    return x0, x1, y0, y1


def sample_candidates(
    rng: np.random.Generator, gt: np.ndarray, n_neg: int, radius: int, width: int, height: int
) -> np.ndarray:
    """Candidates ``[P, 1 + n_neg, 2]`` (x, y): the GT pixel first, then the negatives."""
    p = gt.shape[0]
    x0, x1, y0, y1 = window_bounds(gt, radius, width, height)
    nx = (x1 - x0 + 1)[:, None]
    ny = (y1 - y0 + 1)[:, None]
    cx = x0[:, None] + np.floor(rng.random((p, n_neg)) * nx).astype(np.int64)
    cy = y0[:, None] + np.floor(rng.random((p, n_neg)) * ny).astype(np.int64)
    for _ in range(100):
        same = (cx == gt[:, :1]) & (cy == gt[:, 1:2])
        if not same.any():
            break
        k = int(same.sum())
        rows = np.nonzero(same)[0]
        cx[same] = x0[rows] + np.floor(rng.random(k) * nx[rows, 0]).astype(np.int64)
        cy[same] = y0[rows] + np.floor(rng.random(k) * ny[rows, 0]).astype(np.int64)
    else:  # pragma: no cover - a window always has other pixels when radius >= 1
        raise RuntimeError("could not draw negatives distinct from the GT")
    cand = np.empty((p, 1 + n_neg, 2), np.int64)
    cand[:, 0] = gt
    cand[:, 1:, 0] = cx
    cand[:, 1:, 1] = cy
    return cand


def texture_weight(image_u8: np.ndarray, floor: float = 0.1) -> np.ndarray:
    """Per-pixel sampling weight for training sources: local luma gradient energy (Gaussian
    window, σ 2 px) normalised by its median, clipped to [floor, 1]. Flat pixels carry no
    correspondence signal; sampling them less spends the loss on pixels that can be learned."""
    from scipy import ndimage

    g = image_u8.astype(np.float64)
    if g.ndim == 3:
        g = g @ np.array([0.299, 0.587, 0.114])
    e = ndimage.gaussian_filter(ndimage.sobel(g, 0) ** 2 + ndimage.sobel(g, 1) ** 2, 2.0)
    e = np.sqrt(e)
    return np.clip(e / max(float(np.median(e)), 1e-6), floor, 1.0)


def pair_protocol(rng: np.random.Generator, pair: dict, n_points: int, n_neg: int, radius: int, weight=None):
    """Source pixels, rounded GT and candidates for one pair. Sources whose rounded GT falls
    outside image 2 (possible only at the very border) are dropped. ``weight``: optional source
    sampling weight (training only; evaluation samples valid pixels uniformly)."""
    h, w = pair["valid"].shape
    src = sample_sources(rng, pair["valid"], n_points, weight)
    gt = gt_targets(pair["flow"], src)
    keep = (gt[:, 0] >= 0) & (gt[:, 0] < w) & (gt[:, 1] >= 0) & (gt[:, 1] < h)
    src, gt = src[keep], gt[keep]
    cand = sample_candidates(rng, gt, n_neg, radius, w, h)
    return src, gt, cand


def top1_candidates(d1: np.ndarray, d2: np.ndarray, src: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Per source pixel: True when the GT (candidate 0) scores strictly above every negative.
    ``d1``, ``d2``: ``[H, W, C]`` descriptor maps."""
    a = d1[src[:, 1], src[:, 0]].astype(np.float64)  # [P, C]
    b = d2[cand[..., 1], cand[..., 0]].astype(np.float64)  # [P, K, C]
    s = np.einsum("pc,pkc->pk", a, b)
    return s[:, 0] > s[:, 1:].max(axis=1)


def top1_window(d1: np.ndarray, d2: np.ndarray, src: np.ndarray, gt: np.ndarray, radius: int) -> np.ndarray:
    """Per source pixel: True when the best pixel of the clipped ±radius window is the GT."""
    h, w = d2.shape[:2]
    x0, x1, y0, y1 = window_bounds(gt, radius, w, h)
    out = np.zeros(len(src), bool)
    for i in range(len(src)):
        a = d1[src[i, 1], src[i, 0]].astype(np.float64)
        win = d2[y0[i] : y1[i] + 1, x0[i] : x1[i] + 1].astype(np.float64)
        s = win @ a  # [h_w, w_w]
        k = int(np.argmax(s))  # first maximum in row-major order (NUMERICS.md §10)
        by, bx = divmod(k, s.shape[1])
        out[i] = (bx + x0[i] == gt[i, 0]) and (by + y0[i] == gt[i, 1])
    return out
