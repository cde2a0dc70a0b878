"""Whole-image validation of train.py checkpoints (any config version), for choosing training
variants (issue 16): nearest neighbour over every pixel of B, MMA@1/2/3/5, mutual share.

    python tools/train/wholeval.py --checkpoint tools/train/runs/NAME/checkpoint.pt [--json OUT]

Default protocol ``real``: eval.py's (eval.evaluate_real) on realpairs.py's 48 held-out corpus
pairs, L2-normalised descriptors — the validation models are chosen on. (eval.py's own
``--checkpoint`` reads version-1 configs only, through baselines.load_checkpoint.)

``--protocol skimage``: this file's own small set, written before the corpus existed:

Photos: data.VALIDATION_PHOTOS only (coffee, china, clock: the validation split of DATA.md,
never used in training), at their own resolution (no upsampling). Per photo six pairs of
``SIZE``×``SIZE`` views in three groups:

- ``viewpoint``: a plane seen from a camera turned by 30° and by 45° about the plane's centre
  (vertical and horizontal axis; focal length = SIZE px);
- ``zoom``: ×2 and ×1/2;
- ``zoom_rot``: ×1.5 with 25° rotation and ×1/1.5 with −40°.

The more zoomed-in view samples the photo 1:1 (so zoom never upsamples a photo); view pixels
outside the photo are mid-grey and are never evaluated. B gets a gain and both views a little
noise (fixed seed). Points: a grid of step ``STEP`` px in A, kept where A and the GT point in B
both show the photo. Descriptors are L2-normalised before matching unless ``--raw``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from typing import Callable, Dict, List

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data  # noqa: E402

SIZE = 256
STEP = 8
THRESHOLDS = (1, 2, 3, 5)
SEED = 16


def _dlt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homography mapping 4 points ``src`` → ``dst`` (x, y rows)."""
    a = []
    for (x, y), (u, v) in zip(src, dst):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.array(a, np.float64))
    h = vt[-1].reshape(3, 3)
    return h / h[2, 2]


def viewpoint_h(theta_deg: float, axis: str, size: int = SIZE, focal: float = SIZE) -> np.ndarray:
    """A pixel → B pixel for a fronto-parallel plane at depth 1 and a second camera turned by
    ``theta`` about the plane point on A's optical axis (the camera moves on a circle around it)."""
    t = np.deg2rad(theta_deg)
    c = (size - 1) / 2.0
    if axis == "y":
        r = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    else:
        r = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    p = np.array([0.0, 0.0, 1.0])
    c2 = p + r @ (-p)
    corners = np.array([[0, 0], [size - 1, 0], [0, size - 1], [size - 1, size - 1]], np.float64)
    out = []
    for x, y in corners:
        ray = np.array([(x - c) / focal, (y - c) / focal, 1.0])
        xc = r.T @ (ray - c2)  # the plane point is the ray at depth 1
        out.append([c + focal * xc[0] / xc[2], c + focal * xc[1] / xc[2]])
    return _dlt(corners, np.array(out))


def similarity_h(zoom: float, angle_deg: float, size: int = SIZE) -> np.ndarray:
    """A pixel → B pixel: B shows A magnified ``zoom``× and rotated by ``angle`` about the centre."""
    c = (size - 1) / 2.0
    t = np.deg2rad(angle_deg)
    m = zoom * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    h = np.eye(3)
    h[:2, :2] = m
    h[:2, 2] = np.array([c, c]) - m @ np.array([c, c])
    return h


PAIR_KINDS = (
    ("viewpoint", "view30y", lambda: viewpoint_h(30, "y")),
    ("viewpoint", "view45x", lambda: viewpoint_h(45, "x")),
    ("zoom", "zoom2", lambda: similarity_h(2.0, 0)),
    ("zoom", "zoom0.5", lambda: similarity_h(0.5, 0)),
    ("zoom_rot", "zoom1.5rot25", lambda: similarity_h(1.5, 25)),
    ("zoom_rot", "zoom0.67rot-40", lambda: similarity_h(1 / 1.5, -40)),
)


