"""AutoScaler in PyTorch, exactly as docs/NUMERICS.md §1-§7 define the float model.

Module and parameter names are the tensor names of docs/FORMAT.md §1, so ``state_dict()`` is
the exported safetensors file as is (``num_batches_tracked`` is ignored by readers).

Variants (FORMAT.md §1): ``single`` (feature net at factor 1), ``concat2`` (factors 1 and 2,
channels concatenated), ``x2`` (factors 1 and 2 with scale attention) and ``x4`` (factors
1/2, 1, 3/2, 2 with scale attention).

Version-2 configs (FORMAT.md §1.1, NUMERICS.md §11/§12) describe the feature and attention nets
as layer lists: :class:`GraphConfig` / :class:`GraphNet`. :func:`build` and :func:`load_config`
take either version; :func:`macs_per_pixel` counts the §11 MACs of either.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from input_norm import INPUT_NORMS, apply_input_norm  # NUMERICS.md §13 (numpy only)

NORMALIZE_ROUNDINGS = ("nearest", "norm-exact")  # NUMERICS.md §12's int8 rounding

BN_EPS = 1e-5

DEFAULT_SCALES = {
    "single": [1.0],
    "concat2": [1.0, 2.0],
    "x2": [1.0, 2.0],
    "x4": [0.5, 1.0, 1.5, 2.0],
}
ATTENTION_VARIANTS = ("x2", "x4")


@dataclass
class ModelConfig:
    """The JSON config of FORMAT.md §1 (``NAME.json``)."""

    variant: str = "x4"
    channels: int = 32
    input_channels: int = 3
    scales: List[float] = field(default_factory=lambda: list(DEFAULT_SCALES["x4"]))
    feature_blocks: int = 5
    attention_blocks: int = 4
    bn_eps: float = BN_EPS

    def __post_init__(self) -> None:
        if self.variant not in DEFAULT_SCALES:
            raise ValueError(f"unknown variant {self.variant!r}")
        if self.input_channels not in (1, 3):
            raise ValueError(f"input_channels must be 1 or 3, got {self.input_channels}")
        if not 1 <= self.channels <= 256:
            raise ValueError(f"channels must be in 1..=256, got {self.channels}")
        self.scales = [float(s) for s in self.scales]
        fractions = [scale_fraction(s) for s in self.scales]
        if self.variant == "single" and fractions != [Fraction(1)]:
            raise ValueError("variant 'single' has scales [1.0]")
        if self.variant == "concat2" and len(fractions) != 2:
            raise ValueError("variant 'concat2' has two scales")
        if self.has_attention:
            if Fraction(1) not in fractions:
                raise ValueError("attention variants need the factor 1.0 among their scales")
            if not 1 <= self.attention_blocks <= 8:
                raise ValueError("attention variants need 1..=8 attention blocks")
        else:
            self.attention_blocks = 0
        if not 1 <= len(fractions) <= 4:
            raise ValueError("a model has 1..=4 scales")

    @property
    def has_attention(self) -> bool:
        return self.variant in ATTENTION_VARIANTS

    @property
    def output_channels(self) -> int:
        if self.variant == "concat2":
            return self.channels * len(self.scales)
        return self.channels

    def to_json_dict(self) -> Dict:
        return {
            "format": "autoscaler-float",
            "version": 1,
            "variant": self.variant,
            "channels": self.channels,
            "input_channels": self.input_channels,
            "scales": self.scales,
            "feature_blocks": self.feature_blocks,
            "attention_blocks": self.attention_blocks,
            "bn_eps": self.bn_eps,
        }

    @classmethod
    def from_json_dict(cls, d: Dict) -> "ModelConfig":
        variant = d["variant"]
        return cls(
            variant=variant,
            channels=int(d["channels"]),
            input_channels=int(d.get("input_channels", 3)),
            scales=list(d.get("scales", DEFAULT_SCALES[variant])),
            feature_blocks=int(d.get("feature_blocks", 5)),
            attention_blocks=int(d.get("attention_blocks", 4 if variant in ATTENTION_VARIANTS else 0)),
            bn_eps=float(d.get("bn_eps", BN_EPS)),
        )

    @classmethod
    def load(cls, path: str) -> "ModelConfig":
        with open(path) as f:
            return cls.from_json_dict(json.load(f))


def scale_fraction(s: float) -> Fraction:
    """The factor ``num/den`` (num, den <= 16, FORMAT.md §1) that the float ``s`` stands for."""
    fr = Fraction(s).limit_denominator(16)
    if fr <= 0 or fr.numerator > 16 or fr.denominator > 16 or abs(float(fr) - s) > 1e-9:
        raise ValueError(f"scale {s} is not num/den with num, den <= 16")
    return fr


def pyramid_size(n: int, s: Fraction) -> int:
    """NUMERICS.md §2: ``max(1, floor(n·den/num + 1/2))`` in integers."""
    num, den = s.numerator, s.denominator
    return max(1, (2 * n * den + num) // (2 * num))


def normalize(image_u8: torch.Tensor) -> torch.Tensor:
    """NUMERICS.md §1: u8 pixels ``[N, C, H, W]`` → ``(p − 128) / 128`` as f32."""
    if image_u8.dtype != torch.uint8:
        raise TypeError(f"normalize expects uint8 pixels, got {image_u8.dtype}")
    return (image_u8.to(torch.float32) - 128.0) / 128.0


def model_input(model, images_u8: torch.Tensor) -> torch.Tensor:
    """The float input of ``model`` for u8 images ``[N, C, H, W]``: §13's per-image
    normalisation when the model's config asks for it (each image on its own), then §1."""
    norm = getattr(getattr(model, "config", None), "input_norm", "none")
    if norm != "none":
        import numpy as np

        x = images_u8.numpy()
        images_u8 = torch.from_numpy(np.stack([apply_input_norm(im.transpose(1, 2, 0), norm).transpose(2, 0, 1) for im in x]))
    return normalize(images_u8)


