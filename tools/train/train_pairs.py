"""Real-photo training pairs with exact ground truth (issue 16): the corpus train split
(corpus.py), procedural dead leaves as one part, strong geometry and degradations.

    python tools/train/train_pairs.py OUT.png      # a contact sheet of pairs 0..7

A pair is two renderings of one source picture through two homographies (data.render: bilinear
after an antialiasing blur), with moving foreground patches (data._occluder, data._shape_mask),
so the flow of every pixel of image 1 is known exactly, as in data.make_pair. What differs from
data.make_pair is the range:

- Source: a corpus photo of the **train** split (corpus.photos("train"), manifest order; the val
  split is never read here), each at many positions and scales; with probability
  ``PROCEDURAL_SHARE`` a dead-leaves texture (data.dead_leaves, training seeds 0..47).
- Geometry of view 2 relative to view 1 (B px ← A px): ``T · V(θ, φ) · S(z, ρ)``:
  zoom ``z`` log-uniform in [1/3, 3] (half of the pairs) or within ±√2 (the other half),
  rotation ``ρ`` uniform in ±45° (and 20 % of pairs within ±10°), a viewpoint change ``V``: the
  plane seen from a camera turned by ``θ`` (up to 50°, focal length 1–2 view sizes) about an
  in-plane axis at angle ``φ`` (wholeval.viewpoint_h's construction), and a shift ``T`` of up to
  a sixth of the view. View 1 itself has a random rotation, scale and mild perspective; the more
  zoomed-in view samples 0.75–5 photo px per px (log-uniform, capped so both views fit).
- Degradations, independently per view (the other view usually stays clean): the photometric
  changes of data.py (gain, gamma, mild blur, noise), an illumination ramp, strong blur (defocus
  disc up to radius 4 px, motion blur up to 17 px), JPEG at quality 5–50 (PIL), extra noise.

Everything is a function of (seed, index): train.py's resume sees the same pairs.
"""

from __future__ import annotations

import functools
import io
import os
import sys
from typing import Dict, List, Optional

import numpy as np
from scipy import ndimage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data  # noqa: E402

# Bumped whenever a change alters the pairs a (seed, index) produces (train.py's pair cache).
PAIRS_VERSION = 1
PROCEDURAL_SHARE = 0.2
MAX_VIEWPOINT_DEG = 50.0
ZOOM_RANGE = (1 / 3, 3.0)
MAX_ROTATION_DEG = 45.0
# Photo px per view px of the more zoomed-in view (the corpus cache has a long side of 1600 px:
# at 5 a 192 px view shows 960 px of it, a scene rather than a detail).
MIN_SOURCE_SCALE = 0.75
MAX_SOURCE_SCALE = 5.0


# ---------------------------------------------------------------------------------------------
# Sources


@functools.lru_cache(maxsize=1)
def train_photos():
    import corpus

    photos = [p for p in corpus.photos("train") if p.split == "train"]
    if not photos:
        raise RuntimeError("the corpus manifest has no train photos")
    return tuple(photos)


@functools.lru_cache(maxsize=12)
def _photo_float(index: int) -> np.ndarray:
    import corpus

    return np.ascontiguousarray(corpus.load_u8(train_photos()[index]).astype(np.float32) / 255.0)


@functools.lru_cache(maxsize=data.DEAD_LEAVES_POOL)
def _dead_leaves(seed: int) -> np.ndarray:
    return data.dead_leaves(seed, size=768)


def pick_source(rng: np.random.Generator):
    if rng.uniform() < PROCEDURAL_SHARE:
        s = int(rng.integers(data.DEAD_LEAVES_POOL))
        return f"dead_leaves:{s}", _dead_leaves(s)
    i = int(rng.integers(len(train_photos())))
    return train_photos()[i].name, _photo_float(i)


# ---------------------------------------------------------------------------------------------
# Geometry


def _dlt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    a = []
    for (x, y), (u, v) in zip(src, dst):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.array(a, np.float64))
    h = vt[-1].reshape(3, 3)
    return h / h[2, 2]


