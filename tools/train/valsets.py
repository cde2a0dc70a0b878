"""Validation v3 (issue 35): held-out photo pairs that see pixel precision, fine repetitive
texture, camera-like exposure change and moderate zoom, plus synthetic rectified stereo.

    python tools/train/valsets.py --checkpoint tools/train/runs/NAME/checkpoint.pt --json OUT.json
    python tools/train/valsets.py --weights M.safetensors --config M.json --blob M.asq --ncc --daisy
    python tools/train/valsets.py --ship-rule CANDIDATE.json[:METHOD] SHIPPED.json[:METHOD] \
        [--ncc-result NCC.json[:METHOD]]

Every pair is built from the corpus's held-out ``val`` photos (``realpairs.val_photos()``, never
trained on) or from procedural images; nothing here reads a benchmark. Views are 320×240, u8.
The set is a function of the seed (``DEFAULT_SEED`` 35) and the photos; each group is cached as
one ``.npz`` under ``corpus.cache_dir() / "valsets"``. Pair ``i`` of group ``g`` draws from
``default_rng([seed, 1, GROUPS.index(g), i])`` and uses photo ``perm_g[i mod n]`` for a seeded
permutation per group, so a subset of groups (``--groups``) gives the same pairs as the full set.
Rendering is realpairs.py's (``BlurStack``, ``render_view``, ``similarity_view``,
``tilted_view``: every view anti-aliased for its own local scale).

Groups (pairs):

- ``viewpoint`` (16): realpairs' viewpoint pairs (``realpairs.make_pair``): a frontal view and
  a camera turned by 20°–50° about an in-plane axis, roll ±10°, data._photometric per view.
- ``texture`` (16): fine repetitive texture under a viewpoint change of 20°–45° (tilt uniform in
  that range, random axis, roll ±10°), views at 1.0–1.4 source px per view px so the texture's
  2–6 px periods stay 2–6 px in the views. Sources (the photo windows were chosen before any
  model was run on them):

  * photo regions (up to ``TEXTURE_PHOTO_PAIRS`` = 6): every held-out photo at
    ``realpairs.VAL_LONG_SIDE`` is scanned in 320×240 windows (stride 160 px) by
    :func:`texture_measure`: ``band_rms``, the RMS luma contrast at wavelengths of 2–6 px (the
    Hann-windowed power spectrum's band 1/6–1/2 cycles / px, by Parseval), and ``side_peak``, the
    highest local maximum of the band's normalised autocorrelation at lags of 3–24 px, counted by
    as much as it exceeds the autocorrelation at half its lag (a repetitive texture has strong side
    peaks, noise has none, and a straight edge is as correlated at half the lag), and
    ``coverage``, the share of the window's 80×80 blocks with ``band_rms ≥ 0.02`` (a line or an
    edge across a smooth window fills few). A window qualifies when ``band_rms ≥ 0.02``,
    ``side_peak ≥ 0.25`` and ``coverage ≥ 0.75``; the photos are ranked by their best window's
    ``band_rms · side_peak`` and the best ``TEXTURE_PHOTO_PAIRS`` photos give one pair each,
    centred on that window (the next window of the photo if no tilt fits there);
  * procedural textures for the rest (10 or more), cycling through five kinds no training data
    uses (:func:`procedural_texture`): ``brick`` (running-bond courses 7–12 px high, mortar
    1.5–2.5 px, per-brick shade), ``tiles`` (square tiles of 8–16 px, grout, per-tile colour),
    ``fabric`` (plain or twill weave, thread period 3–6 px, warp and weft colours, a shade
    per thread and per crossing, slow thread wander), ``text`` (lines of random words in PIL's
    default font at 8–14 px, paper and ink colours), ``foliage`` (overlapping elongated leaves of 4–12 px in greens with a midrib).
    Each 1280×960, rendered at 2× and box-downsampled.
- ``zoom_1.25-2`` / ``zoom_1.25-2_rot`` / ``zoom_2-3`` / ``zoom_2-3_rot`` (8 each): B zoomed
  ×z or ×1/z (either way, a coin flip) with z log-uniform in [1.25, 2] or [2, 3]; rotation
  within ±5° (plain) or ±15°–45° (``_rot``, random sign); the zoomed-out view spans 55–95 % of
  the photo, B's centre jittered within the smaller footprint, as realpairs' zoom groups;
  data._photometric per view.
- ``blur``, ``jpeg`` (8 each): realpairs' degradation pairs (``make_degradation_pair``).
- ``exposure`` (16): a camera-like exposure change over realpairs' near-identity similarity
  (``degradation_views``: zoom within ×1.1, rotation within ±5°). Each rendered view is
  linearised (inverse sRGB) and goes through its own camera (:func:`camera_pipeline`): scene
  radiance × 2^EV with EV_A in [−0.5, 0.5] and EV_B = EV_A ± 1–3 EV; half the steps are partly an
  aperture change, whose wider-aperture view gets a mild defocus (Gaussian σ 0.3–0.8 px, in
  linear light); white-balance gains in linear space; a view below −1 EV is a low-light shot:
  auto-ISO gain of up to 2^(−EV·0.8) and shot noise (full well 1 000–4 000 e⁻ at the photo's
  white) plus read noise (2–8 e⁻) before the gain; clipping at the sensor's saturation (0–1.5
  stops above the photo's white); a nonlinear camera response (sRGB, a gamma of 1.8–2.6, a
  filmic curve (Hable's) or extended Reinhard); a tone curve (an S-curve or its inverse), then u8.
- ``stereo`` (8): synthetic rectified stereo pairs with exact disparity (:func:`make_stereo_pair`,
  the idea of tools/examples/stereo_pair.rs in numpy): a slanted background plane (affine
  disparity 2–32 px) and 1–3 foreground layers (superellipses of random size, exponent and
  orientation; fronto-parallel or slanted; ordered back to front in disjoint disparity bands up to
  a maximum drawn in 40–64 px; the largest GT disparity of the 8 pairs is 33–59 px), all cut from
  one held-out photo at different places, scales and rotations, each surface the most textured
  (band RMS at 2–8 px) of ``STEREO_CANDIDATES`` (6) random views of the photo that fit, since a
  stereo scene is mostly surfaces with texture and these wallpapers have wide smooth skies. The right image is rendered by inverse mapping (the front-most surface wins at
  each right pixel: occlusions and disocclusions are exact), cubic-spline sampling; the right
  camera differs photometrically (gain, offset, gamma, colour, noise; per pair). GT: left pixel
  ``(x, y)`` is right pixel ``(x − d, y)``, valid where ``x − d ≥ 0``, occluded pixels included
  (as Middlebury's ``disp0``).

Scores (all in %):

- homography groups: whole-image nearest neighbour (``matching.match_whole_image``, grid step 8,
  the descriptors L2-normalised per pixel, i.e. cosine, as wholeval.py): MMA@1/2/3/5, mutual
  share; a group's figure is the mean over its pairs; ``all`` is the mean over every homography
  pair (each pair weighs the same);
- stereo (:func:`score_stereo`): at every left pixel with GT, winner-take-all over integer
  disparities 0 … (the pair's maximum GT, rounded up, + ``STEREO_MARGIN`` 16) of the inner product
  of the (L2-normalised) descriptors along the row (candidates with ``x − d < 0`` excluded; ties to
  the smallest d); no filters, no sub-pixel. bad1 / bad2: share of pixels with |d − gt| > 1 / > 2.
  The stereo group's score is 100 − bad2;
- spread: the half-width of the 90 % interval of a group's mean over ``BOOTSTRAP`` (1 000)
  resamples of its pairs with replacement (seed 0) — :func:`bootstrap_halfwidth`.

Ship rule (:func:`ship_rule`, issue 35 item 3): a candidate replaces the shipped model of its
class only if (1) its mean MMA@3 over all homography pairs is higher than the shipped model's and
(2) in no group (stereo scored as 100 − bad2) is its mean lower by more than
``max(1 point, the bootstrap spread of the paired per-pair difference candidate − shipped in that
group)``; when it is to be the CLI default, also (3) its stereo bad2 is below NCC 9×9's. Both
results must be on the same pairs.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from scipy import ndimage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data  # noqa: E402
import matching  # noqa: E402
import realpairs  # noqa: E402

VERSION = 1  # bump whenever the pairs a (seed, counts, photos) produce change
DEFAULT_SEED = 35
WIDTH, HEIGHT = 320, 240
GROUPS = ("viewpoint", "texture", "zoom_1.25-2", "zoom_1.25-2_rot", "zoom_2-3", "zoom_2-3_rot",
          "blur", "jpeg", "exposure", "stereo")
HOMOGRAPHY_GROUPS = GROUPS[:-1]
COUNTS = {"viewpoint": 16, "texture": 16, "zoom_1.25-2": 8, "zoom_1.25-2_rot": 8, "zoom_2-3": 8,
          "zoom_2-3_rot": 8, "blur": 8, "jpeg": 8, "exposure": 16, "stereo": 8}
ZOOM_GROUPS = {"zoom_1.25-2": ((1.25, 2.0), False), "zoom_1.25-2_rot": ((1.25, 2.0), True),
               "zoom_2-3": ((2.0, 3.0), False), "zoom_2-3_rot": ((2.0, 3.0), True)}
ROT_RANGE_DEG = (15.0, 45.0)
TEXTURE_KINDS = ("brick", "tiles", "fabric", "text", "foliage")
TEXTURE_VERSION = 2  # bump whenever the texture pairs change (1: a fabric of identical threads)
TEXTURE_PHOTO_PAIRS = 6
TEXTURE_TILT_DEG = (20.0, 45.0)
TEXTURE_SCALE = (1.0, 1.4)
TEXTURE_WINDOW = (320, 240)
TEXTURE_STRIDE = 160
TEXTURE_MIN_BAND_RMS = 0.02
TEXTURE_MIN_SIDE_PEAK = 0.25
TEXTURE_BLOCK = 80
TEXTURE_MIN_COVERAGE = 0.75
PROCEDURAL_SIZE = (1280, 960)
STEREO_MAX_DISP = (40.0, 64.0)
STEREO_MARGIN = 16
STEREO_CANDIDATES = 6  # each stereo surface is the most textured of this many random views
STEREO_VERSION = 2  # bump whenever the stereo pairs change (1: surfaces not chosen by texture)
BOOTSTRAP = 1000
THRESHOLDS = (1, 2, 3, 5)

PhotoSource = Tuple[str, str, Union[np.ndarray, Callable[[], np.ndarray]]]  # (name, sha256, float RGB or loader)


# ---------------------------------------------------------------------------------------------
# Photos


def corpus_sources() -> List[PhotoSource]:
    """The held-out photos (realpairs.val_photos) as (name, sha256, loader at VAL_LONG_SIDE)."""
    import corpus

    return [(p.name, p.sha256, (lambda q: lambda: corpus.load_float(q, realpairs.VAL_LONG_SIDE))(p))
            for p in realpairs.val_photos()]


def _load(src: PhotoSource) -> np.ndarray:
    x = src[2]
    return np.asarray(x() if callable(x) else x, np.float32)


# ---------------------------------------------------------------------------------------------
# Texture: the measurable criterion and the procedural textures


def texture_measure(gray: np.ndarray, band: Tuple[float, float] = (2.0, 6.0),
                    lags: Tuple[float, float] = (3.0, 24.0)) -> Tuple[float, float]:
    """(band_rms, side_peak) of a grey window in [0, 1].

    ``band_rms``: RMS contrast at wavelengths ``band`` px (Hann window, the power spectrum summed
    over frequencies 1/band[1] … 1/band[0] cycles / px, Parseval-normalised by the window's
    energy). ``side_peak``: the highest 3×3 local maximum of the normalised autocorrelation of
    that band at lags of ``lags`` px whose value also exceeds the autocorrelation at half that lag
    by as much (``min(ac(p), ac(p) − ac(p/2))``: a period, not a straight edge, whose autocorrelation
    is as high at half the lag); 0 when there is none."""
    g = np.asarray(gray, np.float64)
    h, w = g.shape
    win = np.outer(np.hanning(h), np.hanning(w))
    f = np.fft.fft2((g - g.mean()) * win)
    p = np.abs(f) ** 2
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    fr = np.hypot(fx, fy)
    m = (fr >= 1.0 / band[1]) & (fr <= 1.0 / band[0])
    band_ms = p[m].sum() / (h * w * (win ** 2).sum())
    ac = np.real(np.fft.ifft2(p * m))
    if ac[0, 0] <= 0:
        return 0.0, 0.0
    ac = np.fft.fftshift(ac / ac[0, 0])
    cy, cx = h // 2, w // 2
    r = int(np.ceil(lags[1])) + 1
    sub = ac[cy - r : cy + r + 1, cx - r : cx + r + 1]
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    rad = np.hypot(xx, yy)
    peak = (sub == ndimage.maximum_filter(sub, 3)) & (rad >= lags[0]) & (rad <= lags[1])
    # A repeat, not a line: the autocorrelation must dip half-way to the peak (a straight edge or
    # line is as correlated at half the lag as at the lag, a period is anti-correlated there).
    half = ndimage.map_coordinates(sub, [r + yy / 2.0, r + xx / 2.0], order=1)
    rep = np.minimum(sub, sub - half)
    side = float(rep[peak].max()) if peak.any() else 0.0
    return float(np.sqrt(band_ms)), max(side, 0.0)


def texture_windows(src: np.ndarray, window: Tuple[int, int] = TEXTURE_WINDOW, stride: int = TEXTURE_STRIDE) -> List[Dict]:
    """Every window of ``src`` (float RGB) with its texture measure, best score first."""
    g = src[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32) if src.ndim == 3 else src
    ww, wh = window
    h, w = g.shape
    out = []
    for y0 in range(0, h - wh + 1, stride):
        for x0 in range(0, w - ww + 1, stride):
            win = g[y0 : y0 + wh, x0 : x0 + ww]
            b, s = texture_measure(win)
            bs = TEXTURE_BLOCK
            blocks = [texture_measure(win[by : by + bs, bx : bx + bs])[0] for by in range(0, wh - bs + 1, bs)
                      for bx in range(0, ww - bs + 1, bs)]
            cover = float(np.mean(np.asarray(blocks) >= TEXTURE_MIN_BAND_RMS))
            ok = b >= TEXTURE_MIN_BAND_RMS and s >= TEXTURE_MIN_SIDE_PEAK and cover >= TEXTURE_MIN_COVERAGE
            out.append(dict(center=(x0 + (ww - 1) / 2.0, y0 + (wh - 1) / 2.0), band_rms=b, side_peak=s,
                            coverage=cover, score=b * s, qualifies=bool(ok)))
    out.sort(key=lambda d: -d["score"])
    return out


def _smooth_field(rng: np.random.Generator, wavelength: float, amplitude: float, n: int = 4):
    """A smooth random field (x, y) → value: ``n`` sinusoids of wavelength ~``wavelength`` px,
    random directions and phases, RMS ≈ ``amplitude``."""
    th = rng.uniform(0, 2 * np.pi, n)
    lam = wavelength * np.exp(rng.uniform(-0.4, 0.4, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    a = amplitude * np.sqrt(2.0 / n)

    def f(x, y):
        return sum(a * np.sin(2 * np.pi * (np.cos(t) * x + np.sin(t) * y) / l + p) for t, l, p in zip(th, lam, ph))

    return f


def _supersample(fn, width: int, height: int, ss: int = 2) -> np.ndarray:
    img = fn(width * ss, height * ss, ss)
    return img.reshape(height, ss, width, ss, -1).mean(axis=(1, 3)).astype(np.float32)


def procedural_texture(kind: str, rng: np.random.Generator, size: Tuple[int, int] = PROCEDURAL_SIZE) -> np.ndarray:
    """A float RGB ``[H, W, 3]`` texture of ``kind`` (TEXTURE_KINDS); features in output px."""
    width, height = size
    if kind == "brick":
        bh = rng.uniform(7, 12)
        bw = bh * rng.uniform(2.0, 2.6)
        mortar = rng.uniform(1.5, 2.5)
        base = np.array([rng.uniform(0.45, 0.7), rng.uniform(0.2, 0.35), rng.uniform(0.12, 0.25)])
        mcol = np.full(3, rng.uniform(0.55, 0.8))
        nrow, ncol = int(height / bh) + 2, int(width / bw) + 3
        shade = np.exp(rng.normal(0, 0.18, (nrow, ncol, 3)) + rng.normal(0, 0.12, (nrow, ncol, 1)))

        def draw(w, h, ss):
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) / ss
            row = np.floor(yy / bh).astype(int)
            xs = xx + (row % 2) * bw / 2
            col = np.floor(xs / bw).astype(int)
            in_m = ((yy - row * bh) < mortar) | ((xs - col * bw) < mortar)
            brick = base * shade[row % nrow, col % ncol]
            return np.where(in_m[..., None], mcol, brick)

        img = _supersample(draw, width, height)
        grain = ndimage.gaussian_filter(rng.normal(0, 0.05, (height, width)), 0.7)
    elif kind == "tiles":
        ts = rng.uniform(8, 16)
        grout = rng.uniform(1.5, 2.5)
        palette = rng.uniform(0.1, 0.9, (4, 3))
        gcol = np.full(3, rng.uniform(0.3, 0.9))
        n = int(max(width, height) / ts) + 2
        pick = rng.integers(0, len(palette), (n, n))
        shade = np.exp(rng.normal(0, 0.08, (n, n, 1)))

        def draw(w, h, ss):
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) / ss
            r, c = np.floor(yy / ts).astype(int), np.floor(xx / ts).astype(int)
            in_g = ((yy - r * ts) < grout) | ((xx - c * ts) < grout)
            tile = palette[pick[r, c]] * shade[r, c]
            return np.where(in_g[..., None], gcol, tile)

        img = _supersample(draw, width, height)
        grain = ndimage.gaussian_filter(rng.normal(0, 0.03, (height, width)), 0.7)
    elif kind == "fabric":
        period = rng.uniform(3, 6)
        twill = rng.uniform() < 0.5
        warp, weft = rng.uniform(0.15, 0.9, 3), rng.uniform(0.15, 0.9, 3)
        ang = rng.uniform(-0.2, 0.2)
        wander = [_smooth_field(rng, 150.0, 3.0) for _ in range(2)]
        # Yarn varies: a shade per warp and per weft thread, and per crossing (slubs), as in real
        # cloth; a perfectly periodic weave would be unmatchable by any descriptor.
        yarn_u, yarn_v = np.exp(rng.normal(0, 0.2, 4096)), np.exp(rng.normal(0, 0.2, 4096))
        slub = np.exp(rng.normal(0, 0.12, (512, 512)))

        def draw(w, h, ss):
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) / ss
            wx, wy = wander[0](xx, yy), wander[1](xx, yy)
            u = (np.cos(ang) * xx + np.sin(ang) * yy + wx) / period
            v = (-np.sin(ang) * xx + np.cos(ang) * yy + wy) / period
            iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
            fu, fv = u - iu, v - iv
            over = ((iu + iv) % 2 == 0) if not twill else (((iu + iv) % 4) < 2)
            prof_warp = np.sin(np.pi * fu) ** 0.7  # thread cross-section across a warp thread
            prof_weft = np.sin(np.pi * fv) ** 0.7
            yarn = np.where(over, yarn_u[iu % 4096], yarn_v[iv % 4096]) * slub[iu % 512, iv % 512]
            top = np.where(over[..., None], warp * prof_warp[..., None], weft * prof_weft[..., None])
            return top * (yarn * (0.6 + 0.4 * np.where(over, np.sin(np.pi * fv), np.sin(np.pi * fu))))[..., None]

        img = _supersample(draw, width, height)
        grain = ndimage.gaussian_filter(rng.normal(0, 0.03, (height, width)), 0.6)
    elif kind == "text":
        from PIL import Image, ImageDraw, ImageFont

        ss = 2
        paper = rng.uniform(0.75, 0.97, 3)
        ink = rng.uniform(0.0, 0.3, 3)
        im = Image.new("L", (width * ss, height * ss), 0)
        dr = ImageDraw.Draw(im)
        y = float(rng.uniform(0, 6))
        letters = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"
        while y < height:
            fs = float(rng.uniform(8, 14))
            font = ImageFont.load_default(size=fs * ss)
            x = float(rng.uniform(-20, 10))
            while x < width:
                word = "".join(letters[k] for k in rng.integers(0, len(letters), int(rng.integers(1, 10))))
                dr.text((x * ss, y * ss), word, fill=255, font=font)
                x += font.getlength(word + " ") / ss
            y += fs * rng.uniform(1.15, 1.5)
        a = np.asarray(im, np.float32).reshape(height, ss, width, ss).mean(axis=(1, 3)) / 255.0
        img = paper * (1 - a[..., None]) + ink * a[..., None]
        grain = ndimage.gaussian_filter(rng.normal(0, 0.02, (height, width)), 1.0)
    elif kind == "foliage":
        ss = 2
        w, h = width * ss, height * ss
        img2 = np.zeros((h, w, 3), np.float64) + np.array([0.03, 0.06, 0.02])
        n = int(2.2 * width * height / 30)
        ls = rng.uniform(4, 12, n) * ss
        wd = ls * rng.uniform(0.3, 0.5, n)
        th = rng.uniform(0, np.pi, n)
        cx, cy = rng.uniform(0, w, n), rng.uniform(0, h, n)
        col = np.stack([rng.uniform(0.05, 0.35, n), rng.uniform(0.2, 0.7, n), rng.uniform(0.02, 0.25, n)], 1)
        for k in range(n):
            r = int(ls[k] / 2) + 1
            x0, x1 = max(int(cx[k]) - r, 0), min(int(cx[k]) + r + 1, w)
            y0, y1 = max(int(cy[k]) - r, 0), min(int(cy[k]) + r + 1, h)
            if x0 >= x1 or y0 >= y1:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1]
            dx, dy = xx - cx[k], yy - cy[k]
            a = np.cos(th[k]) * dx + np.sin(th[k]) * dy
            b = -np.sin(th[k]) * dx + np.cos(th[k]) * dy
            q = (2 * a / ls[k]) ** 2 + (2 * b / wd[k]) ** 2
            m = q <= 1
            shade = 0.7 + 0.3 * (a[m] / ls[k] + 0.5)  # lit towards one tip
            rib = np.where(np.abs(b[m]) < 0.6 * ss, 1.25, 1.0)
            img2[yy[m], xx[m]] = col[k] * (shade * rib)[:, None]
        img = img2.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
        grain = ndimage.gaussian_filter(rng.normal(0, 0.02, (height, width)), 0.7)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    # Slow illumination so the texture is not perfectly uniform.
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    low = _smooth_field(rng, 300.0, 0.15)(xx, yy)
    return np.clip(img * np.exp(low)[..., None] + grain[..., None], 0, 1).astype(np.float32)


def select_texture_photos(sources: Sequence[PhotoSource], k: int = TEXTURE_PHOTO_PAIRS) -> List[Dict]:
    """The ``k`` photos with the best qualifying window (texture_windows), best first:
    ``{"index", "name", "windows"}`` (the photo's qualifying windows, best first)."""
    best = []
    for i, s in enumerate(sources):
        ws = [w for w in texture_windows(_load(s)) if w["qualifies"]]
        if ws:
            best.append(dict(index=i, name=s[0], windows=ws[:8]))
    best.sort(key=lambda d: -d["windows"][0]["score"])
    return best[:k]


# ---------------------------------------------------------------------------------------------
# Exposure: the camera model is camera.py's

from camera import (  # noqa: E402,F401  (re-exported: tests and callers name them here)
    RESPONSES,
    camera_pipeline,
    camera_response,
    draw_camera,
    linear_to_srgb,
    srgb_to_linear,
    tone_curve,
)


def make_exposure_pair(rng: np.random.Generator, name: str, src: np.ndarray, stack=None,
                       options: Optional[realpairs.RealPairOptions] = None) -> Dict:
    o = options or realpairs.RealPairOptions()
    stack = stack or realpairs.BlurStack(src)
    a, b, params = realpairs.degradation_views(rng, "exposure", name, src.shape, o)
    va = realpairs.render_view(stack, a, o.width, o.height)
    vb = realpairs.render_view(stack, b, o.width, o.height)
    ev_a = float(rng.uniform(-0.5, 0.5))
    step = float(rng.uniform(1.0, 3.0) * rng.choice([-1.0, 1.0]))
    ev_b = ev_a + step
    aperture = float(rng.uniform(0.5, min(2.0, abs(step)))) if rng.uniform() < 0.5 else 0.0
    sigma = float(rng.uniform(0.3, 0.8)) if aperture else 0.0
    # The wider aperture belongs to the brighter view.
    cam_a = draw_camera(rng, ev_a, sigma if (aperture and step < 0) else 0.0)
    cam_b = draw_camera(rng, ev_b, sigma if (aperture and step > 0) else 0.0)
    img1 = data._to_u8(camera_pipeline(va, cam_a, rng))
    img2 = data._to_u8(camera_pipeline(vb, cam_b, rng))
    hab = np.linalg.inv(b) @ a
    return dict(image1=img1, image2=img2, h=hab / hab[2, 2], group="exposure", source=name,
                params={**params, "ev_step": step, "aperture_stops": aperture, "camera1": cam_a, "camera2": cam_b})


# ---------------------------------------------------------------------------------------------
# Homography pairs: zoom and texture


def _zoom_views(rng, shape, zoom: Tuple[float, float], rotated: bool, o: realpairs.RealPairOptions):
    hs, ws = shape[:2]
    w, h = o.width, o.height
    c = (rng.uniform(0.3, 0.7) * (ws - 1), rng.uniform(0.3, 0.7) * (hs - 1))
    s_full = min((ws - 1) / (w - 1), (hs - 1) / (h - 1))
    z = float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
    if rotated:
        rot = np.deg2rad(rng.uniform(*ROT_RANGE_DEG) * rng.choice([-1.0, 1.0]))
    else:
        rot = np.deg2rad(rng.uniform(-5.0, 5.0))
    zoom_in_b = rng.uniform() < 0.5
    s_out = s_full * rng.uniform(*o.zoomed_out_footprint)
    s_in = s_out / z
    s_a, s_b = (s_out, s_in) if zoom_in_b else (s_in, s_out)
    a = realpairs.similarity_view(c, s_a, 0.0, w, h)
    jit = rng.uniform(-0.15, 0.15, 2) * np.array([w, h]) * s_in
    b = realpairs.similarity_view((c[0] + jit[0], c[1] + jit[1]), s_b, rot, w, h)
    params = dict(zoom=float(z if zoom_in_b else 1.0 / z), rot_deg=float(np.rad2deg(rot)))
    if realpairs.fits(a, w, h, shape) and realpairs.fits(b, w, h, shape):
        return a, b, params
    return None


def _finish_homography_pair(rng, stack, a, b, group, name, params, o) -> Dict:
    img1 = realpairs.render_view(stack, a, o.width, o.height)
    img2 = realpairs.render_view(stack, b, o.width, o.height)
    if o.photometric:
        img1 = data._photometric(rng, img1)
        img2 = data._photometric(rng, img2)
    hab = np.linalg.inv(b) @ a
    return dict(image1=data._to_u8(img1), image2=data._to_u8(img2), h=hab / hab[2, 2], group=group,
                source=name, params=params)


def make_zoom_pair(rng: np.random.Generator, group: str, name: str, src: np.ndarray, stack=None,
                   options: Optional[realpairs.RealPairOptions] = None) -> Dict:
    o = options or realpairs.RealPairOptions()
    stack = stack or realpairs.BlurStack(src)
    zoom, rotated = ZOOM_GROUPS[group]
    for _ in range(200):
        got = _zoom_views(rng, src.shape, zoom, rotated, o)
        if got is not None:
            break
    else:
        raise RuntimeError(f"no {group} pair fits photo {name} {src.shape[1]}x{src.shape[0]}")
    a, b, params = got
    return _finish_homography_pair(rng, stack, a, b, group, name, params, o)


def make_texture_pair(rng: np.random.Generator, name: str, src: np.ndarray, centers: Sequence[Tuple[float, float]],
                      stack=None, options: Optional[realpairs.RealPairOptions] = None, extra: Optional[Dict] = None) -> Dict:
    """A viewpoint pair of 20°–45° centred on the first of ``centers`` where one fits."""
    o = options or realpairs.RealPairOptions()
    stack = stack or realpairs.BlurStack(src)
    w, h = o.width, o.height
    for ci, c in enumerate(centers):
        for _ in range(100):
            s = float(rng.uniform(*TEXTURE_SCALE))
            tilt = np.deg2rad(rng.uniform(*TEXTURE_TILT_DEG))
            axis = rng.uniform(0, np.pi)
            roll = np.deg2rad(rng.uniform(-10, 10))
            a = realpairs.similarity_view(c, s, 0.0, w, h)
            b = realpairs.tilted_view(c, s, tilt, axis, roll, w, h, realpairs.FOCAL * w)
            if realpairs.fits(a, w, h, src.shape) and realpairs.fits(b, w, h, src.shape):
                params = dict(tilt_deg=float(np.rad2deg(tilt)), axis_deg=float(np.rad2deg(axis)),
                              roll_deg=float(np.rad2deg(roll)), scale=s, center=[float(c[0]), float(c[1])],
                              **(extra or {}))
                return _finish_homography_pair(rng, stack, a, b, "texture", name, params, o)
    raise RuntimeError(f"no texture pair fits photo {name} {src.shape[1]}x{src.shape[0]}")


# ---------------------------------------------------------------------------------------------
# Stereo


def _superellipse(x, y, cx, cy, rx, ry, n, angle):
    ca, sa = np.cos(angle), np.sin(angle)
    u = (ca * (x - cx) + sa * (y - cy)) / rx
    v = (-sa * (x - cx) + ca * (y - cy)) / ry
    return np.abs(u) ** n + np.abs(v) ** n <= 1.0


@dataclass
class Surface:
    """Disparity ``d = base + sx·(x − cx) + sy·(y − cy)`` over a superellipse (or everywhere)."""

    base: float
    sx: float
    sy: float
    cx: float
    cy: float
    shape: Optional[Tuple[float, float, float, float, float]] = None  # rx, ry, exponent, angle, unused
    texture: Optional[np.ndarray] = None  # float RGB canvas in left coords + margin

    def disparity(self, x, y):
        return self.base + self.sx * (x - self.cx) + self.sy * (y - self.cy)

    def contains(self, x, y):
        if self.shape is None:
            return np.ones(np.broadcast(x, y).shape, bool)
        rx, ry, n, ang, _ = self.shape
        return _superellipse(x, y, self.cx, self.cy, rx, ry, n, ang)

    def source_of(self, q, y):
        """The left column x seen at right column q: x − d(x, y) = q."""
        return (q + self.base - self.sx * self.cx + self.sy * (y - self.cy)) / (1.0 - self.sx)


def render_stereo(surfaces: Sequence[Surface], width: int, height: int, margin: int) -> Dict:
    """Left and right float images, GT disparity, validity and occlusion of the back-to-front
    ``surfaces`` (the first is the background, everywhere). Textures are canvases
    ``[height, width + 2·margin, 3]`` in left coordinates shifted by ``margin``."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    sid = np.zeros((height, width), np.int64)
    for k, s in enumerate(surfaces):
        sid[s.contains(xx, yy)] = k
    disp = np.zeros((height, width))
    left = np.zeros((height, width, 3))
    for k, s in enumerate(surfaces):
        m = sid == k
        disp[m] = s.disparity(xx[m], yy[m])
        left[m] = s.texture[yy[m].astype(int), xx[m].astype(int) + margin]
    # Right: at each right pixel the front-most surface whose source lies in its region.
    rid = np.full((height, width), -1, np.int64)
    rx = np.zeros((height, width))
    for k in range(len(surfaces) - 1, -1, -1):
        s = surfaces[k]
        x = s.source_of(xx, yy)
        hit = (rid < 0) & s.contains(x, yy)
        rid[hit] = k
        rx[hit] = x[hit]
    right = np.zeros((height, width, 3))
    for k, s in enumerate(surfaces):
        m = rid == k
        if not m.any():
            continue
        coords = np.stack([yy[m], rx[m] + margin])
        right[m] = np.stack([ndimage.map_coordinates(s.texture[..., c], coords, order=3, mode="nearest") for c in range(3)], -1)
    valid = xx - disp >= 0
    # Occluded: the right pixel at x − d shows another surface (exact: evaluated at the real position).
    q = xx - disp
    occ = np.zeros((height, width), bool)
    for k in range(len(surfaces) - 1, -1, -1):
        s = surfaces[k]
        front = s.contains(s.source_of(q, yy), yy) & (k > sid)
        occ |= front
    return dict(left=left, right=right, disparity=disp, valid=valid, occluded=occ & valid, surface=sid)


def make_stereo_pair(rng: np.random.Generator, name: str, src: np.ndarray, stack=None,
                     width: int = WIDTH, height: int = HEIGHT, photometric: bool = True) -> Dict:
    """One synthetic rectified pair (module docstring): ``image1`` left, ``image2`` right (u8),
    ``disparity`` (float32, left image), ``valid``, ``occluded``, ``max_disp``."""
    stack = stack or realpairs.BlurStack(src)
    hs, ws = src.shape[:2]
    dmax = float(rng.uniform(*STEREO_MAX_DISP))
    margin = int(np.ceil(dmax)) + 8
    cw = width + 2 * margin

    def canvas(scale_range, angle):
        """The most textured of STEREO_CANDIDATES views that fit (band RMS at 2–8 px)."""
        s_full = min((ws - 1) / (cw - 1), (hs - 1) / (height - 1))
        best, best_rms, tried = None, -1.0, 0
        for _ in range(200):
            s = s_full * rng.uniform(*scale_range)
            c = (rng.uniform(0.2, 0.8) * (ws - 1), rng.uniform(0.2, 0.8) * (hs - 1))
            v = realpairs.similarity_view(c, s, angle, cw, height)
            if realpairs.fits(v, cw, height, src.shape):
                img = realpairs.render_view(stack, v, cw, height).astype(np.float64)
                rms = texture_measure(img @ np.array([0.299, 0.587, 0.114]), band=(2.0, 8.0))[0]
                if rms > best_rms:
                    best, best_rms = img, rms
                tried += 1
                if tried == STEREO_CANDIDATES:
                    return best
        if best is not None:
            return best
        raise RuntimeError(f"no stereo layer fits photo {name}")

    # Background plane: affine disparity from lo to hi across the image in a random direction.
    lo = float(rng.uniform(2.0, 10.0))
    hi = float(rng.uniform(lo + 6.0, min(32.0, 0.5 * dmax)))
    th = rng.uniform(0, 2 * np.pi)
    gx, gy = np.cos(th), np.sin(th)
    proj = np.array([gx * x + gy * y for x in (0, width - 1) for y in (0, height - 1)])
    g = (hi - lo) / (proj.max() - proj.min())
    bg = Surface(base=lo - g * proj.min(), sx=g * gx, sy=g * gy, cx=0.0, cy=0.0,
                 texture=canvas((0.35, 0.8), 0.0))
    n_layers = int(rng.integers(1, 4))
    edges = np.linspace(hi + 3.0, dmax, n_layers + 1)
    surfaces = [bg]
    layers = []
    for k in range(n_layers):
        b_lo, b_hi = edges[k], edges[k + 1]
        rxl = rng.uniform(0.1, 0.25) * width
        ryl = rng.uniform(0.12, 0.35) * height
        cx = rng.uniform(0.15, 0.85) * width
        cy = rng.uniform(0.15, 0.85) * height
        n = float(rng.choice([2.0, 3.0, 6.0]))
        ang = float(rng.uniform(0, np.pi))
        r = max(rxl, ryl) * (2 ** 0.5 if n > 2 else 1.0)
        half = (b_hi - b_lo) / 2 * 0.9
        slanted = rng.uniform() < 0.5
        if slanted:  # the layer's disparities stay within its band over its bounding circle
            t = rng.uniform(0, 2 * np.pi)
            mag = half / r * rng.uniform(0.5, 1.0)
            sx, sy = mag * np.cos(t), mag * np.sin(t)
        else:
            sx = sy = 0.0
        tex = canvas((0.2, 0.6), float(rng.choice([np.pi, rng.uniform(-np.pi, np.pi)])))
        surfaces.append(Surface(base=(b_lo + b_hi) / 2, sx=float(sx), sy=float(sy), cx=float(cx), cy=float(cy),
                                shape=(float(rxl), float(ryl), n, ang, 0.0), texture=tex))
        layers.append(dict(base=(b_lo + b_hi) / 2, sx=float(sx), sy=float(sy), center=[float(cx), float(cy)],
                           radii=[float(rxl), float(ryl)], exponent=n, angle_deg=float(np.rad2deg(ang))))
    r = render_stereo(surfaces, width, height, margin)
    left, right = r["left"], r["right"]
    params = dict(max_disp=float(r["disparity"][r["valid"]].max()), background=[lo, hi], layers=layers)
    if photometric:
        gain = float(rng.uniform(0.85, 1.0))
        offset = float(rng.uniform(-6, 8)) / 255
        gamma = float(np.exp(rng.normal(0, 0.08)))
        colour = np.exp(rng.normal(0, 0.03, 3))
        nl, nr = float(rng.uniform(0.5, 2.0)) / 255, float(rng.uniform(1.0, 3.0)) / 255
        left = left + rng.normal(0, nl, left.shape)
        right = np.clip(right, 0, 1) ** gamma * gain * colour + offset + rng.normal(0, nr, right.shape)
        params.update(right_gain=gain, right_offset=offset * 255, right_gamma=gamma, noise=[nl * 255, nr * 255])
    return dict(image1=data._to_u8(left), image2=data._to_u8(right), disparity=r["disparity"].astype(np.float32),
                valid=r["valid"], occluded=r["occluded"], group="stereo", source=name, params=params)


def score_stereo(d_left: np.ndarray, d_right: np.ndarray, gt: np.ndarray, valid: np.ndarray, max_disp: int,
                 normalize: bool = True) -> Dict:
    """Winner-take-all along the row over disparities 0..``max_disp`` of the descriptors' inner
    product (L2-normalised first if ``normalize``), at every pixel with ``valid`` GT; candidates
    with ``x − d < 0`` are excluded, ties go to the smaller d. Returns bad1, bad2 (%), pixels,
    and the WTA map."""
    fl = np.asarray(d_left, np.float32)
    fr = np.asarray(d_right, np.float32)
    if normalize:
        fl, fr = matching.l2_normalize(fl), matching.l2_normalize(fr)
    h, w = fl.shape[:2]
    best = np.full((h, w), -np.inf, np.float32)
    arg = np.zeros((h, w), np.int64)
    for d in range(0, max_disp + 1):
        if d >= w:
            break
        s = np.einsum("ywc,ywc->yw", fl[:, d:], fr[:, : w - d])
        better = s > best[:, d:]
        best[:, d:] = np.where(better, s, best[:, d:])
        arg[:, d:] = np.where(better, d, arg[:, d:])
    err = np.abs(arg - gt)[valid]
    return dict(bad1=float(100 * np.mean(err > 1)), bad2=float(100 * np.mean(err > 2)), pixels=int(valid.sum()),
                wta=arg)


# ---------------------------------------------------------------------------------------------
# The set


def _group_key(group: str, n: int, seed: int, sources: Sequence[PhotoSource]) -> str:
    extra = ()
    if group == "viewpoint":
        extra = (realpairs.VERSION,)
    elif group in ("blur", "jpeg"):
        extra = (realpairs.DEGRADATION_VERSION,)
    elif group == "stereo":
        extra = (STEREO_VERSION,)
    elif group == "texture":
        extra = (TEXTURE_VERSION,)
    key = repr((VERSION, group, n, seed, [s[1] for s in sources], data.DATA_VERSION, extra))
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def cache_path(group: str, n: int, seed: int, sources: Sequence[PhotoSource]) -> Path:
    import corpus

    return corpus.cache_dir() / "valsets" / f"v{VERSION}-{group}-n{n}-seed{seed}-{_group_key(group, n, seed, sources)}.npz"


def _save(path: Path, pairs: List[Dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    meta = []
    for i, p in enumerate(pairs):
        m = {}
        for k, v in p.items():
            if isinstance(v, np.ndarray):
                arrays[f"{k}_{i}"] = v
            else:
                m[k] = v
        meta.append(m)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _load_npz(path: Path) -> List[Dict]:
    z = np.load(path)
    meta = json.loads(bytes(z["meta"]).decode())
    out = [dict(m) for m in meta]
    for k in z.files:
        if k == "meta":
            continue
        name, i = k.rsplit("_", 1)
        out[int(i)][name] = z[k]
    return out


def _assignments(group: str, n: int, seed: int, sources: Sequence[PhotoSource], texture_sel=None):
    """[(i, photo index or None, extra)] of a group's pairs."""
    gi = GROUPS.index(group)
    perm = np.random.default_rng([seed, 0, gi]).permutation(len(sources))
    if group == "texture":
        sel = texture_sel if texture_sel is not None else select_texture_photos(sources)
        out = []
        for i in range(n):
            if i < len(sel):
                out.append((i, sel[i]["index"], dict(windows=sel[i]["windows"])))
            else:
                out.append((i, None, dict(kind=TEXTURE_KINDS[(i - len(sel)) % len(TEXTURE_KINDS)])))
        return out
    return [(i, int(perm[i % len(sources)]), {}) for i in range(n)]


def _make(group: str, i: int, seed: int, name: str, src, stack, extra: Dict, o: realpairs.RealPairOptions) -> Dict:
    rng = np.random.default_rng([seed, 1, GROUPS.index(group), i])
    if group == "viewpoint":
        p = realpairs.make_pair(rng, "viewpoint", name, src, stack, o)
    elif group in ZOOM_GROUPS:
        p = make_zoom_pair(rng, group, name, src, stack, o)
    elif group in ("blur", "jpeg"):
        p = realpairs.make_degradation_pair(rng, group, name, src, stack, o)
    elif group == "exposure":
        p = make_exposure_pair(rng, name, src, stack, o)
    elif group == "stereo":
        p = make_stereo_pair(rng, name, src, stack, o.width, o.height, o.photometric)
    elif group == "texture":
        if "kind" in extra:
            tex = procedural_texture(extra["kind"], np.random.default_rng([seed, 2, i]))
            hs, ws = tex.shape[:2]
            centers = [((ws - 1) / 2.0, (hs - 1) / 2.0)]
            p = make_texture_pair(rng, f"procedural:{extra['kind']}", tex, centers, None, o,
                                  extra=dict(kind=extra["kind"]))
        else:
            ws = extra["windows"]
            p = make_texture_pair(rng, name, src, [tuple(w["center"]) for w in ws], stack, o,
                                  extra=dict(kind="photo", band_rms=ws[0]["band_rms"], side_peak=ws[0]["side_peak"]))
    else:
        raise ValueError(group)
    p["group"] = group
    p["id"] = f"{group}/{i}"
    return p


def make_pairs(sources: Optional[Sequence[PhotoSource]] = None, groups: Optional[Sequence[str]] = None,
               seed: int = DEFAULT_SEED, counts: Optional[Dict[str, int]] = None, cache: bool = True,
               options: Optional[realpairs.RealPairOptions] = None, log=None) -> List[Dict]:
    """The validation v3 pairs of ``groups`` (default all), in GROUPS order, each group in pair
    order. ``sources``: (name, sha256, float RGB or loader) photos, default the held-out corpus
    photos; ``counts`` overrides COUNTS; ``cache`` reads / writes the corpus cache (only with the
    default sources). Each photo's BlurStack is built once for all pairs that use it."""
    groups = list(groups or GROUPS)
    for g in groups:
        if g not in GROUPS:
            raise ValueError(f"unknown group {g!r} (one of {', '.join(GROUPS)})")
    default_sources = sources is None
    sources = corpus_sources() if default_sources else list(sources)
    if not sources:
        raise FileNotFoundError("no validation photos")
    cache = cache and default_sources
    o = options or realpairs.RealPairOptions(width=WIDTH, height=HEIGHT)
    counts = {**COUNTS, **(counts or {})}
    got: Dict[str, List[Dict]] = {}
    todo = []
    for g in groups:
        path = cache_path(g, counts[g], seed, sources) if cache else None
        if path is not None and path.exists():
            got[g] = _load_npz(path)
        else:
            todo.append(g)
    if todo:
        tex_sel = None
        if "texture" in todo:
            tex_sel = select_texture_photos(sources)
            if log:
                log(f"texture photos: {[(s['name'], round(s['windows'][0]['band_rms'], 3), round(s['windows'][0]['side_peak'], 2)) for s in tex_sel]}")
        jobs: Dict[Optional[int], List] = {}
        for g in todo:
            for i, pi, extra in _assignments(g, counts[g], seed, sources, tex_sel):
                jobs.setdefault(pi, []).append((g, i, extra))
        made: Dict[Tuple[str, int], Dict] = {}
        for pi in sorted(jobs, key=lambda k: -1 if k is None else k):
            if pi is None:
                src = stack = None
                name = "procedural"
            else:
                name = sources[pi][0]
                src = _load(sources[pi])
                stack = realpairs.BlurStack(src)
            for g, i, extra in jobs[pi]:
                t = time.time()
                made[(g, i)] = _make(g, i, seed, name, src, stack, extra, o)
                if log:
                    log(f"  {g}/{i} {made[(g, i)]['source']}: {time.time() - t:.1f} s")
            src = stack = None
        for g in todo:
            got[g] = [made[(g, i)] for i in range(counts[g])]
            if cache:
                _save(cache_path(g, counts[g], seed, sources), got[g])
    return [p for g in groups for p in got[g]]


# ---------------------------------------------------------------------------------------------
# Evaluation


def bootstrap_halfwidth(values: Sequence[float], n: int = BOOTSTRAP, seed: int = 0, level: float = 0.9) -> float:
    """Half the width of the central ``level`` interval of the mean of ``values`` over ``n``
    resamples with replacement (seeded); 0 for fewer than two values."""
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if len(v) < 2 or n < 1:
        return 0.0
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (n, len(v)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float((hi - lo) / 2)


def score_pair(p: Dict, d1: np.ndarray, d2: np.ndarray, step: int = 8, normalize: bool = True) -> Dict:
    """The per-pair record: mma@t (%), mutual (%), points, ``score`` (MMA@3; stereo 100 − bad2)."""
    rec = {"id": p.get("id"), "group": p["group"], "source": p["source"]}
    if p["group"] == "stereo":
        gt = p["disparity"]
        md = int(np.ceil(p["params"]["max_disp"])) + STEREO_MARGIN
        r = score_stereo(d1, d2, gt, p["valid"], md, normalize)
        rec.update(bad1=r["bad1"], bad2=r["bad2"], pixels=r["pixels"], max_disp=md, score=100.0 - r["bad2"])
        return rec
    r = matching.match_whole_image(d1, d2, p["h"], step=step, normalize=normalize)
    rec["points"] = r["points"]
    for t in THRESHOLDS:
        rec[f"mma@{t}"] = 100.0 * r[f"mma@{t}"]
    rec["mutual"] = 100.0 * r["mutual"]
    rec["score"] = rec["mma@3"]
    return rec


def summarize(records: Sequence[Dict], n_boot: int = BOOTSTRAP, seed: int = 0) -> Dict:
    """Per group means (+ ``spread`` of ``score``), ``all`` (means over every homography pair)
    and ``stereo`` (bad1, bad2) of per-pair records."""
    groups = [g for g in GROUPS if any(r["group"] == g for r in records)]
    out: Dict = {"groups": {}}
    for g in groups:
        rs = [r for r in records if r["group"] == g and np.isfinite(r["score"])]
        keys = ["bad1", "bad2", "score"] if g == "stereo" else [f"mma@{t}" for t in THRESHOLDS] + ["mutual", "score"]
        s = {k: float(np.mean([r[k] for r in rs])) for k in keys if all(k in r for r in rs)}
        s["pairs"] = len(rs)
        s["spread"] = bootstrap_halfwidth([r["score"] for r in rs], n_boot, seed)
        out["groups"][g] = s
    hom = [r for r in records if r["group"] != "stereo" and np.isfinite(r["score"])]
    if hom:
        out["all"] = {k: float(np.mean([r[k] for r in hom])) for k in [f"mma@{t}" for t in THRESHOLDS] + ["mutual"]
                      if all(k in r for r in hom)}
        out["all"]["pairs"] = len(hom)
    if "stereo" in out["groups"]:
        out["stereo"] = {k: out["groups"]["stereo"][k] for k in ("bad1", "bad2")}
    return out


def evaluate(describe_fns: Dict[str, Callable[[np.ndarray], np.ndarray]], pairs: Optional[List[Dict]] = None,
             groups: Optional[Sequence[str]] = None, step: int = 8, normalize: bool = True, n_boot: int = BOOTSTRAP,
             seed: int = 0, log=None) -> Dict[str, Dict]:
    """``describe_fns``: name → (u8 ``[H, W, 3]`` → ``[H, W, C]``). Returns per method ``pairs``
    (per-pair records), ``groups``, ``all``, ``stereo`` (summarize) and ``seconds``."""
    if pairs is None:
        pairs = make_pairs(groups=groups, log=log)
    out = {}
    for name, fn in describe_fns.items():
        t0 = time.time()
        records = []
        for p in pairs:
            rec = score_pair(p, fn(p["image1"]), fn(p["image2"]), step, normalize)
            records.append(rec)
        res = summarize(records, n_boot, seed)
        res["pairs"] = records
        res["seconds"] = round(time.time() - t0, 1)
        out[name] = res
        if log:
            log(f"  {name}: {res['seconds']} s")
    return out


def validate(describe: Callable[[np.ndarray], np.ndarray], groups: Optional[Sequence[str]] = None,
             per_group: Optional[int] = 4, step: int = 8, pairs: Optional[List[Dict]] = None) -> Dict[str, float]:
    """Fast validation for a training loop: the first ``per_group`` pairs of each group (all with
    None) of the cached set (or of ``pairs``); returns flat figures: ``all_mma@3``, ``all_mma@1``,
    each group's MMA@3, ``stereo_bad1`` / ``stereo_bad2``. No bootstrap."""
    if pairs is None:
        pairs = _cached_pairs(tuple(groups or GROUPS))
    elif groups:
        pairs = [p for p in pairs if p["group"] in groups]
    if per_group is not None:
        seen: Dict[str, int] = {}
        sub = []
        for p in pairs:
            if seen.get(p["group"], 0) < per_group:
                sub.append(p)
                seen[p["group"]] = seen.get(p["group"], 0) + 1
        pairs = sub
    r = summarize([score_pair(p, describe(p["image1"]), describe(p["image2"]), step) for p in pairs], n_boot=0)
    flat = {}
    if "all" in r:
        flat["all_mma@3"] = r["all"]["mma@3"]
        flat["all_mma@1"] = r["all"]["mma@1"]
    for g, s in r["groups"].items():
        if g == "stereo":
            flat["stereo_bad1"], flat["stereo_bad2"] = s["bad1"], s["bad2"]
        else:
            flat[g] = s["mma@3"]
    return flat


_PAIR_CACHE: Dict[Tuple[str, ...], List[Dict]] = {}


def _cached_pairs(groups: Tuple[str, ...]) -> List[Dict]:
    if groups not in _PAIR_CACHE:
        _PAIR_CACHE[groups] = make_pairs(groups=groups)
    return _PAIR_CACHE[groups]


# ---------------------------------------------------------------------------------------------
# Ship rule


def ship_rule(candidate: Dict, shipped: Dict, ncc: Optional[Dict] = None, min_margin: float = 1.0,
              n_boot: int = BOOTSTRAP, seed: int = 0) -> Dict:
    """Issue 35's ship rule between two ``evaluate`` results (one method each) on the same pairs.

    Pass iff
    1. the candidate's mean MMA@3 over all homography pairs is higher than the shipped model's
       (strictly), and
    2. for every group (stereo scored as 100 − bad2), the mean over the group's pairs of the
       paired difference candidate − shipped is ≥ −max(``min_margin`` (1 point),
       bootstrap_halfwidth of those per-pair differences (90 %, ``n_boot`` resamples, ``seed``)),
    3. and, if ``ncc`` (NCC 9×9's result on the same stereo pairs) is given — the candidate is to
       be the CLI default — its stereo bad2 is lower than NCC's.

    Returns ``{"pass": bool, "reasons": [failures], "all": {...}, "groups": {g: {...}}}``."""
    c = {r["id"]: r for r in candidate["pairs"]}
    s = {r["id"]: r for r in shipped["pairs"]}
    reasons: List[str] = []
    if set(c) != set(s):
        return {"pass": False, "reasons": [f"different pairs: {len(set(c) ^ set(s))} ids in one result only"],
                "all": {}, "groups": {}}
    hom = [i for i in c if c[i]["group"] != "stereo"]
    out: Dict = {"groups": {}}
    if hom:
        ca = float(np.mean([c[i]["mma@3"] for i in hom]))
        sa = float(np.mean([s[i]["mma@3"] for i in hom]))
        out["all"] = {"candidate": ca, "shipped": sa, "diff": ca - sa, "ok": ca > sa}
        if not ca > sa:
            reasons.append(f"all-pairs MMA@3 {ca:.2f} is not above the shipped {sa:.2f}")
    else:
        out["all"] = {}
        reasons.append("no homography pairs")
    for g in GROUPS:
        ids = sorted(i for i in c if c[i]["group"] == g)
        if not ids:
            continue
        diffs = [c[i]["score"] - s[i]["score"] for i in ids]
        d = float(np.mean(diffs))
        spread = bootstrap_halfwidth(diffs, n_boot, seed)
        tol = max(min_margin, spread)
        ok = d >= -tol
        out["groups"][g] = {"candidate": float(np.mean([c[i]["score"] for i in ids])),
                            "shipped": float(np.mean([s[i]["score"] for i in ids])),
                            "diff": d, "spread": spread, "tolerance": tol, "ok": ok}
        if not ok:
            what = "100 − bad2" if g == "stereo" else "MMA@3"
            reasons.append(f"{g}: {what} lower by {-d:.2f} > max({min_margin:g}, spread {spread:.2f})")
    if ncc is not None:
        cs = [r["bad2"] for r in candidate["pairs"] if r["group"] == "stereo"]
        ns = [r["bad2"] for r in ncc["pairs"] if r["group"] == "stereo"]
        if not cs or not ns:
            reasons.append("no stereo pairs to compare with NCC")
        else:
            cb, nb = float(np.mean(cs)), float(np.mean(ns))
            out["ncc_stereo"] = {"candidate_bad2": cb, "ncc_bad2": nb, "ok": cb < nb}
            if not cb < nb:
                reasons.append(f"stereo bad2 {cb:.2f} is not below NCC 9×9's {nb:.2f}")
    out["pass"] = not reasons
    out["reasons"] = reasons
    return out


# ---------------------------------------------------------------------------------------------
# Tables and CLI


def markdown_rows(results: Dict[str, Dict], header: bool = True) -> List[str]:
    """Table rows: method, each group's MMA@3 (stereo: bad1 / bad2), all MMA@3, all MMA@1."""
    groups = [g for g in HOMOGRAPHY_GROUPS if any(g in r["groups"] for r in results.values())]
    stereo = any("stereo" in r["groups"] for r in results.values())
    lines = []
    if header:
        cols = groups + ["all MMA@3", "all MMA@1"] + (["stereo bad1", "stereo bad2"] if stereo else [])
        lines.append("| method | " + " | ".join(cols) + " |")
        lines.append("|---|" + "---:|" * len(cols))
    for name, r in results.items():
        cells = [f"{r['groups'][g]['mma@3']:.1f}" if g in r["groups"] else "" for g in groups]
        cells += [f"{r['all']['mma@3']:.1f}", f"{r['all']['mma@1']:.1f}"] if "all" in r else ["", ""]
        if stereo:
            st = r.get("stereo")
            cells += [f"{st['bad1']:.1f}", f"{st['bad2']:.1f}"] if st else ["", ""]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def spread_rows(results: Dict[str, Dict]) -> List[str]:
    groups = [g for g in GROUPS if any(g in r["groups"] for r in results.values())]
    lines = ["| method | " + " | ".join(groups) + " |", "|---|" + "---:|" * len(groups)]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(f"±{r['groups'][g]['spread']:.1f}" if g in r["groups"] else ""
                                                for g in groups) + " |")
    return lines


def _pick(path_method: str) -> Dict:
    """The one result of FILE.json, or FILE.json:METHOD's."""
    path, method = path_method, ""
    if not os.path.exists(path) and ":" in path_method:
        path, _, method = path_method.partition(":")
    with open(path) as f:
        res = json.load(f)["results"]
    if not method:
        if len(res) != 1:
            raise SystemExit(f"{path}: several methods ({', '.join(res)}): name one as {path}:METHOD")
        method = next(iter(res))
    if method not in res:
        raise SystemExit(f"{path}: no method {method!r} (has {', '.join(res)})")
    return res[method]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=[], help="train.py checkpoint (repeatable)")
    ap.add_argument("--weights", action="append", default=[], help="NAME.safetensors (repeatable; each needs a --config)")
    ap.add_argument("--config", action="append", default=[], help="NAME.json of the matching --weights")
    ap.add_argument("--blob", action="append", default=[], help="a quantized .asq blob on the int8 engine (repeatable)")
    ap.add_argument("--cli", help="the autoscaler binary for --blob (default target/release/autoscaler)")
    ap.add_argument("--ncc", action="store_true", help="NCC 9×9")
    ap.add_argument("--daisy", action="store_true", help="skimage DAISY (radius 15)")
    ap.add_argument("--groups", nargs="+", choices=GROUPS, help="default: all")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--step", type=int, default=8, help="grid step in A for whole-image matching")
    ap.add_argument("--threads", type=int, default=1, help="torch threads, and the engine's for --blob")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--update", action="store_true",
                    help="merge into an existing --json (same seed and counts): methods added, a method's groups re-run replaced")
    ap.add_argument("--markdown", action="store_true", help="print the table rows")
    ap.add_argument("--pairs-only", action="store_true", help="build (and cache) the pairs, evaluate nothing")
    ap.add_argument("--ship-rule", nargs=2, metavar=("CANDIDATE", "SHIPPED"),
                    help="apply the ship rule to two result files (FILE.json or FILE.json:METHOD); exit 1 on fail")
    ap.add_argument("--ncc-result", metavar="NCC", help="with --ship-rule: NCC's result (the CLI-default condition)")
    ap.add_argument("--report", metavar="JSON", help="print the markdown tables of a results file, evaluate nothing")
    args = ap.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731

    if args.report:
        with open(args.report) as f:
            results = json.load(f)["results"]
        print("\n".join(markdown_rows(results)))
        print()
        print("\n".join(spread_rows(results)))
        return 0

    if args.ship_rule:
        r = ship_rule(_pick(args.ship_rule[0]), _pick(args.ship_rule[1]),
                      _pick(args.ncc_result) if args.ncc_result else None)
        print(json.dumps(r, indent=1))
        print("PASS" if r["pass"] else "FAIL: " + "; ".join(r["reasons"]))
        return 0 if r["pass"] else 1

    if len(args.weights) != len(args.config):
        ap.error("every --weights needs its --config")
    t = time.time()
    pairs = make_pairs(groups=args.groups, seed=args.seed, log=log)
    log(f"{len(pairs)} pairs ({time.time() - t:.0f} s)")
    if args.pairs_only:
        return 0
    methods: Dict[str, Callable] = {}
    if args.checkpoint or args.weights:
        import torch

        import baselines
        import train
        from model import load_model

        torch.set_num_threads(args.threads)
        desc = lambda m: lambda im: baselines.describe(m, im)  # noqa: E731
        for ck in args.checkpoint:
            m, it = train.load_checkpoint(ck)
            methods[f"{os.path.basename(os.path.dirname(os.path.abspath(ck)))}@{it}"] = desc(m)
        for w, c in zip(args.weights, args.config):
            methods[f"{os.path.basename(w).removesuffix('.safetensors')} float"] = desc(load_model(w, c))
    if args.blob:
        from engine_eval import DEFAULT_CLI, engine_describer

        for b in args.blob:
            methods[f"{os.path.basename(b).removesuffix('.asq')} int8"] = engine_describer(b, args.cli or DEFAULT_CLI, args.threads)
    if args.ncc or args.daisy:
        import eval as ev

        if args.ncc:
            methods["ncc9x9"] = ev.ncc_descriptors
        if args.daisy:
            methods["daisy"] = ev.daisy_descriptors
    if not methods:
        ap.error("nothing to evaluate: give --checkpoint, --weights/--config, --blob, --ncc or --daisy")
    results = {}
    for name, fn in methods.items():
        results.update(evaluate({name: fn}, pairs, step=args.step, log=log))
        r = results[name]
        log(f"{name}: all MMA@3 {r['all']['mma@3']:.1f}" if "all" in r else name)
        if args.json:  # after every method: a long run keeps what it has
            _write(args, pairs, results)
    if args.markdown:
        print("\n".join(markdown_rows(results)))
        print()
        print("\n".join(spread_rows(results)))
    return 0


