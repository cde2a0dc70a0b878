"""Synthetic correspondence pairs with exact ground truth (numpy / scipy / scikit-image only).

No torch here: CI runs this module's tests without PyTorch.

A pair is two renderings of one source picture (a real photo shipped by scikit-image or
scikit-learn, or a procedural dead-leaves texture) through two homographies, with independently
moving foreground patches on top (so parts of each view are occluded in the other) and, optionally,
photometric changes. Because both views sample the same continuous source through known maps, the
flow of every pixel of image 1 is known exactly:

- background pixel ``p`` of view 1: ``q = A2⁻¹(A1(p))`` (A_i: view-i pixel → source pixel);
- pixel of foreground patch ``k``: ``q = G_k2⁻¹(G_k1(p))`` (G_ki: view-i pixel → patch texture).

``valid`` is true where ``q`` lies inside image 2 and image 2 shows the same surface there (all
four bilinear neighbours of ``q`` carry the same layer label as ``p``); ``occluded`` is true where
``q`` is inside image 2 but another layer covers it. Pixel coordinates are pixel centres at
integers, x to the right, y down; flow is ``(q − p)`` as ``[..., 0] = dx``, ``[..., 1] = dy``.

Photos and their licences: tools/train/DATA.md. The validation split uses photos the training
split never sees.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
from scipy import ndimage

# ---------------------------------------------------------------------------------------------
# Sources


def _sk(name: str) -> Callable[[], np.ndarray]:
    def load():
        import skimage.data

        return getattr(skimage.data, name)()

    return load


def _sklearn(name: str) -> Callable[[], np.ndarray]:
    def load():
        from sklearn.datasets import load_sample_image

        return load_sample_image(name)

    return load


@dataclass(frozen=True)
class Photo:
    name: str
    load: Callable[[], np.ndarray]
    licence: str


TRAIN_PHOTOS: List[Photo] = [
    Photo("astronaut", _sk("astronaut"), "public domain (NASA)"),
    Photo("chelsea", _sk("chelsea"), "CC0 (Stefan van der Walt)"),
    Photo("rocket", _sk("rocket"), "public domain (SpaceX)"),
    Photo("retina", _sk("retina"), "CC0 (Mikael Häggström)"),
    Photo("immunohistochemistry", _sk("immunohistochemistry"), "no known copyright restrictions"),
    Photo("hubble_deep_field", _sk("hubble_deep_field"), "public domain (NASA)"),
    Photo("camera", _sk("camera"), "CC0 (Lav Varshney)"),
    Photo("coins", _sk("coins"), "no known copyright restrictions (Brooklyn Museum)"),
    Photo("brick", _sk("brick"), "CC0 (CC0Textures)"),
    Photo("grass", _sk("grass"), "CC0"),
    Photo("gravel", _sk("gravel"), "CC0 (CC0Textures)"),
    Photo("text", _sk("text"), "public domain"),
    Photo("flower.jpg", _sklearn("flower.jpg"), "CC BY 2.0 (vultilion, Flickr)"),
]

VALIDATION_PHOTOS: List[Photo] = [
    Photo("coffee", _sk("coffee"), "CC0 (Rachel Michetti)"),
    Photo("china.jpg", _sklearn("china.jpg"), "CC BY 2.0 (danielbuechele, Flickr)"),
    Photo("clock", _sk("clock"), "public domain (Stefan van der Walt)"),
]

# Share of training sources that are procedural textures rather than photos.
# Bumped whenever a change alters the pairs a (seed, index) produces (train.py's pair cache).
DATA_VERSION = 2

PROCEDURAL_SHARE = 0.3
DEAD_LEAVES_POOL = 48  # distinct procedural textures (cached), seeds 0..POOL-1
# Validation textures come from seeds training never draws.
VALIDATION_DEAD_LEAVES_SEEDS = range(10_000, 10_016)
MIN_SOURCE_SIDE = 512  # small photos are upsampled so every view fits inside the source


def _to_float_rgb(im: np.ndarray) -> np.ndarray:
    im = np.asarray(im)
    if im.dtype == np.bool_:
        im = im.astype(np.uint8) * 255
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    im = im[..., :3]
    if im.dtype == np.uint8:
        out = im.astype(np.float32) / 255.0
    else:
        out = im.astype(np.float32)
        out = (out - out.min()) / max(1e-6, float(out.max() - out.min()))
    short = min(out.shape[:2])
    if short < MIN_SOURCE_SIDE:
        z = MIN_SOURCE_SIDE / short
        out = ndimage.zoom(out, (z, z, 1), order=1)
    return np.ascontiguousarray(out, dtype=np.float32)


@functools.lru_cache(maxsize=None)
def load_photo(name: str) -> np.ndarray:
    """Float RGB ``[H, W, 3]`` in [0, 1] of a listed photo (gray photos are replicated)."""
    for p in TRAIN_PHOTOS + VALIDATION_PHOTOS:
        if p.name == name:
            return _to_float_rgb(p.load())
    raise KeyError(name)


def corpus_photos(split: str) -> List[Photo]:
    """The real-photo corpus's ``split`` (``"train"`` or ``"val"``) as Photo entries (corpus.py).

    Not part of the synthetic stream above (TRAIN_PHOTOS / VALIDATION_PHOTOS, DATA_VERSION 2):
    a training change that draws from it should bump DATA_VERSION. ``load`` gives u8 RGB at a
    long side of corpus.CACHE_LONG_SIDE (1600 px, cached as PNG by ``corpus.py fetch``); the
    sample photos of TRAIN_PHOTOS / VALIDATION_PHOTOS are in the same split here. Validation
    photos are never to be trained on."""
    import corpus

    return [Photo(p.name, functools.partial(corpus.load_u8, p), p.licence) for p in corpus.photos(split)]


@functools.lru_cache(maxsize=96)
def load_corpus_photo(name: str) -> np.ndarray:
    """Float RGB ``[H, W, 3]`` in [0, 1] of a corpus photo by manifest name (e.g.
    ``"mate-backgrounds:Aqua"``), as ``load_photo`` does for the sample photos. The whole
    train split takes about 0.6 GB of memory once cached."""
    import corpus

    for p in corpus.photos():
        if p.name == name:
            return _to_float_rgb(corpus.load_u8(p))
    raise KeyError(name)


def dead_leaves(seed: int, size: int = 512) -> np.ndarray:
    """Dead-leaves texture: discs with radii ∝ r⁻³ (scale-invariant), painted back to front.

    Each disc has a random colour plus a random linear shading so that disc interiors are not
    flat (flat regions have no correspondence signal at all).
    """
    rng = np.random.default_rng([7919, seed])
    img = np.empty((size, size, 3), np.float32)
    img[:] = rng.uniform(0, 1, 3)
    rmin, rmax = 2.0, size / 6
    n = 2500
    u = rng.uniform(0, 1, n)
    radii = (rmin**-2 - u * (rmin**-2 - rmax**-2)) ** -0.5
    radii = np.sort(radii)[::-1]  # big discs first: small ones stay visible on top
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    for r in radii:
        cx, cy = rng.uniform(-r, size + r, 2)
        x0, x1 = int(max(0, cx - r)), int(min(size, cx + r + 1))
        y0, y1 = int(max(0, cy - r)), int(min(size, cy + r + 1))
        if x0 >= x1 or y0 >= y1:
            continue
        sx, sy = xx[y0:y1, x0:x1] - cx, yy[y0:y1, x0:x1] - cy
        m = sx * sx + sy * sy <= r * r
        col = rng.uniform(0, 1, 3).astype(np.float32)
        grad = rng.normal(0, 0.3, 2).astype(np.float32) / r
        shade = (sx * grad[0] + sy * grad[1])[..., None]
        patch = img[y0:y1, x0:x1]
        patch[m] = np.clip(col[None, :] + shade[m], 0, 1)
    return img


@functools.lru_cache(maxsize=DEAD_LEAVES_POOL + len(VALIDATION_DEAD_LEAVES_SEEDS))
def _dead_leaves_cached(seed: int) -> np.ndarray:
    return dead_leaves(seed)


def pick_source(rng: np.random.Generator, split: str) -> Tuple[str, np.ndarray]:
    if split == "train":
        if rng.uniform() < PROCEDURAL_SHARE:
            s = int(rng.integers(DEAD_LEAVES_POOL))
            return f"dead_leaves:{s}", _dead_leaves_cached(s)
        p = TRAIN_PHOTOS[int(rng.integers(len(TRAIN_PHOTOS)))]
    elif split == "val":
        if rng.uniform() < PROCEDURAL_SHARE:
            s = VALIDATION_DEAD_LEAVES_SEEDS[int(rng.integers(len(VALIDATION_DEAD_LEAVES_SEEDS)))]
            return f"dead_leaves:{s}", _dead_leaves_cached(s)
        p = VALIDATION_PHOTOS[int(rng.integers(len(VALIDATION_PHOTOS)))]
    else:
        raise ValueError(f"unknown split {split!r}")
    return p.name, load_photo(p.name)


# ---------------------------------------------------------------------------------------------
# Geometry


def apply_h(h: np.ndarray, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Apply the 3×3 homography ``h`` to coordinate arrays."""
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w