def viewpoint_h(theta: float, phi: float, size: int, focal: float) -> np.ndarray:
    """A px → B px: a fronto-parallel plane at depth 1 seen again from a camera turned by
    ``theta`` (radians) about the in-plane axis at angle ``phi`` through the plane point on A's
    optical axis."""
    c = (size - 1) / 2.0
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)  # Rodrigues
    p = np.array([0.0, 0.0, 1.0])
    c2 = p + r @ (-p)
    corners = np.array([[0, 0], [size - 1, 0], [0, size - 1], [size - 1, size - 1]], np.float64)
    out = []
    for x, y in corners:
        ray = np.array([(x - c) / focal, (y - c) / focal, 1.0])
        xc = r.T @ (ray - c2)
        out.append([c + focal * xc[0] / xc[2], c + focal * xc[1] / xc[2]])
    return _dlt(corners, np.array(out))


def similarity_h(zoom: float, angle: float, size: int, shift=(0.0, 0.0)) -> np.ndarray:
    c = (size - 1) / 2.0
    m = zoom * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    h = np.eye(3)
    h[:2, :2] = m
    h[:2, 2] = np.array([c, c]) - m @ np.array([c, c]) + np.asarray(shift)
    return h


def _fits(h: np.ndarray, size: int, shape) -> bool:
    hs, ws = shape[:2]
    t = np.linspace(0, size - 1, 5)
    x = np.concatenate([t, t, np.zeros(5), np.full(5, size - 1.0)])
    y = np.concatenate([np.zeros(5), np.full(5, size - 1.0), t, t])
    sx, sy = data.apply_h(h, x, y)
    return bool(np.all(np.isfinite(sx)) and sx.min() >= 0 and sx.max() <= ws - 1 and sy.min() >= 0 and sy.max() <= hs - 1)


# The scale-heavy geometry of wave 1's synthetic pairs (data.PairOptions: 40 % of pairs 2–3×
# apart, the rest within ±√2×, rotation within ±0.08π, mild perspective), drawn on the corpus
# photos for ``train_pair(..., scale_share=...)`` (issue 35): the wave-2 stream spreads its zoom
# over ×1/3–3 *with* rotations of ±45° and viewpoint changes, and every wave-2 model lost wave 1's
# moderate-zoom matches.
SCALE_LARGE_SHARE = 0.4
SCALE_LARGE = (2.0, 3.0)
SCALE_MAX_ROTATION_DEG = 0.08 * 180.0


def _scale_heavy_h(rng: np.random.Generator, size: int) -> np.ndarray:
    """B px ← A px for one draw of wave 1's scale-heavy geometry (zoom either way)."""
    if rng.uniform() < SCALE_LARGE_SHARE:
        zoom = np.exp(rng.uniform(np.log(SCALE_LARGE[0]), np.log(SCALE_LARGE[1])))
    else:
        zoom = np.exp(rng.uniform(-0.5, 0.5) * np.log(2.0))
    if rng.uniform() < 0.5:
        zoom = 1.0 / zoom
    rot = np.deg2rad(rng.uniform(-SCALE_MAX_ROTATION_DEG, SCALE_MAX_ROTATION_DEG))
    theta = np.deg2rad(10.0) * rng.uniform()
    v = viewpoint_h(theta, rng.uniform(0, np.pi), size, size * rng.uniform(1.0, 2.0))
    shift = rng.uniform(-1, 1, 2) * size / 6
    return similarity_h(1.0, 0.0, size, shift) @ v @ similarity_h(zoom, rot, size)


