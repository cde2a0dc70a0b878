"""AutoScaler in PyTorch, exactly as docs/NUMERICS.md §1-§7 define the float model.

Module and parameter names are the tensor names of docs/FORMAT.md §1, so ``state_dict()`` is
the exported safetensors file as is (``num_batches_tracked`` is ignored by readers).

Variants (FORMAT.md §1): ``single`` (feature net at factor 1), ``concat2`` (factors 1 and 2,
channels concatenated), ``x2`` (factors 1 and 2 with scale attention) and ``x4`` (factors
1/2, 1, 3/2, 2 with scale attention).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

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
        desc = sum(att[:, k : k + 1] * ups[k] for k in range(len(ups)))  # NUMERICS.md §7
        return desc, att


def build_model(config: ModelConfig) -> AutoScaler:
    return AutoScaler(config)


def load_model(safetensors_path: str, config_path: str) -> AutoScaler:
    from safetensors.torch import load_file

    cfg = ModelConfig.load(config_path)
    model = AutoScaler(cfg)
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
        d, a = model(normalize(t))
    d = d[0].permute(1, 2, 0).contiguous()
    a = None if a is None else a[0].permute(1, 2, 0).contiguous()
    return d, a