def merge_results(old: Dict, new: Dict) -> Dict:
    """``old`` with ``new``'s records replacing its records of the groups ``new`` covers (a
    partial re-run, e.g. ``--groups stereo``), re-summarised; a method ``old`` lacks is added."""
    groups = {r["group"] for r in new["pairs"]}
    if old is None or groups >= {r["group"] for r in old["pairs"]}:
        return new
    recs = [r for r in old["pairs"] if r["group"] not in groups] + new["pairs"]
    order = {g: i for i, g in enumerate(GROUPS)}
    recs.sort(key=lambda r: (order[r["group"]], int(str(r["id"]).rsplit("/", 1)[1])))
    res = summarize(recs)
    res["pairs"] = recs
    res["seconds"] = old.get("seconds")
    res["updated"] = {**old.get("updated", {}), **{g: new.get("seconds") for g in sorted(groups)}}
    return res


def _write(args, pairs, results) -> None:
    meta = {"version": VERSION, "stereo_version": STEREO_VERSION, "seed": args.seed, "step": args.step,
            "size": [WIDTH, HEIGHT], "bootstrap": BOOTSTRAP, "stereo_margin": STEREO_MARGIN,
            "groups": {g: sum(p["group"] == g for p in pairs) for g in GROUPS if any(p["group"] == g for p in pairs)}}
    old = {}
    if args.update and os.path.exists(args.json):
        with open(args.json) as f:
            prev = json.load(f)
        pm = prev.get("meta", {})
        if pm.get("seed") != args.seed or any(pm.get("groups", {}).get(g, n) != n for g, n in meta["groups"].items()):
            raise SystemExit(f"{args.json}: other pairs (seed or pair counts differ); not merged")
        meta["groups"] = {g: n for g, n in {**pm.get("groups", {}), **meta["groups"]}.items()}
        meta["groups"] = {g: meta["groups"][g] for g in GROUPS if g in meta["groups"]}
        old = prev["results"]
    merged = dict(old)
    for name, r in results.items():
        merged[name] = merge_results(old.get(name), r)
    blob = json.dumps({"meta": meta, "results": merged}, indent=1)
    tmp = args.json + ".tmp"
    with open(tmp, "w") as f:
        f.write(blob + "\n")
    os.replace(tmp, args.json)


if __name__ == "__main__":
    sys.exit(main())