def _relative_h(rng: np.random.Generator, size: int, geometry: str = "wave2") -> np.ndarray:
    """B px ← A px for one draw of zoom, rotation, viewpoint and shift (``geometry`` "scale":
    :func:`_scale_heavy_h`)."""
    if geometry == "scale":
        return _scale_heavy_h(rng, size)
    if rng.uniform() < 0.5:
        zoom = np.exp(rng.uniform(np.log(ZOOM_RANGE[0]), np.log(ZOOM_RANGE[1])))
    else:
        zoom = np.exp(rng.uniform(-0.5, 0.5) * np.log(2.0))
    rmax = MAX_ROTATION_DEG if rng.uniform() < 0.8 else 10.0
    rot = np.deg2rad(rng.uniform(-rmax, rmax))
    theta = np.deg2rad(MAX_VIEWPOINT_DEG) * np.sqrt(rng.uniform()) if rng.uniform() < 0.7 else 0.0
    v = viewpoint_h(theta, rng.uniform(0, np.pi), size, size * rng.uniform(1.0, 2.0))
    shift = rng.uniform(-1, 1, 2) * size / 6
    return similarity_h(1.0, 0.0, size, shift) @ v @ similarity_h(zoom, rot, size)


# ---------------------------------------------------------------------------------------------
# Degradations (float RGB in [0, 1] → float RGB; JPEG → u8 at the end)


def _disc_kernel(radius: float) -> np.ndarray:
    r = int(np.ceil(radius))
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = (x * x + y * y <= radius * radius).astype(np.float32)
    return k / k.sum()


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    r = int(np.ceil(length / 2))
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    for t in np.linspace(-length / 2, length / 2, max(2, int(length * 3))):
        x, y = r + t * np.cos(angle), r + t * np.sin(angle)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                if 0 <= y0 + dy <= 2 * r and 0 <= x0 + dx <= 2 * r:
                    k[y0 + dy, x0 + dx] += wy * wx
    return k / k.sum()


