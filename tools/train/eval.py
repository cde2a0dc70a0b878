"""Top-1 correspondence accuracy on the fixed validation pairs (data.validation_pairs).

    python tools/train/eval.py --checkpoint tools/train/runs/x4-c32/checkpoint.pt [--json OUT]
    python tools/train/eval.py --weights M.safetensors --config M.json
    python tools/train/eval.py --baselines-only
    python tools/train/eval.py --weights M.safetensors --config M.json --blob M.asq   # + the int8 engine

Two numbers per method (protocol.py):
- ``top1_201``: the GT among the paper's 201 candidates (GT + 200 negatives drawn in the ±radius
  window), the same sampling as training, fixed seed;
- ``top1_window``: the best of every pixel of the ±radius window (radius 32) is the GT.
Methods: the model (float, eval mode; any Table 1 model for ``--checkpoint``), the int8 engine
on a quantized blob (``--blob``, through the ``autoscaler`` CLI: engine_eval.py), NCC of 9×9 luma
patches, and skimage DAISY (luma, radius 15, 3 rings, 8 histograms, 8 orientations,
L2-normalised) — all on the same pairs, the same source pixels and the same candidates.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data  # noqa: E402
import protocol  # noqa: E402


def ncc_descriptors(image_u8: np.ndarray, patch: int = 9) -> np.ndarray:
    """Zero-mean, unit-norm ``patch``² luma patches: inner product = NCC. ``[H, W, patch²]``."""
    g = data.luma(image_u8).astype(np.float64) if image_u8.ndim == 3 else image_u8.astype(np.float64)
    r = patch // 2
    padded = np.pad(g, r, mode="reflect")
    win = np.lib.stride_tricks.sliding_window_view(padded, (patch, patch))
    d = win.reshape(g.shape[0], g.shape[1], patch * patch)
    d = d - d.mean(axis=2, keepdims=True)
    n = np.linalg.norm(d, axis=2, keepdims=True)
    return (d / np.maximum(n, 1e-6)).astype(np.float32)


def daisy_descriptors(image_u8: np.ndarray, radius: int = 15) -> np.ndarray:
    """Dense DAISY at every pixel (image reflect-padded by the radius), unit norm."""
    from skimage.feature import daisy

    g = data.luma(image_u8) if image_u8.ndim == 3 else image_u8
    padded = np.pad(g.astype(np.float64) / 255.0, radius, mode="reflect")
    d = daisy(padded, step=1, radius=radius, rings=3, histograms=8, orientations=8, normalization="l2")
    assert d.shape[:2] == g.shape, d.shape
    n = np.linalg.norm(d, axis=2, keepdims=True)
    return (d / np.maximum(n, 1e-12)).astype(np.float32)


def evaluate(methods, pairs, points, negatives, radius, seed):
    """``methods``: name → function(u8 image) → ``[H, W, C]`` descriptors."""
    hits = {m: ([], []) for m in methods}
    times = {m: 0.0 for m in methods}
    for i, p in enumerate(pairs):
        rng = np.random.default_rng([seed, i])
        src, gt, cand = protocol.pair_protocol(rng, p, points, negatives, radius)
        for name, fn in methods.items():
            t = time.time()
            d1, d2 = fn(p["image1"]), fn(p["image2"])
            times[name] += time.time() - t
            hits[name][0].append(protocol.top1_candidates(d1, d2, src, cand))
            hits[name][1].append(protocol.top1_window(d1, d2, src, gt, radius))
    out = {}
    for name, (c, w) in hits.items():
        c, w = np.concatenate(c), np.concatenate(w)
        out[name] = {
            "top1_201": float(c.mean()),
            "top1_window": float(w.mean()),
            "points": int(len(c)),
            "descriptor_seconds": round(times[name], 2),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="train.py checkpoint")
    src.add_argument("--weights", help="exported NAME.safetensors (needs --config)")
    src.add_argument("--baselines-only", action="store_true")
    ap.add_argument("--config")
    ap.add_argument("--blob", help="also evaluate this quantized blob (.asq) on the int8 engine")
    ap.add_argument("--cli", help="the autoscaler binary for --blob (default target/release/autoscaler)")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--crop", type=int, default=96)
    ap.add_argument("--points", type=int, default=500, help="source pixels per pair")
    ap.add_argument("--negatives", type=int, default=200)
    ap.add_argument("--radius", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the results as JSON to this file ('-' = stdout)")
    args = ap.parse_args(argv)

    methods = {}
    label = None
    if args.checkpoint or args.weights:
        import torch

        import baselines
        from model import load_model

        torch.set_num_threads(args.threads)
        if args.checkpoint:
            model, it = baselines.load_checkpoint(args.checkpoint)
            label = f"model@{it}"
        else:
            if not args.config:
                ap.error("--weights needs --config")
            model = load_model(args.weights, args.config)
            label = "model"
        model.eval()
        methods[label] = lambda im: baselines.describe(model, im)
    elif not args.baselines_only and not args.blob:
        ap.error("give --checkpoint, --weights, --blob or --baselines-only")
    if args.blob:
        from engine_eval import DEFAULT_CLI, engine_describer

        methods["int8"] = engine_describer(args.blob, args.cli or DEFAULT_CLI)
    if not args.no_baselines:
        methods["ncc9x9"] = ncc_descriptors
        methods["daisy"] = daisy_descriptors

    pairs = data.validation_pairs(args.pairs, data.PairOptions(size=args.crop))
    res = evaluate(methods, pairs, args.points, args.negatives, args.radius, args.seed)
    meta = {
        "pairs": args.pairs,
        "crop": args.crop,
        "points_per_pair": args.points,
        "negatives": args.negatives,
        "radius": args.radius,
        "seed": args.seed,
        "validation_photos": [p.name for p in data.VALIDATION_PHOTOS],
        "validation_textures": [f"dead_leaves:{k}" for k in data.VALIDATION_DEAD_LEAVES_SEEDS],
        "data_version": data.DATA_VERSION,
    }
    print(f"validation: {args.pairs} pairs of {args.crop}x{args.crop} from {meta['validation_photos']} "
          f"and {len(meta['validation_textures'])} dead-leaves textures, "
          f"radius {args.radius}, {args.negatives} negatives, seed {args.seed}")
    print(f"{'method':<16} {'top1_201':>9} {'top1_window':>12} {'points':>7}")
    for name, r in res.items():
        print(f"{name:<16} {100 * r['top1_201']:>8.2f}% {100 * r['top1_window']:>11.2f}% {r['points']:>7}")
    if args.json:
        blob = json.dumps({"meta": meta, "results": res}, indent=2)
        if args.json == "-":
            print(blob)
        else:
            tmp = args.json + ".tmp"
            with open(tmp, "w") as f:
                f.write(blob + "\n")
            os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