def view_homography(center_src, scale, angle, size, persp, aniso, shear) -> np.ndarray:
    """View pixel → source pixel: translate(centre) · R(angle) · S(scale) · shape · P · translate(−c)."""
    c = (size - 1) / 2.0
    t_out = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1]], np.float64)
    p = np.array([[1, 0, 0], [0, 1, 0], [persp[0], persp[1], 1]], np.float64)
    shape = np.array([[aniso, shear, 0], [0, 1 / aniso, 0], [0, 0, 1]], np.float64)
    ca, sa = np.cos(angle), np.sin(angle)
    rs = np.array([[scale * ca, -scale * sa, 0], [scale * sa, scale * ca, 0], [0, 0, 1]], np.float64)
    t_src = np.array([[1, 0, center_src[0]], [0, 1, center_src[1]], [0, 0, 1]], np.float64)
    return t_src @ rs @ shape @ p @ t_out


def local_scale(h: np.ndarray, size: int) -> float:
    """Source pixels per view pixel at the view centre (sqrt of the Jacobian determinant)."""
    c = (size - 1) / 2.0
    e = 0.5
    x = np.array([c - e, c + e, c, c])
    y = np.array([c, c, c - e, c + e])
    sx, sy = apply_h(h, x, y)
    j = np.array([[sx[1] - sx[0], sx[3] - sx[2]], [sy[1] - sy[0], sy[3] - sy[2]]]) / (2 * e)
    return float(np.sqrt(abs(np.linalg.det(j))))