def _convolve(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    return np.stack([ndimage.convolve(img[..., c], k, mode="nearest") for c in range(img.shape[2])], -1)


def degrade(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    out = data._photometric(rng, img)
    if rng.uniform() < 0.3:  # illumination ramp (shadow / vignetting)
        s = img.shape[0]
        yy, xx = np.mgrid[0:s, 0:s] / s - 0.5
        a = rng.uniform(0, 2 * np.pi)
        ramp = np.exp(rng.uniform(-0.6, 0.6) * (np.cos(a) * xx + np.sin(a) * yy) * 2)
        out = out * ramp[..., None]
    u = rng.uniform()
    if u < 0.15:
        out = _convolve(out, _disc_kernel(rng.uniform(1.0, 4.0)))
    elif u < 0.3:
        out = _convolve(out, _motion_kernel(rng.uniform(3.0, 17.0), rng.uniform(0, np.pi)))
    if rng.uniform() < 0.25:
        out = out + rng.normal(0, rng.uniform(0.01, 0.05), out.shape)
    return out


def to_u8(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    u8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    if rng.uniform() < 0.3:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(u8).save(buf, format="JPEG", quality=int(rng.integers(5, 51)))
        u8 = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")).copy()
    return u8


# ---------------------------------------------------------------------------------------------
# Pairs


def _draw_views(rng, size, src, geometry="wave2"):
    hs, ws = src.shape[:2]
    for attempt in range(60):
        rel = _relative_h(rng, size, geometry) if attempt < 40 else similarity_h(np.exp(rng.uniform(-0.3, 0.3)), rng.uniform(-0.3, 0.3), size)
        # Scale view 1 so that the more zoomed-in view has MIN_SOURCE_SCALE..MAX_SOURCE_SCALE
        # photo px per px, capped where the more zoomed-out view would not fit the photo.
        z = data.local_scale(rel, size)  # B px per A px at the centre
        s_cap = (min(ws, hs) / 2 - 6) / (size * 0.75 * max(z, 1 / z))
        hi = min(MAX_SOURCE_SCALE, s_cap)
        if hi < MIN_SOURCE_SCALE:
            continue
        s_in = np.exp(rng.uniform(np.log(MIN_SOURCE_SCALE), np.log(hi)))
        s1 = s_in * max(1.0, z)
        # View 1 must leave room for view 2 (which spans 1/z as much source when zoomed out).
        foot = s1 * size * 0.75 * max(1.0, 1.0 / z) + 4
        if 2 * foot >= min(ws, hs) - 1:
            continue
        center = (rng.uniform(foot, ws - 1 - foot), rng.uniform(foot, hs - 1 - foot))
        angle = rng.uniform(-np.pi, np.pi)
        persp = rng.uniform(-1, 1, 2) * 0.6e-3
        a1 = data.view_homography(center, s1, angle, size, persp, np.exp(rng.uniform(-0.05, 0.05)), rng.uniform(-0.05, 0.05))
        a2 = a1 @ np.linalg.inv(rel)
        if _fits(a1, size, src.shape) and _fits(a2, size, src.shape):
            return a1, a2
    return None


def camera_views(rng: np.random.Generator, img1: np.ndarray, img2: np.ndarray):
    """Both float views through cameras of their own (camera.py): view 1 at an exposure within
    ±0.5 EV of the photo, view 2 0.5–3 EV brighter or darker, half the steps partly an aperture
    change (mild defocus on the wider aperture's view), the low-light view noisy."""
    import camera

    ev1 = float(rng.uniform(-0.5, 0.5))
    step = float(rng.uniform(0.5, 3.0) * rng.choice([-1.0, 1.0]))
    sigma = float(rng.uniform(0.3, 0.8)) if rng.uniform() < 0.5 else 0.0
    cam1 = camera.draw_camera(rng, ev1, sigma if step < 0 else 0.0)
    cam2 = camera.draw_camera(rng, ev1 + step, sigma if step > 0 else 0.0)
    return camera.camera_pipeline(img1, cam1, rng), camera.camera_pipeline(img2, cam2, rng)


def make_pair(rng: np.random.Generator, size: int = 192, occluders: bool = True, max_occluders: int = 3,
              geometry: str = "wave2", camera_rng: Optional[np.random.Generator] = None) -> Dict:
    """One training pair: the keys of data.make_pair (image1, image2, flow, valid, occluded,
    in_view, labels1, labels2, source, scale_ratio). With ``camera_rng`` both views first go
    through :func:`camera_views` (drawn from that stream, so the rest of the pair is the same)."""
    for _ in range(20):
        name, src = pick_source(rng)
        views = _draw_views(rng, size, src, geometry)
        if views is not None:
            break
    else:  # pragma: no cover - every source fits a mild pair
        raise RuntimeError("could not draw views")
    a1, a2 = views
    img1, _ = data.render(src, a1, size)
    img2, _ = data.render(src, a2, size)
    bg_1to2 = np.linalg.inv(a2) @ a1
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    qx, qy = data.apply_h(bg_1to2, xx, yy)
    labels1 = np.zeros((size, size), np.int32)
    labels2 = np.zeros((size, size), np.int32)

    n_occ = int(rng.integers(0, max_occluders + 1)) if occluders else 0
    for k in range(1, n_occ + 1):
        occ = data._occluder(rng, size, "train", bg_1to2)
        for g, img, lab in ((occ["g1"], img1, labels1), (occ["g2"], img2, labels2)):
            tx, ty = data.apply_h(g, xx, yy)
            m = data._shape_mask(occ, tx, ty)
            if not m.any():
                continue
            s = data.local_scale(g, size)
            sigma = 0.45 * np.sqrt(max(s * s - 1.0, 0.0))
            tex = occ["tex"]
            y0 = x0 = 0
            sub = tex
            if sigma > 0.05:
                r = int(occ["r_tex"] * 2.2 + 3 * sigma + 4)
                cx0, cy0 = int(occ["tc"][0]), int(occ["tc"][1])
                y0, x0 = max(0, cy0 - r), max(0, cx0 - r)
                sub = ndimage.gaussian_filter(tex[y0 : cy0 + r, x0 : cx0 + r], (sigma, sigma, 0), mode="nearest")
            coords = np.stack([ty[m] - y0, tx[m] - x0])
            img[m] = np.stack([ndimage.map_coordinates(sub[..., ch], coords, order=1, mode="nearest") for ch in range(3)], -1)
            lab[m] = k
        m1 = labels1 == k
        if m1.any():
            px, py = data.apply_h(np.linalg.inv(occ["g2"]) @ occ["g1"], xx[m1], yy[m1])
            qx[m1], qy[m1] = px, py

    in_view = (qx >= 0) & (qx <= size - 1) & (qy >= 0) & (qy <= size - 1)
    ix0 = np.clip(np.floor(qx), 0, size - 1).astype(int)
    iy0 = np.clip(np.floor(qy), 0, size - 1).astype(int)
    ix1, iy1 = np.clip(ix0 + 1, 0, size - 1), np.clip(iy0 + 1, 0, size - 1)
    same = (
        (labels2[iy0, ix0] == labels1) & (labels2[iy0, ix1] == labels1)
        & (labels2[iy1, ix0] == labels1) & (labels2[iy1, ix1] == labels1)
    )
    occluded = in_view & ~same
    valid = in_view & same
    if camera_rng is not None:
        img1, img2 = camera_views(camera_rng, img1, img2)
    # Usually one view stays clean: both degraded in 40 % of pairs, one in 50 %.
    u = rng.uniform()
    if u < 0.4:
        deg1 = deg2 = True
    elif u < 0.9:
        deg1 = bool(rng.uniform() < 0.5)
        deg2 = not deg1
    else:
        deg1 = deg2 = False
    img1 = degrade(rng, img1) if deg1 else img1
    img2 = degrade(rng, img2) if deg2 else img2
    flow = np.stack([qx - xx, qy - yy], axis=-1).astype(np.float32)
    return dict(
        image1=to_u8(rng, img1) if deg1 else data._to_u8(img1),
        image2=to_u8(rng, img2) if deg2 else data._to_u8(img2),
        flow=flow, valid=valid, occluded=occluded, in_view=in_view, labels1=labels1, labels2=labels2,
        source=name, scale_ratio=float(data.local_scale(a2, size) / data.local_scale(a1, size)),
    )


def is_scale_pair(seed: int, index: int, scale_share: float) -> bool:
    """Whether pair ``index`` of the stream takes the scale-heavy geometry: drawn from a stream
    of its own, so the other pairs are those of ``scale_share = 0``."""
    return scale_share > 0 and np.random.default_rng([seed, index, 17]).uniform() < scale_share


def is_camera_pair(seed: int, index: int, camera_share: float) -> bool:
    """Whether pair ``index`` goes through :func:`camera_views` (a stream of its own)."""
    return camera_share > 0 and np.random.default_rng([seed, index, 18]).uniform() < camera_share


def pair_tag(seed: int, index: int, scale_share: float = 0.0, camera_share: float = 0.0) -> str:
    """What sets pair ``index`` apart from the plain stream ("", "scale", "camera" or both):
    train.py's pair cache keeps each kind under its own name."""
    return ("scale" if is_scale_pair(seed, index, scale_share) else "") + (
        "camera" if is_camera_pair(seed, index, camera_share) else "")


def train_pair(seed: int, index: int, size: int = 192, scale_share: float = 0.0, camera_share: float = 0.0) -> Dict:
    """Training pair number ``index`` of the stream ``seed`` (deterministic); with
    ``scale_share`` that share of the pairs has wave 1's scale-heavy geometry instead, with
    ``camera_share`` that share goes through two cameras (:func:`camera_views`)."""
    geometry = "scale" if is_scale_pair(seed, index, scale_share) else "wave2"
    cam = np.random.default_rng([seed, index, 19]) if is_camera_pair(seed, index, camera_share) else None
    return make_pair(np.random.default_rng([seed, index, 16]), size, geometry=geometry, camera_rng=cam)


if __name__ == "__main__":
    from skimage.io import imsave

    rows = []
    for i in range(8):
        p = train_pair(0, i)
        v = (p["valid"][..., None] * 255).astype(np.uint8).repeat(3, 2)
        w = np.clip(data.warp_image2_to_image1(p["image2"], p["flow"]), 0, 255).astype(np.uint8)
        rows.append(np.concatenate([p["image1"], p["image2"], w, v], axis=1))
        print(i, p["source"], round(p["scale_ratio"], 2), p["valid"].mean().round(3))
    imsave(sys.argv[1] if len(sys.argv) > 1 else "/tmp/real_pairs.png", np.concatenate(rows, axis=0))
