"""Train AutoScaler with the paper's siamese loss on synthetic pairs (data.py).

    nice -n 10 python tools/train/train.py --config tools/train/configs/x4-c32.json \
        --run-dir tools/train/runs/x4-c32 --iterations 6000 [--resume]

Loss (PAPER.md "Training", protocol.py): per sampled source pixel with valid GT, the 201
candidates are the rounded GT pixel + 200 negatives drawn in the ±radius window around it;
softmax cross-entropy over the inner products, GT as the class; no attention supervision.
Defaults are the paper's recipe: SGD, Nesterov momentum 0.9, lr 0.002 divided by 5 at 1/3 and
2/3 of the budget (the paper's "/5 every 50K" scaled to our budget), weight decay 1e-4, uniform
source pixels. The shipped models use ``--optimizer adam --lr 0.001 --textured`` and their own
``--lr-drops`` (tools/train/README.md has the measurements behind that choice). ``--config`` may
also name a Table 1 baseline (baselines.py).

The run directory gets ``checkpoint.pt`` (latest, written atomically every
``--checkpoint-every`` iterations), ``checkpoint-{N}.pt`` every ``--keep-every`` iterations and
``log.jsonl`` (one JSON object per logged iteration; validation entries carry ``val_*`` keys).
Everything a batch contains is a function of (seed, iteration), so a resumed run sees exactly the
data an uninterrupted one would.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data  # noqa: E402
import protocol  # noqa: E402


PREFETCH = 3


CACHED_KEYS = ("image1", "image2", "flow", "valid")


def _render_pair(seed, index, crop, source, mix=(0.0, 0.0)):
    if source == "synthetic":
        return data.train_pair(seed, index, data.PairOptions(size=crop))
    import train_pairs

    return train_pairs.train_pair(seed, index, crop, *mix)


def _cache_tag(source, seed=0, index=0, mix=(0.0, 0.0)):
    if source == "synthetic":
        return f"v{data.DATA_VERSION}"
    import train_pairs

    return f"real{train_pairs.PAIRS_VERSION}{train_pairs.pair_tag(seed, index, *mix)}"


def load_train_pair(seed, index, crop, cache_dir, source="synthetic", mix=(0.0, 0.0)):
    """``data.train_pair`` (``source`` "synthetic") or ``train_pairs.train_pair`` ("real"; ``mix``
    its scale-heavy and camera shares), through an optional on-disk cache shared by concurrent
    runs (a pair is a pure function of (data version, seed, index, crop, its kind), so the cache
    changes nothing)."""
    if not cache_dir:
        return _render_pair(seed, index, crop, source, mix)
    path = os.path.join(cache_dir, f"{_cache_tag(source, seed, index, mix)}-s{seed}-c{crop}-{index}.npz")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in CACHED_KEYS}
    except (OSError, ValueError, KeyError):
        pass
    p = _render_pair(seed, index, crop, source, mix)
    os.makedirs(cache_dir, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, **{k: p[k] for k in CACHED_KEYS})
    os.replace(tmp, path)
    return p


def make_batch(args_tuple):
    """Pairs and protocol samples for one iteration (runs in the data worker; numpy only)."""
    seed, it, pairs, crop, points, negatives, radius, gray, textured, cache_dir, daisy_radii, source = args_tuple[:12]
    mix = args_tuple[12] if len(args_tuple) > 12 else (0.0, 0.0)
    out = []
    for b in range(pairs):
        p = load_train_pair(seed, it * pairs + b, crop, cache_dir, source, mix)
        rng = np.random.default_rng([seed, it, b, 99])
        weight = protocol.texture_weight(p["image1"]) if textured else None
        src, gt, cand = protocol.pair_protocol(rng, p, points, negatives, radius, weight)
        i1, i2 = p["image1"], p["image2"]
        if gray:
            i1, i2 = data.luma(i1)[..., None], data.luma(i2)[..., None]
        extra = None
        if daisy_radii:
            import baselines

            extra = tuple(baselines.daisy_stack(im, daisy_radii).astype(np.float16) for im in (p["image1"], p["image2"]))
        gt = src.astype(np.float64) + p["flow"][src[:, 1], src[:, 0]]  # float GT in image 2
        out.append((i1, i2, src, cand, extra, gt))
    return it, out


def to_tensor_u8(images):
    import torch

    return torch.from_numpy(np.stack([im.transpose(2, 0, 1) for im in images]).copy())


def siamese_loss(d1, d2, srcs, cands, reduction="sum"):
    """Mean 201-way cross-entropy and train top-1 over all sampled pixels of the batch.

    ``d1``, ``d2``: ``[B, C, H, W]``; per pair ``src`` ``[P, 2]`` and ``cand`` ``[P, K, 2]`` (x, y).
    """
    import torch
    import torch.nn.functional as F

    logits = []
    for b, (src, cand) in enumerate(zip(srcs, cands)):
        if len(src) == 0:
            continue
        s = torch.from_numpy(src)
        c = torch.from_numpy(cand)
        a = d1[b][:, s[:, 1], s[:, 0]].t()  # [P, C]
        cd = d2[b][:, c[..., 1], c[..., 0]].permute(1, 2, 0)  # [P, K, C]
        logits.append(torch.einsum("pc,pkc->pk", a, cd))
    z = torch.cat(logits)
    target = torch.zeros(z.shape[0], dtype=torch.long)
    # The paper minimises the *sum* over training examples (its Eq. 1); "mean" divides by the
    # number of sampled pixels, which with lr 0.002 makes steps ~2000× smaller.
    loss = F.cross_entropy(z, target, reduction=reduction)
    acc = (z[:, 0] > z[:, 1:].max(dim=1).values).float().mean()
    return loss, float(acc)


def validate(model, pairs, gray, points=300, negatives=200, radius=32, seed=1):
    """Top-1 on the 201-candidate and the full-window protocols (model in eval mode)."""
    import torch

    import baselines

    was_training = model.training
    model.eval()
    hits_c, hits_w = [], []
    with torch.no_grad():
        for i, p in enumerate(pairs):
            rng = np.random.default_rng([seed, i])
            src, gt, cand = protocol.pair_protocol(rng, p, points, negatives, radius)
            i1, i2 = p["image1"], p["image2"]
            d1 = baselines.describe(model, i1)
            d2 = baselines.describe(model, i2)
            hits_c.append(protocol.top1_candidates(d1, d2, src, cand))
            hits_w.append(protocol.top1_window(d1, d2, src, gt, radius))
    model.train(was_training)
    return float(np.concatenate(hits_c).mean()), float(np.concatenate(hits_w).mean())


def build_model(config_dict):
    """(model, config) for an AutoScaler config of either version (model.build) or a Table 1
    baseline (baselines.build)."""
    import baselines
    import model as model_lib

    if config_dict.get("format") == "autoscaler-float":
        m = model_lib.build(config_dict)
        return m, m.config
    return baselines.build(config_dict)


def load_checkpoint(path):
    """(eval-mode model, iteration) from a train.py checkpoint (any config version, baselines)."""
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=False)
    m, _ = build_model(ck["config"])
    m.load_state_dict(ck["model"])
    return m.eval(), int(ck["iteration"])


def step_schedule(base, iterations, drops=2, factor=0.2, step=0):
    """``base`` ÷5 ``drops`` times, every ``step`` iterations or evenly over ``iterations``, as an
    ``--lr-schedule``."""
    step = step or math.ceil(iterations / (drops + 1))
    return [(k * step, base * factor**k) for k in range(drops + 1)]


def parse_lr_schedule(text):
    """``"0:1e-3,1200:2e-4"`` → [(0, 1e-3), (1200, 2e-4)]: lr from each iteration on, first at 0."""
    try:
        steps = [(int(a), float(b)) for a, b in (item.split(":") for item in text.split(","))]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lr-schedule {text!r}: expected ITER:LR[,ITER:LR...]") from None
    if not steps or steps[0][0] != 0 or any(b[0] <= a[0] for a, b in zip(steps, steps[1:])) or any(lr <= 0 for _, lr in steps):
        raise argparse.ArgumentTypeError(f"--lr-schedule {text!r}: iterations must start at 0 and increase, lrs be > 0")
    return steps


def scheduled_lr(it, steps):
    return [lr for start, lr in steps if start <= it][-1]


def lr_at(it, base, iterations, drops=2, factor=0.2, step=0):
    """The lr of iteration ``it`` under ``step_schedule``."""
    return scheduled_lr(it, step_schedule(base, iterations, drops, factor, step))


def atomic_torch_save(obj, path):
    import torch

    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--iterations", type=int, default=6000)
    ap.add_argument("--pairs", type=int, default=2, help="pairs per iteration")
    ap.add_argument("--crop", type=int, default=96)
    ap.add_argument("--points", type=int, default=1000, help="source pixels per pair")
    ap.add_argument("--negatives", type=int, default=200)
    ap.add_argument("--radius", type=int, default=32, help="negatives within ±radius of the GT")
    ap.add_argument("--lr", type=float, default=0.002)
    ap.add_argument("--data-cache", default="", help="directory caching training pairs across runs (optional)")
    ap.add_argument("--lr-drops", type=int, default=2, help="lr ÷5 this many times, evenly over --iterations")
    ap.add_argument("--lr-step", type=int, default=0, help="drop every this many iterations instead (0: evenly)")
    ap.add_argument("--lr-schedule", type=parse_lr_schedule, default=None,
                    help="piecewise-constant lr ITER:LR,... (first at 0); replaces --lr, --lr-drops and --lr-step")
    ap.add_argument("--optimizer", choices=["sgd", "adam"], default="sgd")
    ap.add_argument("--textured", action="store_true", help="sample training sources by texture (protocol.texture_weight)")
    ap.add_argument("--momentum", type=float, default=0.9)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--loss-reduction", choices=["sum", "mean"], default="mean",
                    help="mean over sampled pixels, or their sum (the paper's Eq. 1; diverges here with lr 0.002)")
    ap.add_argument("--loss-scale", type=float, default=1.0,
                    help="multiply the loss (a mean scaled by k = a sum over k pixel-equivalents)")
    ap.add_argument("--scale-pairs", type=float, default=0.0,
                    help="real pairs: this share of the pairs takes wave 1's scale-heavy geometry (train_pairs.py)")
    ap.add_argument("--camera-pairs", type=float, default=0.0,
                    help="real pairs: this share of the pairs goes through two cameras' exposures (train_pairs.camera_views)")
    ap.add_argument("--pairs-source", choices=["synthetic", "real"], default="synthetic",
                    help="data.py's synthetic pairs, or train_pairs.py's real-photo pairs (corpus train split)")
    ap.add_argument("--loss", choices=["paper", "matching"], default="paper",
                    help="paper: 201-way softmax over raw inner products; matching: losses.MatchingLoss "
                         "(normalised descriptors, cosine/T, 201-candidate term + whole-image negatives)")
    ap.add_argument("--temperature", type=float, default=0.07, help="matching: softmax temperature on cosines")
    ap.add_argument("--learn-temperature", action="store_true", help="matching: learn log(1/T), starting at --temperature")
    ap.add_argument("--w-window", type=float, default=1.0, help="matching: weight of the 201-candidate term")
    ap.add_argument("--w-dense", type=float, default=1.0, help="matching: weight of the whole-image term")
    ap.add_argument("--dense-stride", type=int, default=4, help="matching: B's pixels on this grid are the negatives")
    ap.add_argument("--dense-points", type=int, default=256, help="matching: source pixels per pair in the whole-image term")
    ap.add_argument("--dense-exclude", type=float, default=3.0, help="matching: grid pixels closer than this (px) to the GT are not negatives")
    ap.add_argument("--no-batch-negatives", action="store_true", help="matching: no negatives from the other pairs' B")
    ap.add_argument("--distill-from", default="", help="matching: a train.py checkpoint of a trained model, the frozen "
                    "teacher of the distillation term (its descriptors of the same images)")
    ap.add_argument("--w-fine", type=float, default=0.0, help="matching: weight of the pixel-precision term (losses.py)")
    ap.add_argument("--fine-radius", type=int, default=3, help="matching: the fine term's candidates lie within ±this of the GT")
    ap.add_argument("--fine-points", type=int, default=256, help="matching: source pixels per pair in the fine term")
    ap.add_argument("--w-distill", type=float, default=1.0, help="matching: weight of the distillation term (with --distill-from)")
    ap.add_argument("--val-mma-every", type=int, default=0,
                    help="every this many iterations, whole-image MMA validation (wholeval.py; 0: never)")
    ap.add_argument("--val-mma-protocol", choices=["real", "v3", "skimage"], default="real",
                    help="real: eval.py's protocol on realpairs.py's 48 held-out corpus pairs; v3: valsets.py's groups (--val-v3-pairs each); skimage: wholeval.py's 18")
    ap.add_argument("--val-v3-pairs", type=int, default=4,
                    help="v3 protocol: the first this many pairs of each valsets.py group (0: all 104 + stereo)")
    ap.add_argument("--val-mma-step", type=int, default=8, help="grid step of the real-pair validation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads; 1 is much faster than 2 when another process holds the other core")
    ap.add_argument("--checkpoint-every", type=int, default=100)
    ap.add_argument("--keep-every", type=int, default=1000)
    ap.add_argument("--val-every", type=int, default=500)
    ap.add_argument("--val-pairs", type=int, default=16)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init-from", default="", help="a new run starts from this train.py checkpoint's state (model, "
                    "optimizer, loss, iteration, torch RNG) — an A/B arm continuing a shipped run; its config may differ "
                    "from --config only where the weights do not (input_norm)")
    ap.add_argument("--input-norm", choices=["none", "image", "local"], default=None,
                    help="override the config's input_norm (NUMERICS.md §13); version-2 configs only")
    ap.add_argument("--max-seconds", type=float, default=0, help="stop (with a checkpoint) after this long; 0 = no limit")
    ap.add_argument("--stop-at", type=int, default=0, help="stop (with a checkpoint) after this iteration; the lr schedule stays that of --iterations")
    args = ap.parse_args(argv)
    lr_schedule = args.lr_schedule or step_schedule(args.lr, args.iterations, args.lr_drops, step=args.lr_step)

    import torch

    import baselines

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    os.makedirs(args.run_dir, exist_ok=True)
    ck_path = os.path.join(args.run_dir, "checkpoint.pt")
    log_path = os.path.join(args.run_dir, "log.jsonl")

    with open(args.config) as f:
        config_dict = json.load(f)
    if args.input_norm is not None:
        if config_dict.get("version") != 2:
            raise SystemExit("--input-norm needs a version-2 config")
        config_dict = {**config_dict, "input_norm": args.input_norm}
    model, cfg = build_model(config_dict)
    matching = None
    groups = [{"params": list(model.parameters())}]
    if args.loss == "matching":
        import losses

        matching = losses.MatchingLoss(
            temperature=args.temperature, learn_temperature=args.learn_temperature, w_window=args.w_window,
            w_dense=args.w_dense, dense_stride=args.dense_stride, dense_points=args.dense_points,
            dense_exclude=args.dense_exclude, batch_negatives=not args.no_batch_negatives,
            inputs_normalized=bool(getattr(cfg, "normalize", False)),
            w_distill=args.w_distill if args.distill_from else 0.0,
            w_fine=args.w_fine, fine_radius=args.fine_radius, fine_points=args.fine_points,
        )
        if args.learn_temperature:
            groups.append({"params": [matching.log_scale], "weight_decay": 0.0})
    teacher = None
    if args.distill_from:
        if matching is None:
            raise SystemExit("--distill-from needs --loss matching")
        teacher, teacher_it = load_checkpoint(args.distill_from)
        teacher_channels = getattr(getattr(teacher, "config", None), "input_channels", None)
        if teacher_channels != cfg.input_channels:
            raise SystemExit(f"{args.distill_from}: the teacher reads {teacher_channels} input channels, the model {cfg.input_channels}")
        teacher.requires_grad_(False)
        print(f"teacher: {args.distill_from} (iteration {teacher_it})", flush=True)
    if args.optimizer == "sgd":
        opt = torch.optim.SGD(groups, lr=args.lr, momentum=args.momentum, nesterov=True, weight_decay=args.weight_decay)
    else:
        opt = torch.optim.Adam(groups, lr=args.lr, weight_decay=args.weight_decay)
    start, elapsed = 0, 0.0
    if args.resume and os.path.exists(ck_path):
        ck = torch.load(ck_path, map_location="cpu", weights_only=False)
        if ck["config"] != cfg.to_json_dict():
            raise SystemExit(f"{ck_path}: checkpoint config differs from {args.config}")
        model.load_state_dict(ck["model"])
        if matching is not None:
            matching.load_state_dict(ck["loss"])
        opt.load_state_dict(ck["optimizer"])
        start, elapsed = ck["iteration"], ck.get("elapsed", 0.0)
        torch.set_rng_state(ck["torch_rng"])
        # Drop log lines past the checkpoint: those iterations are redone.
        if os.path.exists(log_path):
            with open(log_path) as f:
                keep = [ln for ln in f if ln.strip() and json.loads(ln)["iter"] <= start]
            with open(log_path + ".tmp", "w") as f:
                f.writelines(keep)
            os.replace(log_path + ".tmp", log_path)
        print(f"resumed at iteration {start}", flush=True)
    elif os.path.exists(ck_path):
        raise SystemExit(f"{ck_path} exists: pass --resume or use a new --run-dir")
    elif args.init_from:
        ck = torch.load(args.init_from, map_location="cpu", weights_only=False)
        mine = {k: v for k, v in cfg.to_json_dict().items() if k != "input_norm"}
        theirs = {k: v for k, v in ck["config"].items() if k != "input_norm"}
        if mine != theirs:
            raise SystemExit(f"{args.init_from}: its config differs from {args.config} beyond input_norm")
        model.load_state_dict(ck["model"])
        if matching is not None and "loss" in ck:
            matching.load_state_dict(ck["loss"])
        opt.load_state_dict(ck["optimizer"])
        start = ck["iteration"]
        torch.set_rng_state(ck["torch_rng"])
        print(f"initialised from {args.init_from} at iteration {start}", flush=True)
    with open(os.path.join(args.run_dir, "args.json"), "w") as f:
        json.dump(vars(args), f, indent=2)

    gray = cfg.input_channels == 1
    val = data.validation_pairs(args.val_pairs, data.PairOptions(size=args.crop))
    if gray:
        for p in val:
            p["image1"], p["image2"] = data.luma(p["image1"]), data.luma(p["image2"])

    def save(it):
        ck = {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "iteration": it,
            "elapsed": elapsed,
            "config": cfg.to_json_dict(),
            "args": vars(args),
            "torch_rng": torch.get_rng_state(),
        }
        if matching is not None:
            ck["loss"] = matching.state_dict()
        atomic_torch_save(ck, ck_path)
        if it % args.keep_every == 0:
            atomic_torch_save(ck, os.path.join(args.run_dir, f"checkpoint-{it}.pt"))

    def job(it):
        return (args.seed, it, args.pairs, args.crop, args.points, args.negatives, args.radius, gray, args.textured, args.data_cache,
                tuple(cfg.daisy_radii) if getattr(model, "needs_daisy", False) else (), args.pairs_source,
                (args.scale_pairs, args.camera_pairs))

    ctx = mp.get_context("fork")
    model.train()
    t_run = time.time()
    with ctx.Pool(1) as pool, open(log_path, "a") as log:
        loss_acc, n_acc, t_last, extra_acc = 0.0, 0.0, time.time(), {}
        # One data worker, at most PREFETCH batches ahead (imap would race through the whole run).
        pending = [pool.apply_async(make_batch, (job(i),)) for i in range(start, min(start + PREFETCH, args.iterations))]
        next_it = start + len(pending)
        while pending:
            it, batch = pending.pop(0).get()
            if next_it < args.iterations:
                pending.append(pool.apply_async(make_batch, (job(next_it),)))
                next_it += 1
            t0 = time.time()
            lr = scheduled_lr(it, lr_schedule)
            for g in opt.param_groups:
                g["lr"] = lr
            i1 = to_tensor_u8([b[0] for b in batch])
            i2 = to_tensor_u8([b[1] for b in batch])
            from model import model_input

            daisy = None
            if getattr(model, "needs_daisy", False):
                daisy = baselines.daisy_tensor([b[4][0] for b in batch] + [b[4][1] for b in batch])
            x = model_input(model, torch.cat([i1, i2]))
            d, _ = model(x, daisy) if daisy is not None else model(x)
            d1, d2 = d[: len(batch)], d[len(batch) :]
            if matching is None:
                loss, acc = siamese_loss(d1, d2, [b[2] for b in batch], [b[3] for b in batch], args.loss_reduction)
                extra = {}
            else:
                taught = None
                if teacher is not None:
                    with torch.no_grad():
                        t, _ = teacher(model_input(teacher, torch.cat([i1, i2])))
                    taught = (t[: len(batch)], t[len(batch) :])
                loss, extra = matching(d1, d2, [b[2] for b in batch], [b[3] for b in batch], [b[5] for b in batch], taught)
                acc = extra.pop("top1_201")
            n_pts = sum(len(b[2]) for b in batch)
            per_pixel = float(loss.detach()) / (n_pts if args.loss_reduction == "sum" else 1)
            for k, v in extra.items():
                extra_acc[k] = extra_acc.get(k, 0.0) + v
            loss = loss * args.loss_scale
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            elapsed += time.time() - t0
            done = it + 1
            # Logged per pixel whatever the reduction, so runs stay comparable.
            loss_acc += per_pixel
            n_acc += acc
            if done % args.log_every == 0 or done == args.iterations:
                k = args.log_every if done % args.log_every == 0 else done % args.log_every
                now = time.time()
                rec = {
                    "iter": done,
                    "loss": round(loss_acc / k, 5),
                    "train_top1_201": round(n_acc / k, 4),
                    "lr": lr,
                    "s_per_iter": round((now - t_last) / k, 3),
                    "wall": round(now - t_run, 1),
                }
                rec.update({key: round(v / k, 5) for key, v in extra_acc.items()})
                log.write(json.dumps(rec) + "\n")
                log.flush()
                print(json.dumps(rec), flush=True)
                loss_acc, n_acc, t_last, extra_acc = 0.0, 0.0, now, {}
            if done % args.val_every == 0 or done == args.iterations:
                a201, awin = validate(model, val, gray, radius=args.radius)
                rec = {"iter": done, "val_top1_201": round(a201, 4), "val_top1_window": round(awin, 4)}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                print(json.dumps(rec), flush=True)
            if args.val_mma_every and (done % args.val_mma_every == 0 or done == args.iterations):
                import wholeval

                was = model.training
                model.eval()
                rec = {"iter": done}
                if args.val_mma_protocol == "v3":
                    import valsets

                    r = valsets.validate(wholeval.model_describer(model), per_group=args.val_v3_pairs or None)
                    rec.update({f"val_v3_{k}": v for k, v in r.items()})
                elif args.val_mma_protocol == "real":
                    r = wholeval.real_validation(wholeval.model_describer(model), step=args.val_mma_step)
                    for g in ("viewpoint", "zoom", "zoom_rot"):
                        rec[f"val_real_{g}_mma3"] = r[g]["mma@3"]
                    rec.update({f"val_real_all_{k}": v for k, v in r["all"].items()})
                    rec["val_real_top1_201"] = r["top1_201"]
                else:
                    r = wholeval.evaluate(wholeval.model_describer(model))
                    for g in ("viewpoint", "zoom", "zoom_rot", "mean"):
                        rec.update({f"val_{g}_{k}": v for k, v in r[g].items() if k in ("mma3", "mnn") or g == "mean"})
                model.train(was)
                log.write(json.dumps(rec) + "\n")
                log.flush()
                print(json.dumps(rec), flush=True)
            if done % args.checkpoint_every == 0 or done == args.iterations:
                save(done)
            if args.stop_at and done >= args.stop_at:
                save(done)
                print(f"stopping at iteration {done} (--stop-at)", flush=True)
                break
            if args.max_seconds and time.time() - t_run > args.max_seconds:
                save(done)
                print(f"stopping after {args.max_seconds}s at iteration {done}", flush=True)
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