def render(src: np.ndarray, h: np.ndarray, size: int) -> Tuple[np.ndarray, np.ndarray]:
    """Sample ``src`` at ``h(p)`` for every view pixel, bilinearly, after an antialiasing blur.

    Returns the float RGB view and a mask of pixels whose source point lies inside ``src``.
    """
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    sx, sy = apply_h(h, xx, yy)
    hs, ws = src.shape[:2]
    inside = (sx >= 0) & (sx <= ws - 1) & (sy >= 0) & (sy <= hs - 1)
    s = local_scale(h, size)
    sigma = 0.45 * np.sqrt(max(s * s - 1.0, 0.0))
    margin = int(np.ceil(3 * sigma)) + 2
    x0 = int(np.clip(np.floor(sx.min()) - margin, 0, ws - 1))
    x1 = int(np.clip(np.ceil(sx.max()) + margin + 1, 1, ws))
    y0 = int(np.clip(np.floor(sy.min()) - margin, 0, hs - 1))
    y1 = int(np.clip(np.ceil(sy.max()) + margin + 1, 1, hs))
    crop = src[y0:y1, x0:x1]
    if sigma > 0.05:
        crop = ndimage.gaussian_filter(crop, (sigma, sigma, 0), mode="nearest")
    coords = np.stack([sy - y0, sx - x0])
    out = np.stack([ndimage.map_coordinates(crop[..., ch], coords, order=1, mode="nearest") for ch in range(3)], axis=-1)
    return out.astype(np.float32), inside


# ---------------------------------------------------------------------------------------------
# Pairs


@dataclass
class PairOptions:
    size: int = 96
    photometric: bool = True
    occluders: bool = True
    # Probability that the two views differ in scale by 2× to 3× (else within ±√2×).
    large_scale_share: float = 0.4
    # Source pixels per view pixel of the less zoomed-out view (log-uniform). Below ~1 a 96 px
    # view of a 512 px photo shows a few flat square centimetres: nothing can match there.
    view_scale: Tuple[float, float] = (1.0, 2.2)
    max_occluders: int = 3


