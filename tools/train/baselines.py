"""The rows of the paper's Table 1 that are not AutoScaler models (training and evaluation only).

- ``cnn31``: "CNN-31x31", the fully convolutional matching net of Luo et al. 2016 as the paper
  describes it (nine convolutions, no pooling, no stride, 31×31 receptive field, trained with the
  same softmax loss). Luo's nets end in a convolution with neither BN nor ReLU and put BN + ReLU
  after every other one; six 5×5 then three 3×3 kernels give 1 + 6·4 + 3·2 = 31.
- ``daisy-attention``: the paper's "Extensions to hand-crafted features": DAISY computed at K
  radii is the multi-scale feature, and an attention net (the same shape as AutoScaler's: stem,
  5 + 4 residual blocks, 1×1 head to K logits, per-pixel softmax) learns to fuse them. DAISY
  vectors are unit-norm, so their inner products lie in [−1, 1]; a learned gain (one scalar)
  sets the softmax temperature of the loss and changes no ranking.
- ``daisy-concat`` needs no training: the K unit-norm DAISY maps concatenated.

The int8 engine runs none of these (FORMAT.md describes AutoScaler models only).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from model import AutoScaler, BN_EPS, ConvBN, ModelConfig, ResBlock, describe_u8, image_tensor_u8, model_input

BASELINE_FORMAT = "autoscaler-baseline"
# DAISY radii of the multi-scale rows (the "daisy" baseline of eval.py uses radius 15 alone).
DAISY_RADII = (5, 10, 20)
CNN31_KERNELS = (5, 5, 5, 5, 5, 5, 3, 3, 3)


def daisy_stack(image_u8: np.ndarray, radii=DAISY_RADII) -> np.ndarray:
    """``[K, H, W, 200]`` float32: unit-norm dense DAISY at each radius (eval.daisy_descriptors)."""
    from eval import daisy_descriptors

    return np.stack([daisy_descriptors(image_u8, radius=r) for r in radii])


def daisy_concat(image_u8: np.ndarray) -> np.ndarray:
    """The "Daisy concat" row: ``[H, W, K·200]``."""
    s = daisy_stack(image_u8)
    return np.concatenate(list(s), axis=-1)


@dataclass
class BaselineConfig:
    variant: str
    channels: int = 32
    input_channels: int = 3
    daisy_radii: List[int] = field(default_factory=lambda: list(DAISY_RADII))

    def __post_init__(self) -> None:
        if self.variant not in ("cnn31", "daisy-attention"):
            raise ValueError(f"unknown baseline {self.variant!r}")

    def to_json_dict(self) -> Dict:
        return {
            "format": BASELINE_FORMAT,
            "variant": self.variant,
            "channels": self.channels,
            "input_channels": self.input_channels,
            "daisy_radii": self.daisy_radii,
        }

    @classmethod
    def from_json_dict(cls, d: Dict) -> "BaselineConfig":
        return cls(
            variant=d["variant"],
            channels=int(d.get("channels", 32)),
            input_channels=int(d.get("input_channels", 3)),
            daisy_radii=[int(r) for r in d.get("daisy_radii", DAISY_RADII)],
        )


class Cnn31(nn.Module):
    needs_daisy = False

    def __init__(self, config: BaselineConfig):
        super().__init__()
        self.config = config
        layers: List[nn.Module] = []
        c_in = config.input_channels
        for i, k in enumerate(CNN31_KERNELS):
            last = i == len(CNN31_KERNELS) - 1
            layers.append(nn.Conv2d(c_in, config.channels, k, padding=k // 2, bias=last))
            if not last:
                layers += [nn.BatchNorm2d(config.channels, eps=BN_EPS), nn.ReLU()]
            c_in = config.channels
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, daisy: Optional[torch.Tensor] = None):
        return self.net(x), None


class DaisyAttention(nn.Module):
    needs_daisy = True

    def __init__(self, config: BaselineConfig):
        super().__init__()
        self.config = config
        c, k = config.channels, len(config.daisy_radii)
        self.stem = ConvBN(config.input_channels, c, BN_EPS)
        self.blocks = nn.ModuleList([ResBlock(c, BN_EPS, final_relu=True) for _ in range(5 + 3)])
        self.blocks.append(ResBlock(c, BN_EPS, final_relu=False))
        self.head = nn.Conv2d(c, k, 1, bias=True)
        self.log_gain = nn.Parameter(torch.tensor(math.log(math.sqrt(20.0))))

    def forward(self, x: torch.Tensor, daisy: torch.Tensor):
        """``daisy``: ``[N, K, D, H, W]`` unit-norm DAISY maps."""
        y = self.stem(x)
        for b in self.blocks:
            y = b(y)
        att = torch.softmax(self.head(y), dim=1)  # [N, K, H, W]
        d = (att[:, :, None] * daisy).sum(dim=1)
        return d * self.log_gain.exp(), att


def build(config_dict: Dict):
    """A model for a config dict: an AutoScaler (FORMAT.md §1) or a baseline of this module."""
    if config_dict.get("format") == BASELINE_FORMAT:
        cfg = BaselineConfig.from_json_dict(config_dict)
        return (Cnn31 if cfg.variant == "cnn31" else DaisyAttention)(cfg), cfg
    cfg = ModelConfig.from_json_dict(config_dict)
    return AutoScaler(cfg), cfg


def load_config(path: str) -> Dict:
    with open(path) as f:
        return json.load(f)


def load_checkpoint(path: str):
    """(eval-mode model, iteration) from a train.py checkpoint of any Table 1 row."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model, _ = build(ck["config"])
    model.load_state_dict(ck["model"])
    return model.eval(), int(ck["iteration"])


def daisy_tensor(stacks: List[np.ndarray]) -> torch.Tensor:
    """``[N, K, D, H, W]`` from per-image ``[K, H, W, D]`` stacks."""
    return torch.from_numpy(np.stack([s.transpose(0, 3, 1, 2) for s in stacks]).astype(np.float32))


def describe(model, image_u8: np.ndarray) -> np.ndarray:
    """Eval-mode ``[H, W, C]`` descriptors of one u8 image for any Table 1 model."""
    if isinstance(model, AutoScaler):
        return describe_u8(model, image_u8)[0].numpy()
    t = image_tensor_u8(image_u8, model.config.input_channels)
    daisy = daisy_tensor([daisy_stack(image_u8, model.config.daisy_radii)]) if model.needs_daisy else None
    with torch.no_grad():
        d, _ = model(model_input(model, t), daisy)
    return d[0].permute(1, 2, 0).contiguous().numpy()