def _photo(p: data.Photo) -> np.ndarray:
    im = np.asarray(p.load())
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, 2)
    return np.ascontiguousarray(im[..., :3].astype(np.float32) / 255.0)


@functools.lru_cache(maxsize=1)
def make_pairs(size: int = SIZE) -> List[Dict]:
    rng = np.random.default_rng(SEED)
    pairs = []
    for photo in data.VALIDATION_PHOTOS:
        src = _photo(photo)
        hs, ws = src.shape[:2]
        for group, name, hf in PAIR_KINDS:
            h = hf()  # A px → B px
            # Scale so the more zoomed-in view samples the photo 1:1 at its centre.
            zoom = data.local_scale(np.linalg.inv(h), size)  # A px per B px at the centre
            s_a = max(1.0, 1.0 / zoom)
            a1 = data.view_homography(((ws - 1) / 2, (hs - 1) / 2), s_a, 0.0, size, (0.0, 0.0), 1.0, 0.0)
            a2 = a1 @ np.linalg.inv(h)  # B px → photo px
            img1, in1 = data.render(src, a1, size)
            img2, in2 = data.render(src, a2, size)
            img1[~in1] = 0.5
            img2[~in2] = 0.5
            img2 = img2 * rng.uniform(0.8, 1.2)
            img1 = img1 + rng.normal(0, 1.5 / 255, img1.shape)
            img2 = img2 + rng.normal(0, 1.5 / 255, img2.shape)
            pairs.append(dict(
                name=f"{photo.name}/{name}", group=group, h=h,
                image1=np.clip(np.round(img1 * 255), 0, 255).astype(np.uint8),
                image2=np.clip(np.round(img2 * 255), 0, 255).astype(np.uint8),
                inside1=in1, inside2=in2,
            ))
    return pairs


