"""Export an AutoScaler model: ``NAME.safetensors`` + ``NAME.json`` (docs/FORMAT.md §1) and the
golden tensors ``NAME.golden.safetensors`` for the Rust tests.

Trained model (a checkpoint written by train.py)::

    python tools/train/export.py --checkpoint tools/train/runs/x4-c32/checkpoint.pt \
        --out model-weights/autoscaler-x4-c32

Random-init model for development (reproducible: same seed, same bytes)::

    python tools/train/export.py --random --config tools/train/configs/x4-c8.json --seed 0 \
        --out tests/data/random/random-x4-c8

Either config version works: a version-2 config (FORMAT.md §1.1) gives a ``GraphNet``. The
small version-2 test model with every op kind (tests/data/README.md)::

    python tools/train/export.py --random --config tests/data/random/random-graph-c8.json \
        --seed 0 --out tests/data/random/random-graph-c8 \
        --images '' --random-sizes 1x1,2x3,3x1,5x4,7x5,11x13,17x24

Golden file: for every ``tests/data/images/*.png`` (sorted by name) with stem ``S``:
``S.descriptors`` f32 ``[H, W, C_out]`` and, for attention variants, ``S.attention`` f32
``[H, W, K]`` — PyTorch eval mode — plus ``S.image`` u8 ``[H, W, C_in]``, the exact pixels the
model was given. ``--images`` may also name one PNG; ``--random-sizes HxW,...`` adds seeded
random-pixel images with stems ``random-HxW`` (odd and tiny sizes, where strided maps, bilinear
borders and 1-pixel maps matter). For a gray model (input_channels 1) that is the luma of the RGB PNG computed with
NUMERICS.md §1 (``Y = (77R + 150G + 29B + 128) >> 8``).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from model import (  # noqa: E402
    AutoScaler,
    GraphNet,
    build,
    config_from_dict,
    describe_u8,
    load_config,
    luma_u8,
    model_input,
)

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
DEFAULT_IMAGES = os.path.join(REPO, "tests", "data", "images")
DEFAULT_CALIBRATION = os.path.join(REPO, "tests", "data", "calibration")


def read_png_u8(path: str) -> np.ndarray:
    from skimage.io import imread

    im = imread(path)
    if im.dtype != np.uint8:
        raise ValueError(f"{path}: expected 8-bit pixels, got {im.dtype}")
    if im.ndim == 3 and im.shape[2] == 4:
        im = im[..., :3]
    return im


def model_input_u8(model: AutoScaler, im: np.ndarray) -> np.ndarray:
    """The ``[H, W, C_in]`` u8 pixels the model sees for a PNG (luma for gray models)."""
    if im.ndim == 2:
        im = im[..., None]
    if model.config.input_channels == 1 and im.shape[2] == 3:
        im = luma_u8(im)[..., None]
    return np.ascontiguousarray(im)


def _atomic_write_bytes(path: str, writer) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    os.close(fd)
    try:
        writer(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def float_state(model: AutoScaler) -> dict:
    """FORMAT.md §1 tensors as contiguous f32 (``num_batches_tracked`` dropped)."""
    out = {}
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue
        out[k] = v.detach().to(torch.float32).contiguous().clone()
    return out


def write_model(model: AutoScaler, out_prefix: str, normalize_rounding=None) -> None:
    state = float_state(model)
    cfg = model.config.to_json_dict()
    if normalize_rounding is not None:
        cfg.pop("normalize_rounding", None)
        if normalize_rounding != "nearest":
            if not cfg.get("normalize"):
                raise SystemExit("--normalize-rounding needs a model that normalises its descriptors")
            cfg["normalize_rounding"] = normalize_rounding
    _atomic_write_bytes(out_prefix + ".safetensors", lambda p: save_file(state, p, metadata={"format": "pt"}))

    def wj(p):
        with open(p, "w") as f:
            json.dump(cfg, f, indent=2)
            f.write("\n")

    _atomic_write_bytes(out_prefix + ".json", wj)


def golden_inputs(model, image_dir: str, random_sizes=(), seed: int = 12345):
    """``(stem, [H, W, C_in] u8)`` of every golden input: the PNGs of ``image_dir`` (a directory,
    sorted by name, or one PNG file; none when empty), then a seeded random image of each
    ``(h, w)``."""
    if not image_dir:
        paths = []
    elif os.path.isfile(image_dir):
        paths = [image_dir]
    else:
        paths = sorted(glob.glob(os.path.join(image_dir, "*.png")))
    if not paths and not random_sizes:
        raise ValueError(f"no PNG images in {image_dir}")
    out = [(os.path.splitext(os.path.basename(p))[0], model_input_u8(model, read_png_u8(p))) for p in paths]
    rng = np.random.default_rng(seed)
    for h, w in random_sizes:
        img = rng.integers(0, 256, size=(h, w, model.config.input_channels), dtype=np.uint8)
        out.append((f"random-{h}x{w}", img))
    return out


def parse_sizes(text: str):
    """``"1x1,7x5"`` → ``[(1, 1), (7, 5)]`` (height × width)."""
    if not text:
        return []
    sizes = []
    for part in text.split(","):
        h, w = part.lower().split("x")
        sizes.append((int(h), int(w)))
    return sizes


def write_golden(model, out_prefix: str, image_dir: str, random_sizes=()) -> dict:
    model.eval()
    tensors = {}
    stats = {}
    for stem, x in golden_inputs(model, image_dir, random_sizes):
        d, a = describe_u8(model, x)
        tensors[f"{stem}.image"] = torch.from_numpy(x.copy())
        tensors[f"{stem}.descriptors"] = d.to(torch.float32).contiguous()
        st = {"shape": list(d.shape), "desc_std": float(d.std()), "desc_absmax": float(d.abs().max())}
        if a is not None:
            tensors[f"{stem}.attention"] = a.to(torch.float32).contiguous()
            st["att_mean"] = [round(float(v), 4) for v in a.mean(dim=(0, 1))]
            st["att_max_mean"] = float(a.max(dim=2).values.mean())
        stats[stem] = st
    _atomic_write_bytes(out_prefix + ".golden.safetensors", lambda p: save_file(tensors, p))
    return stats


def _residual_bns(model) -> set:
    """Names of the BN modules whose output feeds a residual sum: ``…bn2`` of a version-1 block,
    the BN of a version-2 conv with ``residual`` or of a conv feeding an ``add``."""
    if not isinstance(model, GraphNet):
        return {n for n, m in model.named_modules() if isinstance(m, torch.nn.BatchNorm2d) and n.endswith("bn2")}
    names = set()
    for list_name in ("feature", "attention"):
        layers = getattr(model.config, list_name) or []
        summed = set()
        for l in layers:
            if l["op"] == "add":
                summed.update(l["in"])
        for l in layers:
            if l["op"] == "conv" and not l.get("bias", False) and ("residual" in l or l["name"] in summed):
                names.add(f"{list_name}.{l['name']}.bn")
    return names


def _head_conv(model):
    """The attention head's ``Conv2d``."""
    if isinstance(model, GraphNet):
        return model.attention.layer(model.config.attention[-1]["name"]).conv
    return model.attention.head


