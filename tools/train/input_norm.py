"""NUMERICS.md §13: the input normalisation a version-2 config selects with ``"input_norm"``
(numpy only, exact in integers, so the int8 engine can reproduce it bit for bit).

- ``"none"``: the picture as it is (every model before issue 35).
- ``"image"``: per channel, the whole picture's mean and spread mapped to 128 and 48 grey levels
  by a 256-entry lookup table (one statistics pass, then a table per channel: an MCU streams it).
- ``"local"``: the same rule over a sliding (2R+1)² box (R = 32), cut at the borders, so smooth
  shading and vignetting cancel too.

Why (issue 35): the models were not exposure invariant; normalising each input's mean and
contrast before extraction lifted the MCU model's worst real exposure pair from 49.5 to 73.1 %.
"""

from __future__ import annotations

import math

import numpy as np

INPUT_NORMS = ("none", "image", "local")
# NUMERICS.md §13: the input normalisation's target spread and floor, in grey levels, and the
# window radius of the local variant (a (2R+1)² box, cut at the image's borders).
INPUT_NORM_TARGET = 48
INPUT_NORM_MIN_STD = 8
INPUT_NORM_RADIUS = 32


def _round_div(num, den):
    """NUMERICS.md §13 rounding: ``num / den`` rounded half away from zero (``den > 0``), exact
    in integers (numpy int64 arrays or Python ints)."""
    mag = (2 * np.abs(num) + den) // (2 * den)
    return np.where(num < 0, -mag, mag)


def input_norm_lut(image_hwc_u8):
    """NUMERICS.md §13 (``"input_norm": "image"``): the ``[C, 256]`` u8 lookup table that maps
    each channel's pixels to ``128 + 48·(p − μ)/σ`` (μ, σ that channel's mean and standard
    deviation over the whole image, σ at least 8 grey levels), rounded and clamped to 0..=255, all
    in integers: ``N`` pixels, ``S1 = Σp``, ``S2 = Σp²``, ``r = max(isqrt(N·S2 − S1²), 8·N)``,
    ``LUT[p] = clamp(128 + round(48·(p·N − S1) / r), 0, 255)``."""
    img = np.asarray(image_hwc_u8)
    if img.ndim == 2:
        img = img[..., None]
    if img.dtype != np.uint8:
        raise TypeError(f"input_norm_lut expects uint8 pixels, got {img.dtype}")
    n = img.shape[0] * img.shape[1]
    p = np.arange(256, dtype=np.int64)
    luts = []
    for c in range(img.shape[2]):
        hist = np.bincount(img[..., c].ravel(), minlength=256).astype(np.int64)
        s1 = int((hist * p).sum())
        s2 = int((hist * p * p).sum())
        r = max(math.isqrt(n * s2 - s1 * s1), INPUT_NORM_MIN_STD * n)
        q = 128 + _round_div(INPUT_NORM_TARGET * (p * n - s1), r)
        luts.append(np.clip(q, 0, 255).astype(np.uint8))
    return np.stack(luts)


def _box_sums(x, radius: int):
    """Sums of ``x`` ``[H, W]`` (int64) over the ``(2·radius+1)²`` box around each pixel, cut at
    the borders, by an integral image."""
    h, w = x.shape
    ii = np.zeros((h + 1, w + 1), np.int64)
    ii[1:, 1:] = x.cumsum(0).cumsum(1)
    y0 = np.clip(np.arange(h) - radius, 0, h)
    y1 = np.clip(np.arange(h) + radius + 1, 0, h)
    x0 = np.clip(np.arange(w) - radius, 0, w)
    x1 = np.clip(np.arange(w) + radius + 1, 0, w)
    return ii[y1][:, x1] - ii[y0][:, x1] - ii[y1][:, x0] + ii[y0][:, x0]