def _random_view_params(rng, size, src_shape, scale, center=None):
    hs, ws = src_shape[:2]
    angle = rng.uniform(-np.pi, np.pi) * 0.08
    persp = rng.uniform(-1, 1, 2) * 1.2e-3  # per view pixel: up to ~±10% scale across a 96 px view
    aniso = np.exp(rng.uniform(-0.08, 0.08))
    shear = rng.uniform(-0.08, 0.08)
    foot = scale * size * 0.75 + 4
    if center is None:
        if 2 * foot >= min(ws, hs) - 1:
            return None  # too big for this source: the caller draws again
        center = (rng.uniform(foot, ws - 1 - foot), rng.uniform(foot, hs - 1 - foot))
    return view_homography(center, scale, angle, size, persp, aniso, shear)


def _fits(h, size, src_shape) -> bool:
    hs, ws = src_shape[:2]
    c = np.array([0, size - 1, 0, size - 1], np.float64)
    r = np.array([0, 0, size - 1, size - 1], np.float64)
    sx, sy = apply_h(h, c, r)
    return bool((sx.min() >= 0) & (sx.max() <= ws - 1) & (sy.min() >= 0) & (sy.max() <= hs - 1))


def _photometric(rng, img: np.ndarray) -> np.ndarray:
    gain = np.exp(rng.normal(0, 0.15)) * np.exp(rng.normal(0, 0.04, 3))
    gamma = np.exp(rng.normal(0, 0.2))
    out = np.clip(img, 0, 1) ** gamma * gain
    if rng.uniform() < 0.3:
        s = rng.uniform(0.3, 1.2)
        out = ndimage.gaussian_filter(out, (s, s, 0), mode="nearest")
    noise = rng.uniform(0, 0.03)
    out = out + rng.normal(0, noise, out.shape)
    return out


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def _occluder(rng, size, split, a1_inv_a2):
    """One foreground patch: texture, shape, and its maps view-1/2 pixel → texture pixel."""
    _, tex = pick_source(rng, split)
    th, tw = tex.shape[:2]
    radius_view = rng.uniform(0.08, 0.22) * size  # in view-1 pixels
    # Patch scale in texture pixels per view-1 pixel.
    s1 = np.exp(rng.uniform(np.log(0.6), np.log(2.0)))
    r_tex = radius_view * s1
    # The shape reaches at most ~2.1 r_tex from the centre (blob, aspect): keep it on the texture.
    margin = 2.2 * r_tex + 8
    tc = (rng.uniform(margin, tw - 1 - margin), rng.uniform(margin, th - 1 - margin))
    # View-1 placement.
    p1 = rng.uniform(0.1 * size, 0.9 * size, 2)
    ang1 = rng.uniform(-np.pi, np.pi)
    g1 = _similarity_view_to_tex(p1, tc, s1, ang1)
    # View 2: where the background would carry p1, plus an independent motion.
    qx, qy = apply_h(a1_inv_a2, np.array([p1[0]]), np.array([p1[1]]))
    bg_scale = 1.0 / max(local_scale(a1_inv_a2, size), 1e-6)  # view-2 px per view-1 px (≈)
    p2 = np.array([qx[0], qy[0]]) + rng.normal(0, 0.12 * size, 2)
    s2 = s1 * bg_scale * np.exp(rng.normal(0, 0.15))
    ang2 = ang1 + rng.normal(0, 0.15)
    g2 = _similarity_view_to_tex(p2, tc, s2, ang2)
    kind = int(rng.integers(3))  # 0 ellipse, 1 rectangle, 2 wobbly blob
    ab = r_tex * np.exp(rng.uniform(-0.4, 0.4, 2))
    phase = rng.uniform(0, 2 * np.pi, 3)
    return dict(tex=tex, g1=g1, g2=g2, tc=tc, kind=kind, ab=ab, phase=phase, r_tex=r_tex)


def _similarity_view_to_tex(p_view, c_tex, scale, angle) -> np.ndarray:
    ca, sa = np.cos(angle), np.sin(angle)
    t1 = np.array([[1, 0, -p_view[0]], [0, 1, -p_view[1]], [0, 0, 1]], np.float64)
    rs = np.array([[scale * ca, -scale * sa, 0], [scale * sa, scale * ca, 0], [0, 0, 1]], np.float64)
    t2 = np.array([[1, 0, c_tex[0]], [0, 1, c_tex[1]], [0, 0, 1]], np.float64)
    return t2 @ rs @ t1


