"""Correspondence accuracy: whole-image matching on real-photo pairs (realpairs.py) and top-1 on
the fixed synthetic validation pairs (data.validation_pairs).

    python tools/train/eval.py --checkpoint tools/train/runs/x4-c32/checkpoint.pt [--json OUT]
    python tools/train/eval.py --weights M.safetensors --config M.json
    python tools/train/eval.py --models model-weights/autoscaler-x4-c32 model-weights/autoscaler-x2-c32
    python tools/train/eval.py --baselines-only
    python tools/train/eval.py --weights M.safetensors --config M.json --blob M.asq   # + the int8 engine
    python tools/train/eval.py ... --protocol real        # or synthetic; default both

Real pairs (``--protocol real``, needs ``python tools/train/corpus.py fetch`` once): 48 pairs of
320×240 views of the corpus's held-out photos related by exact homographies, 16 per group
(viewpoint, zoom, zoom + rotation; realpairs.py). For a grid of points in A (step ``--step``)
whose true correspondent lies in B, the match is the best inner product over every pixel of B
(matching.py); MMA@1/2/3/5, the mutual-nearest-neighbour share and mutual & within 3 px, each
the mean over the pairs of a group, and over all pairs; once on the raw descriptors and once
L2-normalised per pixel (cosine). Also ``top1_201`` on the same real pairs (the paper's
protocol, GT from the homography). NCC and DAISY descriptors are unit-norm already, so their raw
and normalised rows agree.

Synthetic pairs, two numbers per method (protocol.py):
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
import matching  # noqa: E402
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


def _real_flow_pair(p: dict) -> dict:
    """The real pair as protocol.pair_protocol wants it: flow and validity of every A pixel."""
    h, w = p["image1"].shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    qx, qy = data.apply_h(p["h"], xx, yy)
    valid = (qx >= 0) & (qx <= w - 1) & (qy >= 0) & (qy <= h - 1)
    return {"valid": valid, "flow": np.stack([qx - xx, qy - yy], -1).astype(np.float32)}


def evaluate_real(methods, pairs, step: int = 8, points: int = 500, negatives: int = 200, radius: int = 32,
                  seed: int = 1) -> dict:
    """Whole-image matching (raw and L2-normalised) and 201-candidate top-1 on real pairs.

    Returns ``{method: {"raw": {group: pooled, ..., "all": pooled}, "normalized": ...,
    "top1_201": {group: share, "all": share}, "pairs": [per-pair records]}}``."""
    out = {}
    for name, fn in methods.items():
        per = {"raw": [], "normalized": []}
        top1 = []
        records = []
        t0 = time.time()
        for i, p in enumerate(pairs):
            d1, d2 = fn(p["image1"]), fn(p["image2"])
            rec = {"group": p["group"], "source": p["source"], "params": p["params"]}
            for mode in ("raw", "normalized"):
                r = matching.match_whole_image(d1, d2, p["h"], step=step, normalize=mode == "normalized")
                per[mode].append(r)
                rec[mode] = {k: v for k, v in r.items() if k not in ("errors", "mutual_mask")}
            rng = np.random.default_rng([seed, i])
            src, gt, cand = protocol.pair_protocol(rng, _real_flow_pair(p), points, negatives, radius)
            hit = protocol.top1_candidates(d1, d2, src, cand)
            top1.append(float(hit.mean()) if len(hit) else float("nan"))
            rec["top1_201"] = top1[-1]
            records.append(rec)
        res = {}
        # The groups the pairs carry, in their order (realpairs.GROUPS or DEGRADATION_GROUPS).
        groups = list(dict.fromkeys(p["group"] for p in pairs))
        for mode in ("raw", "normalized"):
            res[mode] = {g: matching.pool([r for r, p in zip(per[mode], pairs) if p["group"] == g])
                         for g in groups}
            res[mode]["all"] = matching.pool(per[mode])
        res["top1_201"] = {g: float(np.nanmean([t for t, p in zip(top1, pairs) if p["group"] == g]))
                           for g in groups}
        res["top1_201"]["all"] = float(np.nanmean(top1))
        res["pairs"] = records
        res["seconds"] = round(time.time() - t0, 1)
        out[name] = res
        print(f"  {name}: {res['seconds']} s", file=sys.stderr, flush=True)
    return out


def print_real(res: dict, n_pairs: int, step: int) -> None:
    import realpairs

    print(f"real pairs: {n_pairs} ({', '.join(realpairs.GROUPS)}), 320x240, grid step {step}; "
          "MMA@3 by whole-image NN, mean over pairs")
    g = realpairs.GROUPS
    head = "".join(f"{x:>10}" for x in g) + f"{'all':>8}{'MMA@1':>7}{'@2':>6}{'@5':>6}{'mutual':>8}{'mut&3':>7}{'top1_201':>9}"
    print(f"{'method':<34}{head}")
    for name, r in res.items():
        for mode in ("raw", "normalized"):
            m = r[mode]
            cells = "".join(f"{100 * m[x]['mma@3']:>9.1f}%" for x in g)
            cells += f"{100 * m['all']['mma@3']:>7.1f}%{100 * m['all']['mma@1']:>6.1f}%{100 * m['all']['mma@2']:>5.1f}%"
            cells += f"{100 * m['all']['mma@5']:>5.1f}%{100 * m['all']['mutual']:>7.1f}%{100 * m['all']['mutual_mma@3']:>6.1f}%"
            t = f"{100 * r['top1_201']['all']:>8.1f}%" if mode == "raw" else ""
            print(f"{name + ' ' + mode:<34}{cells}{t}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="train.py checkpoint")
    src.add_argument("--weights", help="exported NAME.safetensors (needs --config)")
    src.add_argument("--baselines-only", action="store_true")
    src.add_argument("--models", nargs="+", metavar="PREFIX",
                     help="exported models PREFIX.safetensors + PREFIX.json (label: the file name)")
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
    ap.add_argument("--protocol", choices=("both", "real", "synthetic"), default="both")
    ap.add_argument("--real-pairs", type=int, default=48, help="real-photo pairs (a multiple of 3)")
    ap.add_argument("--real-seed", type=int, default=None, help="default: realpairs.DEFAULT_SEED")
    ap.add_argument("--step", type=int, default=8, help="grid step in A for whole-image matching")
    args = ap.parse_args(argv)

    methods = {}
    label = None
    if args.checkpoint or args.weights or args.models:
        import torch

        import baselines
        from model import load_model

        torch.set_num_threads(args.threads)
        if args.models:
            for prefix in args.models:
                m = load_model(prefix + ".safetensors", prefix + ".json").eval()
                methods[os.path.basename(prefix)] = (lambda mm: lambda im: baselines.describe(mm, im))(m)
        elif args.checkpoint:
            model, it = baselines.load_checkpoint(args.checkpoint)
            label = f"model@{it}"
        else:
            if not args.config:
                ap.error("--weights needs --config")
            model = load_model(args.weights, args.config)
            label = "model"
        if not args.models:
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

    meta = {"protocol": args.protocol}
    results = {}
    real = None
    if args.protocol in ("both", "real"):
        import realpairs

        seed = realpairs.DEFAULT_SEED if args.real_seed is None else args.real_seed
        try:
            rp = realpairs.validation_pairs(args.real_pairs, seed)
        except FileNotFoundError as e:
            if args.protocol == "real":
                raise
            print(f"real pairs skipped ({e})", file=sys.stderr)
            rp = None
        if rp:
            real = evaluate_real(methods, rp, args.step, args.points, args.negatives, args.radius, args.seed)
            meta["real"] = {
                "pairs": len(rp), "seed": seed, "step": args.step, "version": realpairs.VERSION,
                "size": list(rp[0]["image1"].shape[1::-1]),
                "photos": sorted({p["source"] for p in rp}),
            }
            print_real(real, len(rp), args.step)
    if args.protocol in ("both", "synthetic"):
        pairs = data.validation_pairs(args.pairs, data.PairOptions(size=args.crop))
        res = evaluate(methods, pairs, args.points, args.negatives, args.radius, args.seed)
        results = res
        meta.update({
            "pairs": args.pairs,
            "crop": args.crop,
            "points_per_pair": args.points,
            "negatives": args.negatives,
            "radius": args.radius,
            "seed": args.seed,
            "validation_photos": [p.name for p in data.VALIDATION_PHOTOS],
            "validation_textures": [f"dead_leaves:{k}" for k in data.VALIDATION_DEAD_LEAVES_SEEDS],
            "data_version": data.DATA_VERSION,
        })
        m = meta
        print(f"synthetic validation: {args.pairs} pairs of {args.crop}x{args.crop} from {m['validation_photos']} "
              f"and {len(m['validation_textures'])} dead-leaves textures, "
              f"radius {args.radius}, {args.negatives} negatives, seed {args.seed}")
        print(f"{'method':<16} {'top1_201':>9} {'top1_window':>12} {'points':>7}")
        for name, r in res.items():
            print(f"{name:<16} {100 * r['top1_201']:>8.2f}% {100 * r['top1_window']:>11.2f}% {r['points']:>7}")
    if args.json:
        # "results": the synthetic protocol, as before; "real": the real-pair protocol.
        blob = json.dumps({"meta": meta, "results": results, "real": real}, indent=2)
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
