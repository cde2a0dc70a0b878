"""Write the version-2 graph configs (FORMAT.md §1.1) of the small AutoScaler models and print
their MACs per output pixel (NUMERICS.md §11, at 320×240).

    python tools/train/make_configs.py            # writes tools/train/configs/{mcu,mid}-*.json
                                                  # and the paper models' *-c32-v2.json

Every model keeps AutoScaler's structure: one feature net shared by every pyramid level, fused
by a per-pixel softmax attention over the levels. The feature net is a small U-net:

- a shallow full-resolution path (one 3×3 conv) for localisation;
- an encoder of stride-2 3×3 convs (1/2, 1/4, 1/8 of the level), each stage followed by
  depthwise-separable residual blocks (3×3 depthwise → ReLU → 1×1 → + input → ReLU), where the
  context (receptive field) is gathered cheaply;
- a decoder that upsamples each stage to the one above (upsample to a named layer), concatenates
  it with that stage and mixes with a 1×1 conv;
- F = a 1×1 conv of [decoder at 1/2 upsampled to full size, full-resolution path].

The attention net reads ReLU(F_1) through a stride-2 depthwise 3×3 + 1×1, a stride-2 3×3 and a
depthwise-separable block, and ends in the 1×1 head (K logits at 1/4 size, upsampled to W×H).
"""

from __future__ import annotations

import json
import os
import sys
from typing import Dict, List, Sequence

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import model  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def conv(name, src, out, k=3, stride=1, relu=True, depthwise=False, residual=None, bias=False) -> Dict:
    d = {"name": name, "op": "conv", "in": src, "k": k, "out": out}
    if stride != 1:
        d["stride"] = stride
    if depthwise:
        d["depthwise"] = True
    if relu:
        d["relu"] = True
    if residual:
        d["residual"] = residual
    if bias:
        d["bias"] = True
    return d


def sep_blocks(prefix: str, src: str, width: int, n: int) -> (List[Dict], str):
    """``n`` residual depthwise-separable blocks at ``width`` channels."""
    layers = []
    for i in range(n):
        dw, pw = f"{prefix}b{i}dw", f"{prefix}b{i}pw"
        layers += [conv(dw, src, width, depthwise=True), conv(pw, dw, width, k=1, residual=src)]
        src = pw
    return layers, src


def decoder(enc: Sequence[str], dec: Sequence[int], out: int) -> List[Dict]:
    """The U-Net decoder over the encoder stages' outputs ``enc`` (finest first): from the
    coarsest up, each stage up-sampled to the next finer one, concatenated with it and mixed by
    a 1×1 to ``dec[i]``; last, up-sampled to full resolution, concatenated with ``full`` and a
    1×1 to the ``out`` feature channels."""
    layers, top = [], enc[-1]
    for i in range(len(enc) - 2, -1, -1):
        layers += [
            {"name": f"u{i}", "op": "upsample", "in": top, "to": enc[i]},
            {"name": f"c{i}", "op": "concat", "in": [f"u{i}", enc[i]]},
            conv(f"d{i}", f"c{i}", dec[i], k=1),
        ]
        top = f"d{i}"
    return layers + [
        {"name": "up", "op": "upsample", "in": top, "to": "full"},
        {"name": "cat", "op": "concat", "in": ["up", "full"]},
        conv("f", "cat", out, k=1, relu=False),
    ]


def unet_feature(full: int, widths: Sequence[int], blocks: Sequence[int], dec: Sequence[int], out: int) -> List[Dict]:
    """The feature list: ``widths``/``blocks`` per encoder stage (1/2, 1/4, ...), ``dec`` the
    decoder width per stage (same order; the coarsest stage's decoder is its encoder output)."""
    layers = [conv("full", "input", full)]
    enc, src = [], "input"
    for i, (w, n) in enumerate(zip(widths, blocks)):
        layers.append(conv(f"e{i}", src, w, stride=2))
        bl, src = sep_blocks(f"e{i}", f"e{i}", w, n)
        layers += bl
        enc.append(src)
    return layers + decoder(enc, dec, out)