def _shape_mask(occ, tx, ty) -> np.ndarray:
    dx, dy = tx - occ["tc"][0], ty - occ["tc"][1]
    a, b = occ["ab"]
    if occ["kind"] == 0:
        return (dx / a) ** 2 + (dy / b) ** 2 <= 1.0
    if occ["kind"] == 1:
        return (np.abs(dx) <= a) & (np.abs(dy) <= b)
    th = np.arctan2(dy, dx)
    ph = occ["phase"]
    rr = 1.0 + 0.25 * np.sin(3 * th + ph[0]) + 0.15 * np.sin(5 * th + ph[1])
    return np.hypot(dx / a, dy / b) <= rr


def make_pair(rng: np.random.Generator, split: str = "train", options: Optional[PairOptions] = None) -> Dict:
    """One pair. Returns a dict with:

    ``image1``, ``image2``: u8 ``[S, S, 3]``; ``flow``: f32 ``[S, S, 2]`` (dx, dy) for pixels of
    image 1; ``valid``: bool ``[S, S]`` (in view and not occluded); ``occluded``: bool; ``in_view``:
    bool (q inside image 2); ``labels1``/``labels2``: layer labels (0 background, k foreground
    patch k); ``source``: name; ``scale_ratio``: background scale of view 2 over view 1.
    """
    o = options or PairOptions()
    size = o.size
    name, src = pick_source(rng, split)
    hs, ws = src.shape[:2]
    for _attempt in range(50):
        # Late attempts drop the large scale change (a small source may not hold a 3× view).
        large = rng.uniform() < o.large_scale_share and _attempt < 40
        if large:
            ratio = np.exp(rng.uniform(np.log(2.0), np.log(3.0)))
        else:
            ratio = np.exp(rng.uniform(-0.5 * np.log(2.0), 0.5 * np.log(2.0)))
        if rng.uniform() < 0.5:
            ratio = 1.0 / ratio
        s_small = np.exp(rng.uniform(np.log(o.view_scale[0]), np.log(o.view_scale[1])))
        s1 = s_small if ratio >= 1 else s_small / ratio
        s2 = s1 * ratio
        a1 = _random_view_params(rng, size, src.shape, s1)
        if a1 is None:
            continue
        # Put view 2's centre near where view 1's centre lands, so the views overlap a lot.
        c = (size - 1) / 2.0
        cx, cy = apply_h(a1, np.array([c]), np.array([c]))
        jitter = rng.normal(0, 0.15 * size * min(s1, s2), 2)
        a2 = _random_view_params(rng, size, src.shape, s2, center=(cx[0] + jitter[0], cy[0] + jitter[1]))
        if _fits(a1, size, src.shape) and _fits(a2, size, src.shape):
            break
    else:
        raise RuntimeError(f"could not fit views in source {name} ({ws}x{hs})")

    img1, inside1 = render(src, a1, size)
    img2, _ = render(src, a2, size)
    a2_inv = np.linalg.inv(a2)
    bg_1to2 = a2_inv @ a1

    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    qx, qy = apply_h(bg_1to2, xx, yy)
    labels1 = np.zeros((size, size), np.int32)
    labels2 = np.zeros((size, size), np.int32)
    tex_ok1 = inside1.copy()

    n_occ = int(rng.integers(0, o.max_occluders + 1)) if o.occluders else 0
    for k in range(1, n_occ + 1):
        occ = _occluder(rng, size, split, bg_1to2)
        for view, (g, img, lab) in enumerate(((occ["g1"], img1, labels1), (occ["g2"], img2, labels2))):
            tx, ty = apply_h(g, xx, yy)
            m = _shape_mask(occ, tx, ty)
            if not m.any():
                continue
            s = local_scale(g, size)
            sigma = 0.45 * np.sqrt(max(s * s - 1.0, 0.0))
            tex = occ["tex"]
            if sigma > 0.05:
                r = int(occ["r_tex"] * 2.2 + 3 * sigma + 4)
                cx0, cy0 = int(occ["tc"][0]), int(occ["tc"][1])
                y0, x0 = max(0, cy0 - r), max(0, cx0 - r)
                sub = ndimage.gaussian_filter(tex[y0 : cy0 + r, x0 : cx0 + r], (sigma, sigma, 0), mode="nearest")
            else:
                y0 = x0 = 0
                sub = tex
            coords = np.stack([ty[m] - y0, tx[m] - x0])
            vals = np.stack([ndimage.map_coordinates(sub[..., ch], coords, order=1, mode="nearest") for ch in range(3)], -1)
            img[m] = vals
            lab[m] = k
        # Flow of the view-1 pixels that show patch k (a later patch may cover it again).
        m1 = labels1 == k
        if m1.any():
            g12 = np.linalg.inv(occ["g2"]) @ occ["g1"]
            px, py = apply_h(g12, xx[m1], yy[m1])
            qx[m1], qy[m1] = px, py
            tex_ok1[m1] = True

    in_view = (qx >= 0) & (qx <= size - 1) & (qy >= 0) & (qy <= size - 1)
    same = np.zeros((size, size), bool)
    ix0 = np.clip(np.floor(qx), 0, size - 1).astype(int)
    iy0 = np.clip(np.floor(qy), 0, size - 1).astype(int)
    ix1 = np.clip(ix0 + 1, 0, size - 1)
    iy1 = np.clip(iy0 + 1, 0, size - 1)
    same = (
        (labels2[iy0, ix0] == labels1)
        & (labels2[iy0, ix1] == labels1)
        & (labels2[iy1, ix0] == labels1)
        & (labels2[iy1, ix1] == labels1)
    )
    occluded = in_view & ~same
    valid = in_view & same & tex_ok1

    if o.photometric:
        img1 = _photometric(rng, img1)
        img2 = _photometric(rng, img2)
    flow = np.stack([qx - xx, qy - yy], axis=-1).astype(np.float32)
    return dict(
        image1=_to_u8(img1),
        image2=_to_u8(img2),
        flow=flow,
        valid=valid,
        occluded=occluded,
        in_view=in_view,
        labels1=labels1,
        labels2=labels2,
        source=name,
        scale_ratio=float(local_scale(a2, size) / local_scale(a1, size)),
    )


