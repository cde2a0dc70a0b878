"""Real-photo validation pairs related by an exact homography (numpy / scipy only).

Why: the synthetic 96×96 validation (data.validation_pairs) is cut from three small sample
photos and asks only for the truth among 201 candidates within ±32 px; the models chosen on it
did not show how they match real pictures over a whole image (issue 16). These pairs are cut
from the corpus's held-out ``val`` photos (corpus.py, never trained on), at least 320×240, and
are evaluated by whole-image nearest neighbour (matching.py, eval.py).

A pair is two views of one photo, each a homography of the photo (view pixel → photo pixel),
so the map A pixel → B pixel is the exact homography ``H = B⁻¹·A``; both views lie wholly
inside the photo (no padding, no occlusion). Three groups, interleaved (pair ``i`` is group
``i % 3``):

Views show a scene rather than a detail: the frontal view A of a viewpoint pair spans 35–65 %
of the largest view that fits the photo, the zoomed-out view of a zoom pair 55–95 %.

- ``viewpoint``: the photo is a plane; A looks at it frontally, B from a camera turned by
  θ ∈ [20°, 50°] about an in-plane axis of random direction through the plane point at A's
  centre (both cameras at the same distance, focal length ``FOCAL`` × the view width, i.e. a
  ~53° horizontal field of view), with a roll within ±10° (draws whose views leave the photo
  are drawn again, which thins out the steepest tilts: the default 16 pairs span 22°–45°);
- ``zoom``: B magnified ×z or ×1/z, z log-uniform in [1.5, 3], rotation within ±5°;
- ``zoom_rot``: z log-uniform in [1.3, 2.5] either way, rotation uniform in ±45°.

Every view is anti-aliased for its own local scale (a Gaussian per pixel, σ = 0.45·√(s²−1)
source px for s source px per view px, blended between precomputed blur levels), so a
zoomed-out view or the far side of a tilted one is not aliased. Photometric changes,
independently per view: data._photometric (gain, gamma, sometimes blur, noise), then u8.

A second set, :func:`degradation_pairs`, tests what the homography groups do not: ``blur``
(defocus disc of radius 2–5 px or motion blur of 9–21 px), ``jpeg`` (quality 5–20) and
``illumination`` (gain, gamma, colour cast and a strong shading ramp), each in view B only, over
a near-identity similarity (zoom within ×1.1, rotation within ±5°).

Photos come from the manifest's ``val`` split at a long side of ``VAL_LONG_SIDE`` px (so the
zoomed-in view of a ×3 pair still samples the photo at about 1 photo px per view px); pair ``i``
uses photo ``perm[i mod n]`` for a seeded permutation, so each photo serves one or two pairs.
Deterministic from ``seed``; cached as one ``.npz`` under the corpus cache directory.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy import ndimage

import corpus
import data

VERSION = 1  # bump whenever the pairs a (seed, n) produces change
GROUPS = ("viewpoint", "zoom", "zoom_rot")
VAL_LONG_SIDE = 2048
FOCAL = 1.0  # focal length in view widths (≈ 53° horizontal field of view)
DEFAULT_SEED = 16
MIN_PHOTO_PIXELS = 1_500_000


@dataclass(frozen=True)
class RealPairOptions:
    width: int = 320
    height: int = 240
    photometric: bool = True
    tilt_deg: Tuple[float, float] = (20.0, 50.0)
    zoom: Tuple[float, float] = (1.5, 3.0)
    zoom_rot: Tuple[float, float] = (1.3, 2.5)
    max_rot_deg: float = 45.0
    # Footprint of the frontal view A (viewpoint) and of the more zoomed-out view (zoom groups),
    # as a fraction of the largest view that fits the photo: views show a scene, not a detail.
    frontal_footprint: Tuple[float, float] = (0.35, 0.65)
    zoomed_out_footprint: Tuple[float, float] = (0.55, 0.95)


# ---------------------------------------------------------------------------------------------
# Geometry


def _t(x: float, y: float) -> np.ndarray:
    return np.array([[1, 0, x], [0, 1, y], [0, 0, 1]], np.float64)


def similarity_view(center: Tuple[float, float], scale: float, angle: float, width: int, height: int) -> np.ndarray:
    """View pixel → photo pixel: the view centre at ``center``, ``scale`` photo px per view px,
    rotated by ``angle`` (radians)."""
    ca, sa = np.cos(angle), np.sin(angle)
    rs = np.array([[scale * ca, -scale * sa, 0], [scale * sa, scale * ca, 0], [0, 0, 1]], np.float64)
    return _t(*center) @ rs @ _t(-(width - 1) / 2.0, -(height - 1) / 2.0)


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation about the unit ``axis``."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], np.float64)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def tilted_view(center: Tuple[float, float], scale: float, tilt: float, axis_dir: float, roll: float,
                width: int, height: int, focal: float) -> np.ndarray:
    """View pixel → photo pixel for a pinhole camera (focal ``focal`` px, principal point at the
    view centre) that sees the photo plane from direction ``tilt`` off its normal, turned about
    the in-plane axis at angle ``axis_dir``, looking at ``center``, from the distance at which a
    frontal camera would see ``scale`` photo px per view px at the centre; ``roll`` about its
    optical axis. ``tilt = 0`` gives ``similarity_view(center, scale, roll)``."""
    # World: the plane z = 0 in photo px centred at ``center``; frontal camera at (0, 0, -d).
    d = scale * focal
    r = _rot(np.array([np.cos(axis_dir), np.sin(axis_dir), 0.0]), tilt)
    cam_c = r @ np.array([0.0, 0.0, -d])
    cr, sr = np.cos(roll), np.sin(roll)
    r_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]], np.float64)
    rc = r_roll @ r.T  # world → camera
    k = np.array([[focal, 0, (width - 1) / 2.0], [0, focal, (height - 1) / 2.0], [0, 0, 1]], np.float64)
    plane_to_img = k @ np.column_stack([rc[:, 0], rc[:, 1], -rc @ cam_c])
    return _t(*center) @ np.linalg.inv(plane_to_img)


def local_scales(h: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """sqrt |det J| of ``h`` (photo px per view px) at the given view pixels."""
    w = h[2, 0] * xs + h[2, 1] * ys + h[2, 2]
    u = (h[0, 0] * xs + h[0, 1] * ys + h[0, 2]) / w
    v = (h[1, 0] * xs + h[1, 1] * ys + h[1, 2]) / w
    j00 = (h[0, 0] - u * h[2, 0]) / w
    j01 = (h[0, 1] - u * h[2, 1]) / w
    j10 = (h[1, 0] - v * h[2, 0]) / w
    j11 = (h[1, 1] - v * h[2, 1]) / w
    return np.sqrt(np.abs(j00 * j11 - j01 * j10))


def _corners(width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    return (np.array([0, width - 1, 0, width - 1], np.float64), np.array([0, 0, height - 1, height - 1], np.float64))


def fits(h: np.ndarray, width: int, height: int, shape: Tuple[int, ...], margin: float = 2.0) -> bool:
    """Every view pixel maps in front of the camera and inside the photo (with ``margin``)."""
    xs, ys = _corners(width, height)
    w = h[2, 0] * xs + h[2, 1] * ys + h[2, 2]
    if np.any(w <= 0) and not np.all(w < 0):
        return False
    u, v = data.apply_h(h, xs, ys)
    hs, ws = shape[:2]
    return bool(u.min() >= margin and v.min() >= margin and u.max() <= ws - 1 - margin and v.max() <= hs - 1 - margin)


# ---------------------------------------------------------------------------------------------
# Rendering


class BlurStack:
    """A photo at increasing Gaussian blurs, for per-pixel anti-aliasing (mip-map style)."""

    SIGMAS = (0.0, 0.35, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)

    def __init__(self, src: np.ndarray):
        self.levels = [src if s == 0 else ndimage.gaussian_filter(src, (s, s, 0), mode="nearest") for s in self.SIGMAS]

    def sample(self, sx: np.ndarray, sy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Bilinear samples at (sx, sy) blurred by ``sigma`` (linear blend between levels)."""
        sig = np.asarray(self.SIGMAS)
        s = np.clip(sigma, 0, sig[-1])
        hi = np.clip(np.searchsorted(sig, s, side="left"), 1, len(sig) - 1)
        lo = hi - 1
        t = ((s - sig[lo]) / (sig[hi] - sig[lo]))[..., None]
        coords = np.stack([sy, sx])
        out = np.zeros(sx.shape + (3,), np.float32)
        for k in np.unique(np.concatenate([lo.ravel(), hi.ravel()])):
            wk = np.where(lo == k, 1 - t[..., 0], 0) + np.where(hi == k, t[..., 0], 0)
            m = wk > 0
            if not m.any():
                continue
            lev = self.levels[k]
            vals = np.stack([ndimage.map_coordinates(lev[..., c], coords[:, m], order=1, mode="nearest") for c in range(3)], -1)
            out[m] += (wk[m][:, None] * vals).astype(np.float32)
        return out


