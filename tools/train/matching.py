"""Whole-image nearest-neighbour matching under a known homography (numpy only).

The metric of issue 16's real-pair validation: for a grid of points in image A whose true
correspondent ``H·p`` lies inside image B, the match is the pixel of B with the highest inner
product over *every* pixel of B (not a window around the truth, not a candidate list), ties to
the first in row-major order (NUMERICS.md §10). MMA@t is the share of grid points whose match
lies within ``t`` px (Euclidean) of ``H·p``. The mutual share is the share of grid points whose
match ``q`` has, over every pixel of A, ``p`` itself as its best match — what a matcher with a
mutual check keeps; ``mutual_mma@3`` is the share of points that are mutual and within 3 px.

Why whole-image: the 201-candidate protocol only asks whether the truth beats negatives within
±32 px; nearest-neighbour matching over an image also meets every distant look-alike, and raw
inner products let a few high-norm pixels win everywhere. ``normalize=True`` L2-normalises
each descriptor first (cosine matching).

Cost: one float32 matrix product per direction in chunks of ``chunk`` query rows (points × all
pixels × channels), so memory stays at ``chunk × H·W`` floats.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np

THRESHOLDS: Tuple[int, ...] = (1, 2, 3, 5)


def apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``[P, 2]`` (x, y) points through the 3×3 homography ``h``."""
    p = np.asarray(pts, np.float64)
    w = h[2, 0] * p[:, 0] + h[2, 1] * p[:, 1] + h[2, 2]
    x = (h[0, 0] * p[:, 0] + h[0, 1] * p[:, 1] + h[0, 2]) / w
    y = (h[1, 0] * p[:, 0] + h[1, 1] * p[:, 1] + h[1, 2]) / w
    return np.stack([x, y], axis=1)


def grid_points(
    shape_a: Tuple[int, int], shape_b: Tuple[int, int], h: np.ndarray, step: int = 8,
    mask_a: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Grid points of A (``step`` px apart, offset ``step // 2``) whose true correspondent lies
    inside B (``0 ≤ x ≤ W−1``, ``0 ≤ y ≤ H−1``) and, if given, where ``mask_a`` is true.
    Returns (points ``[P, 2]`` int64 (x, y), their true positions in B ``[P, 2]`` float64)."""
    ha, wa = shape_a
    hb, wb = shape_b
    ys, xs = np.mgrid[step // 2 : ha : step, step // 2 : wa : step]
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int64)
    if mask_a is not None:
        pts = pts[mask_a[pts[:, 1], pts[:, 0]]]
    gt = apply_h(h, pts)
    inside = (gt[:, 0] >= 0) & (gt[:, 0] <= wb - 1) & (gt[:, 1] >= 0) & (gt[:, 1] <= hb - 1)
    return pts[inside], gt[inside]


def l2_normalize(d: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit-norm descriptors along the last axis (a zero vector stays zero)."""
    d = np.asarray(d, np.float32)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d / np.maximum(n, np.float32(eps))


def nearest(queries: np.ndarray, table: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Index into ``table`` ``[N, C]`` of the highest inner product for each query ``[P, C]``
    (first maximum on ties), by float32 matrix products of ``chunk`` queries at a time."""
    q = np.ascontiguousarray(queries, np.float32)
    t = np.ascontiguousarray(table, np.float32)
    out = np.empty(len(q), np.int64)
    for s in range(0, len(q), chunk):
        out[s : s + chunk] = np.argmax(q[s : s + chunk] @ t.T, axis=1)
    return out


def match_whole_image(
    d1: np.ndarray, d2: np.ndarray, h: np.ndarray, step: int = 8, normalize: bool = False,
    thresholds: Sequence[int] = THRESHOLDS, mask_a: Optional[np.ndarray] = None, chunk: int = 1024,
) -> Dict[str, object]:
    """Whole-image NN matching of descriptor maps ``d1`` ``[Ha, Wa, C]`` → ``d2`` ``[Hb, Wb, C]``
    with ``h`` mapping A pixels to B pixels.

    Returns ``points`` (the number of grid points evaluated), ``mma@t`` for each threshold,
    ``mutual`` and ``mutual_mma@3`` (shares of ``points``), and ``errors`` (px, per point) for
    pooling. Shares are NaN when no grid point has its correspondent in B."""
    ha, wa = d1.shape[:2]
    hb, wb = d2.shape[:2]
    pts, gt = grid_points((ha, wa), (hb, wb), h, step, mask_a)
    f1 = d1.reshape(-1, d1.shape[-1])
    f2 = d2.reshape(-1, d2.shape[-1])
    if normalize:
        f1, f2 = l2_normalize(f1), l2_normalize(f2)
    res: Dict[str, object] = {"points": int(len(pts))}
    if len(pts) == 0:
        for t in thresholds:
            res[f"mma@{t}"] = float("nan")
        res["mutual"] = res["mutual_mma@3"] = float("nan")
        res["errors"] = np.zeros(0)
        return res
    qa = pts[:, 1] * wa + pts[:, 0]
    best = nearest(f1[qa], f2, chunk)
    by, bx = np.divmod(best, wb)
    err = np.hypot(bx - gt[:, 0], by - gt[:, 1])
    back = nearest(f2[best], f1, chunk)
    mutual = back == qa
    for t in thresholds:
        res[f"mma@{t}"] = float(np.mean(err <= t))
    res["mutual"] = float(np.mean(mutual))
    res["mutual_mma@3"] = float(np.mean(mutual & (err <= 3)))
    res["errors"] = err
    res["mutual_mask"] = mutual
    return res


def pool(results: Sequence[Dict[str, object]], thresholds: Sequence[int] = THRESHOLDS) -> Dict[str, float]:
    """Mean over pairs of each pair's shares (every pair weighs the same, however many points it
    has: a ×3 zoom-out pair has a ninth of the points of a viewpoint pair), plus the pooled
    point count. Pairs without points are skipped."""
    rs = [r for r in results if r["points"]]
    out: Dict[str, float] = {"pairs": len(rs), "points": int(sum(r["points"] for r in rs))}
    for k in [f"mma@{t}" for t in thresholds] + ["mutual", "mutual_mma@3"]:
        out[k] = float(np.mean([r[k] for r in rs])) if rs else float("nan")
    return out