def train_pair(seed: int, index: int, options: Optional[PairOptions] = None) -> Dict:
    """Training pair number ``index`` of the stream ``seed`` (deterministic)."""
    return make_pair(np.random.default_rng([seed, index]), "train", options)


VALIDATION_SEED = 20170721  # fixed: the validation set never changes


def validation_pairs(n: int = 48, options: Optional[PairOptions] = None) -> List[Dict]:
    """The fixed validation set: ``n`` pairs from VALIDATION_PHOTOS only."""
    return [make_pair(np.random.default_rng([VALIDATION_SEED, i]), "val", options) for i in range(n)]


def warp_image2_to_image1(image2: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Bilinearly sample image 2 at ``p + flow(p)``: equals image 1 where the flow is right."""
    size_y, size_x = flow.shape[:2]
    yy, xx = np.mgrid[0:size_y, 0:size_x].astype(np.float64)
    coords = np.stack([yy + flow[..., 1], xx + flow[..., 0]])
    im = image2.astype(np.float32)
    return np.stack([ndimage.map_coordinates(im[..., c], coords, order=1, mode="nearest") for c in range(im.shape[2])], -1)


def luma(image_u8: np.ndarray) -> np.ndarray:
    """NUMERICS.md §1 luma, u8."""
    a = image_u8.astype(np.int32)
    return ((77 * a[..., 0] + 150 * a[..., 1] + 29 * a[..., 2] + 128) >> 8).astype(np.uint8)


if __name__ == "__main__":  # a quick look: python tools/train/data.py OUT.png
    import sys

    from skimage.io import imsave

    rows = []
    for i in range(6):
        p = train_pair(0, i)
        v = (p["valid"][..., None] * 255).astype(np.uint8).repeat(3, 2)
        oc = (p["occluded"][..., None] * 255).astype(np.uint8).repeat(3, 2)
        w = np.clip(warp_image2_to_image1(p["image2"], p["flow"]), 0, 255).astype(np.uint8)
        rows.append(np.concatenate([p["image1"], p["image2"], w, v, oc], axis=1))
        print(i, p["source"], round(p["scale_ratio"], 2), p["valid"].mean().round(3), p["occluded"].mean().round(3))
    imsave(sys.argv[1] if len(sys.argv) > 1 else "/tmp/pairs.png", np.concatenate(rows, axis=0))