def render_view(stack: BlurStack, h: np.ndarray, width: int, height: int) -> np.ndarray:
    """Float RGB view ``[height, width, 3]`` of the photo through ``h`` (view px → photo px)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    sx, sy = data.apply_h(h, xx, yy)
    s = local_scales(h, xx, yy)
    sigma = 0.45 * np.sqrt(np.maximum(s * s - 1.0, 0.0))
    return stack.sample(sx, sy, sigma)


# ---------------------------------------------------------------------------------------------
# Pairs


def _draw(rng: np.random.Generator, group: str, shape: Tuple[int, ...], o: RealPairOptions):
    """(A, B, params) view → photo homographies that fit the photo, or None to draw again."""
    hs, ws = shape[:2]
    w, h = o.width, o.height
    c = (rng.uniform(0.3, 0.7) * (ws - 1), rng.uniform(0.3, 0.7) * (hs - 1))
    s_full = min((ws - 1) / (w - 1), (hs - 1) / (h - 1))  # photo px per view px of a view spanning it
    if group == "viewpoint":
        s = s_full * rng.uniform(*o.frontal_footprint)
        tilt = np.deg2rad(rng.uniform(*o.tilt_deg))
        axis = rng.uniform(0, np.pi)
        roll = np.deg2rad(rng.uniform(-10, 10))
        a = similarity_view(c, s, 0.0, w, h)
        b = tilted_view(c, s, tilt, axis, roll, w, h, FOCAL * w)
        params = dict(tilt_deg=float(np.rad2deg(tilt)), axis_deg=float(np.rad2deg(axis)), roll_deg=float(np.rad2deg(roll)))
    else:
        lo, hi = o.zoom if group == "zoom" else o.zoom_rot
        z = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        max_rot = 5.0 if group == "zoom" else o.max_rot_deg
        rot = np.deg2rad(rng.uniform(-max_rot, max_rot))
        zoom_in_b = rng.uniform() < 0.5
        s_out = s_full * rng.uniform(*o.zoomed_out_footprint)
        s_in = s_out / z
        s_a, s_b = (s_out, s_in) if zoom_in_b else (s_in, s_out)
        a = similarity_view(c, s_a, 0.0, w, h)
        # B's centre lands near A's centre, jittered within the smaller footprint.
        jit = rng.uniform(-0.15, 0.15, 2) * np.array([w, h]) * s_in
        b = similarity_view((c[0] + jit[0], c[1] + jit[1]), s_b, rot, w, h)
        params = dict(zoom=float(z if zoom_in_b else 1.0 / z), rot_deg=float(np.rad2deg(rot)))
    if fits(a, w, h, shape) and fits(b, w, h, shape):
        return a, b, params
    return None


def make_pair(rng: np.random.Generator, group: str, name: str, src: np.ndarray, stack: Optional[BlurStack] = None,
              options: Optional[RealPairOptions] = None) -> Dict:
    """One pair of ``group`` from the float photo ``src``. Returns ``image1``, ``image2`` (u8),
    ``h`` (3×3, image 1 px → image 2 px), ``group``, ``source``, ``params``."""
    o = options or RealPairOptions()
    stack = stack or BlurStack(src)
    for _ in range(200):
        got = _draw(rng, group, src.shape, o)
        if got is not None:
            break
    else:
        raise RuntimeError(f"no {group} pair fits photo {name} {src.shape[1]}x{src.shape[0]}")
    a, b, params = got
    img1 = render_view(stack, a, o.width, o.height)
    img2 = render_view(stack, b, o.width, o.height)
    if o.photometric:
        img1 = data._photometric(rng, img1)
        img2 = data._photometric(rng, img2)
    hab = np.linalg.inv(b) @ a
    return dict(image1=data._to_u8(img1), image2=data._to_u8(img2), h=hab / hab[2, 2], group=group,
                source=name, params=params)


def val_photos() -> List[corpus.CorpusPhoto]:
    """The manifest's ``val`` photos big enough for 320×240 views at ×3 zoom (Debian ones)."""
    return [p for p in corpus.photos("val") if p.width * p.height >= MIN_PHOTO_PIXELS]


