"""A camera model for exposure changes (numpy/scipy only): scene radiance through exposure,
white balance, defocus, sensor noise, clipping, a nonlinear response and a tone curve.

Shared by the validation's ``exposure`` group (valsets.py, held-out photos) and the training
pairs' camera degradation (train_pairs.py, ``--camera-pairs``, train photos only), so both
describe one camera; the draws differ in their streams, not in the physics.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np
from scipy import ndimage



def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    v = np.clip(v, 0, 1)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


RESPONSES = ("srgb", "gamma", "filmic", "reinhard")


def _hable(x):
    a, b, c, d, e, f = 0.15, 0.50, 0.10, 0.20, 0.02, 0.30
    return (x * (a * x + c * b) + d * e) / (x * (a * x + b) + d * f) - e / f


def camera_response(x: np.ndarray, kind: str, param: float, sat: float) -> np.ndarray:
    """Display value in [0, 1] of linear sensor values ``x`` in [0, ``sat``]; non-decreasing.
    ``srgb``: the sRGB curve, white at 1 (values above clip); ``gamma``: x^(1/param), white at 1;
    ``filmic``: Hable's curve f(param·x)/f(param·sat), then 1/2.2; ``reinhard``: extended
    Reinhard with white ``sat``, then 1/2.2."""
    x = np.clip(x, 0, sat)
    if kind == "srgb":
        return linear_to_srgb(x)
    if kind == "gamma":
        return np.clip(x, 0, 1) ** (1.0 / param)
    if kind == "filmic":
        return np.clip(_hable(param * x) / _hable(param * sat), 0, 1) ** (1 / 2.2)
    if kind == "reinhard":
        return np.clip(x * (1 + x / sat ** 2) / (1 + x), 0, 1) ** (1 / 2.2)
    raise ValueError(f"unknown response {kind!r}")


def tone_curve(y: np.ndarray, s: float) -> np.ndarray:
    """y + s·y(1−y)(2y−1): an S-curve (s > 0, more contrast) or its inverse (s < 0); monotone
    for −2 < s < 1, fixes 0, ½ and 1."""
    y = np.clip(y, 0, 1)
    return y + s * y * (1 - y) * (2 * y - 1)


def draw_camera(rng: np.random.Generator, ev: float, defocus: float = 0.0) -> Dict:
    """One view's camera for exposure ``ev`` (stops relative to the photo as decoded)."""
    response = RESPONSES[int(rng.integers(len(RESPONSES)))]
    param = {"srgb": 0.0, "gamma": float(rng.uniform(1.8, 2.6)), "filmic": float(rng.uniform(2.0, 6.0)),
             "reinhard": 0.0}[response]
    wb = np.exp(np.array([rng.normal(0, 0.12), 0.0, rng.normal(0, 0.12)]))
    low = ev < -1.0
    cam = dict(ev=float(ev), wb=[float(v) for v in wb], sat=float(2 ** rng.uniform(0.0, 1.5)),
               response=response, response_param=param, tone=float(rng.uniform(-0.3, 0.6)),
               defocus_sigma=float(defocus), noise=bool(low),
               iso_gain=float(2 ** (rng.uniform(0.0, 0.8) * -ev)) if low else 1.0,
               full_well=float(rng.uniform(1000, 4000)), read_noise=float(rng.uniform(2, 8)))
    return cam


def camera_pipeline(view_srgb: np.ndarray, cam: Dict, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """A float view (sRGB-encoded, [0, 1]) through the camera ``cam`` (draw_camera): linearise,
    × 2^ev, white balance, defocus (linear light), shot + read noise if ``cam["noise"]`` (needs
    ``rng``), × ISO gain, clip at ``sat``, response, tone curve. Float in [0, 1] out."""
    x = srgb_to_linear(np.asarray(view_srgb, np.float64)) * (2.0 ** cam["ev"]) * np.asarray(cam["wb"])
    if cam.get("defocus_sigma", 0) > 0:
        x = ndimage.gaussian_filter(x, (cam["defocus_sigma"], cam["defocus_sigma"], 0), mode="nearest")
    if cam.get("noise"):
        if rng is None:
            raise ValueError("noise needs an rng")
        e = np.maximum(x, 0) * cam["full_well"]
        e = e + rng.normal(0, 1, e.shape) * np.sqrt(e) + rng.normal(0, cam["read_noise"], e.shape)
        x = e / cam["full_well"]
    x = np.clip(x * cam.get("iso_gain", 1.0), 0, cam["sat"])
    y = camera_response(x, cam["response"], cam["response_param"], cam["sat"])
    return tone_curve(y, cam["tone"])