def grid_points(pair: Dict, step: int = STEP):
    """Grid points of A (x, y) whose GT lies inside B's photo area, and the GT (float)."""
    size = pair["inside1"].shape[0]
    ys, xs = np.mgrid[step // 2 : size : step, step // 2 : size : step]
    xs, ys = xs.ravel(), ys.ravel()
    keep = pair["inside1"][ys, xs]
    xs, ys = xs[keep], ys[keep]
    qx, qy = data.apply_h(pair["h"], xs.astype(np.float64), ys.astype(np.float64))
    ok = (qx >= 0) & (qx <= size - 1) & (qy >= 0) & (qy <= size - 1)
    ix, iy = np.clip(np.round(qx), 0, size - 1).astype(int), np.clip(np.round(qy), 0, size - 1).astype(int)
    ok &= pair["inside2"][iy, ix]
    return np.stack([xs[ok], ys[ok]], 1), np.stack([qx[ok], qy[ok]], 1)


def match_pair(d1: np.ndarray, d2: np.ndarray, pts: np.ndarray, normalize: bool = True):
    """NN over every pixel of B (first maximum in row-major order) → (match xy, mutual flags)."""
    import torch

    a = torch.from_numpy(np.ascontiguousarray(d1[pts[:, 1], pts[:, 0]], np.float32))
    b = torch.from_numpy(np.ascontiguousarray(d2.reshape(-1, d2.shape[-1]), np.float32))
    fa = torch.from_numpy(np.ascontiguousarray(d1.reshape(-1, d1.shape[-1]), np.float32))
    if normalize:
        a, b, fa = (torch.nn.functional.normalize(t, dim=1) for t in (a, b, fa))
    w = d2.shape[1]
    nn12 = torch.argmax(a @ b.t(), dim=1)
    back = torch.argmax(b[nn12] @ fa.t(), dim=1)
    m = np.stack([(nn12 % w).numpy(), (nn12 // w).numpy()], 1)
    mutual = back.numpy() == pts[:, 1] * d1.shape[1] + pts[:, 0]
    return m, mutual


def evaluate(describe: Callable[[np.ndarray], np.ndarray], normalize: bool = True, pairs=None) -> Dict:
    """``describe``: u8 ``[H, W, 3]`` → ``[H, W, C]``. Returns per-group and mean MMA / MNN."""
    pairs = pairs or make_pairs()
    per_pair, by_group = [], {}
    for p in pairs:
        pts, gt = grid_points(p)
        d1, d2 = describe(p["image1"]), describe(p["image2"])
        m, mutual = match_pair(d1, d2, pts, normalize)
        err = np.hypot(m[:, 0] - gt[:, 0], m[:, 1] - gt[:, 1])
        rec = {"name": p["name"], "group": p["group"], "points": int(len(pts)), "mnn": float(mutual.mean())}
        for t in THRESHOLDS:
            rec[f"mma{t}"] = float((err <= t).mean())
        per_pair.append(rec)
        by_group.setdefault(p["group"], []).append(rec)
    out = {"pairs": per_pair}
    keys = [f"mma{t}" for t in THRESHOLDS] + ["mnn"]
    for g, recs in by_group.items():
        out[g] = {k: round(float(np.mean([r[k] for r in recs])), 4) for k in keys}
    out["mean"] = {k: round(float(np.mean([r[k] for r in per_pair])), 4) for k in keys}
    return out


def model_describer(model) -> Callable[[np.ndarray], np.ndarray]:
    import baselines

    return lambda im: baselines.describe(model, im)


def real_validation(describe: Callable[[np.ndarray], np.ndarray], n: int = 48, step: int = 8,
                    pair_set: str = "homography") -> Dict:
    """eval.py's whole-image protocol on realpairs.py's held-out corpus pairs (the committed
    validation of issue 16; ``pair_set`` "degradation": its blur / JPEG / illumination set),
    L2-normalised descriptors: MMA@1/2/3/5 and mutual share per group and over all pairs, plus
    top1_201 on the same pairs."""
    import eval as ev

    pairs = _real_pairs(n, pair_set)
    r = ev.evaluate_real({"m": describe}, pairs, step=step)["m"]
    groups = list(dict.fromkeys(p["group"] for p in pairs))
    out = {g: {k: round(v, 4) for k, v in r["normalized"][g].items() if k not in ("pairs", "points")}
           for g in groups + ["all"]}
    out["top1_201"] = round(r["top1_201"]["all"], 4)
    return out


@functools.lru_cache(maxsize=2)
def _real_pairs(n: int, pair_set: str = "homography"):
    import realpairs

    if pair_set == "degradation":
        return realpairs.degradation_pairs(n)
    return realpairs.validation_pairs(n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=[], help="train.py checkpoint (repeatable)")
    ap.add_argument("--protocol", choices=["real", "skimage"], default="real",
                    help="real: eval.py's 48 held-out corpus pairs (realpairs.py); skimage: this file's 18 pairs")
    ap.add_argument("--step", type=int, default=8, help="grid step (real protocol)")
    ap.add_argument("--set", dest="pair_set", choices=["homography", "degradation"], default="homography",
                    help="real protocol: the 48 homography pairs, or the 24 blur / JPEG / illumination pairs")
    ap.add_argument("--pairs", type=int, default=0, help="real protocol: pairs (default 48 homography, 24 degradation)")
    ap.add_argument("--ncc", action="store_true", help="also NCC 9×9")
    ap.add_argument("--raw", action="store_true", help="skimage protocol: raw inner products (no L2 normalisation)")
    ap.add_argument("--json", default="")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import torch

    import train

    torch.set_num_threads(args.threads)
    methods = {}
    if args.ncc:
        import eval as ev

        methods["ncc9"] = ev.ncc_descriptors
    for ck in args.checkpoint:
        model, it = train.load_checkpoint(ck)
        methods[f"{ck}@{it}"] = model_describer(model)
    results = {}
    for name, fn in methods.items():
        if args.protocol == "real":
            n = args.pairs or (24 if args.pair_set == "degradation" else 48)
            results[name] = real_validation(fn, n=n, step=args.step, pair_set=args.pair_set)
            print(name, json.dumps(results[name]), flush=True)
        else:
            r = evaluate(fn, normalize=not args.raw)
            results[name] = r
            print(name, json.dumps({g: r[g] for g in r if g != "pairs"}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