def _cache_file(n: int, seed: int, o: RealPairOptions, photos: Sequence[corpus.CorpusPhoto], prefix: str = "") -> Path:
    key = hashlib.sha256(repr((VERSION, n, seed, o, [p.sha256 for p in photos], data.DATA_VERSION)).encode()).hexdigest()[:16]
    return corpus.cache_dir() / "realpairs" / f"{prefix}v{VERSION}-n{n}-seed{seed}-{key}.npz"


def validation_pairs(n: int = 48, seed: int = DEFAULT_SEED, options: Optional[RealPairOptions] = None,
                     cache: bool = True) -> List[Dict]:
    """The real-pair validation set: ``n`` pairs (``n // 3`` per group), deterministic from
    ``seed``, cached. Needs the corpus (``python tools/train/corpus.py fetch``)."""
    o = options or RealPairOptions()
    photos = val_photos()
    if not photos:
        raise FileNotFoundError("no validation photos in the manifest")
    path = _cache_file(n, seed, o, photos)
    if cache and path.exists():
        return _load(path)
    perm = np.random.default_rng([seed, 0]).permutation(len(photos))
    pairs = []
    stacks: Dict[str, Tuple[np.ndarray, BlurStack]] = {}
    for i in range(n):
        p = photos[perm[i % len(photos)]]
        if p.name not in stacks:
            stacks.clear()  # photo i and i + len(photos) share a photo; keep memory flat
            src = corpus.load_float(p, VAL_LONG_SIDE)
            stacks[p.name] = (src, BlurStack(src))
        src, stack = stacks[p.name]
        rng = np.random.default_rng([seed, 1, i])
        pairs.append(make_pair(rng, GROUPS[i % 3], p.name, src, stack, o))
    if cache:
        _save(path, pairs)
    return pairs