def luma_u8(rgb):
    """NUMERICS.md §1 luma of u8 RGB (numpy ``[..., 3]`` or torch ``[N, 3, H, W]``)."""
    if isinstance(rgb, torch.Tensor):
        r, g, b = (rgb[:, i].to(torch.int32) for i in range(3))
        return ((77 * r + 150 * g + 29 * b + 128) >> 8).to(torch.uint8).unsqueeze(1)
    import numpy as np

    a = rgb.astype(np.int32)
    return ((77 * a[..., 0] + 150 * a[..., 1] + 29 * a[..., 2] + 128) >> 8).astype(np.uint8)


def resize_bilinear(x: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """NUMERICS.md §3: bilinear, align_corners=False, no antialiasing; identity when equal."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=False)


def fuse(att: torch.Tensor, ups: Sequence[torch.Tensor]) -> torch.Tensor:
    """NUMERICS.md §7 fusion ``Σ_k a_k · F_k`` (``att`` ``[N, K, H, W]``, each ``F_k`` at W×H).

    One product, then one ``addcmul`` per further scale: a Python ``sum`` of products adds a
    ``0 +`` and materialises every product, which on a CPU costs a tenth of a small model's
    training step."""
    desc = att[:, 0:1] * ups[0]
    for k in range(1, len(ups)):
        desc = torch.addcmul(desc, att[:, k : k + 1], ups[k])
    return desc


def l2_normalize(desc: torch.Tensor) -> torch.Tensor:
    """NUMERICS.md §12 in float: ``d / max(‖d‖, 1e-12)`` over the channel axis, i.e.
    ``F.normalize(desc, dim=1, eps=1e-12)`` to within rounding, as ``d · rsqrt(max(Σd², 1e-24))``:
    on a CPU a sum of squares is several times faster than ``linalg.vector_norm`` across the
    channels of an NCHW tensor."""
    return desc * torch.rsqrt((desc * desc).sum(1, keepdim=True).clamp_min(1e-24))


class ConvBN(nn.Module):
    """3×3 conv (no bias, zero padding 1) followed by BN: the stem of NUMERICS.md §4."""

    def __init__(self, c_in: int, c_out: int, eps: float):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class ResBlock(nn.Module):
    """``y = ReLU?(x + BN2(conv2(ReLU(BN1(conv1(x))))))`` (NUMERICS.md §4)."""

    def __init__(self, c: int, eps: float, final_relu: bool):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c, eps=eps)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c, eps=eps)
        self.final_relu = final_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = x + self.bn2(self.conv2(y))
        return F.relu(y) if self.final_relu else y


class BlockStack(nn.Module):
    """``n`` residual blocks; the last one has no final ReLU."""

    def __init__(self, c: int, n: int, eps: float):
        super().__init__()
        self.blocks = nn.ModuleList([ResBlock(c, eps, final_relu=(i < n - 1)) for i in range(n)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.blocks:
            x = b(x)
        return x


class AttentionNet(nn.Module):
    """The attention net's own part (NUMERICS.md §6): ReLU(F_1) → blocks → 1×1 head → logits."""

    def __init__(self, c: int, n: int, k: int, eps: float):
        super().__init__()
        self.blocks = nn.ModuleList([ResBlock(c, eps, final_relu=(i < n - 1)) for i in range(n)])
        self.head = nn.Conv2d(c, k, 1, bias=True)

    def forward(self, f1: torch.Tensor) -> torch.Tensor:
        x = F.relu(f1)
        for b in self.blocks:
            x = b(x)
        return self.head(x)


class AutoScaler(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c = config.channels
        self.fractions = [scale_fraction(s) for s in config.scales]
        self.stem = ConvBN(config.input_channels, c, config.bn_eps)
        self.feature = BlockStack(c, config.feature_blocks, config.bn_eps)
        if config.has_attention:
            self.attention = AttentionNet(c, config.attention_blocks, len(self.fractions), config.bn_eps)
        else:
            self.attention = None

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Feature net F_s on one pyramid level (NUMERICS.md §4)."""
        return self.feature(self.stem(x))

    def level_sizes(self, h: int, w: int) -> List[Tuple[int, int]]:
        return [(pyramid_size(h, s), pyramid_size(w, s)) for s in self.fractions]

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``x``: normalised input ``[N, C_in, H, W]`` (see :func:`normalize`).

        Returns descriptors ``[N, C_out, H, W]`` and attention ``[N, K, H, W]`` (``None`` for
        ``single`` and ``concat2``).
        """
        h, w = x.shape[-2:]
        ups = []
        f1 = None
        for s, size in zip(self.fractions, self.level_sizes(h, w)):
            level = x if s == 1 else resize_bilinear(x, size)  # NUMERICS.md §2
            f = self.features(level)
            if s == 1:
                f1 = f
            ups.append(f if s == 1 else resize_bilinear(f, (h, w)))  # NUMERICS.md §5
        if self.config.variant == "single":
            return ups[0], None
        if self.config.variant == "concat2":
            return torch.cat(ups, dim=1), None  # NUMERICS.md §7
        logits = self.attention(f1)  # NUMERICS.md §6
        att = torch.softmax(logits, dim=1)
        desc = fuse(att, ups)  # NUMERICS.md §7
        return desc, att


def build_model(config: ModelConfig) -> AutoScaler:
    return AutoScaler(config)


def load_model(safetensors_path: str, config_path: str):
    """An eval-mode AutoScaler (version-1 config) or GraphNet (version 2) with its weights."""
    from safetensors.torch import load_file

    model = build(load_config(config_path))
    state = load_file(safetensors_path)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [m for m in missing if not m.endswith("num_batches_tracked")]
    if missing:
        raise ValueError(f"{safetensors_path}: missing tensors {missing}")
    unexpected = [u for u in unexpected if not u.endswith("num_batches_tracked")]
    if unexpected:
        raise ValueError(f"{safetensors_path}: unexpected tensors {unexpected}")
    return model.eval()


def image_tensor_u8(image_hwc_u8, input_channels: int) -> torch.Tensor:
    """u8 ``[1, C_in, H, W]`` from a numpy ``[H, W, C]`` or ``[H, W]`` image; an RGB image for a
    gray model becomes its NUMERICS.md §1 luma."""
    import numpy as np

    img = np.asarray(image_hwc_u8)
    if img.ndim == 2:
        img = img[..., None]
    if input_channels == 1 and img.shape[2] == 3:
        img = luma_u8(img)[..., None]
    if img.shape[2] != input_channels:
        raise ValueError(f"image has {img.shape[2]} channels, model takes {input_channels}")
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None]


def describe_u8(model: AutoScaler, image_hwc_u8) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Eval-mode descriptors of one u8 image (numpy ``[H, W, C]`` or ``[H, W]``).

    An RGB image given to a gray model is converted with the luma of NUMERICS.md §1.
    Returns ``[H, W, C_out]`` descriptors and ``[H, W, K]`` attention (or ``None``).
    """
    t = image_tensor_u8(image_hwc_u8, model.config.input_channels)
    with torch.no_grad():
        d, a = model(model_input(model, t))
    d = d[0].permute(1, 2, 0).contiguous()
    a = None if a is None else a[0].permute(1, 2, 0).contiguous()
    return d, a


# ---------------------------------------------------------------------------------------------
# Version 2: the feature and attention nets as lists of layers (NUMERICS.md §11, FORMAT.md §1.1)

GRAPH_OPS = ("conv", "upsample", "concat", "add", "relu")
_LAYER_KEYS = {
    "conv": {"name", "op", "in", "k", "stride", "out", "depthwise", "relu", "residual", "bias"},
    "upsample": {"name", "op", "in", "to"},
    "concat": {"name", "op", "in"},
    "add": {"name", "op", "in", "relu"},
    "relu": {"name", "op", "in"},
}


def _inputs(layer: Dict) -> List[str]:
    i = layer["in"]
    return list(i) if isinstance(i, (list, tuple)) else [i]


def _check_graph(layers: List[Dict], list_name: str, c_input: int) -> Dict[str, int]:
    """Validate one layer list (FORMAT.md §1.1); returns the channel count of every layer."""
    if not layers:
        raise ValueError(f"{list_name}: empty layer list")
    channels: Dict[str, int] = {"input": c_input}
    names = {l.get("name") for l in layers}
    for layer in layers:
        name, op = layer.get("name"), layer.get("op")
        where = f"{list_name}.{name}"
        if not isinstance(name, str) or not name or name == "input" or "." in name:
            raise ValueError(f"{list_name}: bad layer name {name!r}")
        if name in channels:
            raise ValueError(f"{where}: duplicate layer name")
        if op not in GRAPH_OPS:
            raise ValueError(f"{where}: unknown op {op!r}")
        extra = set(layer) - _LAYER_KEYS[op]
        if extra:
            raise ValueError(f"{where}: unknown keys {sorted(extra)}")
        ins = _inputs(layer)
        for i in ins:
            if i not in channels:
                raise ValueError(f"{where}: input {i!r} is not an earlier layer or 'input'")
        if op in ("conv", "upsample", "relu") and len(ins) != 1:
            raise ValueError(f"{where}: {op} has one input")
        if op == "add" and len(ins) != 2:
            raise ValueError(f"{where}: add has two inputs")
        if op == "concat" and (len(ins) < 1 or not isinstance(layer["in"], (list, tuple))):
            raise ValueError(f"{where}: concat's 'in' is a list")
        c_in = channels[ins[0]]
        if op == "conv":
            k, stride = int(layer.get("k", 3)), int(layer.get("stride", 1))
            if k not in (1, 3) or stride not in (1, 2):
                raise ValueError(f"{where}: k must be 1 or 3 and stride 1 or 2")
            out = int(layer["out"])
            if layer.get("depthwise", False) and out != c_in:
                raise ValueError(f"{where}: a depthwise conv has out = in channels ({c_in})")
            if not 1 <= out <= 256:
                raise ValueError(f"{where}: out must be in 1..=256")
            if layer.get("bias", False) and (layer.get("relu", False) or "residual" in layer):
                raise ValueError(f"{where}: a bias (head) conv has no relu and no residual")
            if "residual" in layer:
                r = layer["residual"]
                if r not in channels or channels[r] != out:
                    raise ValueError(f"{where}: residual {r!r} must be an earlier layer with {out} channels")
            channels[name] = out
        elif op == "upsample":
            if layer.get("to") not in names | {"input"} or layer.get("to") == name:
                raise ValueError(f"{where}: upsample 'to' must name another layer")
            channels[name] = c_in
        elif op == "concat":
            channels[name] = sum(channels[i] for i in ins)
        elif op == "add":
            if channels[ins[1]] != c_in:
                raise ValueError(f"{where}: add inputs differ in channels")
            channels[name] = c_in
        else:
            channels[name] = c_in
    return channels


def graph_sizes(layers: List[Dict], h: int, w: int) -> Dict[str, Tuple[int, int]]:
    """Map size of every layer for an input of ``h×w`` (NUMERICS.md §11: conv ``ceil(n/stride)``,
    upsample the size of its ``to`` layer, which may come later in the list)."""
    by_name = {l["name"]: l for l in layers}
    sizes: Dict[str, Tuple[int, int]] = {"input": (h, w)}
    visiting = set()

    def size(name: str) -> Tuple[int, int]:
        if name in sizes:
            return sizes[name]
        if name in visiting:
            raise ValueError(f"layer {name!r}: its size depends on itself (upsample 'to' cycle)")
        visiting.add(name)
        layer = by_name[name]
        ins = _inputs(layer)
        op = layer["op"]
        if op == "conv":
            s = int(layer.get("stride", 1))
            ih, iw = size(ins[0])
            out = ((ih + s - 1) // s, (iw + s - 1) // s)
        elif op == "upsample":
            size(ins[0])
            out = size(layer["to"])
        else:
            out = size(ins[0])
            for i in ins[1:]:
                if size(i) != out:
                    raise ValueError(f"layer {name!r}: inputs of sizes {out} and {size(i)} differ")
        if op == "conv" and "residual" in layer and size(layer["residual"]) != out:
            raise ValueError(f"layer {name!r}: residual {layer['residual']!r} has size {size(layer['residual'])}, not {out}")
        visiting.discard(name)
        sizes[name] = out
        return out

    for layer in layers:
        size(layer["name"])
    return sizes


def graph_macs(layers: List[Dict], c_input: int, h: int, w: int) -> int:
    """NUMERICS.md §11's MAC count of one layer list on an ``h×w`` input."""
    channels = _check_graph(layers, "graph", c_input)
    sizes = graph_sizes(layers, h, w)
    total = 0
    for layer in layers:
        if layer["op"] != "conv":
            continue
        k = int(layer.get("k", 3))
        c_in = channels[_inputs(layer)[0]]
        per = k * k * (c_in if layer.get("depthwise", False) else c_in * int(layer["out"]))
        oh, ow = sizes[layer["name"]]
        total += per * oh * ow
    return total


@dataclass
class GraphConfig:
    """The version-2 JSON config of FORMAT.md §1.1."""

    feature: List[Dict]
    attention: Optional[List[Dict]] = None
    input_channels: int = 3
    scales: List[float] = field(default_factory=lambda: [1.0])
    bn_eps: float = BN_EPS
    normalize: bool = False
    input_norm: str = "none"
    # NUMERICS.md §12: how the int8 engine rounds the unit descriptors ("nearest" or
    # "norm-exact"); the float model is the same either way, so export.py chooses it.
    normalize_rounding: str = "nearest"

    variant = "graph"

    def __post_init__(self) -> None:
        if self.input_channels not in (1, 3):
            raise ValueError(f"input_channels must be 1 or 3, got {self.input_channels}")
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {self.input_norm!r}")
        if self.normalize_rounding not in NORMALIZE_ROUNDINGS:
            raise ValueError(f"normalize_rounding must be one of {NORMALIZE_ROUNDINGS}, got {self.normalize_rounding!r}")
        if self.normalize_rounding != "nearest" and not self.normalize:
            raise ValueError("normalize_rounding needs normalize")
        self.scales = [float(s) for s in self.scales]
        fractions = [scale_fraction(s) for s in self.scales]
        if not 1 <= len(fractions) <= 4:
            raise ValueError("a model has 1..=4 scales")
        if len(set(fractions)) != len(fractions):
            raise ValueError("scales must be distinct")
        self.feature = [dict(l) for l in self.feature]
        ch = _check_graph(self.feature, "feature", self.input_channels)
        self.channels = ch[self.feature[-1]["name"]]
        if len(fractions) > 1:
            if Fraction(1) not in fractions:
                raise ValueError("a multi-scale model needs the factor 1.0 among its scales")
            if not self.attention:
                raise ValueError("a multi-scale model needs an attention list")
            self.attention = [dict(l) for l in self.attention]
            _check_graph(self.attention, "attention", self.channels)
            head = self.attention[-1]
            if head["op"] != "conv" or not head.get("bias", False) or int(head["out"]) != len(fractions):
                raise ValueError(f"attention's last layer is the head: a conv with bias and out = {len(fractions)}")
        elif self.attention:
            raise ValueError("a one-scale model has no attention list")
        else:
            self.attention = None

    @property
    def has_attention(self) -> bool:
        return self.attention is not None

    @property
    def output_channels(self) -> int:
        return self.channels

    def to_json_dict(self) -> Dict:
        d = {
            "format": "autoscaler-float",
            "version": 2,
            "input_channels": self.input_channels,
            "scales": self.scales,
            "bn_eps": self.bn_eps,
            "normalize": self.normalize,
            "feature": [dict(l) for l in self.feature],
        }
        if self.input_norm != "none":  # absent in the configs that predate §13: their bytes stay
            d["input_norm"] = self.input_norm
        if self.normalize_rounding != "nearest":  # likewise for §12's norm correction
            d["normalize_rounding"] = self.normalize_rounding
        if self.attention is not None:
            d["attention"] = [dict(l) for l in self.attention]
        return d

    @classmethod
    def from_json_dict(cls, d: Dict) -> "GraphConfig":
        if int(d.get("version", 1)) != 2:
            raise ValueError("GraphConfig reads version-2 configs")
        return cls(
            feature=list(d["feature"]),
            attention=list(d["attention"]) if d.get("attention") else None,
            input_channels=int(d.get("input_channels", 3)),
            scales=list(d.get("scales", [1.0])),
            bn_eps=float(d.get("bn_eps", BN_EPS)),
            normalize=bool(d.get("normalize", False)),
            input_norm=str(d.get("input_norm", "none")),
            normalize_rounding=str(d.get("normalize_rounding", "nearest")),
        )

    @classmethod
    def load(cls, path: str) -> "GraphConfig":
        with open(path) as f:
            return cls.from_json_dict(json.load(f))


class GraphConv(nn.Module):
    """One **conv** layer of §11: ``conv`` (no bias) → ``bn``, or ``conv`` with bias (the head)."""

    def __init__(self, layer: Dict, c_in: int, eps: float):
        super().__init__()
        k = int(layer.get("k", 3))
        out = int(layer["out"])
        self.stride = int(layer.get("stride", 1))
        groups = c_in if layer.get("depthwise", False) else 1
        has_bias = bool(layer.get("bias", False))
        self.conv = nn.Conv2d(c_in, out, k, self.stride, padding=(k - 1) // 2, groups=groups, bias=has_bias)
        self.bn = None if has_bias else nn.BatchNorm2d(out, eps=eps)

    def forward(self, x: torch.Tensor, residual: Optional[torch.Tensor] = None, relu: bool = False) -> torch.Tensor:
        y = self.conv(x)
        if self.bn is not None:
            y = self.bn(y)
        if residual is not None:
            y = y + residual
        return F.relu(y) if relu else y


class LayerGraph(nn.Module):
    """A layer list run on one input. Each conv layer ``L`` is the submodule ``L``, so a list
    ``X`` has the FORMAT.md §1.1 tensors ``X.L.conv.weight``, ``X.L.bn.*`` / ``X.L.conv.bias``."""

    def __init__(self, layers: List[Dict], c_input: int, eps: float):
        super().__init__()
        self._graph_layers = [dict(l) for l in layers]
        self._graph_channels = _check_graph(self._graph_layers, "graph", c_input)
        for layer in self._graph_layers:
            if layer["op"] == "conv":
                # Straight into _modules (as add_module does, without its attribute check): a
                # layer may be called "half" or "train" like an nn.Module method. Reach it with
                # :meth:`layer`.
                self._modules[layer["name"]] = GraphConv(layer, self._graph_channels[_inputs(layer)[0]], eps)

    def layer(self, name: str) -> "GraphConv":
        return self._modules[name]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        layers = self._graph_layers
        sizes = graph_sizes(layers, *x.shape[-2:])
        vals: Dict[str, torch.Tensor] = {"input": x}
        for layer in layers:
            name, op = layer["name"], layer["op"]
            ins = [vals[i] for i in _inputs(layer)]
            if op == "conv":
                res = vals[layer["residual"]] if "residual" in layer else None
                y = self._modules[name](ins[0], res, bool(layer.get("relu", False)))
            elif op == "upsample":
                y = resize_bilinear(ins[0], sizes[layer["to"]])
            elif op == "concat":
                y = torch.cat(ins, dim=1)
            elif op == "add":
                y = ins[0] + ins[1]
                if layer.get("relu", False):
                    y = F.relu(y)
            else:
                y = F.relu(ins[0])
            vals[name] = y
        return vals[layers[-1]["name"]]


class GraphNet(nn.Module):
    """A version-2 AutoScaler: the §11 feature graph shared across the §2 pyramid, the attention
    graph on F_1, §5 resampling of every F_s (and of the logits) to W×H, §6 softmax, §7 fusion and
    the §12 normalisation. Same forward contract as :class:`AutoScaler`."""

    needs_daisy = False  # baselines.describe calls model(x, None) for non-AutoScaler models

    def __init__(self, config: GraphConfig):
        super().__init__()
        self.config = config
        self.fractions = [scale_fraction(s) for s in config.scales]
        self.feature = LayerGraph(config.feature, config.input_channels, config.bn_eps)
        self.attention = LayerGraph(config.attention, config.channels, config.bn_eps) if config.has_attention else None

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.feature(x)

    def level_sizes(self, h: int, w: int) -> List[Tuple[int, int]]:
        return [(pyramid_size(h, s), pyramid_size(w, s)) for s in self.fractions]

    def forward(self, x: torch.Tensor, _daisy=None) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        h, w = x.shape[-2:]
        ups, f1 = [], None
        for s, size in zip(self.fractions, self.level_sizes(h, w)):
            level = x if s == 1 else resize_bilinear(x, size)  # NUMERICS.md §2
            f = self.features(level)
            if s == 1:
                f1 = f
            ups.append(resize_bilinear(f, (h, w)))  # NUMERICS.md §5 (identity when equal)
        att = None
        if self.attention is None:
            desc = ups[0]
        else:
            logits = resize_bilinear(self.attention(f1), (h, w))  # NUMERICS.md §11
            att = torch.softmax(logits, dim=1)
            desc = fuse(att, ups)  # NUMERICS.md §7
        if self.config.normalize:
            desc = l2_normalize(desc)  # NUMERICS.md §12
        return desc, att


def config_from_dict(d: Dict):
    """ModelConfig (version 1) or GraphConfig (version 2) of a FORMAT.md §1 JSON dict."""
    if int(d.get("version", 1)) == 2:
        return GraphConfig.from_json_dict(d)
    return ModelConfig.from_json_dict(d)


def load_config(path: str):
    with open(path) as f:
        return config_from_dict(json.load(f))


def build(config):
    """AutoScaler for a ModelConfig, GraphNet for a GraphConfig (or either JSON dict)."""
    if isinstance(config, dict):
        config = config_from_dict(config)
    return GraphNet(config) if isinstance(config, GraphConfig) else AutoScaler(config)


def macs_per_pixel(config, width: int = 320, height: int = 240) -> float:
    """NUMERICS.md §11: conv MACs of every pyramid level and of the attention net per output pixel
    of a ``width×height`` image (a config object, a JSON dict or a path)."""
    if isinstance(config, str):
        config = load_config(config)
    elif isinstance(config, dict):
        config = config_from_dict(config)
    fr = [scale_fraction(s) for s in config.scales]
    total = 0
    if isinstance(config, GraphConfig):
        f1_size = None
        for s in fr:
            lh, lw = pyramid_size(height, s), pyramid_size(width, s)
            total += graph_macs(config.feature, config.input_channels, lh, lw)
            if s == 1:
                f1_size = graph_sizes(config.feature, lh, lw)[config.feature[-1]["name"]]
        if config.has_attention:
            total += graph_macs(config.attention, config.channels, *f1_size)
    else:
        c = config.channels
        per_level = 9 * config.input_channels * c + config.feature_blocks * 2 * 9 * c * c
        for s in fr:
            total += per_level * pyramid_size(height, s) * pyramid_size(width, s)
        if config.has_attention:
            total += (config.attention_blocks * 2 * 9 * c * c + c * len(fr)) * width * height
    return total / (width * height)