def local_input_norm(image_hwc_u8, radius: int = INPUT_NORM_RADIUS):
    """NUMERICS.md §13 (``"input_norm": "local"``): each channel's pixel ``p`` becomes
    ``clamp(128 + round(48·(p·n − S1) / r), 0, 255)`` with ``n``, ``S1 = Σq``, ``S2 = Σq²`` over
    the pixels ``q`` of the ``(2R+1)²`` box around it that lie in the image and
    ``r = max(isqrt(n·S2 − S1²), 8·n)`` — the per-image rule of :func:`input_norm_lut` on a
    sliding window, in integers."""
    img = np.asarray(image_hwc_u8)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    h, w = img.shape[:2]
    ones = np.ones((h, w), np.int64)
    n = _box_sums(ones, radius)
    out = np.empty_like(img)
    for c in range(img.shape[2]):
        p = img[..., c].astype(np.int64)
        s1 = _box_sums(p, radius)
        s2 = _box_sums(p * p, radius)
        v = n * s2 - s1 * s1  # < 2^63 for windows of up to 2^22 pixels
        r = np.floor(np.sqrt(v.astype(np.float64))).astype(np.int64)
        # isqrt: the float root may be one off either way; fix it exactly in integers.
        r -= (r * r > v).astype(np.int64)
        r += ((r + 1) * (r + 1) <= v).astype(np.int64)
        r = np.maximum(r, INPUT_NORM_MIN_STD * n)
        out[..., c] = np.clip(128 + _round_div(INPUT_NORM_TARGET * (p * n - s1), r), 0, 255).astype(np.uint8)
    return out[..., 0] if squeeze else out


def apply_input_norm(image_hwc_u8, input_norm: str = "image"):
    """The image as the model's first op sees it: unchanged for ``"none"``, through
    :func:`input_norm_lut` for ``"image"``, :func:`local_input_norm` for ``"local"``
    (NUMERICS.md §13). u8 ``[H, W, C]`` or ``[H, W]``."""
    if input_norm == "none":
        return image_hwc_u8
    if input_norm == "local":
        return local_input_norm(image_hwc_u8)
    if input_norm != "image":
        raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {input_norm!r}")
    img = np.asarray(image_hwc_u8)
    lut = input_norm_lut(img)
    if img.ndim == 2:
        return lut[0][img]
    return np.stack([lut[c][img[..., c]] for c in range(img.shape[2])], -1)


# The pictures of tests/data/input_norm_tables.json, which pins the engine's tables
# (tools/tests/input_norm_engine.rs) and these (tests/test_input_norm.py) to the same values.
GOLDEN_CASES = (
    dict(name="full range rgb", w=37, h=23, c=3, a=11, b=5, m=256, off=3, base=0),
    dict(name="low contrast rgb", w=64, h=48, c=3, a=1, b=2, m=9, off=0, base=120),
    dict(name="flat gray (the floor)", w=5, h=4, c=1, a=0, b=0, m=1, off=0, base=77),
    dict(name="dark gray ramp", w=320, h=240, c=1, a=1, b=1, m=40, off=1, base=2),
    dict(name="clipped highlights rgb", w=17, h=31, c=3, a=29, b=13, m=60, off=5, base=195),
    dict(name="one pixel rgb", w=1, h=1, c=3, a=0, b=0, m=256, off=200, base=0),
)


def golden_picture(case):
    """Picture ``case`` of the golden file: ``w × h × c`` u8 made by an integer formula both
    languages evaluate, ``p = ((a·x + b·y + 7·ch² + off) mod m) + base``."""
    w, h, c, a, b, m, off, base = (case[k] for k in ("w", "h", "c", "a", "b", "m", "off", "base"))
    y, x, ch = np.meshgrid(np.arange(h), np.arange(w), np.arange(c), indexing="ij")
    return (((a * x + b * y + 7 * ch * ch + off) % m) + base).astype(np.uint8)


def write_golden(path):
    """Writes the golden file (only when §13 changes: the engine's test reads it)."""
    import json

    cases = [dict(c, tables=input_norm_lut(golden_picture(c)).tolist()) for c in GOLDEN_CASES]
    doc = {
        "about": "NUMERICS.md §13 tables of tools/train/input_norm.py on the pictures of "
        "input_norm.golden_picture; checked by tools/train/tests/test_input_norm.py and "
        "tools/tests/input_norm_engine.rs. Regenerate only when §13 changes: "
        "python tools/train/input_norm.py --write-golden tests/data/input_norm_tables.json",
        "cases": cases,
    }
    with open(path, "w") as f:
        f.write(json.dumps(doc, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write-golden", metavar="JSON", required=True)
    write_golden(ap.parse_args().write_golden)