def random_init(model, seed: int, calibration_dir: str) -> None:
    """Non-degenerate random weights whose eval-mode BN is far from identity.

    Kaiming-normal convs; BN γ, β random; running statistics first measured on the calibration
    crops at every pyramid level (so activations stay O(1)) and then perturbed, so that folding
    BN into the conv (NUMERICS.md §4) changes the weights and biases noticeably. Works for
    version-1 (AutoScaler) and version-2 (GraphNet) models.
    """
    g = torch.Generator().manual_seed(seed)

    def normal(shape, std):
        return torch.randn(shape, generator=g) * std

    def uniform(shape, lo, hi):
        return lo + (hi - lo) * torch.rand(shape, generator=g)

    bns = []
    residual_bns = _residual_bns(model)
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.Conv2d):
            fan_in = (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]
            with torch.no_grad():
                m.weight.copy_(normal(m.weight.shape, (2.0 / fan_in) ** 0.5))
                if m.bias is not None:
                    m.bias.copy_(normal(m.bias.shape, 0.3))
        elif isinstance(m, torch.nn.BatchNorm2d):
            bns.append((name, m))
            with torch.no_grad():
                m.weight.copy_(uniform(m.weight.shape, 0.6, 1.4))
                # The second BN of a block feeds the residual sum: keep it smaller so the
                # residual stream does not grow block after block.
                if name in residual_bns:
                    m.weight.mul_(0.5)
                m.bias.copy_(normal(m.bias.shape, 0.2))

    # Measure the real per-channel statistics (cumulative average over all levels/images).
    ims = [read_png_u8(p) for p in sorted(glob.glob(os.path.join(calibration_dir, "*.png")))]
    if not ims:
        raise ValueError(f"no calibration PNGs in {calibration_dir}")
    for _, m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    with torch.no_grad():
        for im in ims:
            x = model_input_u8(model, im)
            t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]
            model(model_input(model, t))
    for _, m in bns:
        m.momentum = 0.1
        with torch.no_grad():
            sd = m.running_var.sqrt()
            m.running_mean.add_(normal(m.running_mean.shape, 1.0) * 0.2 * sd)
            m.running_var.mul_(uniform(m.running_var.shape, 0.7, 1.5))
    model.eval()
    if model.attention is not None:
        # Rescale the head so the logits differ by O(1) between scales: attention is then
        # mixed (every scale contributes), not one-hot, and the softmax is exercised.
        with torch.no_grad():
            spread = []
            for im in ims:
                x = model_input_u8(model, im)
                t = model_input(model, torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None])
                logits = model.attention(model.features(t))
                spread.append((logits - logits.mean(dim=1, keepdim=True)).std())
            head = _head_conv(model)
            head.weight.mul_(1.0 / float(torch.stack(spread).mean()))
            head.bias.copy_(normal(head.bias.shape, 0.3))