def stream_feature(full: int, widths: Sequence[int], blocks: Sequence[int], dec: Sequence[int], out: int,
                   skips: Sequence[int]) -> List[Dict]:
    """``unet_feature`` shaped for the streamed schedule (issue 17): each skip goes through a 1×1
    projection to ``skips[i]`` channels (the engine runs it ahead of the decoder, so the lag is
    held at the projection's width: ``Graph::runs_ahead``), and the deepest stage's blocks are
    1×1 only (each 3×3 at ⅛ resolution added 8 rows of look-ahead at full resolution)."""
    layers = [conv("full", "input", full)]
    enc, src = [], "input"
    deepest = len(widths) - 1
    for i, (w, n) in enumerate(zip(widths, blocks)):
        layers.append(conv(f"e{i}", src, w, stride=2))
        src = f"e{i}"
        for b in range(n):
            if i == deepest:
                layers.append(conv(f"e{i}b{b}pw", src, w, k=1, residual=src))
                src = f"e{i}b{b}pw"
            else:
                bl, src = sep_blocks(f"e{i}b{b}", src, w, 1)
                for layer in bl:  # sep_blocks names its one block "<prefix>b0..."
                    layer["name"] = layer["name"].replace(f"e{i}b{b}b0", f"e{i}b{b}")
                    if layer["in"].startswith(f"e{i}b{b}b0"):
                        layer["in"] = layer["in"].replace(f"e{i}b{b}b0", f"e{i}b{b}")
                src = bl[-1]["name"]
                layers += bl
        if i < deepest:
            layers.append(conv(f"s{i}", src, skips[i], k=1))
            enc.append(f"s{i}")
        else:
            enc.append(src)
    return layers + decoder(enc, dec, out)


def budget_feature(full: int, widths: Sequence[int], skips: Sequence[int], dec: Sequence[int], out: int) -> List[Dict]:
    """The firmware budget's feature net (issue 38 item 3): ``stream_feature``'s shape (skip
    projections run ahead, a pointwise deepest stage) with one block per stage, and F not a 1×1
    of a full-resolution concat but the full-resolution path's 1×1 plus the decoder's output
    up-sampled (``residual``): the decoder's last 1×1 (no ReLU) mixes at half resolution what
    F's 1×1 mixed at full, a quarter of its MACs, and the full-resolution concat is gone."""
    layers = [conv("full", "input", full)]
    enc, src = [], "input"
    deepest = len(widths) - 1
    for i, w in enumerate(widths):
        layers.append(conv(f"e{i}", src, w, stride=2))
        if i == deepest:
            layers.append(conv(f"e{i}b0pw", f"e{i}", w, k=1, residual=f"e{i}"))
            src = f"e{i}b0pw"
            enc.append(src)
        else:
            bl, src = sep_blocks(f"e{i}", f"e{i}", w, 1)
            layers += bl
            layers.append(conv(f"s{i}", src, skips[i], k=1))
            enc.append(f"s{i}")
    top = enc[-1]
    for i in range(len(enc) - 2, -1, -1):
        layers += [
            {"name": f"u{i}", "op": "upsample", "in": top, "to": enc[i]},
            {"name": f"c{i}", "op": "concat", "in": [f"u{i}", enc[i]]},
            conv(f"d{i}", f"c{i}", out if i == 0 else dec[i], k=1, relu=i != 0),
        ]
        top = f"d{i}"
    return layers + [
        {"name": "up", "op": "upsample", "in": top, "to": "full"},
        conv("f", "full", out, k=1, relu=False, residual="up"),
    ]


def stream_attention(width: int, k: int, out: int) -> List[Dict]:
    """One stride-2 stage on F itself (no ReLU copy of F to hold), a depthwise-separable block
    and the head: F's look-ahead is one stage, not two."""
    return [
        conv("a0dw", "input", out, stride=2, depthwise=True),
        conv("a0", "a0dw", width, k=1),
        conv("a1dw", "a0", width, depthwise=True),
        conv("a1", "a1dw", width, k=1, residual="a0"),
        conv("head", "a1", k, k=1, relu=False, bias=True),
    ]


def attention(width: int, k: int) -> List[Dict]:
    return [
        {"name": "r", "op": "relu", "in": "input"},
        conv("a0dw", "r", None, stride=2, depthwise=True),
        conv("a0", "a0dw", width, k=1),
        conv("a1", "a0", width, stride=2),
        conv("a2dw", "a1", width, depthwise=True),
        conv("a2", "a2dw", width, k=1, residual="a1"),
        conv("head", "a2", k, k=1, relu=False, bias=True),
    ]


def graph_config(feature: List[Dict], scales: Sequence[float], att_width: int, normalize=True) -> Dict:
    out = feature[-1]["out"]
    att = attention(att_width, len(scales)) if len(scales) > 1 else None
    if att:
        att[1]["out"] = out  # the depthwise conv keeps F's channels
    d = {"format": "autoscaler-float", "version": 2, "input_channels": 3, "scales": list(map(float, scales)),
         "bn_eps": 1e-5, "normalize": normalize, "feature": feature}
    if att:
        d["attention"] = att
    return d