# ---------------------------------------------------------------------------------------------
# Degradation pairs

DEGRADATION_GROUPS = ("blur", "jpeg", "illumination")
DEGRADATION_SEED = DEFAULT_SEED + 1
DEGRADATION_VERSION = 2  # bump whenever the degradation pairs a (seed, n) produces change
# The views' relative geometry: a near-identity similarity, so the set measures the degradation
# (HPatches-style blur / JPEG / illumination sequences barely move the camera).
DEGRADATION_ZOOM = 1.1
DEGRADATION_ROT_DEG = 5.0


def _degrade_b(rng: np.random.Generator, group: str, img: np.ndarray) -> Tuple[np.ndarray, Dict]:
    """View B of a degradation pair: ``group``'s change, strong, on top of the usual photometric
    jitter; float RGB in, u8 out (JPEG needs the bytes)."""
    import train_pairs

    out = data._photometric(rng, img)
    params: Dict = {}
    if group == "blur":
        if rng.uniform() < 0.5:
            r = float(rng.uniform(2.0, 5.0))
            out = train_pairs._convolve(out, train_pairs._disc_kernel(r))
            params = dict(blur="defocus", radius=r)
        else:
            length, angle = float(rng.uniform(9.0, 21.0)), float(rng.uniform(0, np.pi))
            out = train_pairs._convolve(out, train_pairs._motion_kernel(length, angle))
            params = dict(blur="motion", length=length, angle_deg=float(np.rad2deg(angle)))
    elif group == "illumination":
        h, w = img.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w] / max(h, w) - 0.5
        a = rng.uniform(0, 2 * np.pi)
        ramp = np.exp(rng.uniform(0.8, 1.6) * rng.choice([-1, 1]) * (np.cos(a) * xx + np.sin(a) * yy) * 2)
        gain = float(np.exp(rng.uniform(-1.0, 0.5)))
        gamma = float(np.exp(rng.uniform(-0.6, 0.6)))
        cast = np.exp(rng.normal(0, 0.15, 3))
        out = (np.clip(out, 0, 1) ** gamma) * gain * cast * ramp[..., None]
        params = dict(gain=gain, gamma=gamma)
    u8 = data._to_u8(out)
    if group == "jpeg":
        from PIL import Image
        import io

        q = int(rng.integers(5, 21))
        buf = io.BytesIO()
        Image.fromarray(u8).save(buf, format="JPEG", quality=q)
        u8 = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")).copy()
        params = dict(jpeg_quality=q)
    return u8, params


def degradation_views(rng: np.random.Generator, group: str, name: str, shape: Tuple[int, ...],
                      options: Optional[RealPairOptions] = None) -> Tuple[np.ndarray, np.ndarray, Dict]:
    """(A, B, params) view → photo homographies of a degradation pair: a near-identity similarity
    (zoom within ×``DEGRADATION_ZOOM`` either way, rotation within ±``DEGRADATION_ROT_DEG``°) that
    fits a photo of ``shape``. Shared with valsets.py's exposure group."""
    o = options or RealPairOptions()
    mild = RealPairOptions(width=o.width, height=o.height, zoom_rot=(1.0, DEGRADATION_ZOOM),
                           max_rot_deg=DEGRADATION_ROT_DEG, zoomed_out_footprint=o.zoomed_out_footprint)
    for _ in range(200):
        got = _draw(rng, "zoom_rot", shape, mild)
        if got is not None:
            return got
    raise RuntimeError(f"no {group} pair fits photo {name} {shape[1]}x{shape[0]}")