def load_checkpoint_model(path: str):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = build(config_from_dict(ck["config"]))
    model.load_state_dict(ck["model"])
    return model.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--random", action="store_true", help="random-init model (needs --config)")
    src.add_argument("--checkpoint", help="train.py checkpoint (.pt)")
    ap.add_argument("--config", help="model config JSON (FORMAT.md §1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="output prefix: writes OUT.safetensors, OUT.json, OUT.golden.safetensors")
    ap.add_argument("--images", default=DEFAULT_IMAGES, help="directory of golden PNGs, or one PNG, or '' for none")
    ap.add_argument("--random-sizes", default="", help="also golden random images of these sizes, e.g. 1x1,7x5 (HxW)")
    ap.add_argument("--calibration", default=DEFAULT_CALIBRATION, help="PNGs that set random BN statistics")
    ap.add_argument("--no-golden", action="store_true")
    ap.add_argument("--normalize-rounding", choices=["nearest", "norm-exact"], default=None,
                    help="the int8 engine's rounding of the unit descriptors (NUMERICS.md §12) in the "
                    "exported config; the float model is the same either way (default: the checkpoint's)")
    args = ap.parse_args(argv)

    torch.set_num_threads(min(2, torch.get_num_threads()))
    if args.random:
        if not args.config:
            ap.error("--random needs --config")
        model = build(load_config(args.config))
        random_init(model, args.seed, args.calibration)
    else:
        model = load_checkpoint_model(args.checkpoint)
    write_model(model, args.out, args.normalize_rounding)
    print(f"wrote {args.out}.safetensors, {args.out}.json")
    if not args.no_golden:
        stats = write_golden(model, args.out, args.images, parse_sizes(args.random_sizes))
        print(f"wrote {args.out}.golden.safetensors")
        for k, v in stats.items():
            print(f"  {k}: {json.dumps(v)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