def paper_blocks(prefix: str, src: str, width: int, n: int) -> List[Dict]:
    """The paper's residual blocks (NUMERICS.md §4): ``y = ReLU?(x + conv(ReLU(conv(x))))``, two
    3×3 convs each (BN folded at export); the last block has no final ReLU."""
    layers = []
    for i in range(n):
        a, b = f"{prefix}{i}a", f"{prefix}{i}b"
        layers += [conv(a, src, width), conv(b, a, width, residual=src, relu=i < n - 1)]
        src = b
    return layers


def paper_config(width: int, scales: Sequence[float], feature_blocks: int, attention_blocks: int) -> Dict:
    """The paper's single / x2 / x4 (version-1 ``AutoScaler``) as a version-2 graph with the
    descriptor normalisation, so that they train with the whole-image matching recipe and
    the engine emits normalised descriptors (issue 16): a 3×3 stem and ``feature_blocks``
    residual blocks; the attention net reads ReLU(F_1) through ``attention_blocks`` blocks into
    the 1×1 head. Same weights and MACs as the version-1 model of the same size."""
    feature = [conv("stem", "input", width)] + paper_blocks("fb", "stem", width, feature_blocks)
    d = {"format": "autoscaler-float", "version": 2, "input_channels": 3, "scales": list(map(float, scales)),
         "bn_eps": 1e-5, "normalize": True, "feature": feature}
    if len(scales) > 1:
        att = [{"name": "r", "op": "relu", "in": "input"}]
        att += paper_blocks("ab", "r", width, attention_blocks)
        att.append(conv("head", att[-1]["name"], len(scales), k=1, relu=False, bias=True))
        d["attention"] = att
    return d


MODELS = {
    # ≤ 6 000 MACs per output pixel.
    "mcu-c32": graph_config(
        unet_feature(full=12, widths=(24, 40, 64), blocks=(1, 2, 2), dec=(32, 40), out=32),
        scales=(1.0, 2.0, 4.0), att_width=16),
    # The same budget, shaped for the streamed schedule (issue 17): skip projections, a
    # pointwise deepest stage and a one-stage attention net; 35 % less streamed scratch.
    "mcu-stream-c32": dict(
        graph_config(
            stream_feature(full=12, widths=(24, 40, 64), blocks=(1, 2, 2), dec=(32, 40), out=32, skips=(8, 16)),
            scales=(1.0, 2.0, 4.0), att_width=16),
        attention=stream_attention(16, 3, 32)),
    # The firmware budget (issue 38 item 3): ~45 % of mcu-c32's MACs, a third less streamed
    # scratch; attention with a one-stage look-ahead on F itself.
    "mcu-budget-c32": dict(
        graph_config(
            budget_feature(full=12, widths=(16, 32, 48), skips=(8, 16), dec=(None, 32), out=32),
            scales=(1.0, 2.0, 4.0), att_width=16),
        attention=stream_attention(16, 3, 32)),
    # ≤ 26 000 MACs per output pixel.
    "mid-c64": graph_config(
        unet_feature(full=24, widths=(48, 96, 128), blocks=(1, 3, 3), dec=(64, 96), out=64),
        scales=(1.0, 2.0, 4.0), att_width=32),
    # The paper's Table 1 models, retrained with the matching recipe (same sizes as configs/
    # single-c32.json, x2-c32.json, x4-c32.json).
    "single-c32-v2": paper_config(32, (1.0,), feature_blocks=5, attention_blocks=0),
    "x2-c32-v2": paper_config(32, (1.0, 2.0), feature_blocks=5, attention_blocks=4),
    "x4-c32-v2": paper_config(32, (0.5, 1.0, 1.5, 2.0), feature_blocks=5, attention_blocks=4),
}


def main() -> int:
    for name, cfg in MODELS.items():
        model.GraphConfig.from_json_dict(cfg)  # validates
        path = os.path.join(HERE, "configs", f"{name}.json")
        with open(path, "w") as f:
            json.dump(cfg, f, indent=1)
            f.write("\n")
        m = model.build(cfg)
        params = sum(p.numel() for p in m.parameters())
        print(f"{name}: {model.macs_per_pixel(cfg):,.0f} MACs/pixel at 320x240, {params:,} parameters -> {path}")
    for name in ("single-c32", "x2-c32", "x4-c32"):
        print(f"{name}: {model.macs_per_pixel(os.path.join(HERE, 'configs', name + '.json')):,.0f} MACs/pixel")
    return 0


if __name__ == "__main__":
    sys.exit(main())