def make_degradation_pair(rng: np.random.Generator, group: str, name: str, src: np.ndarray,
                          stack: Optional[BlurStack] = None, options: Optional[RealPairOptions] = None) -> Dict:
    """One pair of ``group`` (blur, jpeg, illumination): a near-identity similarity (zoom within
    ×``DEGRADATION_ZOOM`` either way, rotation within ±``DEGRADATION_ROT_DEG``°) so the views are
    not pixel-aligned, A with the usual photometric jitter, B degraded by ``group``."""
    o = options or RealPairOptions()
    stack = stack or BlurStack(src)
    a, b, params = degradation_views(rng, group, name, src.shape, o)
    img1 = data._to_u8(data._photometric(rng, render_view(stack, a, o.width, o.height)))
    img2, degradation = _degrade_b(rng, group, render_view(stack, b, o.width, o.height))
    hab = np.linalg.inv(b) @ a
    return dict(image1=img1, image2=img2, h=hab / hab[2, 2], group=group, source=name,
                params={**params, **degradation})


def degradation_pairs(n: int = 24, seed: int = DEGRADATION_SEED, options: Optional[RealPairOptions] = None,
                      cache: bool = True) -> List[Dict]:
    """The degradation validation set: ``n`` pairs of the held-out photos (``n // 3`` per group of
    ``DEGRADATION_GROUPS``, interleaved), deterministic from ``seed``, cached like
    :func:`validation_pairs`; the issue's blur / JPEG / illumination columns, which the
    homography set does not test."""
    o = options or RealPairOptions()
    photos = val_photos()
    if not photos:
        raise FileNotFoundError("no validation photos in the manifest")
    path = _cache_file(n, seed, o, photos, prefix=f"degradation{DEGRADATION_VERSION}-")
    if cache and path.exists():
        return _load(path)
    perm = np.random.default_rng([seed, 0]).permutation(len(photos))
    pairs = []
    for i in range(n):
        p = photos[perm[i % len(photos)]]
        src = corpus.load_float(p, VAL_LONG_SIDE)
        rng = np.random.default_rng([seed, 1, i])
        pairs.append(make_degradation_pair(rng, DEGRADATION_GROUPS[i % 3], p.name, src, BlurStack(src), o))
    if cache:
        _save(path, pairs)
    return pairs


def _save(path: Path, pairs: List[Dict]) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for i, p in enumerate(pairs):
        arrays[f"image1_{i}"] = p["image1"]
        arrays[f"image2_{i}"] = p["image2"]
        arrays[f"h_{i}"] = p["h"]
    meta = [{k: p[k] for k in ("group", "source", "params")} for p in pairs]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _load(path: Path) -> List[Dict]:
    import json

    z = np.load(path)
    meta = json.loads(bytes(z["meta"]).decode())
    return [dict(image1=z[f"image1_{i}"], image2=z[f"image2_{i}"], h=z[f"h_{i}"], **m) for i, m in enumerate(meta)]


if __name__ == "__main__":  # a look: python tools/train/realpairs.py OUT.png [N]
    import sys

    from PIL import Image

    n = int(sys.argv[2]) if len(sys.argv) > 2 else 9
    ps = validation_pairs(48)[:n]
    rows = []
    for p in ps:
        # image 2 warped back onto image 1 through H: equal where H is right
        yy, xx = np.mgrid[0 : p["image1"].shape[0], 0 : p["image1"].shape[1]].astype(np.float64)
        qx, qy = data.apply_h(p["h"], xx, yy)
        im2 = p["image2"].astype(np.float32)
        warped = np.stack([ndimage.map_coordinates(im2[..., c], [qy, qx], order=1, cval=0) for c in range(3)], -1)
        rows.append(np.concatenate([p["image1"], p["image2"], np.clip(warped, 0, 255).astype(np.uint8)], 1))
        print(p["group"], p["source"], p["params"])
    Image.fromarray(np.concatenate(rows, 0)).save(sys.argv[1] if len(sys.argv) > 1 else "/tmp/realpairs.png")
